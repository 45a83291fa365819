"""The two box containers that flow through every stage.

:class:`Detections` is what a detector returns, an extrapolator carries forward,
a sink writes and the metric scores. :class:`GroundTruth` is what a dataset says
is in a frame, with an ignore mask for regions that must not count as false
positives (KITTI ``DontCare``, COCO crowd).

Boxes are pixel ``xyxy`` (x1, y1, x2, y2) in the original image, float32.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

#: label of a ground-truth ignore region that applies to every class (KITTI DontCare)
ANY_CLASS = -1

FloatArray = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def _as_boxes(xyxy: Any, what: str) -> FloatArray:
    boxes = np.asarray(xyxy, dtype=np.float32)
    if boxes.size == 0:
        return np.zeros((0, 4), dtype=np.float32)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"{what}: xyxy must have shape (N, 4), got {boxes.shape}")
    if not np.isfinite(boxes).all():
        bad = int(np.flatnonzero(~np.isfinite(boxes).all(axis=1))[0])
        raise ValueError(f"{what}: box {bad} is not finite: {boxes[bad].tolist()}")
    inverted = (boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])
    if inverted.any():
        bad = int(np.flatnonzero(inverted)[0])
        raise ValueError(f"{what}: box {bad} has x2<x1 or y2<y1: {boxes[bad].tolist()}")
    return np.ascontiguousarray(boxes)


def _as_vector(values: Any, dtype: Any, n: int, what: str, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.size == 0 and n == 0:
        return np.zeros((0,), dtype=dtype)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValueError(
            f"{what}: {name} must have shape ({n},) to match the boxes, got {arr.shape}"
        )
    if np.issubdtype(np.dtype(dtype), np.integer) and arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError(f"{what}: {name} must be integers")
    return np.ascontiguousarray(arr.astype(dtype, copy=False))


@dataclass(frozen=True, eq=False)
class Detections:
    """Boxes, scores and class labels of one frame's prediction.

    ``xyxy`` float32 (N, 4) pixel boxes, ``scores`` float32 (N,), ``labels`` int64 (N,).
    Construction validates shapes and values and raises ``ValueError`` naming the problem.
    """

    xyxy: FloatArray
    scores: FloatArray
    labels: IntArray

    def __post_init__(self) -> None:
        boxes = _as_boxes(self.xyxy, "Detections")
        n = boxes.shape[0]
        scores = _as_vector(self.scores, np.float32, n, "Detections", "scores")
        if not np.isfinite(scores).all():
            raise ValueError("Detections: scores must be finite")
        labels = _as_vector(self.labels, np.int64, n, "Detections", "labels")
        if (labels < 0).any():
            raise ValueError("Detections: labels must be >= 0")
        object.__setattr__(self, "xyxy", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "labels", labels)

    @classmethod
    def empty(cls) -> Detections:
        return cls(
            np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), np.zeros((0,), np.int64)
        )

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def __getitem__(self, index: Any) -> Detections:
        """Boolean mask, integer array or slice selection."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return Detections(self.xyxy[index], self.scores[index], self.labels[index])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Detections):
            return NotImplemented
        return (
            np.array_equal(self.xyxy, other.xyxy)
            and np.array_equal(self.scores, other.scores)
            and np.array_equal(self.labels, other.labels)
        )

    @property
    def area(self) -> FloatArray:
        return ((self.xyxy[:, 2] - self.xyxy[:, 0]) * (self.xyxy[:, 3] - self.xyxy[:, 1])).astype(
            np.float32
        )

    def __repr__(self) -> str:
        return f"Detections(n={len(self)})"


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground-truth boxes of one frame.

    ``ignore[i]`` marks a box that is neither a true positive to find nor a place where
    a detection counts as false positive; it behaves like a COCO crowd region (a
    detection is matched to it by intersection over the detection's own area). A box
    with label :data:`ANY_CLASS` (-1) is an ignore region for every class and must have
    ``ignore`` set. ``track_ids`` is optional (-1 where unknown).
    """

    xyxy: FloatArray
    labels: IntArray
    ignore: BoolArray = field(default_factory=lambda: np.zeros((0,), bool))
    track_ids: IntArray = field(default_factory=lambda: np.zeros((0,), np.int64))

    def __post_init__(self) -> None:
        boxes = _as_boxes(self.xyxy, "GroundTruth")
        n = boxes.shape[0]
        labels = _as_vector(self.labels, np.int64, n, "GroundTruth", "labels")
        ignore_in = np.asarray(self.ignore)
        ignore = (
            np.zeros((n,), bool)
            if ignore_in.size == 0 and n > 0
            else _as_vector(ignore_in, np.bool_, n, "GroundTruth", "ignore")
        )
        tracks_in = np.asarray(self.track_ids)
        tracks = (
            np.full((n,), -1, np.int64)
            if tracks_in.size == 0 and n > 0
            else _as_vector(tracks_in, np.int64, n, "GroundTruth", "track_ids")
        )
        if (labels < ANY_CLASS).any():
            raise ValueError(
                "GroundTruth: labels must be >= 0, or -1 for an all-class ignore region"
            )
        if ((labels == ANY_CLASS) & ~ignore).any():
            raise ValueError("GroundTruth: a box with label -1 (any class) must be marked ignore")
        object.__setattr__(self, "xyxy", boxes)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "ignore", ignore)
        object.__setattr__(self, "track_ids", tracks)

    @classmethod
    def empty(cls) -> GroundTruth:
        return cls(np.zeros((0, 4), np.float32), np.zeros((0,), np.int64))

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def __getitem__(self, index: Any) -> GroundTruth:
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        return GroundTruth(
            self.xyxy[index], self.labels[index], self.ignore[index], self.track_ids[index]
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GroundTruth):
            return NotImplemented
        return all(
            np.array_equal(a, b)
            for a, b in (
                (self.xyxy, other.xyxy),
                (self.labels, other.labels),
                (self.ignore, other.ignore),
                (self.track_ids, other.track_ids),
            )
        )

    @property
    def num_evaluated(self) -> int:
        """Number of boxes that count (not ignore)."""
        return int((~self.ignore).sum())

    def __repr__(self) -> str:
        return f"GroundTruth(n={len(self)}, ignore={int(self.ignore.sum())})"


def box_iou(a: Any, b: Any) -> npt.NDArray[np.float64]:
    """Pairwise IoU of xyxy boxes, float64 (len(a), len(b)); 0 for empty intersections."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return iou
