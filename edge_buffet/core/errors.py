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
    exception's own message) is joined with "; " where it had line breaks. It is also kept
    short: a message longer than :data:`MAX_MESSAGE` characters (a hostile file's 10 MB
    line quoted whole) keeps its start, which names the file, and its end."""

    def __init__(self, message: object = "") -> None:
        text = str(message)
        if "\n" in text or "\r" in text:
            text = "; ".join(" ".join(part.split()) for part in text.splitlines() if part.strip())
        if len(text) > MAX_MESSAGE:
            text = text[: MAX_MESSAGE - 200] + " [...] " + text[-190:]
        super().__init__(text)


#: the longest message an :class:`InputError` keeps (characters)
MAX_MESSAGE = 1000


def brief(text: str, limit: int = 60) -> str:
    """``text`` cut to about ``limit`` characters (saying how long it was), for quoting
    input in a message."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text):,} characters)"


def shown(value: object, limit: int = 60) -> str:
    """``repr(value)``, cut by :func:`brief`."""
    return brief(repr(value), limit)


def suggest(word: str, choices: Iterable[str]) -> str:
    """A ``" (did you mean 'x'?)"`` suffix for the closest choice, or ``""``."""
    options = [str(c) for c in choices]
    word = str(word)
    if len(word) > 200:  # no typo is that long (and difflib on a 10 MB word takes seconds)
        return ""
    close = difflib.get_close_matches(word, options, n=1, cutoff=0.6)
    if not close and word:  # a prefix is a likely abbreviation: 'jetson' -> 'jetson-agx-xavier'
        close = [c for c in options if c.startswith(word)][:1]
    return f" (did you mean {close[0]!r}?)" if close else ""


def where(path: str | Path, line: int | None = None) -> str:
    """``"path"`` or ``"path:line"`` for error messages."""
    return f"{path}:{line}" if line is not None else str(path)
