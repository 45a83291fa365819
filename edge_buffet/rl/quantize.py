"""``export policy --quantize int8`` and ``--precision fp16``: a smaller policy, gated.

The reduced model is made from the checked float ONNX policy:

* **int8**: ONNX Runtime static quantization (QDQ format, int8 weights per output channel,
  uint8 activations, min-max calibration) of the convolutions and matrix products; the
  distributional head (softmax, expectation) stays float. Calibration feeds exactly what the
  runtime feeds: uint8 ``(1, C, 84, 84)`` observations (the graph divides by 255 itself),
  drawn with a fixed seed from the observations the float policy meets when it is played
  over its **training** sequences of the table, never the validation ones.
* **fp16**: every float weight and operation in half precision (inputs and outputs keep
  their types: uint8 in, float32 Q values out); meant for GPU providers (CUDA, TensorRT).
  The check runs on the CPU provider, where ONNX Runtime runs half precision slowly.

The gate: the float policy is played over the validation sequences; on every observation it
meets there the reduced model's argmax must agree with the float model's on at least
``min_agreement`` of them, and the reduced model, played over the same sequences, must
reach a validation AP within ``max_ap_change`` of the float one. A model that fails is
not written (nor any temporary file); one that passes records all of it in its metadata.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import replacing
from edge_buffet.stream.policies import POLICY_KEY as KEY

QUANTIZE = ("int8",)
PRECISIONS = ("fp32", "fp16")
#: the operations int8 quantization replaces (the head's softmax and sums stay float)
QUANTIZED_OPS = ("Conv", "Gemm", "MatMul")

Key = tuple[int, int, int, int]


@dataclass(frozen=True)
class Reduction:
    """What ``export policy`` makes of the float policy: ``quantize`` (``int8`` or None)
    or ``precision`` ``fp16``, calibrated on ``calibration`` training observations drawn
    with ``seed``, and the gate's thresholds. ``table`` and ``profile`` are where the
    policy is played (None: the ones its training run recorded)."""

    quantize: str | None = None
    precision: str = "fp32"
    calibration: int = 1024
    seed: int = 0
    min_agreement: float = 0.99
    max_ap_change: float = 0.002
    table: str | Path | None = None
    profile: str | Path | None = None

    def __post_init__(self) -> None:
        if self.quantize is not None and self.quantize not in QUANTIZE:
            raise InputError(f"--quantize {self.quantize!r}: use {', '.join(QUANTIZE)}")
        if self.precision not in PRECISIONS:
            raise InputError(f"--precision {self.precision!r}: use {', '.join(PRECISIONS)}")
        if self.quantize is not None and self.precision != "fp32":
            raise InputError(
                f"--quantize {self.quantize} and --precision {self.precision} exclude each "
                "other: give one of them"
            )
        if self.calibration < 1:
            raise InputError(f"--calibration-size must be >= 1, got {self.calibration}")

    @property
    def active(self) -> bool:
        """Whether anything is to be reduced (False: the plain float export)."""
        return self.quantize is not None or self.precision != "fp32"

    @property
    def label(self) -> str:
        """``int8`` or ``fp16`` (what the messages call the reduced model)."""
        return self.quantize or self.precision


# ------------------------------------------------------------------------ environments


def policy_envs(
    doc: dict[str, Any],
    table: str | Path | None,
    profile: str | Path | None,
    what: str,
    purpose: str,
) -> tuple[Any, Any]:
    """The environments of the policy described by ``doc`` (its metadata): its training
    sequences and its validation ones, on ``table`` and ``profile`` or those ``doc``
    records; ``what`` names the policy in errors, ``purpose`` what the envs are for
    (``check --quantize int8``, ``choose --margin``)."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.env import BuffetEnv

    table_path, profile_name = table or doc.get("table"), profile or doc.get("profile")
    if not table_path or not profile_name:
        missing = " and ".join(
            f"--{n}" for n, v in (("table", table_path), ("profile", profile_name)) if not v
        )
        raise InputError(f"{what} records no table or profile to {purpose} on: give {missing}")
    train, val = doc.get("train_sequences"), doc.get("val_sequences")
    if not train or not val:
        raise InputError(f"{what} records no training and validation sequences to check on")
    tab, prof = PredictionTable.load(table_path), load_profile(profile_name)
    kw: dict[str, Any] = dict(
        detectors=doc["actions"],
        setting=doc["setting"],
        accounting=doc["accounting"],
        observation=doc["observation"],
        extrapolation=doc.get("extrapolation", "hold"),
        age_scale=doc.get("age_scale"),
    )
    return (
        BuffetEnv(tab, prof, sequences=list(train), **kw),
        BuffetEnv(tab, prof, sequences=list(val), **kw),
    )


