"""``export policy --margin``: a learned policy deployed behind its fallback detector.

The fallback is the single detector that scored best on the policy's validation sequences
(its ``val_singles`` record). The exported graph adds a margin ``delta`` to the fallback's
output, so that the policy leaves the fallback only where its own choice scores more than
``delta`` above it::

    q'(s) = q(s) + delta * onehot(fallback)      argmax q' = fallback unless
                                                  q(s, a*) - q(s, fallback) > delta

``delta`` is in the network's own units (expected return for Rainbow, scores for the
guided learner). ``--margin auto`` chooses it on the validation sequences: the float
policy is played there once, the gaps ``q(s, a*) - q(s, fallback)`` of the decisions where
it leaves the fallback give a grid (0 and their 5th..95th percentiles), each margin on the
grid is played over the same sequences, and the one with the highest validation AP is
kept (of equals, the larger: closer to the fallback). A policy that does not beat the
fallback alone with it is said to have lost (``--safe`` then writes the fallback instead).
That AP is optimistic: the margin was chosen on the sequences it is scored on. So the
record also holds a leave-one-sequence-out estimate (the margin chosen on the other
validation sequences, scored on the one left out, for each in turn). The test sequences
are never played.

Measured (``examples/*/run.sh`` with ``--margin auto`` in the exports, 2026-12-17): the
margin chosen on validation did not carry over to the test sequences, on the synthetic
table (guided learner behind big lidar: +0.015 on validation, -0.008 on test) nor on
KITTI (below the unmargined policies on test at every IoU setting); so it is off unless
asked for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError

#: the percentiles of the validation gaps that ``--margin auto`` tries (beside 0)
GRID_PERCENTILES = tuple(range(5, 100, 5))
#: validation APs closer than this are equal (then the larger margin is kept)
AP_TIE = 1e-9


def parse_margin(text: str) -> float | str:
    """``--margin``: ``auto``, ``off`` or a number >= 0 (a one-line error otherwise)."""
    if text in ("auto", "off"):
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value) or value < 0:
        raise InputError(f"--margin {text!r}: use auto, off or a number >= 0")
    return value


def fallback_of(doc: dict[str, Any], what: str) -> str:
    """The best single detector of a policy's validation record (``val_singles``)."""
    from edge_buffet.stream.policies import recorded_singles

    scored = {k: v for k, v in recorded_singles(doc).items() if k in doc["actions"]}
    if not scored:
        raise InputError(
            f"{what} records no validation AP of the single detectors: cannot pick the "
            "fallback for --margin (train it again with this version)"
        )
    return max(scored, key=lambda k: scored[k])


class _Cached:
    """The float policy's values on an env's observations, each key computed once."""

    def __init__(self, policy: Any, env: Any) -> None:
        self.policy, self.env = policy, env
        self.values: dict[tuple[int, int, int, int], npt.NDArray[np.float64]] = {}

    def q(self) -> npt.NDArray[np.float64]:
        key = self.env.key()
        got = self.values.get(key)
        if got is None:
            got = self.values[key] = self.policy.q_values(self.env.observe(key))
        return got


def _play_margin(
    env: Any, cached: _Cached, fallback: int, delta: float
) -> tuple[_Played, list[float]]:
    """The policy behind ``fallback`` with margin ``delta`` (inf: the fallback alone)
    played over ``env``'s sequences, and the gaps of the decisions where the unmargined
    choice is not the fallback."""
    from edge_buffet.lab.env import play

    gaps: list[float] = []

    def act(obs: Any, info: Any) -> int:
        if math.isinf(delta):
            return fallback
        q = cached.q().astype(np.float32)  # as the graph adds it: in float32
        a = int(np.argmax(q))
        if a != fallback:
            gaps.append(float(q[a] - q[fallback]))
        q[fallback] += np.float32(delta)
        return int(np.argmax(q))

    frame_ap = np.full(env.table.num_frames, np.nan)
    ap, counts, _ = play(env, act, frame_ap=frame_ap)
    sums = np.array([float(np.nansum(frame_ap[s.rows])) for s in env.seqs])
    return _Played(delta, ap, [int(c) for c in counts], sums), gaps


@dataclass(frozen=True)
class _Played:
    """One margin played: its validation AP, action counts and each sequence's AP sum."""

    delta: float
    ap: float
    counts: list[int]
    sums: npt.NDArray[np.float64]


