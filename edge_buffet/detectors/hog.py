"""OpenCV's built-in HOG + linear SVM people detector (Dalal & Triggs), shipped in the wheel.

A real pretrained detector with no model file, to show that the buffet is not tied to one
framework. Settings trade speed for recall: ``fast`` (stride 16, scale step 1.2),
``balanced`` (8, 1.1) and ``accurate`` (4, 1.05). Needs opencv-python-headless < 5.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError, suggest
from edge_buffet.data.types import Frame
from edge_buffet.detectors.base import Image, LabelMap, frame_image, option

#: the people detector's window (width, height)
WINDOW = (64, 128)
SETTINGS = {
    "fast": {"win_stride": 16, "scale": 1.2},
    "balanced": {"win_stride": 8, "scale": 1.1},
    "accurate": {"win_stride": 4, "scale": 1.05},
}


class OpenCvHogDetector:
    """Pedestrians with OpenCV's default HOG people detector."""

    def __init__(
        self,
        name: str = "hog",
        classes: ClassList | None = None,
        modality: str = "rgb",
        setting: str = "balanced",
        score_threshold: float = 0.0,
        max_width: int | None = 640,
        **options: Any,
    ) -> None:
        import cv2

        if not hasattr(cv2, "HOGDescriptor"):
            raise InputError(
                "this OpenCV build has no HOG detector (opencv-python-headless 5.x dropped it; use <5)"
            )
        if setting not in SETTINGS:
            raise InputError(
                f"unknown HOG setting {setting!r}{suggest(setting, SETTINGS)}; use {', '.join(SETTINGS)}"
            )
        if options:
            raise InputError(f"unknown option(s): {', '.join(options)}")
        self.name, self.modality = name, modality
        self.classes = classes or ClassList(("pedestrian",))
        self._labels = LabelMap(("pedestrian",), self.classes)
        self.setting = SETTINGS[setting]
        self.score_threshold = option("score_threshold", score_threshold, -1e9, 1e9)
        self.max_width = (
            None if max_width is None else option("max_width", max_width, 64, 65_536, integer=True)
        )
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())  # type: ignore[attr-defined]

    def detect(self, frame: Frame | Image) -> Detections:
        import cv2

        img: np.ndarray = frame_image(frame, self.modality)
        scale = 1.0
        if self.max_width and img.shape[1] > self.max_width:
            scale = self.max_width / img.shape[1]
            img = cv2.resize(
                img, (self.max_width, round(img.shape[0] * scale)), interpolation=cv2.INTER_AREA
            )
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        # OpenCV's detectMultiScale crashes (segfault) on images smaller than its 64 x 128
        # window: pad them at the bottom and right (boxes keep their coordinates)
        short_h, short_w = max(0, WINDOW[1] - gray.shape[0]), max(0, WINDOW[0] - gray.shape[1])
        if short_h or short_w:
            gray = cv2.copyMakeBorder(gray, 0, short_h, 0, short_w, cv2.BORDER_CONSTANT, value=0)
        s = int(self.setting["win_stride"])
        rects, weights = self._hog.detectMultiScale(
            gray, winStride=(s, s), padding=(8, 8), scale=self.setting["scale"]
        )
        if len(rects) == 0:
            return Detections.empty()
        r = np.asarray(rects, np.float32).reshape(-1, 4) / scale
        xyxy = np.concatenate([r[:, :2], r[:, :2] + r[:, 2:]], axis=1)
        scores = np.asarray(weights, np.float32).reshape(-1)
        keep = scores >= self.score_threshold
        dets = Detections(xyxy[keep], scores[keep], np.zeros(int(keep.sum()), np.int64))
        return self._labels(dets)
