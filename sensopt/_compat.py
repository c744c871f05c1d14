"""What differs between the Python versions sensopt supports (3.10 and later)."""
from __future__ import annotations

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, from the package index
    import tomli as tomllib



def read_toml(path, error) -> dict:
    """The TOML document at ``path``; a file that cannot be read or parsed raises
    ``error(message)``, the message naming the path in one line."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None


__all__ = ["read_toml", "tomllib"]