def _best(pool: Sequence[_Played], keep: npt.NDArray[np.bool_]) -> _Played:
    """The margin of ``pool`` with the highest AP over the sequences in ``keep`` (of
    equals, the larger margin)."""
    return max(pool, key=lambda p: (round(float(p.sums[keep].sum()) / AP_TIE), p.delta))


def leave_one_out(
    pool: Sequence[_Played], frames: npt.NDArray[np.int64]
) -> tuple[float, list[float]]:
    """The validation AP of choosing the margin on all sequences but one and playing it on
    that one, for each in turn (an estimate of the chosen margin's AP on unseen drives,
    free of the choice's own optimism); and the margin each fold chose."""
    total, picks = 0.0, []
    for i in range(len(frames)):
        keep = np.ones(len(frames), bool)
        keep[i] = False
        pick = _best(pool, keep) if keep.any() else _best(pool, ~keep)
        total += float(pick.sums[i])
        picks.append(pick.delta)
    return total / max(1, int(frames.sum())), picks


def margin_grid(gaps: Sequence[float]) -> list[float]:
    """0 and the :data:`GRID_PERCENTILES` of ``gaps``, ascending, without repeats."""
    pos = np.asarray([g for g in gaps if g > 0], np.float64)
    grid = {0.0}
    if pos.size:
        grid.update(float(v) for v in np.percentile(pos, GRID_PERCENTILES))
    return sorted(grid)


def choose_margin(
    float_path: Path,
    doc: dict[str, Any],
    margin: float | str,
    table: str | Path | None,
    profile: str | Path | None,
    what: str,
) -> dict[str, Any]:
    """Play the float ONNX policy at ``float_path`` (metadata ``doc``) behind its fallback
    on its validation sequences; returns the ``fallback_margin`` record: the fallback, the
    margin (``margin`` itself, or the best of the grid for ``auto``), the validation APs
    with it, without it and of the fallback alone, and every margin tried."""
    from edge_buffet.rl.quantize import policy_envs
    from edge_buffet.stream.policies import OnnxPolicy

    fallback = fallback_of(doc, what)
    _, val_env = policy_envs(doc, table, profile, what, "choose --margin")
    f = list(doc["actions"]).index(fallback)
    cached = _Cached(OnnxPolicy(float_path, list(doc["actions"])), val_env)
    plain, gaps = _play_margin(val_env, cached, f, 0.0)
    alone = _play_margin(val_env, cached, f, math.inf)[0]
    tried = [plain]
    grid = margin_grid(gaps) if margin == "auto" else [float(margin)]
    tried += [_play_margin(val_env, cached, f, delta)[0] for delta in grid if delta > 0]
    pool = tried if margin == "auto" else [t for t in tried if t.delta == float(margin)]
    frames = np.array([len(s.rows) for s in val_env.seqs], np.int64)
    best = _best(pool, np.ones(len(frames), bool))
    loo, picks = leave_one_out(pool, frames) if len(pool) > 1 else (best.ap, [best.delta])
    return {
        "action": fallback,
        "delta": best.delta,
        "chosen": "auto: the best validation AP of the grid" if margin == "auto" else "given",
        "val_ap": best.ap,
        "val_ap_without": plain.ap,
        "val_ap_fallback": alone.ap,
        "val_ap_leave_one_out": loo,
        "leave_one_out_margins": picks,
        "usage": dict(zip(doc["actions"], best.counts, strict=True)),
        "tried": [[t.delta, t.ap] for t in tried],
        "val_sequences": [s.name for s in val_env.seqs],
    }


def add_margin(path: Path, actions: Sequence[str], fallback: str, delta: float) -> None:
    """Rewrite the ONNX policy at ``path`` so that its output ``q`` is the network's plus
    ``delta`` on ``fallback``'s entry (the network's own output is renamed ``q_network``)."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(str(path))
    g = model.graph
    if [o.name for o in g.output] != ["q"]:
        raise InputError(f"{path}: a policy graph has one output named q")
    for node in g.node:
        node.output[:] = ["q_network" if o == "q" else o for o in node.output]
    bias = np.zeros(len(actions), np.float32)
    bias[list(actions).index(fallback)] = np.float32(delta)
    g.initializer.append(numpy_helper.from_array(bias, "fallback_margin"))
    g.node.append(helper.make_node("Add", ["q_network", "fallback_margin"], ["q"]))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
