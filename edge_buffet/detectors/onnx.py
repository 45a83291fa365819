"""Detectors exported to ONNX, run with ONNX Runtime (no torch)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from edge_buffet.classes import ClassList
from edge_buffet.data.types import Frame
from edge_buffet.detections import Detections
from edge_buffet.detectors.base import Image, LabelMap, frame_image
from edge_buffet.detectors.metadata import KEY, DetectorMetadata, parse_metadata
from edge_buffet.errors import InputError
from edge_buffet.onnxrt import create_session

_DTYPES = {"float32": ("tensor(float)", np.float32), "uint8": ("tensor(uint8)", np.uint8)}


class OnnxDetector:
    """One ONNX Runtime session; pre-processing from the model's own metadata."""

    def __init__(
        self,
        path: str | Path,
        name: str | None = None,
        classes: ClassList | None = None,
        providers: Sequence[str] = ("cpu",),
        score_threshold: float = 0.05,
        max_detections: int = 100,
        warmup: int = 1,
        threads: int = 2,
    ) -> None:
        self.path = Path(path)
        self.session = create_session(self.path, providers, threads=threads)
        meta_map = self.session.session.get_modelmeta().custom_metadata_map
        if KEY not in meta_map:
            raise InputError(
                f"{self.path}: no edge_buffet metadata (export it with 'edge-buffet detector export')"
            )
        self.meta: DetectorMetadata = parse_metadata(meta_map[KEY], str(self.path))
        self.name = name or self.path.stem
        self.modality = self.meta.modality
        self.classes = classes or ClassList(self.meta.classes)
        self._labels = LabelMap(self.meta.classes, self.classes)
        self.score_threshold, self.max_detections = float(score_threshold), int(max_detections)
        if max_detections < 1:
            raise InputError(f"{self.path}: max_detections must be >= 1")
        self._check_io()
        self.warnings = list(self.session.warnings)
        if warmup > 0:
            h, w = self.meta.input.size or (288, 480)
            blank = np.zeros((h, w, 3), np.uint8)
            for _ in range(warmup):
                self.detect(blank)

    @property
    def provider(self) -> str:
        return self.session.provider

    def _check_io(self) -> None:
        spec = self.meta.input
        inputs = {i.name: i for i in self.session.inputs}
        if spec.name not in inputs or len(inputs) != 1:
            raise InputError(
                f"{self.path}: model inputs {list(inputs)} do not match the metadata input {spec.name!r}"
            )
        inp = inputs[spec.name]
        expected_type = _DTYPES[spec.dtype][0]
        if inp.type != expected_type:
            raise InputError(
                f"{self.path}: input {spec.name!r} is {inp.type}, metadata says {spec.dtype}"
            )
        shape = list(inp.shape)
        ch_axis = 1 if spec.layout == "nchw" else 3
        if len(shape) != 4 or (isinstance(shape[ch_axis], int) and shape[ch_axis] != spec.channels):
            raise InputError(
                f"{self.path}: input shape {shape} does not take {spec.channels}-channel {spec.layout} images"
            )
        outs = {o.name for o in self.session.session.get_outputs()}
        missing = [v for v in self.meta.outputs.values() if v not in outs]
        if missing:
            raise InputError(
                f"{self.path}: outputs {missing} named in the metadata are not in the model ({sorted(outs)})"
            )

    def preprocess(self, img: Image) -> tuple[np.ndarray, float, float]:
        """The model input for an H x W x 3 RGB image, and the x and y scale back to it."""
        import cv2

        spec = self.meta.input
        h, w = img.shape[:2]
        x: np.ndarray = img
        if spec.size is not None and (h, w) != spec.size:
            x = cv2.resize(x, (spec.size[1], spec.size[0]), interpolation=cv2.INTER_LINEAR)
        sy, sx = h / x.shape[0], w / x.shape[1]
        if spec.channel_order == "bgr":
            x = x[:, :, ::-1]
        if spec.channels == 1:
            x = cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY)[:, :, None]
        arr: np.ndarray
        if spec.dtype == "float32":
            arr = x.astype(np.float32) * np.float32(spec.scale)
            arr = (arr - np.asarray(spec.mean, np.float32)) / np.asarray(spec.std, np.float32)
        else:
            arr = x.astype(np.uint8)
        arr = arr.transpose(2, 0, 1)[None] if spec.layout == "nchw" else arr[None]
        return np.ascontiguousarray(arr), sx, sy

    def detect(self, frame: Frame | Image) -> Detections:
        img = frame_image(frame, self.modality)
        feed, sx, sy = self.preprocess(img)
        names = self.meta.outputs
        out = dict(
            zip(
                [o.name for o in self.session.session.get_outputs()],
                self.session.session.run(None, {self.meta.input.name: feed}),
                strict=True,
            )
        )
        boxes = np.asarray(out[names["boxes"]], np.float32).reshape(-1, 4)
        scores = np.asarray(out[names["scores"]], np.float32).reshape(-1)
        labels = (
            np.asarray(out[names["labels"]]).reshape(-1).astype(np.int64) - self.meta.label_offset
        )
        if not (boxes.shape[0] == scores.shape[0] == labels.shape[0]):
            raise ValueError(
                f"{self.name}: model returned {boxes.shape[0]} boxes, {scores.shape[0]} scores, {labels.shape[0]} labels"
            )
        keep = (
            np.isfinite(boxes).all(axis=1)
            & np.isfinite(scores)
            & (scores >= self.score_threshold)
            & (labels >= 0)
        )
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        order = np.argsort(-scores, kind="stable")[: self.max_detections]
        boxes = boxes[order] * np.array([sx, sy, sx, sy], np.float32)
        h, w = img.shape[:2]
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w)
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h)
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2])
        return self._labels(Detections(boxes, scores[order], labels[order]))
