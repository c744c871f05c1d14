"""What differs between the Python versions sensopt supports (3.10 and later), and the one
TOML reader every TOML input goes through."""
from __future__ import annotations

import re

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, from the package index
    import tomli as tomllib

from .params import MAX_NESTING, TEXT_CAP, bracket_depth, data_depth, read_input_bytes

# what may hold a bracket that is not an array or an inline table: strings (multi-line
# first) and comments; removed before the brackets are counted
_TOML_NOT_CODE = re.compile(r'"""(?:[^\\]|\\[\s\S])*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:[^"\\\n]|\\.)*"'
                            r"|'[^'\n]*'|#[^\n]*")


def read_toml(path, error, *, what: str = "file", invalid: str = "not valid TOML") -> dict:
    """The TOML document at ``path``; a file that cannot be read or parsed raises
    ``error(message)``, the message naming the path in one line. The file must be a
    regular file of at most :data:`~sensopt.core.params.TEXT_CAP` bytes (checked before
    reading), and its arrays, tables and dotted keys nest at most
    :data:`~sensopt.core.params.MAX_NESTING` deep. ``what`` names the file in the size and
    type errors; ``invalid`` opens the message of a parse error."""
    data = read_input_bytes(path, what, TEXT_CAP, lambda problem: error(f"{path}: {problem}"))
    return loads_toml(data, str(path), error, invalid=invalid)


def loads_toml(data: bytes, where: str, error, *, invalid: str = "not valid TOML") -> dict:
    """The TOML document in ``data`` (read by the caller); the checks of :func:`read_toml`."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise error(f"{where}: cannot read (not UTF-8 text)") from None
    too_deep = f"{where}: arrays and tables nested more than {MAX_NESTING} deep (sensopt reads at most {MAX_NESTING})"
    if bracket_depth(_TOML_NOT_CODE.sub("", text)) > MAX_NESTING:
        raise error(too_deep)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: {invalid} ({exc})") from None
    except RecursionError:
        raise error(too_deep) from None
    if data_depth(doc) > MAX_NESTING:  # dotted keys and table headers nest without brackets
        raise error(too_deep)
    return doc


__all__ = ["loads_toml", "read_toml", "tomllib"]
