"""ONNX Runtime sessions made the same way everywhere (calibrate, detectors, policy).

Providers are asked for in precedence order and the session's ``get_providers()`` is
checked afterwards, so a silent fallback (say TensorRT missing on the device, everything
running on the CPU) is reported instead of trusted. Sessions use 2 intra-op threads and
spinning off by default: with several sessions in one process, spinning threads steal
time from each other.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError, suggest

#: short names accepted on the command line, in the usual precedence order
PROVIDER_ALIASES = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
    "coreml": "CoreMLExecutionProvider",
    "cpu": "CPUExecutionProvider",
}
#: ONNX tensor element types -> numpy dtypes
_ORT_TYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
    "tensor(int8)": np.int8,
    "tensor(int32)": np.int32,
    "tensor(int64)": np.int64,
    "tensor(bool)": np.bool_,
}
DEFAULT_IMAGE_SIZE = (480, 640)
#: the most elements one input made up by :func:`synthetic_feed` may have (1 GiB of
#: float32): a model declaring a fixed input of billions of elements is refused, not fed
MAX_FEED_ELEMENTS = 2**28


def provider_name(name: str) -> str:
    """Full ONNX Runtime provider name from a short alias (``cpu``) or the full name."""
    key = name.strip()
    if key.lower() in PROVIDER_ALIASES:
        return PROVIDER_ALIASES[key.lower()]
    known = list(PROVIDER_ALIASES.values())
    if key in known or key.endswith("ExecutionProvider"):
        return key
    raise InputError(
        f"unknown execution provider {name!r}{suggest(key.lower(), PROVIDER_ALIASES)}; "
        f"use {', '.join(PROVIDER_ALIASES)} or a full ONNX Runtime provider name"
    )


@dataclass
class Session:
    """An ONNX Runtime session with what was asked for and what really runs."""

    path: Path
    session: Any
    requested: list[str]
    active: list[str]
    warnings: list[str] = field(default_factory=list)

    @property
    def provider(self) -> str:
        """The provider that runs the model (the first one active)."""
        return self.active[0] if self.active else "unknown"

    @property
    def inputs(self) -> list[Any]:
        return list(self.session.get_inputs())

    def run(self, feed: Mapping[str, np.ndarray]) -> list[np.ndarray]:
        return list(self.session.run(None, dict(feed)))


def import_ort() -> ModuleType:
    """The ``onnxruntime`` module, whichever build provides it; a one-line
    :class:`InputError` saying how to install one where none is."""
    try:
        import onnxruntime
    except ImportError as exc:
        raise InputError(
            f"ONNX Runtime is not installed ({exc}): pip install 'edge-buffet[cpu]', or on "
            "a GPU machine a GPU build of onnxruntime and 'edge-buffet[gpu]'"
        ) from None
    return onnxruntime


def create_session(
    path: str | Path, providers: Sequence[str] = ("cpu",), threads: int = 2, spinning: bool = False
) -> Session:
    """Load an ONNX model; a missing or unreadable file is a one-line :class:`InputError`."""
    ort = import_ort()

    path = Path(path)
    if not path.is_file():
        raise InputError(f"ONNX model not found: {path}")
    requested = [provider_name(p) for p in providers] or ["CPUExecutionProvider"]
    available = ort.get_available_providers()
    warnings = [
        f"{p} is not available in this onnxruntime build (available: {', '.join(available)})"
        for p in requested
        if p not in available
    ]
    usable = [p for p in requested if p in available] or ["CPUExecutionProvider"]
    opts = _options(ort, threads, spinning)
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=usable)
        # what the wrappers read, read once here: onnxruntime hands names and metadata
        # over as UTF-8 text, and a damaged file's bytes are not
        [(i.name, i.type, i.shape) for i in (*sess.get_inputs(), *sess.get_outputs())]
        dict(sess.get_modelmeta().custom_metadata_map)
    except UnicodeDecodeError:
        raise InputError(
            f"cannot load ONNX model {path}: its names or metadata are not UTF-8 text"
        ) from None
    except Exception as exc:  # onnxruntime raises its own exception types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"cannot load ONNX model {path}: {first}") from None
    active = list(sess.get_providers())
    if active and active[0] != requested[0]:
        warnings.append(f"asked for {requested[0]} first, but {active[0]} runs the model")
    return Session(path, sess, requested, active, warnings)


def _options(ort: ModuleType, threads: int, spinning: bool) -> Any:
    """Session options: ``threads`` intra-op threads, one inter-op, quiet, spinning off
    unless asked for."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return opts


