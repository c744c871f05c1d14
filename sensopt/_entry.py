"""What a module run as ``python -m sensopt[.module]`` does before it imports anything else.

``python -m`` puts the working folder first on ``sys.path``, so a ``numpy.py`` or
``argparse.py`` lying there would be imported instead of the real one. The ``sensopt``
command does not (its first entry is the folder of the script); ``python -m`` does, and by
the time a module's own code runs, only the ``sensopt`` package itself (and what Python
imports to start) has been found that way.
"""
from __future__ import annotations

import os
import sys


def drop_working_folder() -> None:
    """Remove the working folder (``''`` or its path) from ``sys.path``."""
    try:
        here = os.path.realpath(os.getcwd())
    except OSError:  # the working folder is gone: only '' can name it
        here = None
    sys.path[:] = [p for p in sys.path
                   if p != "" and not (here is not None and os.path.realpath(p) == here)]


__all__ = ["drop_working_folder"]
