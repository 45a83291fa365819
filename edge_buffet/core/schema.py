"""One reader for every YAML and JSON input: each check names the file, the place in the
document and the value, in one line.

Every input format of edge-buffet (latency profiles, portfolios, ``train --config``, COCO
JSON, a prediction table's ``meta``, a detector's and a policy's ONNX metadata) is parsed
by its loader and then read through a :class:`Reader`, so a wrong value gets the same kind
of message everywhere::

    profiles/x.yaml: detectors.fbnet-rgb.summary.mean: must be a number of ms, got 'fast'
    stream.json: annotations[3]: bbox[2] must be a number, got "w"
    table.npz: prediction table meta: sequences[0]: fps must be a positive number, got 0

A message is ``FILE: [CONTEXT: ][WHERE: ][NAME ]WHAT``: ``where`` is the item (a dotted
key path or ``list[i]``), ``name`` the field inside it when the item is a record. Formats
add their own checks (a bounding box, a latency) as methods of a subclass, built on these.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from edge_buffet.core.errors import InputError, shown, suggest

#: the int64 range: ids, indices, counts and track ids are stored as int64
INT64 = (-(2**63), 2**63 - 1)


def finite_number(value: Any) -> bool:
    """A finite JSON number: an int of any size or a float, not a bool, not NaN or inf."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an int of 400 digits
        return False


