"""Captures: the clear and condition frames at P poses that span the disturbance family.

``record.py`` holds the :class:`Captures` record and its one validation; ``preprocess.py``
the crop and exact area downsampling (:class:`Preprocess`, :func:`area_weights`);
``npz.py`` reads and writes ``.npz`` archives; ``png.py`` decodes PNG frames (8 and 16
bits); ``folder.py`` reads a folder of PNG frames; ``read.py`` is the one way in,
:func:`read_captures`. Every problem is a one-line :class:`CapturesError` naming the file.
docs/captures.md describes the formats.
"""
from .npz import write_captures
from .png import MAX_FRAME_PIXELS
from .preprocess import Preprocess, area_weights
from .read import read_captures
from .record import (CONDITION_NAME_RE, RESERVED_KEYS, Captures, CapturesError, captures_from_arrays,
                     check_condition_name)

__all__ = ["CONDITION_NAME_RE", "Captures", "CapturesError", "MAX_FRAME_PIXELS", "Preprocess", "RESERVED_KEYS",
           "area_weights", "captures_from_arrays", "check_condition_name", "read_captures", "write_captures"]