def played_keys(env: Any, act: Callable[[Any, Any], int]) -> tuple[float, list[Key]]:
    """Play ``act`` over every sequence of ``env``: its mean per-frame AP and the key
    (:meth:`BuffetEnv.key`) of every observation it met."""
    from edge_buffet.lab.env import play

    keys: list[Key] = []

    def record(obs: Any, info: Any) -> int:
        keys.append(env.key())
        return act(obs, info)

    return play(env, record)[0], keys


def calibration_keys(keys: Sequence[Key], count: int, seed: int) -> list[Key]:
    """``count`` of ``keys`` (all of them when there are fewer), drawn with ``seed``, in
    their played order."""
    if len(keys) <= count:
        return list(keys)
    pick = np.random.default_rng(seed).choice(len(keys), size=count, replace=False)
    return [keys[i] for i in sorted(pick.tolist())]


# --------------------------------------------------------------------------- reduction


@contextlib.contextmanager
def _quiet_quantizer() -> Iterator[None]:
    """Silence onnxruntime.quantization's advice on the root logger while it runs."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def quantize_int8(src: Path, dst: Path, observations: Sequence[npt.NDArray[np.uint8]]) -> None:
    """Static int8 quantization of the float policy ``src`` into ``dst``, calibrated on
    ``observations`` (each ``(C, 84, 84)`` uint8, fed as the runtime feeds them)."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(observations)

        def get_next(self) -> dict[str, npt.NDArray[np.uint8]] | None:
            obs = next(self._it, None)
            return None if obs is None else {"observation": np.ascontiguousarray(obs[None])}

    with _quiet_quantizer():
        quantize_static(
            str(src),
            str(dst),
            Reader(),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(QUANTIZED_OPS),
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
        )


def _float16_converter() -> Callable[..., Any]:
    """``convert_float_to_float16`` of onnxconverter-common, else the copy onnxruntime
    ships; a one-line error when neither is installed."""
    try:
        from onnxconverter_common.float16 import (  # type: ignore[import-not-found]
            convert_float_to_float16,
        )

        return convert_float_to_float16
    except ImportError:
        pass
    try:
        from onnxruntime.transformers.float16 import convert_float_to_float16 as ort_convert

        return ort_convert
    except ImportError:
        raise InputError(
            "--precision fp16 needs a float16 converter: pip install onnxconverter-common"
        ) from None


def to_fp16(src: Path, dst: Path) -> None:
    """The float policy ``src`` in half precision into ``dst`` (uint8 in, float32 out)."""
    import onnx

    convert = _float16_converter()
    model = convert(onnx.load(str(src)), keep_io_types=True)
    onnx.save(model, str(dst))


# -------------------------------------------------------------------------------- gate


def _load(path: Path, actions: Sequence[str], red: Reduction, out: Path) -> Any:
    """The reduced model at ``path`` as the runtime loads it (:class:`OnnxPolicy`, CPU);
    a model it cannot load fails the gate with a line that says so."""
    from edge_buffet.stream.policies import OnnxPolicy

    try:
        return OnnxPolicy(path, actions)
    except InputError as exc:
        where = " on the CPU provider (where the gate runs)" if red.precision == "fp16" else ""
        reason = str(exc).split(": ", 1)[-1]  # without the temporary file's name
        raise InputError(
            f"ONNX Runtime cannot load the {red.label} policy{where}: {reason}; "
            f"{out} was not written"
        ) from None


