"""Errors that reach the user as one line.

Library code raises :class:`InputError` (a ``ValueError``) for anything wrong with
what the user handed in: a file, a value, a flag. The CLI prints it as
``edge-buffet: error: <message>`` and exits 2, without a traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from pathlib import Path


class InputError(ValueError):
    """Bad input from the user: the message names the file or value at fault.

    The message is kept to one line: text from elsewhere (a YAML parser's report, an
    exception's own message) is joined with "; " where it had line breaks."""

    def __init__(self, message: object = "") -> None:
        text = str(message)
        if "\n" in text:
            text = "; ".join(" ".join(part.split()) for part in text.splitlines() if part.strip())
        super().__init__(text)


def suggest(word: str, choices: Iterable[str]) -> str:
    """A ``" (did you mean 'x'?)"`` suffix for the closest choice, or ``""``."""
    options = list(choices)
    close = difflib.get_close_matches(word, options, n=1, cutoff=0.6)
    if not close and word:  # a prefix is a likely abbreviation: 'jetson' -> 'jetson-agx-xavier'
        close = [c for c in options if c.startswith(word)][:1]
    return f" (did you mean {close[0]!r}?)" if close else ""


def where(path: str | Path, line: int | None = None) -> str:
    """``"path"`` or ``"path:line"`` for error messages."""
    return f"{path}:{line}" if line is not None else str(path)