def batch_session(session: Session, threads: int = 1) -> Session | None:
    """A session of ``session``'s model that takes a batch of any size: ``session`` itself
    where its inputs' and outputs' first dimension is already free, else the model reloaded
    with that dimension renamed ``batch`` (the intermediate shapes inferred again) on the
    same providers. None where the model cannot be made so; it may still not treat the
    rows apart (callers check what it returns)."""
    import onnx

    inner = session.session
    values = [*inner.get_inputs(), *inner.get_outputs()]
    if all(v.shape and not isinstance(v.shape[0], int) for v in values):
        return session
    try:
        model = onnx.load(str(session.path))
        weights = {t.name for t in model.graph.initializer}
        for v in (*model.graph.input, *model.graph.output):
            if v.name not in weights and v.type.tensor_type.shape.dim:
                v.type.tensor_type.shape.dim[0].dim_param = "batch"
        del model.graph.value_info[:]  # intermediate shapes recorded for batch 1
        ort = import_ort()
        opts = _options(ort, threads, False)
        inner = ort.InferenceSession(model.SerializeToString(), opts, providers=session.active)
    except Exception:  # onnx and onnxruntime raise their own exception types
        return None
    return Session(session.path, inner, session.requested, list(inner.get_providers()))


def _dim(value: Any, default: int) -> int:
    return value if isinstance(value, int) and value > 0 else default


def image_input_layout(shape: Sequence[Any]) -> tuple[str, int] | None:
    """("nchw" | "nhwc", channels) if a declared input shape looks like an image batch."""
    if len(shape) != 4:
        return None
    if shape[1] in (1, 3, 4):
        return "nchw", int(shape[1])
    if shape[3] in (1, 3, 4):
        return "nhwc", int(shape[3])
    return None


def synthetic_feed(
    session: Session, image_size: tuple[int, int] | None = None, seed: int = 0
) -> dict[str, np.ndarray]:
    """Inputs of the model's declared shapes and types; dynamic dims get 1 (batch) or the
    image size (default 480x640) for image-like inputs."""
    rng = np.random.default_rng(seed)
    h, w = image_size or DEFAULT_IMAGE_SIZE
    feed: dict[str, np.ndarray] = {}
    for inp in session.inputs:
        dtype = _ORT_TYPES.get(inp.type)
        if dtype is None:
            raise InputError(f"{session.path}: input {inp.name!r} has unsupported type {inp.type}")
        shape = list(inp.shape)
        layout = image_input_layout(shape)
        if layout is not None and layout[0] == "nchw":
            dims = [_dim(shape[0], 1), layout[1], _dim(shape[2], h), _dim(shape[3], w)]
        elif layout is not None:
            dims = [_dim(shape[0], 1), _dim(shape[1], h), _dim(shape[2], w), layout[1]]
        else:
            dims = [_dim(d, 1) for d in shape]
        if int(np.prod(dims, dtype=object)) > MAX_FEED_ELEMENTS:
            raise InputError(
                f"{session.path}: input {inp.name!r} of shape {dims} is too large to feed "
                f"(more than {MAX_FEED_ELEMENTS:,} elements)"
            )
        if np.issubdtype(dtype, np.floating):
            feed[inp.name] = rng.random(dims).astype(dtype)
        elif dtype == np.bool_:
            feed[inp.name] = rng.random(dims) < 0.5
        else:
            feed[inp.name] = rng.integers(0, 255, dims).astype(dtype)
    return feed


def image_feed(session: Session, frame: npt.NDArray[np.uint8]) -> dict[str, np.ndarray] | None:
    """Generic pre-processing of an RGB frame for a single-image model: resize to the
    declared size (if fixed), channels to the declared layout, float inputs scaled to
    [0, 1]. None when the model's first input is not image-like. Detector wrappers with
    their own pre-processing (read from the model's metadata) replace this."""
    import cv2

    inputs = session.inputs
    if len(inputs) != 1:
        return None
    inp = inputs[0]
    layout = image_input_layout(list(inp.shape))
    dtype = _ORT_TYPES.get(inp.type)
    if layout is None or dtype is None:
        return None
    order, channels = layout
    shape = list(inp.shape)
    hw = (shape[2], shape[3]) if order == "nchw" else (shape[1], shape[2])
    img: np.ndarray = frame
    if all(isinstance(v, int) and v > 0 for v in hw) and img.shape[:2] != tuple(hw):
        img = cv2.resize(img, (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_LINEAR)
    if channels == 1:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[:, :, None]
    elif channels == 4:
        img = np.concatenate([img, np.full((*img.shape[:2], 1), 255, np.uint8)], axis=2)
    arr = img.astype(dtype) / dtype(255) if np.issubdtype(dtype, np.floating) else img.astype(dtype)
    arr = arr.transpose(2, 0, 1)[None] if order == "nchw" else arr[None]
    return {inp.name: np.ascontiguousarray(arr)}
