"""Ragged arrays: a variable number of rows per frame (boxes), stored flat.

A :class:`Ragged` block is one flat array per field plus per-frame offsets, so a table of
100k frames holds its boxes in a handful of arrays instead of 100k small ones:
``fields[k][offsets[i]:offsets[i + 1]]`` is frame i's rows. :func:`pack_gt` and
:func:`pack_dets` pack ground truth and detections (in the table file's field order,
:data:`GT_FIELDS` and :data:`PRED_FIELDS`); :func:`concat` joins blocks.
"""

from __future__ import annotations

from collections.abc import Mapping
from collections.abc import Sequence as Seq
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import Detections, GroundTruth

#: the ragged fields of the ground truth and of each detector's predictions, in file order
GT_FIELDS = ("xyxy", "labels", "ignore", "track")
PRED_FIELDS = ("xyxy", "scores", "labels")


@dataclass
class Ragged:
    """Per-frame variable-length rows: ``fields[k][offsets[i]:offsets[i+1]]`` is frame i."""

    offsets: npt.NDArray[np.int64]
    fields: dict[str, np.ndarray]

    def rows(self, i: int) -> dict[str, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return {k: v[a:b] for k, v in self.fields.items()}


def concat(parts: Seq[Ragged]) -> Ragged:
    """The blocks one after the other (frames of ``parts[0]`` first)."""
    shifts = row_offsets([int(p.offsets[-1]) for p in parts])
    offsets = np.concatenate(
        [shifts[:1]] + [p.offsets[1:] + b for p, b in zip(parts, shifts[:-1], strict=True)]
    )
    return Ragged(
        offsets, {k: np.concatenate([p.fields[k] for p in parts]) for k in parts[0].fields}
    )


def row_offsets(lengths: list[int]) -> npt.NDArray[np.int64]:
    """Offsets (n + 1,) from 0 of blocks of ``lengths`` rows."""
    return np.concatenate(([0], np.cumsum(lengths, dtype=np.int64))).astype(np.int64)


def pack(items: Seq[Any], fields: Mapping[str, tuple[str, Any, tuple[int, ...]]]) -> Ragged:
    """Concatenate per-frame arrays: ``fields`` maps a stored name to (attribute, dtype, row shape)."""
    return Ragged(
        row_offsets([len(it) for it in items]),
        {
            name: np.concatenate([getattr(it, attr) for it in items])
            .reshape(-1, *shape)
            .astype(dtype)
            if items
            else np.zeros((0, *shape), dtype)
            for name, (attr, dtype, shape) in fields.items()
        },
    )


def pack_gt(gts: Seq[GroundTruth]) -> Ragged:
    return pack(
        gts,
        {
            "xyxy": ("xyxy", np.float32, (4,)),
            "labels": ("labels", np.int64, ()),
            "ignore": ("ignore", np.bool_, ()),
            "track": ("track_ids", np.int64, ()),
        },
    )


def pack_dets(dets: Seq[Detections]) -> Ragged:
    return pack(
        dets,
        {
            "xyxy": ("xyxy", np.float32, (4,)),
            "scores": ("scores", np.float32, ()),
            "labels": ("labels", np.int64, ()),
        },
    )
