"""Replaying recorded predictions (KITTI's RRC / PointRCNN outputs, or any table) as a detector."""

from __future__ import annotations

import numpy as np

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Frame
from edge_buffet.detectors.base import Image


class RecordedDetector:
    """Returns what the detector predicted on this frame, from a prediction table."""

    #: needs the data set frame, not its image (the runtime masks it where there is none)
    replays = True

    def __init__(self, table: PredictionTable, detector: str, name: str | None = None) -> None:
        self.table = table
        self.index = table.detector(detector)
        info = table.detectors[self.index]
        self.name = name or info.name
        self.modality = info.modality
        self.classes: ClassList = table.classes
        seq_of = table.sequence_of_rows()
        self._rows = {
            (table.sequences[int(s)].name, int(f)): r
            for r, (s, f) in enumerate(zip(seq_of, table.frame_index, strict=True))
        }

    def detect(self, frame: Frame | Image) -> Detections:
        if not isinstance(frame, Frame):
            raise InputError(
                f"recorded detector {self.name!r} replays a table: it needs a dataset frame, not an image"
            )
        row = self._rows.get((frame.sequence, frame.index))
        if row is None:
            raise InputError(
                f"recorded detector {self.name!r} has no prediction for {frame.sequence}/{frame.index}"
            )
        return self.table.prediction(self.index, row)

    def has(self, sequence: str, index: int) -> bool:
        return (sequence, index) in self._rows

    def __len__(self) -> int:
        return int(np.asarray(self.table.frame_index).size)
