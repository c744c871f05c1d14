"""Names read from files (conditions, models, cases): how they may be printed.

A name comes from a captures file, a checkpoint's file name or a result JSON, so it is
untrusted: it is never printed raw (control characters could forge a table row or drive
the terminal) and never becomes part of a path (paths are built from hashes).
"""
from __future__ import annotations

import re

# letters, digits and _ . + -, starting with a letter or digit: no path separator, no
# leading dot, nothing a terminal interprets
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def is_safe_name(name) -> bool:
    return isinstance(name, str) and SAFE_NAME.fullmatch(name) is not None


def check_name(name, what: str) -> str:
    """``name`` when it matches :data:`SAFE_NAME`; ValueError naming it (escaped) otherwise."""
    if not is_safe_name(name):
        raise ValueError(f"{what} {safe_text(repr(name))} is not a safe name: use 1-64 letters, "
                         f"digits, '_', '.', '+' or '-', starting with a letter or digit")
    return name



def safe_text(value) -> str:
    """A name as it may be printed: control and non-ASCII characters escaped."""
    text = str(value)
    if text.isascii() and text.isprintable():
        return text
    return ascii(text)[1:-1]


def printable(value) -> str:
    """Text sensopt composed around values from files (a table cell, a note) as it may be
    printed: every character that is not printable (controls, terminal escapes,
    bidirectional overrides) escaped; printable text, sensopt's own marks such as the
    dagger included, kept as it is."""
    text = str(value)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in text)


#: how a spreadsheet's formula may start a cell (OWASP's CSV injection list: = + - @, tab, CR)
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_text(value) -> str:
    """A text cell of a CSV sensopt writes: one that starts like a formula, or with the
    quote itself, gets a leading ``'``, so a spreadsheet shows it as text and never
    evaluates it. Only text goes through here; numbers stay numbers (``-0.0123``)."""
    text = str(value)
    return "'" + text if text.startswith(FORMULA_START + ("'",)) else text


def csv_text_read(cell: str) -> str:
    """The text :func:`csv_text` wrote into ``cell``."""
    return cell[1:] if cell.startswith("'") else cell


def one_line(message) -> str:
    """An error message as one printable line: whitespace runs (newlines included) become
    one space and every other control or non-ASCII character is escaped."""
    return safe_text(" ".join(str(message).split()))


__all__ = ["FORMULA_START", "SAFE_NAME", "check_name", "csv_text", "csv_text_read", "is_safe_name", "one_line",
           "printable", "safe_text"]
