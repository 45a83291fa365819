"""Class lists: the one mapping between class names and integer labels.

Datasets and prediction tables carry a :class:`ClassList` so that labels coming
from different sources (a KITTI file, a COCO JSON, an ONNX detector) line up.
Internal labels are ``0..C-1`` in list order; ``ids`` holds the external ids a
format uses (COCO ``category_id``), by default ``1..C``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from edge_buffet.core.errors import InputError, suggest


@dataclass(frozen=True)
class ClassList:
    """Ordered class names; label ``i`` is ``names[i]``."""

    names: tuple[str, ...]
    ids: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        object.__setattr__(self, "names", names)
        if not names:
            raise InputError("class list is empty")
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InputError(f"class list has duplicate names: {', '.join(dup)}")
        ids = tuple(int(i) for i in self.ids) if self.ids else tuple(range(1, len(names) + 1))
        if len(ids) != len(names):
            raise InputError(f"class list has {len(names)} names but {len(ids)} ids")
        if len(set(ids)) != len(ids):
            raise InputError(f"class list has duplicate ids: {ids}")
        object.__setattr__(self, "ids", ids)

    @classmethod
    def of(cls, names: Iterable[str]) -> ClassList:
        return cls(tuple(names))

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.names)

    def label(self, name: str) -> int:
        """Internal label of ``name``; an :class:`InputError` with a suggestion if unknown."""
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(
                f"unknown class {name!r}{suggest(name, self.names)}; known: {', '.join(self.names)}"
            ) from None

    def name(self, label: int) -> str:
        if not 0 <= label < len(self.names):
            raise InputError(f"label {label} is outside the class list (0..{len(self.names) - 1})")
        return self.names[label]

    def label_of_id(self, external_id: int) -> int:
        """Internal label of an external (COCO) id."""
        try:
            return self.ids.index(int(external_id))
        except ValueError:
            raise InputError(
                f"category id {external_id} is not in the class list (ids {list(self.ids)})"
            ) from None

    def to_json(self) -> list[dict[str, object]]:
        return [{"id": i, "name": n} for i, n in zip(self.ids, self.names, strict=True)]

    @classmethod
    def from_json(cls, items: Sequence[dict[str, object]]) -> ClassList:
        names = tuple(str(it["name"]) for it in items)
        ids = tuple(int(it["id"]) for it in items)  # type: ignore[call-overload]
        return cls(names, ids)
