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

from edge_buffet.core.errors import shown
from edge_buffet.core.schema import Reader, finite_number, json_object, whole_number

KEY = "edge_buffet"
FORMAT = "edge-buffet-detector/1"
#: the largest input side (pixels) a model may ask for: a frame is resized to it
MAX_SIDE = 8_192
#: the largest label offset (labels are int64)
MAX_LABEL_OFFSET = 2**31 - 1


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
    r = Reader(where, "edge_buffet metadata", json=True)
    doc = json_object(text, lambda what: r.fail("", what))
    if doc.get("format") != FORMAT:
        raise r.fail("", f"format must be {FORMAT!r}, got {doc.get('format')!r}")
    classes = r.names(doc.get("classes"), "classes", "class names")
    modality = doc.get("modality")
    if not isinstance(modality, str) or not modality:
        raise r.fail("", "modality must be a name such as rgb or lidar")
    outputs = doc.get("outputs", {"boxes": "boxes", "scores": "scores", "labels": "labels"})
    if (
        not isinstance(outputs, dict)
        or set(outputs) != {"boxes", "scores", "labels"}
        or not all(isinstance(v, str) and v for v in outputs.values())
    ):
        raise r.fail("", "outputs must name boxes, scores and labels (output names of the model)")
    offset = doc.get("label_offset", 0)
    if not whole_number(offset, 0, MAX_LABEL_OFFSET):
        raise r.fail(
            "label_offset",
            f"must be a whole number in [0, {MAX_LABEL_OFFSET}], got {shown(offset)}",
        )
    extra = doc.get("extra", {})
    return DetectorMetadata(
        classes,
        modality,
        _input_spec(r, doc.get("input")),
        {k: str(v) for k, v in outputs.items()},
        offset,
        extra if isinstance(extra, dict) else {},
    )


def _input_spec(r: Reader, inp: Any) -> InputSpec:
    """The ``input`` object: name, layout, channels, dtype, size and normalization."""
    if not isinstance(inp, dict) or not isinstance(inp.get("name"), str):
        raise r.fail("input", "must be an object with a name")
    r.mapping(inp, "input", InputSpec.__dataclass_fields__)
    layout = r.choice(inp.get("layout", "nchw"), "input.layout", ("nchw", "nhwc"))
    dtype = r.choice(inp.get("dtype", "float32"), "input.dtype", ("float32", "uint8"))
    order = r.choice(inp.get("channel_order", "rgb"), "input.channel_order", ("rgb", "bgr"))
    channels = inp.get("channels", 3)
    if not any(whole_number(channels, c, c) for c in (1, 3)):
        raise r.fail("input.channels", f"must be 1 or 3, got {shown(channels)}")
    size = inp.get("size")
    if size is not None and not (
        isinstance(size, list)
        and len(size) == 2
        and all(whole_number(v, 1, MAX_SIDE) for v in size)
    ):
        raise r.fail(
            "input.size",
            f"must be [height, width] (1..{MAX_SIDE} pixels) or null, got {shown(size)}",
        )
    scale = r.number(inp.get("scale", 1 / 255), "input.scale", positive=True)
    norm: dict[str, tuple[float, ...]] = {}
    for key, default in (("mean", 0.0), ("std", 1.0)):
        v = inp.get(key, [default] * channels)
        if not (isinstance(v, list) and len(v) == channels and all(finite_number(x) for x in v)):
            raise r.fail(f"input.{key}", f"must be {channels} numbers, got {shown(v)}")
        if key == "std" and any(x <= 0 for x in v):
            raise r.fail("input.std", f"must be > 0, got {shown(v)}")
        norm[key] = tuple(float(x) for x in v)
    return InputSpec(
        name=inp["name"],
        layout=layout,
        channels=channels,
        dtype=dtype,
        size=(int(size[0]), int(size[1])) if size else None,
        scale=scale,
        mean=norm["mean"],
        std=norm["std"],
        channel_order=order,
    )


def attach_metadata(model: Any, meta: DetectorMetadata) -> None:
    """Store ``meta`` in an ``onnx.ModelProto`` (replacing an earlier entry)."""
    props = [p for p in model.metadata_props if p.key != KEY]
    del model.metadata_props[:]
    model.metadata_props.extend(props)
    entry = model.metadata_props.add()
    entry.key, entry.value = KEY, meta.to_json()
