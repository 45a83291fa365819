"""Detectors exported to ONNX, run with ONNX Runtime (no torch)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.data.types import Frame
from edge_buffet.detectors.base import Image, LabelMap, frame_image, option
from edge_buffet.detectors.metadata import KEY, DetectorMetadata, parse_metadata
from edge_buffet.detectors.onnxrt import create_session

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
        score_threshold = option("score_threshold", score_threshold, -1e9, 1e9)
        max_detections = option("max_detections", max_detections, 1, 100_000, integer=True)
        warmup = option("warmup", warmup, 0, 1_000, integer=True)
        threads = option("threads", threads, 1, 256, integer=True)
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
        self.score_threshold, self.max_detections = score_threshold, max_detections
        self._check_io()
        self.warnings = list(self.session.warnings)
        if warmup > 0:
            h, w = self.meta.input.size or (288, 480)
            blank = np.zeros((h, w, 3), np.uint8)
            for _ in range(warmup):
                self.detect(blank)  # a model that cannot run fails here, naming its file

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
        if isinstance(shape[0], int) and shape[0] != 1:
            raise InputError(f"{self.path}: input shape {shape} takes a batch of {shape[0]}, not 1")
        hw = shape[2:4] if spec.layout == "nchw" else shape[1:3]
        fixed = tuple(v if isinstance(v, int) and v > 0 else None for v in hw)
        wanted = spec.size or (None, None)
        for axis, have, want in zip(("height", "width"), fixed, wanted, strict=True):
            if have is not None and have != want:
                raise InputError(
                    f"{self.path}: input {spec.name!r} has a fixed {axis} of {have} pixels, but the "
                    f"metadata input size is {list(spec.size) if spec.size else 'null (any)'}"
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
        try:
            values = self.session.session.run(None, {self.meta.input.name: feed})
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{self.path}: running the model failed: {first}") from None
        names = [o.name for o in self.session.session.get_outputs()]
        boxes, scores, labels = self._outputs(dict(zip(names, values, strict=True)))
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

    def _outputs(self, out: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(boxes (N, 4) float32, scores (N,) float32, labels (N,) int64, offset removed) from
        the model's outputs, checked: numbers, 4 values a box, as many boxes as scores and
        labels (a label that is not a whole number is -1, dropped). Else an InputError."""
        names = self.meta.outputs
        arrays = {k: np.asarray(out[v]) for k, v in names.items()}
        for k, a in arrays.items():
            if a.dtype.kind not in "biuf":
                raise InputError(
                    f"{self.path}: output {names[k]!r} ({k}) holds {a.dtype}, not numbers"
                )
        if arrays["boxes"].size % 4:
            raise InputError(
                f"{self.path}: output {names['boxes']!r} has {arrays['boxes'].size} values, "
                f"not 4 per box (shape {list(arrays['boxes'].shape)})"
            )
        with np.errstate(over="ignore", invalid="ignore"):
            boxes = arrays["boxes"].astype(np.float32).reshape(-1, 4)
            scores = arrays["scores"].astype(np.float32).reshape(-1)
            raw = arrays["labels"].reshape(-1)
            if raw.dtype.kind == "f":
                whole = np.isfinite(raw) & (raw == np.round(raw)) & (np.abs(raw) < 2**62)
                raw = np.where(whole, raw, -1 - self.meta.label_offset)
            labels = raw.astype(np.int64) - self.meta.label_offset
        if not (boxes.shape[0] == scores.shape[0] == labels.shape[0]):
            raise InputError(
                f"{self.path}: model returned {boxes.shape[0]} boxes, {scores.shape[0]} scores, "
                f"{labels.shape[0]} labels"
            )
        return boxes, scores, labels
