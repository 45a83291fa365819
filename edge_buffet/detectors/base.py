"""The detector interface: one verb, ``detect(frame) -> Detections``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError, shown
from edge_buffet.data.types import Frame

Image = npt.NDArray[np.uint8]


@runtime_checkable
class Detector(Protocol):
    """Anything that turns a frame into boxes in the frame's own pixels."""

    name: str
    modality: str
    #: the class list the returned labels refer to
    classes: ClassList

    def detect(self, frame: Frame | Image) -> Detections: ...


def option(name: str, value: Any, lo: float, hi: float, integer: bool = False) -> Any:
    """A detector option (from a portfolio's ``options``) checked to be a number in
    [lo, hi] (a whole number with ``integer``); else a one-line :class:`InputError`."""
    kind = "a whole number" if integer else "a number"
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
        raise InputError(f"option {name} must be {kind} in [{lo:g}, {hi:g}], got {shown(value)}")
    try:
        inside = lo <= float(value) <= hi  # also refuses nan
    except OverflowError:
        inside = False
    if not inside:
        raise InputError(f"option {name} must be {kind} in [{lo:g}, {hi:g}], got {shown(value)}")
    return int(value) if integer else float(value)


def frame_image(frame: Frame | Image, modality: str) -> Image:
    """The H x W x 3 uint8 image a detector of ``modality`` works on."""
    if isinstance(frame, Frame):
        return frame.image(modality)
    img = np.asarray(frame)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"a frame image must be H x W x 3 uint8, got {img.shape} {img.dtype}")
    return img


class LabelMap:
    """Maps a model's own class names onto a target class list (unknown names dropped)."""

    def __init__(self, own: Sequence[str], target: ClassList) -> None:
        self.own = tuple(own)
        self.target = target
        self.table = np.array(
            [target.names.index(n) if n in target.names else -1 for n in self.own], np.int64
        )
        if (self.table < 0).all():
            raise InputError(
                f"none of the model's classes ({', '.join(self.own)}) is in the class list "
                f"({', '.join(target.names)})"
            )

    def __call__(self, dets: Detections) -> Detections:
        if len(dets) == 0:
            return dets
        labels = dets.labels
        valid = (labels >= 0) & (labels < self.table.size)
        mapped = np.where(valid, self.table[np.clip(labels, 0, self.table.size - 1)], -1)
        keep = mapped >= 0
        return Detections(dets.xyxy[keep], dets.scores[keep], mapped[keep])
