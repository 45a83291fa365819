"""Small ONNX models of clearly different cost, built with onnx.helper (no torch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _save(graph: onnx.GraphProto, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def cheap_image_model(path: Path, size: int = 64) -> Path:
    """(1, 3, size, size) float -> per-channel mean: microseconds."""
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])
    y = helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 3, 1, 1])
    node = helper.make_node("ReduceMean", ["images"], ["out"], keepdims=1, axes=[2, 3])
    return _save(helper.make_graph([node], "cheap", [x], [y]), path)


def costly_image_model(path: Path, size: int = 64, layers: int = 4, channels: int = 32) -> Path:
    """(1, 3, size, size) float through ``layers`` 3x3 convolutions: milliseconds."""
    rng = np.random.default_rng(0)
    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])
    nodes, inits, prev, cin = [], [], "images", 3
    for i in range(layers):
        w = numpy_helper.from_array(
            (rng.standard_normal((channels, cin, 3, 3)) * 0.1).astype(np.float32), f"w{i}"
        )
        inits.append(w)
        nodes.append(helper.make_node("Conv", [prev, f"w{i}"], [f"c{i}"], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("Relu", [f"c{i}"], [f"r{i}"]))
        prev, cin = f"r{i}", channels
    nodes.append(helper.make_node("ReduceMean", [prev], ["out"], keepdims=0, axes=[2, 3]))
    y = helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, channels])
    return _save(helper.make_graph(nodes, "costly", [x], [y], initializer=inits), path)


def vector_model(path: Path, n: int = 64) -> Path:
    """A non-image model: (batch, n) float times a matrix (dynamic batch)."""
    w = numpy_helper.from_array(np.eye(n, dtype=np.float32), "w")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", n])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", n])
    node = helper.make_node("MatMul", ["x", "w"], ["y"])
    return _save(helper.make_graph([node], "vector", [x], [y], initializer=[w]), path)


def fake_detector(
    path: Path,
    size: tuple[int, int] = (64, 96),
    channels: int = 3,
    meta: bool = True,
    mean: float = 0.5,
    std: float = 0.25,
    input_type: int = TensorProto.FLOAT,
) -> Path:
    """A "detector" with fixed boxes whose first score is the mean of its input.

    Outputs, in input pixels: boxes [[10, 10, 50, 40], [20, 20, 30, 60]], scores
    [mean(input), 0.9], labels [1, 2] (label_offset 1: 0 is background). The first score
    shows what pre-processing the runtime applied.
    """
    from edge_buffet.detectors.metadata import DetectorMetadata, InputSpec, attach_metadata

    h, w = size
    x = helper.make_tensor_value_info("images", input_type, [1, channels, h, w])
    boxes = helper.make_tensor_value_info("boxes", TensorProto.FLOAT, [2, 4])
    scores = helper.make_tensor_value_info("scores", TensorProto.FLOAT, [2])
    labels = helper.make_tensor_value_info("labels", TensorProto.INT64, [2])
    b = numpy_helper.from_array(np.array([[10, 10, 50, 40], [20, 20, 30, 60]], np.float32), "b")
    c = numpy_helper.from_array(np.array([0.9], np.float32), "c")
    lab = numpy_helper.from_array(np.array([1, 2], np.int64), "lab")
    nodes = [
        helper.make_node("Identity", ["b"], ["boxes"]),
        helper.make_node("Identity", ["lab"], ["labels"]),
        helper.make_node("Cast", ["images"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["f"], ["m"], keepdims=0),
        helper.make_node("Reshape", ["m", "one"], ["m1"]),
        helper.make_node("Concat", ["m1", "c"], ["scores"], axis=0),
    ]
    one = numpy_helper.from_array(np.array([1], np.int64), "one")
    graph = helper.make_graph(
        nodes, "fake", [x], [boxes, scores, labels], initializer=[b, c, lab, one]
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta:
        attach_metadata(
            model,
            DetectorMetadata(
                classes=("car", "pedestrian"),
                modality="rgb",
                input=InputSpec(
                    "images", "nchw", 3, "float32", (h, w), 1 / 255, (mean,) * 3, (std,) * 3, "rgb"
                ),
                label_offset=1,
            ),
        )
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def fake_policy(
    path: Path,
    actions: list[str],
    observation: str = "rgb84",
    channels: int = 3,
    threshold: float = 127.5,
) -> Path:
    """A "policy" on the first channel's mean m (0..255): Q = [2 t - m, 0, ..., m], so
    frames darker than t pick the first action and brighter ones the last; with
    edge_buffet_policy metadata."""
    import json

    n = len(actions)
    w = np.zeros((1, n), np.float32)
    w[0, 0], w[0, -1] = -1.0, 1.0
    b = np.zeros(n, np.float32)
    b[0] = 2 * threshold
    x = helper.make_tensor_value_info("observation", TensorProto.UINT8, [1, channels, 84, 84])
    q = helper.make_tensor_value_info("q", TensorProto.FLOAT, [1, n])
    nodes = [
        helper.make_node("Cast", ["observation"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("Slice", ["f", "s0", "s1", "ax"], ["first"]),
        helper.make_node("ReduceMean", ["first"], ["m"], keepdims=0, axes=[1, 2, 3]),
        helper.make_node("Unsqueeze", ["m", "ax"], ["m2"]),
        helper.make_node("MatMul", ["m2", "w"], ["wm"]),
        helper.make_node("Add", ["wm", "b"], ["q"]),
    ]
    inits = [
        numpy_helper.from_array(w, "w"),
        numpy_helper.from_array(b, "b"),
        numpy_helper.from_array(np.array([0], np.int64), "s0"),
        numpy_helper.from_array(np.array([1], np.int64), "s1"),
        numpy_helper.from_array(np.array([1], np.int64), "ax"),
    ]
    graph = helper.make_graph(nodes, "fake_policy", [x], [q], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    doc = {
        "format": "edge-buffet-policy/1",
        "actions": actions,
        "observation": observation,
        "channels": channels,
        "normalisation": "uint8 in",
        "setting": "AP@0.5:0.95",
        "accounting": "paper",
        "extrapolation": "hold",
        "support": [0.0, 400.0],
    }
    entry = model.metadata_props.add()
    entry.key, entry.value = "edge_buffet_policy", json.dumps(doc)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path
