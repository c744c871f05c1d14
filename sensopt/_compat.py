"""What differs between the Python versions sensopt supports (3.10 and later)."""
from __future__ import annotations

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, from the package index
    import tomli as tomllib

__all__ = ["tomllib"]
