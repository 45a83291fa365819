"""How far a policy's lead over the best single detector is beyond the sequences' spread.

A split of a few drives can show a lead of 0.005 AP that the next split reverses: the
frames of one drive are not independent draws. :func:`bootstrap` resamples whole
sequences (a paired bootstrap: the same draw for the policy, the best single and the
oracle) and gives the interval of the frame-weighted mean lead and of its share of the
best-single-to-oracle gap. The best single is the one of the whole evaluated split, the
same in every draw (the interval leaves out the chance that another single would lead on
other drives). ``edge-buffet evaluate`` reports it for every learned policy and the
lighting heuristic; ``examples/synthetic/seq_spread.py`` prints it per sequence.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

#: the interval's quantiles (a 90 % interval)
QUANTILES = (0.05, 0.95)
#: draws of the sequences, by default
DRAWS = 10_000
#: the most entries of the draws x sequences count matrix built at once
_CHUNK = 4_000_000


def sequence_sums(frame_ap: np.ndarray, spans: Sequence[tuple[int, int]]) -> np.ndarray:
    """Per (start row, frames) span, the sum of ``frame_ap`` (one entry per table row) over
    its frames."""
    return np.array([float(np.sum(frame_ap[a : a + n])) for a, n in spans])


def bootstrap(
    diff: np.ndarray,
    gap: np.ndarray | None,
    frames: np.ndarray,
    draws: int = DRAWS,
    seed: int = 0,
) -> dict[str, Any]:
    """Paired bootstrap over sequences of the frame-weighted mean difference.

    ``diff`` holds each sequence's summed per-frame difference (policy - best single),
    ``gap`` its summed oracle - best single (None: no oracle), ``frames`` its frame count.
    Each draw takes the sequences with replacement. Returns the 5 and 95 % quantiles of the
    mean difference (``diff``) and of its share of the gap (``share``; draws without a gap
    left out and counted in ``no_gap_draws``), and the share of draws with a difference
    above 0 (``above_zero``)."""
    diff, frames = np.asarray(diff, float), np.asarray(frames, float)
    gap = None if gap is None else np.asarray(gap, float)
    n = len(frames)
    if n == 0 or draws < 1:
        raise ValueError("bootstrap needs at least one sequence and one draw")
    rng = np.random.default_rng(seed)
    lead: list[np.ndarray] = []
    total: list[np.ndarray] = []
    g_all: list[np.ndarray] = []
    step = max(1, _CHUNK // n)
    for lo in range(0, draws, step):
        k = min(step, draws - lo)
        picks = rng.integers(0, n, size=(k, n))
        counts = np.zeros((k, n))
        np.add.at(counts, (np.arange(k)[:, None], picks), 1.0)
        lead.append(counts @ diff)
        total.append(counts @ frames)
        if gap is not None:
            g_all.append(counts @ gap)
    summed, weight = np.concatenate(lead), np.concatenate(total)
    mean = summed / weight
    out: dict[str, Any] = {
        "draws": draws,
        "seed": seed,
        "sequences": n,
        "diff": [float(v) for v in np.quantile(mean, QUANTILES)],
        "above_zero": float(np.mean(mean > 0)),
        "share": None,
        "no_gap_draws": 0,
    }
    if gap is not None:
        g = np.concatenate(g_all)
        ok = g > 0
        out["no_gap_draws"] = int(draws - ok.sum())
        if ok.any():
            out["share"] = [float(v) for v in np.quantile(summed[ok] / g[ok], QUANTILES)]
    return out


def lead_spread(
    policy: np.ndarray,
    best: np.ndarray,
    oracle: np.ndarray | None,
    spans: Sequence[tuple[int, int]],
    draws: int = DRAWS,
    seed: int = 0,
) -> dict[str, Any]:
    """The lead of per-frame AP ``policy`` over ``best`` (the best single's), both one
    entry per table row, on the sequences ``spans`` ((start row, frames) each): the mean
    lead, on how many sequences the policy leads and ties, and :func:`bootstrap`'s interval
    (of the share of the gap too, where ``oracle``'s per-frame AP is given)."""
    frames = np.array([float(n) for _, n in spans])
    diff = sequence_sums(policy, spans) - sequence_sums(best, spans)
    gap = None if oracle is None else sequence_sums(oracle, spans) - sequence_sums(best, spans)
    per_seq = diff / frames
    return {
        "lead": float(diff.sum() / frames.sum()),
        "wins": int(np.sum(per_seq > 0)),
        "ties": int(np.sum(per_seq == 0)),
        **bootstrap(diff, gap, frames, draws, seed),
    }


def spread_text(info: dict[str, Any]) -> str:
    """One clause: ``lead +0.023 over the best single, 90 % over 16 sequences +0.002 to
    +0.047 (share of the gap 6 to 63 %), ahead on 9 (3 tied)``."""
    lo, hi = info["diff"]
    text = (
        f"lead {info['lead']:+.3f} over the best single, 90 % over {info['sequences']} "
        f"sequences {lo:+.3f} to {hi:+.3f}"
    )
    if info.get("share") is not None:
        a, b = info["share"]
        text += f" (share of the gap {100 * a:.0f} to {100 * b:.0f} %)"
    text += f", ahead on {info['wins']}"
    if info["ties"]:
        text += f" ({info['ties']} tied)"
    return text
