"""What an exported detector says about itself, stored in the ONNX file.

Exporters write one ``metadata_props`` entry, key ``edge_buffet``, holding JSON::

    {"format": "edge-buffet-detector/1",
     "classes": ["car", "pedestrian"],          # the model's label order
     "modality": "rgb",                         # rgb, lidar, ...
     "input": {"name": "images", "layout": "nchw", "channels": 3, "dtype": "float32",
               "size": [288, 480],              # [H, W] the model expects, or null: any
               "scale": 0.00392156862745098,    # pixel * scale, then (x - mean) / std
               "mean": [0, 0, 0], "std": [1, 1, 1], "channel_order": "rgb"},
     "outputs": {"boxes": "boxes", "scores": "scores", "labels": "labels"},
     "label_offset": 0}                         # subtract from output labels (1 if 0 is background)

Output boxes are xyxy in the pixels of the model's input; the runtime scales them back
to the frame. Nothing about pre-processing is guessed: a model without this entry is
refused with a one-line error.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

from edge_buffet.core.errors import InputError, shown
from edge_buffet.core.fileio import finite_number, json_object

KEY = "edge_buffet"
FORMAT = "edge-buffet-detector/1"
#: the largest input side (pixels) a model may ask for: a frame is resized to it
MAX_SIDE = 8_192
#: the largest label offset (labels are int64)
MAX_LABEL_OFFSET = 2**31 - 1


def _whole(value: Any, lo: int, hi: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


@dataclass(frozen=True)
class InputSpec:
    name: str
    layout: str = "nchw"
    channels: int = 3
    dtype: str = "float32"
    size: tuple[int, int] | None = None
    scale: float = 1 / 255
    mean: tuple[float, ...] = (0.0, 0.0, 0.0)
    std: tuple[float, ...] = (1.0, 1.0, 1.0)
    channel_order: str = "rgb"


@dataclass(frozen=True)
class DetectorMetadata:
    classes: tuple[str, ...]
    modality: str
    input: InputSpec
    outputs: dict[str, str] = field(
        default_factory=lambda: {"boxes": "boxes", "scores": "scores", "labels": "labels"}
    )
    label_offset: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        doc = asdict(self)
        doc["format"] = FORMAT
        doc["input"]["size"] = list(self.input.size) if self.input.size else None
        return json.dumps(doc, sort_keys=True)


def parse_metadata(text: str, where: str) -> DetectorMetadata:
    """Validate the JSON of the ``edge_buffet`` metadata entry."""

    def fail(what: str) -> InputError:
        return InputError(f"{where}: edge_buffet metadata: {what}")

    doc = json_object(text, fail)
    if doc.get("format") != FORMAT:
        raise fail(f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    classes = doc.get("classes")
    if (
        not isinstance(classes, list)
        or not classes
        or not all(isinstance(c, str) and c for c in classes)
    ):
        raise fail("classes must be a non-empty list of names")
    if len(set(classes)) != len(classes):
        raise fail("classes has duplicate names")
    modality = doc.get("modality")
    if not isinstance(modality, str) or not modality:
        raise fail("modality must be a name such as rgb or lidar")
    inp = doc.get("input")
    if not isinstance(inp, dict) or not isinstance(inp.get("name"), str):
        raise fail("input must be an object with a name")
    known = {f for f in InputSpec.__dataclass_fields__}
    unknown = set(inp) - known
    if unknown:
        raise fail(f"unknown input key(s): {', '.join(sorted(unknown))}")
    if inp.get("layout", "nchw") not in ("nchw", "nhwc"):
        raise fail(f"input layout must be nchw or nhwc, got {shown(inp.get('layout'))}")
    if not any(_whole(inp.get("channels", 3), c, c) for c in (1, 3)):
        raise fail(f"input channels must be 1 or 3, got {shown(inp.get('channels'))}")
    if inp.get("dtype", "float32") not in ("float32", "uint8"):
        raise fail(f"input dtype must be float32 or uint8, got {shown(inp.get('dtype'))}")
    if inp.get("channel_order", "rgb") not in ("rgb", "bgr"):
        raise fail(f"channel_order must be rgb or bgr, got {shown(inp.get('channel_order'))}")
    size = inp.get("size")
    if size is not None and not (
        isinstance(size, list) and len(size) == 2 and all(_whole(v, 1, MAX_SIDE) for v in size)
    ):
        raise fail(
            f"input size must be [height, width] (1..{MAX_SIDE} pixels) or null, got {shown(size)}"
        )
    nums: dict[str, Any] = {}
    for key in ("scale",):
        v = inp.get(key, 1 / 255)
        if not finite_number(v) or v <= 0:
            raise fail(f"input {key} must be a positive number, got {shown(v)}")
        nums[key] = float(v)
    channels = int(inp.get("channels", 3))
    for key, default in (("mean", 0.0), ("std", 1.0)):
        v = inp.get(key, [default] * channels)
        if not (isinstance(v, list) and len(v) == channels and all(finite_number(x) for x in v)):
            raise fail(f"input {key} must be {channels} numbers, got {shown(v)}")
        if key == "std" and any(x <= 0 for x in v):
            raise fail(f"input std must be > 0, got {shown(v)}")
        nums[key] = tuple(float(x) for x in v)
    outputs = doc.get("outputs", {"boxes": "boxes", "scores": "scores", "labels": "labels"})
    if (
        not isinstance(outputs, dict)
        or set(outputs) != {"boxes", "scores", "labels"}
        or not all(isinstance(v, str) and v for v in outputs.values())
    ):
        raise fail("outputs must name boxes, scores and labels (output names of the model)")
    offset = doc.get("label_offset", 0)
    if not _whole(offset, 0, MAX_LABEL_OFFSET):
        raise fail(
            f"label_offset must be a whole number in [0, {MAX_LABEL_OFFSET}], got {shown(offset)}"
        )
    spec = InputSpec(
        name=inp["name"],
        layout=inp.get("layout", "nchw"),
        channels=channels,
        dtype=inp.get("dtype", "float32"),
        size=(int(size[0]), int(size[1])) if size else None,
        scale=nums["scale"],
        mean=nums["mean"],
        std=nums["std"],
        channel_order=inp.get("channel_order", "rgb"),
    )
    extra = doc.get("extra", {})
    return DetectorMetadata(
        tuple(classes),
        modality,
        spec,
        {k: str(v) for k, v in outputs.items()},
        offset,
        extra if isinstance(extra, dict) else {},
    )


def attach_metadata(model: Any, meta: DetectorMetadata) -> None:
    """Store ``meta`` in an ``onnx.ModelProto`` (replacing an earlier entry)."""
    props = [p for p in model.metadata_props if p.key != KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(props)
    entry = model.metadata_props.add()
    entry.key, entry.value = KEY, meta.to_json()
