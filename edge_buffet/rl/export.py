"""``edge-buffet export policy``: the Q-network as ONNX, with what the runtime must check.

The graph takes a batch of ``(N, C, 84, 84)`` uint8 observations (N free; the runtime
feeds one, ``evaluate`` all its sequences at once) and returns the expected return of each
action ``(N, A)`` (policies exported before had N fixed at 1; they still run, see
:func:`edge_buffet.detectors.onnxrt.batch_session`). The ``edge_buffet_policy`` metadata
entry names the actions (the
detector names, in order), the observation kind and its normalisation, the IoU setting and
the accounting, so that the runtime refuses a portfolio that does not match.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import replacing
from edge_buffet.rl.agent import QValues, agent_from_state, read_checkpoint
from edge_buffet.rl.margin import AP_TIE, add_margin, choose_margin
from edge_buffet.rl.quantize import Reduction, reduce_policy, write_meta
from edge_buffet.stream.policies import POLICY_KEY as KEY
from edge_buffet.stream.policies import OnnxPolicy, lost_on_validation

FORMAT = "edge-buffet-policy/1"
#: tolerance on |Q_torch - Q_onnx| relative to the Q scale: float32 kernels summing in a
#: different order differ by ~1e-7 of the value, and returns here reach hundreds
Q_TOL = 1e-5


def _load_exportable(checkpoint: str | Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The network to export (Q values of a Rainbow agent, or a guided learner's scores)
    and its metadata."""
    st = read_checkpoint(checkpoint)
    if st.get("kind") == "guided":
        from edge_buffet.rl.guided import load_guided

        net, meta = load_guided(st, checkpoint)
        _check_meta(meta, checkpoint)
        return net.eval(), meta
    if st.get("kind") == "linear":
        from edge_buffet.rl.linear import load_linear

        lin, meta = load_linear(st, checkpoint)
        _check_meta(meta, checkpoint)
        return lin, meta
    agent, z, meta = agent_from_state(st, checkpoint)
    _check_meta(meta, checkpoint)
    if "val_ap" not in meta:  # a Rainbow checkpoint keeps its best validation AP beside
        best = st.get("best", float("nan"))
        meta["val_ap"] = float(best) if isinstance(best, (int, float)) else float("nan")
    return QValues(agent, z).eval(), meta


def _check_meta(meta: Any, checkpoint: str | Path) -> None:
    """What the export writes from a checkpoint's metadata must be there: the actions (the
    detector names), the observation kind, the IoU setting and the accounting."""
    problem = None
    if not isinstance(meta, dict):
        problem = "its metadata is not a mapping"
    elif not (
        isinstance(meta.get("actions"), list)
        and meta["actions"]
        and all(isinstance(a, str) and a for a in meta["actions"])
    ):
        problem = "its metadata has no list of actions (detector names)"
    else:
        missing = [
            k for k in ("observation", "setting", "accounting") if not isinstance(meta.get(k), str)
        ]
        problem = f"its metadata lacks {', '.join(missing)}" if missing else None
    if problem is not None:
        raise InputError(f"{checkpoint}: not an exportable edge-buffet checkpoint ({problem})")