def whole_number(value: Any, lo: int, hi: int) -> bool:
    """An int (not a bool) in ``[lo, hi]``."""
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def json_object(text: str, fail: Callable[[str], Exception]) -> dict[str, Any]:
    """``text`` parsed as a JSON object; anything else raises ``fail(what is wrong)``."""
    try:
        doc = json.loads(text)
    except ValueError as exc:  # also int() of a number of 10,000 digits
        raise fail(f"not JSON ({exc})") from None
    except RecursionError:
        raise fail("not JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise fail("must be a JSON object")
    return doc


def show_json(value: Any, limit: int = 40) -> str:
    """A short rendering of a JSON value (``null``, ``"text"``) for an error message."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Reader:
    """Checks the values of one parsed document; every failure is an :class:`InputError`.

    ``file`` names the input (a path, or ``path:line``), ``context`` what part of it is read
    (``"prediction table meta"``); ``json=True`` words the kinds as JSON does ("a JSON
    object", ``null``) instead of YAML ("a mapping", ``None``)."""

    def __init__(self, file: str | Path, context: str = "", *, json: bool = False) -> None:
        self.file = str(file)
        self.context = context
        self.json = json

    # ------------------------------------------------------------------ messages

    def fail(self, where: str, what: str) -> InputError:
        parts = [p for p in (self.file, self.context, where) if p]
        return InputError(": ".join([*parts, what]))

    def show(self, value: Any) -> str:
        return show_json(value) if self.json else shown(value)

    def _bad(self, where: str, name: str, what: str) -> InputError:
        return self.fail(where, f"{name} {what}" if name else what)

    # ------------------------------------------------------------------ containers

    def mapping(
        self,
        value: Any,
        where: str,
        allowed: Iterable[str] | None = None,
        required: Iterable[str] = (),
        name: str = "",
    ) -> dict[str, Any]:
        """A mapping with only ``allowed`` keys (None: any) and every ``required`` one."""
        if not isinstance(value, Mapping):
            kind = "a JSON object" if self.json else "a mapping"
            raise self._bad(where, name, f"must be {kind}, got {self.show(value)}")
        if allowed is not None:
            allowed = list(allowed)
            for key in value:
                if key not in allowed:
                    raise self._bad(where, name, f"unknown key {key!r}{suggest(str(key), allowed)}")
        for key in required:
            if key not in value:
                raise self._bad(where, name, f"missing key {key!r}")
        return dict(value)

    def key(self, obj: Mapping[str, Any], key: str, where: str) -> Any:
        """``obj[key]``; a missing key is named, with the closest one there."""
        if key not in obj:
            raise self.fail(where, f"missing key {key!r}{suggest(key, [str(k) for k in obj])}")
        return obj[key]

    def array(self, value: Any, where: str, name: str = "", nonempty: bool = False) -> list[Any]:
        if not isinstance(value, list) or (nonempty and not value):
            kind = "JSON list" if self.json else "list"
            kind = f"a non-empty {kind}" if nonempty else f"a {kind}"
            raise self._bad(where, name, f"must be {kind}, got {self.show(value)}")
        return value

    def records(self, value: Any, where: str) -> list[dict[str, Any]]:
        """A list of mappings (objects)."""
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(where, f"must be a list of objects, got {self.show(value)}")
        return [dict(v) for v in value]

    # ------------------------------------------------------------------ scalars

    def text(self, value: Any, where: str, name: str = "", empty_ok: bool = False) -> str:
        """A string (non-empty unless ``empty_ok``)."""
        if not isinstance(value, str):
            raise self._bad(where, name, f"must be a string, got {self.show(value)}")
        if not value and not empty_ok:
            raise self._bad(where, name, "is empty")
        return value

    def names(
        self, value: Any, where: str, what: str = "names", nonempty: bool = True
    ) -> tuple[str, ...]:
        """A list of unique non-empty strings (class names, detector names)."""
        if (
            not isinstance(value, list)
            or (nonempty and not value)
            or not all(isinstance(v, str) and v for v in value)
        ):
            empty = "non-empty " if nonempty else ""
            raise self.fail(where, f"must be a {empty}list of {what}, got {self.show(value)}")
        if len(set(value)) != len(value):
            raise self.fail(where, f"has duplicate {what}")
        return tuple(value)

    def integer(
        self, value: Any, where: str, name: str = "", lo: int = INT64[0], hi: int = INT64[1]
    ) -> int:
        """A whole number in ``[lo, hi]`` (the int64 range unless narrowed)."""
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._bad(where, name, f"must be an integer, got {self.show(value)}")
        if (lo, hi) == INT64 and not lo <= value <= hi:
            raise self._bad(where, name, f"is out of the int64 range: {self.show(value)}")
        if not lo <= value <= hi:
            raise self._bad(where, name, f"must be in [{lo}, {hi}], got {self.show(value)}")
        return value

    def number(
        self,
        value: Any,
        where: str,
        name: str = "",
        lo: float = -math.inf,
        hi: float = math.inf,
        positive: bool = False,
    ) -> float:
        """A finite number in ``[lo, hi]`` (``positive``: above 0), as a float."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._bad(where, name, f"must be a number, got {self.show(value)}")
        try:
            out = float(value)
        except OverflowError:
            raise self._bad(where, name, f"is out of range: {self.show(value)}") from None
        if not math.isfinite(out):
            raise self._bad(where, name, f"must be finite, got {out}")
        if positive and not out > 0:
            raise self._bad(where, name, f"must be a positive number, got {self.show(value)}")
        if not lo <= out <= hi:
            raise self._bad(where, name, f"must be in [{lo:g}, {hi:g}], got {self.show(value)}")
        return out

    def flag(self, value: Any, where: str, name: str = "") -> bool:
        """0/1 (JSON) or true/false; None is false."""
        if value is None:
            return False
        if isinstance(value, int) and value in (0, 1):  # bool is an int
            return bool(value)
        allowed = "0 or 1" if self.json else "true or false"
        raise self._bad(where, name, f"must be {allowed}, got {self.show(value)}")

    def choice(self, value: Any, where: str, choices: Iterable[str], name: str = "") -> str:
        """One of ``choices`` (a string)."""
        options = list(choices)
        if not isinstance(value, str) or value not in options:
            hint = suggest(value, options) if isinstance(value, str) else ""
            listed = " or ".join(options) if len(options) <= 2 else ", ".join(options)
            raise self._bad(where, name, f"must be {listed}{hint}, got {self.show(value)}")
        return value
