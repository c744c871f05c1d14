"""The one way in: :func:`read_captures` reads an ``.npz`` archive or a folder of PNG frames."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Union

from .folder import read_folder
from .npz import read_npz
from .preprocess import Preprocess, as_preprocess
from .record import Captures, CapturesError, PathLike

__all__ = ["read_captures"]


def read_captures(path: PathLike, preprocess: Union[Preprocess, Mapping, None] = None) -> Captures:
    """Read captures from an ``.npz`` archive or a folder of PNG frames.

    A folder holds ``clear/`` and one subfolder per condition with the same frame files;
    ``preprocess`` (or, when None, the folder's ``preprocess.toml``) is applied to every
    full-resolution frame. For an npz the spec, when given, is applied to its frames.
    """
    p = Path(path)
    where = str(path)
    spec = as_preprocess(preprocess, where)
    if p.is_dir():
        return read_folder(p, spec)
    if not p.exists():
        raise CapturesError(where, "no such file or folder")
    return read_npz(p, spec)