def export_single(out: str | Path, doc: dict[str, Any], action: str) -> dict[str, Any]:
    """A policy that always chooses ``action``, with the metadata of ``doc`` (the policy it
    stands in for): what ``export policy --safe`` writes when a policy lost on validation."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    actions = list(doc["actions"])
    c = int(doc["channels"])
    q = np.zeros((1, len(actions)), np.float32)
    q[0, actions.index(action)] = 1.0
    x = helper.make_tensor_value_info("observation", TensorProto.UINT8, [1, c, 84, 84])
    y = helper.make_tensor_value_info("q", TensorProto.FLOAT, [1, len(actions)])
    nodes = [  # q = const + 0 * mean(observation): the graph reads its input
        helper.make_node("Cast", ["observation"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["f"], ["m"], keepdims=0),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["const", "m0"], ["q"]),
    ]
    inits = [
        numpy_helper.from_array(q, "const"),
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
    ]
    graph = helper.make_graph(nodes, "single_policy", [x], [y], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    single = dict(doc)
    single.update(
        {
            "learner": "single",
            "single": action,
            "values": "1 for the chosen detector, 0 for the others",
            "stands_in_for": {k: doc.get(k) for k in ("learner", "val_ap")},
            "val_ap": (doc.get("val_singles") or {}).get(action),
        }
    )
    entry = model.metadata_props.add()
    entry.key, entry.value = KEY, json.dumps(single)
    onnx.checker.check_model(model)
    with replacing(out, ".onnx") as tmp:
        onnx.save(model, str(tmp))
    return {"path": str(out), **single}


def export_policy(
    checkpoint: str | Path,
    out: str | Path,
    samples: int = 16,
    seed: int = 0,
    safe: bool = False,
    reduction: Reduction | None = None,
    margin: float | str = "off",
) -> dict[str, Any]:
    """Write the ONNX policy and check it against torch on random observations; with
    ``safe``, a policy that lost to a single detector on its validation sequences is
    written as that single (:func:`export_single`) instead. ``out`` is written only once
    the model has passed the check: a failed export leaves it as it was.

    ``margin`` (``auto`` or a number; ``off``: none): the policy is deployed behind its
    fallback, the best single detector on its validation sequences
    (:mod:`edge_buffet.rl.margin`); its validation AP is then the margined policy's.

    ``reduction`` (``--quantize int8``, ``--precision fp16``): the checked float model is
    reduced and gated on the validation sequences (:mod:`edge_buffet.rl.quantize`);
    ``checkpoint`` may then be an exported float ONNX policy instead."""
    red = reduction if reduction is not None and reduction.active else None
    if Path(checkpoint).suffix.lower() == ".onnx":
        if margin != "off":
            raise InputError(
                f"--margin needs the run (or its checkpoint), not the exported {checkpoint}"
            )
        return _reduce_onnx(Path(checkpoint), Path(out), red)
    model, meta = _load_exportable(checkpoint)
    c = int(meta["channels"])
    out = Path(out)
    doc = _policy_doc(meta, c)
    table = (reduction.table if reduction else None) or meta.get("table")
    profile = (reduction.profile if reduction else None) or meta.get("profile_file")
    profile = profile or meta.get("profile")
    if red is not None:  # where the run was trained, unless told otherwise
        red = dataclasses.replace(red, table=table, profile=profile)
    if margin == "off":
        loser = lost_on_validation(doc)
        if safe and loser is not None:
            return {**export_single(out, doc, loser), "lost_to": loser}
        if red is None:
            with replacing(out, ".onnx") as tmp:  # renamed onto out once it matches torch
                check = _write_checked(model, doc, c, tmp, out, samples, seed)
            return {"path": str(out), **check, "lost_to": loser, **doc}
    with tempfile.TemporaryDirectory(prefix="edge-buffet-export.") as work:
        flt = Path(work) / "float.onnx"
        check = _write_checked(model, doc, c, flt, out, samples, seed)
        if margin != "off":
            rec = choose_margin(flt, doc, margin, table, profile, str(checkpoint))
            doc = {
                **doc,
                "val_ap": rec["val_ap"],
                "values": f"{doc['values']}, plus {rec['delta']:g} on {rec['action']} "
                "(the fallback margin)",
                "fallback_margin": rec,
            }
            behind = rec["val_ap"] <= rec["val_ap_fallback"] + AP_TIE
            loser = rec["action"] if behind else lost_on_validation(doc)
            if safe and loser is not None:
                return {**export_single(out, doc, loser), "lost_to": loser}
            add_margin(flt, doc["actions"], rec["action"], rec["delta"])
            write_meta(flt, doc)
        else:
            loser = lost_on_validation(doc)
        if red is None:
            with replacing(out, ".onnx") as tmp:
                shutil.copyfile(flt, tmp)
            return {"path": str(out), **check, "lost_to": loser, **doc}
        small = reduce_policy(flt, out, doc, red, str(checkpoint))
    return {"path": str(out), **check, "lost_to": loser, **small}


def _reduce_onnx(src: Path, out: Path, red: Reduction | None) -> dict[str, Any]:
    """``--run POLICY.onnx``: reduce an exported float policy (its metadata says what it
    was trained on; the table and profile are given)."""
    if red is None:
        raise InputError(
            f"--run {src} is an exported policy already: give --quantize int8 or "
            "--precision fp16 to reduce it, or the run folder to export it again"
        )
    doc = dict(OnnxPolicy(src).meta.doc)  # checked: a damaged file or entry is one line
    if doc.get("quantization", "none") != "none" or doc.get("precision", "fp32") != "fp32":
        raise InputError(
            f"{src} is a {doc.get('quantization')}/{doc.get('precision')} policy already: "
            "reduce the float one"
        )
    if doc.get("learner") == "single":
        raise InputError(f"{src} always chooses {doc.get('single')}: nothing to reduce")
    _check_meta(doc, src)
    return {"path": str(out), **reduce_policy(src, out, doc, red, str(src))}


def _write_checked(
    model: Any, doc: dict[str, Any], c: int, path: Path, out: Path, samples: int, seed: int
) -> dict[str, Any]:
    """Export ``model`` with metadata ``doc`` to ``path`` and check it against torch (a
    one-line InputError saying ``out`` was not written when it does not match)."""

    with torch.no_grad():
        torch.onnx.export(
            model,
            (torch.zeros(1, c, 84, 84, dtype=torch.uint8),),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["observation"],
            output_names=["q"],
            dynamic_axes={"observation": {0: "batch"}, "q": {0: "batch"}},
        )
    write_meta(path, doc)
    check = _match_torch(model, path, c, samples, seed)
    if check["relative_diff"] > Q_TOL or not check["argmax_equal"]:
        raise InputError(
            f"exported policy {out} does not match torch: max |dQ| "
            f"{check['max_q_diff']:.2e} (Q up to {check['max_q']:.1f}), argmax equal "
            f"{check['argmax_equal']}; {out} was not written"
        )
    return check


def _policy_doc(meta: dict[str, Any], c: int) -> dict[str, Any]:
    """The ``edge_buffet_policy`` metadata of a policy with ``c`` observation channels, from
    its checkpoint's metadata."""
    return {
        "format": FORMAT,
        "actions": meta["actions"],
        "observation": meta["observation"],
        "channels": c,
        "normalisation": "uint8 in, divided by 255 inside the graph",
        "quantization": "none",
        "precision": "fp32",
        "setting": meta["setting"],
        "accounting": meta["accounting"],
        "extrapolation": meta.get("extrapolation", "hold"),
        "support": meta.get("support"),
        "age_scale": meta.get("age_scale"),
        "learner": meta.get("learner", "rainbow"),
        "values": "scores"
        if meta.get("learner") in ("guided", "linear")
        else "expected return (frame discount)"
        if meta.get("discount", "decision") == "frame"
        else "expected return",
        "val_ap": meta.get("val_ap"),
        "val_singles": meta.get("val_singles"),
        "val_sequences": meta.get("val_sequences"),
        "train_sequences": meta.get("train_sequences"),
    }