def gate(
    float_path: Path, reduced_path: Path, val_env: Any, red: Reduction, out: Path
) -> dict[str, Any]:
    """Play the float policy over ``val_env``'s sequences; on every observation it meets,
    the share where the reduced model's argmax agrees; then the reduced model's own
    validation AP. Raises a one-line InputError with both figures where either misses
    ``red``'s thresholds."""
    from edge_buffet.lab.env import play
    from edge_buffet.stream.policies import OnnxPolicy

    actions = list(val_env.names)
    flt, small = OnnxPolicy(float_path, actions), _load(reduced_path, actions, red, out)
    ap_float, keys = played_keys(val_env, flt.act)
    agree = 0
    for key in keys:
        obs = val_env.observe(key)
        agree += int(flt.act(obs) == small.act(obs))
    try:
        ap_small = play(val_env, small.act)[0]
    except InputError as exc:
        raise InputError(
            f"the {red.label} policy does not run: {exc}; {out} was not written"
        ) from None
    share = agree / max(1, len(keys))
    change = abs(ap_small - ap_float)
    if share < red.min_agreement or not change <= red.max_ap_change:
        raise InputError(
            f"the {red.label} policy fails the gate: argmax agrees with float on {share:.2%} of "
            f"{len(keys)} validation observations (needs >= {red.min_agreement:.2%}), "
            f"validation AP {ap_small:.4f} vs float {ap_float:.4f} (change {change:.4f}, "
            f"at most {red.max_ap_change:g}); {out} was not written"
        )
    return {
        "argmax_agreement": share,
        "validation_observations": len(keys),
        "val_ap_float": ap_float,
        "val_ap": ap_small,
        "thresholds": {"min_agreement": red.min_agreement, "max_ap_change": red.max_ap_change},
    }


def reduce_policy(
    float_path: Path, out: str | Path, doc: dict[str, Any], red: Reduction, what: str
) -> dict[str, Any]:
    """Write the reduced policy of the checked float ONNX policy ``float_path`` (metadata
    ``doc``) to ``out`` once it passes :func:`gate`; returns its metadata. ``out`` is
    left as it was, with no temporary file beside it, when anything fails."""
    out = Path(out)
    train_env, val_env = policy_envs(doc, red.table, red.profile, what, f"check --{red.label}")
    t0 = time.perf_counter()
    with replacing(out, ".onnx") as tmp:
        if red.quantize is not None:
            calibration = _quantize(float_path, tmp, train_env, red)
        else:
            to_fp16(float_path, tmp)
            calibration = None
        check = gate(float_path, tmp, val_env, red, out)
        small = {**doc, **_reduced_fields(red, calibration, check, time.perf_counter() - t0)}
        write_meta(tmp, small)
    return small


def _quantize(float_path: Path, tmp: Path, train_env: Any, red: Reduction) -> dict[str, Any]:
    """Calibrate on observations of the training sequences and quantize into ``tmp``;
    returns what the metadata records of the calibration."""
    from edge_buffet.stream.policies import OnnxPolicy

    flt = OnnxPolicy(float_path, list(train_env.names))
    _, keys = played_keys(train_env, flt.act)
    picked = calibration_keys(keys, red.calibration, red.seed)
    quantize_int8(float_path, tmp, [train_env.observe(k) for k in picked])
    return {
        "observations": len(picked),
        "of": len(keys),
        "seed": red.seed,
        "sequences": [s.name for s in train_env.seqs],
        "source": "observations the float policy meets on its training sequences",
        "method": "min-max",
    }


def _reduced_fields(
    red: Reduction, calibration: dict[str, Any] | None, check: dict[str, Any], seconds: float
) -> dict[str, Any]:
    """The metadata a reduced policy adds to its float policy's."""
    fields: dict[str, Any] = {
        "quantization": red.quantize or "none",
        "precision": red.precision,
        "provider": "gpu" if red.precision == "fp16" else "any",
        "val_ap": check["val_ap"],
        "reduction": {
            **check,
            "format": "QDQ, int8 weights per channel, uint8 activations; "
            f"{', '.join(QUANTIZED_OPS)} quantized, the head float"
            if red.quantize
            else "float16 weights and operations, uint8 in, float32 out; "
            "for a GPU execution provider (CUDA, TensorRT), slow on CPU",
            "calibration": calibration,
            "seconds": round(seconds, 2),
        },
    }
    return fields


def write_meta(path: Path, doc: dict[str, Any]) -> None:
    """Replace the ``edge_buffet_policy`` metadata of the model at ``path`` with ``doc``."""
    import onnx

    model = onnx.load(str(path))
    keep = [(e.key, e.value) for e in model.metadata_props if e.key != KEY]
    del model.metadata_props[:]
    for k, v in [*keep, (KEY, json.dumps(doc))]:
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
