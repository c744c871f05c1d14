"""The one error the network layer raises: a network, architecture or checkpoint that
sensopt cannot use, said in one line."""
from __future__ import annotations

from ..core.errors import SensoptError
from ..core.names import one_line


class NetworkError(SensoptError, ValueError):
    """A network, architecture or checkpoint that sensopt cannot use (one-line message).

    Whitespace runs (newlines included) become one space and any other non-printable
    character is escaped, so text from a hostile file cannot break the line or reach the
    terminal as an escape sequence.
    """

    def __init__(self, message="", *rest):
        super().__init__(one_line(message), *rest)


__all__ = ["NetworkError"]