def _match_torch(model: Any, path: Path, c: int, samples: int, seed: int) -> dict[str, Any]:
    """The ONNX model at ``path`` against torch on ``samples`` random observations."""
    from edge_buffet.detectors.onnxrt import create_session

    sess = create_session(path, threads=1)
    rng = np.random.default_rng(seed)
    worst, scale, same = 0.0, 1.0, True
    for _ in range(samples):
        obs = rng.integers(0, 256, (1, c, 84, 84), dtype=np.uint8)
        with torch.no_grad():
            q_t = model(torch.from_numpy(obs)).numpy()
        q_o = sess.run({"observation": obs})[0]
        worst = max(worst, float(np.abs(q_t - q_o).max()))
        scale = max(scale, float(np.abs(q_t).max()))
        same &= bool(q_t.argmax() == q_o.argmax())
    batch = rng.integers(0, 256, (max(2, samples), c, 84, 84), dtype=np.uint8)
    with torch.no_grad():  # and all at once: the graph takes a batch
        q_t = model(torch.from_numpy(batch)).numpy()
    q_o = sess.run({"observation": batch})[0]
    worst = max(worst, float(np.abs(q_t - q_o).max()) if q_o.shape == q_t.shape else np.inf)
    same &= bool(q_o.shape == q_t.shape and (q_t.argmax(1) == q_o.argmax(1)).all())
    return {
        "max_q_diff": worst,
        "max_q": scale,
        "relative_diff": worst / scale,
        "argmax_equal": same,
    }
