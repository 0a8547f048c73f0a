"""The one error of the bag package, :class:`BagError`, and its one-line wording."""
from __future__ import annotations

__all__ = ["BagError", "one_line"]


class BagError(Exception):
    """A bag that cannot be read (missing, corrupt, truncated, unknown format). One line."""


def one_line(exc: BaseException) -> str:
    """Return the text of ``exc`` on one line of at most 300 characters (its type if empty)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."
