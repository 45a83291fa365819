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

from edge_buffet.errors import InputError
from edge_buffet.rl.agent import QValues, load_agent

KEY = "edge_buffet_policy"
FORMAT = "edge-buffet-policy/1"
#: tolerance on |Q_torch - Q_onnx| relative to the Q scale: float32 kernels summing in a
#: different order differ by ~1e-7 of the value, and returns here reach hundreds
Q_TOL = 1e-5


def export_policy(
    checkpoint: str | Path, out: str | Path, samples: int = 16, seed: int = 0
) -> dict[str, Any]:
    """Write the ONNX policy and check it against torch on random observations."""
    import onnx

    from edge_buffet.onnxrt import create_session

    net, z, meta = load_agent(checkpoint)
    model = QValues(net, z).eval()
    c = int(meta["channels"])
    dummy = torch.zeros(1, c, 84, 84, dtype=torch.uint8)
    out = Path(out)
    tmp = out.with_suffix(".tmp.onnx")
    with torch.no_grad():
        torch.onnx.export(
            model,
            (dummy,),
            str(tmp),
            dynamo=False,
            opset_version=17,
            input_names=["observation"],
            output_names=["q"],
        )
    proto = onnx.load(str(tmp))
    doc = {
        "format": FORMAT,
        "actions": meta["actions"],
        "observation": meta["observation"],
        "channels": c,
        "normalisation": "uint8 in, divided by 255 inside the graph",
        "setting": meta["setting"],
        "accounting": meta["accounting"],
        "extrapolation": meta.get("extrapolation", "hold"),
        "support": meta["support"],
    }
    entry = proto.metadata_props.add()
    entry.key, entry.value = KEY, json.dumps(doc)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))
    tmp.unlink(missing_ok=True)
    sess = create_session(out, threads=1)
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
    if worst > Q_TOL * scale or not same:
        raise InputError(
            f"exported policy {out} does not match torch: max |dQ| {worst:.2e} "
            f"(Q up to {scale:.1f}), argmax equal {same}"
        )
    return {
        "path": str(out),
        "max_q_diff": worst,
        "max_q": scale,
        "relative_diff": worst / scale,
        "argmax_equal": same,
        **doc,
    }
