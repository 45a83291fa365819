"""``edge-buffet export policy``: the Q-network as ONNX, with what the runtime must check.

The graph takes one ``(1, C, 84, 84)`` uint8 observation and returns the expected return
of each action ``(1, A)``. The ``edge_buffet_policy`` metadata entry names the actions (the
detector names, in order), the observation kind and its normalisation, the IoU setting and
the accounting, so that the runtime refuses a portfolio that does not match.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import replacing
from edge_buffet.rl.agent import QValues, agent_from_state, read_checkpoint
from edge_buffet.stream.policies import lost_on_validation

KEY = "edge_buffet_policy"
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
    checkpoint: str | Path, out: str | Path, samples: int = 16, seed: int = 0, safe: bool = False
) -> dict[str, Any]:
    """Write the ONNX policy and check it against torch on random observations; with
    ``safe``, a policy that lost to a single detector on its validation sequences is
    written as that single (:func:`export_single`) instead. ``out`` is written only once
    the model has passed the check: a failed export leaves it as it was."""
    import onnx

    model, meta = _load_exportable(checkpoint)
    c = int(meta["channels"])
    out = Path(out)
    doc = _policy_doc(meta, c)
    loser = lost_on_validation(doc)
    if safe and loser is not None:
        return {**export_single(out, doc, loser), "lost_to": loser}
    with replacing(out, ".onnx") as tmp:  # renamed onto out once it matches torch
        with torch.no_grad():
            torch.onnx.export(
                model,
                (torch.zeros(1, c, 84, 84, dtype=torch.uint8),),
                str(tmp),
                dynamo=False,
                opset_version=17,
                input_names=["observation"],
                output_names=["q"],
            )
        proto = onnx.load(str(tmp))
        entry = proto.metadata_props.add()
        entry.key, entry.value = KEY, json.dumps(doc)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))
        check = _match_torch(model, tmp, c, samples, seed)
        if check["relative_diff"] > Q_TOL or not check["argmax_equal"]:
            raise InputError(
                f"exported policy {out} does not match torch: max |dQ| "
                f"{check['max_q_diff']:.2e} (Q up to {check['max_q']:.1f}), argmax equal "
                f"{check['argmax_equal']}; {out} was not written"
            )
    return {"path": str(out), **check, "lost_to": loser, **doc}


def _policy_doc(meta: dict[str, Any], c: int) -> dict[str, Any]:
    """The ``edge_buffet_policy`` metadata of a policy with ``c`` observation channels, from
    its checkpoint's metadata."""
    return {
        "format": FORMAT,
        "actions": meta["actions"],
        "observation": meta["observation"],
        "channels": c,
        "normalisation": "uint8 in, divided by 255 inside the graph",
        "setting": meta["setting"],
        "accounting": meta["accounting"],
        "extrapolation": meta.get("extrapolation", "hold"),
        "support": meta.get("support"),
        "age_scale": meta.get("age_scale"),
        "learner": meta.get("learner", "rainbow"),
        "values": "scores"
        if meta.get("learner") == "guided"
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
    return {
        "max_q_diff": worst,
        "max_q": scale,
        "relative_diff": worst / scale,
        "argmax_equal": same,
    }
