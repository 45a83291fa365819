"""Policies that pick the next detector, and the hindsight oracle (paper §IV-C, and beyond).

A policy has one verb: ``act(observation, info) -> action``. ``info`` carries what a
baseline may look at besides the observation: the frame's ``mean_pixel`` (lighting
heuristic) and the ``row``. Baselines: a single detector, uniform random (optionally
without some detectors), alternating round-robin, and the lighting heuristic (the dark
detector when the mean pixel value is below a threshold, else the bright one).

:func:`oracle` is the best schedule in hindsight for one sequence, by dynamic programming
over (decision frame, previous detector) under the same accounting, blocked frames and
extrapolation;
no policy can beat it, so it tells how much is left to gain.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from edge_buffet.errors import InputError


class Policy(Protocol):
    name: str

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int: ...

    def reset(self) -> None: ...


class SinglePolicy:
    def __init__(self, action: int, name: str) -> None:
        self.action, self.name = int(action), name

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        return self.action

    def reset(self) -> None:
        pass


class RandomPolicy:
    def __init__(self, actions: Sequence[int], seed: int = 0, name: str = "random") -> None:
        if not actions:
            raise InputError("a random policy needs at least one action")
        self.actions, self.seed, self.name = list(actions), seed, name
        self.rng = np.random.default_rng(seed)

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        return int(self.actions[int(self.rng.integers(len(self.actions)))])

    def reset(self) -> None:
        pass  # one stream of draws over all sequences, reproducible from the seed


class AlternatingPolicy:
    def __init__(self, actions: Sequence[int], name: str = "alternating") -> None:
        if not actions:
            raise InputError("an alternating policy needs at least one action")
        self.actions, self.name, self._i = list(actions), name, 0

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        a = self.actions[self._i % len(self.actions)]
        self._i += 1
        return int(a)

    def reset(self) -> None:
        self._i = 0


class LightingPolicy:
    """The paper's heuristic: ``dark`` if the frame's mean pixel value < threshold, else ``bright``."""

    def __init__(self, dark: int, bright: int, threshold: float, name: str = "lighting") -> None:
        self.dark, self.bright, self.threshold, self.name = (
            int(dark),
            int(bright),
            float(threshold),
            name,
        )

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        value = (info or {}).get("mean_pixel")
        if value is None or not np.isfinite(value):
            value = float(np.mean(observation[:3])) if observation is not None else float("nan")
        if not np.isfinite(value):
            raise InputError(
                "the lighting heuristic needs images (mean pixel value) for every frame"
            )
        return self.dark if value < self.threshold else self.bright

    def reset(self) -> None:
        pass


def run_policy(env: Any, policy: Policy) -> tuple[float, np.ndarray, list[list[int]]]:
    """Mean per-frame AP of ``policy`` over every sequence of ``env`` (a BuffetEnv), the
    action counts, and the actions per sequence."""
    from edge_buffet.env import play

    return play(env, policy.act, policy.reset)


def oracle(env: Any, sequence: int) -> tuple[float, list[int], int]:
    """Best total AP for one sequence of ``env`` and the schedule reaching it.

    Dynamic programming over (decision frame t, previous detector p), and with
    constant-velocity extrapolation also the detector q before p (its boxes set the
    velocity): with blocked frames fixed per detector, the previous prediction's frame is
    t - k_p - 1 and the one before it t - k_p - k_q - 2, so that is the whole state.
    Returns (total AP, actions, frames).
    """
    if env.fixed_k is None:
        raise InputError("the oracle needs fixed latencies (latency mode quantile or mean)")
    seq = env.seqs[sequence]
    start, end = seq.start, seq.start + seq.length
    n_act = len(env.names)
    none = n_act  # "no prediction yet"
    ks = [int(k) for k in env.fixed_k]
    dets = [int(d) for d in env.det_index] + [-1]
    two = env.extrapolation != "hold"  # does the prediction before the latest matter?
    n_q = n_act + 1 if two else 1
    width = end - start + 1
    value = np.full((width, n_act + 1, n_q), -np.inf)
    choice = np.zeros((width, n_act + 1, n_q), np.int64)

    def row_of(t: int, p: int) -> int:
        return -1 if p == none else t - ks[p] - 1

    def sweep(credit: Any) -> None:
        for t in range(end - 1, start - 1, -1):
            for p in range(n_act + 1):
                prow = row_of(t, p)
                if (p == none) != (t == start) or (p != none and prow < start):
                    continue
                for qi in range(n_q):
                    q = qi if two else none
                    qrow = row_of(prow, q) if p != none else -1
                    if two and (
                        (p == none and q != none)
                        or (p != none and (q == none) != (prow == start))
                        or (q != none and qrow < start)
                    ):
                        continue
                    pdet, qdet = dets[p], dets[q]
                    # the latest prediction carried to frames t, t+1, ... (the same for every action)
                    held = [
                        credit(pdet, prow, qdet, qrow, t + i)
                        for i in range(min(max(ks), end - t - 1) + 1)
                    ]
                    best, arg = -np.inf, 0
                    for a in range(n_act):
                        k = min(ks[a], end - t - 1)
                        if env.accounting == "paper":
                            r = credit(dets[a], t, pdet, prow, t) + sum(held[1 : k + 1])
                        elif ks[a] > end - t - 1:  # the result would come after the sequence ends
                            r = sum(held[: k + 1])
                        else:
                            r = sum(held[:k]) + credit(dets[a], t, pdet, prow, t + k)
                        nxt = t + k + 1
                        v = r + (value[nxt - start, a, p if two else 0] if nxt < end else 0.0)
                        if v > best:
                            best, arg = v, a
                    value[t - start, p, qi], choice[t - start, p, qi] = best, arg

    if two:  # one batch for every AP the sweep needs, instead of one AP at a time
        keys: list[tuple[int, ...]] = []

        def record(*key: int) -> float:
            keys.append(key)
            return 0.0

        sweep(record)
        env.prefetch(keys)
    sweep(env.credit_ap)
    actions, t, p, qi = [], start, none, (none if two else 0)
    while t < end:
        a = int(choice[t - start, p, qi])
        actions.append(a)
        t, p, qi = t + min(ks[a], end - t - 1) + 1, a, (p if two else 0)
    return float(value[0, none, none if two else 0]), actions, seq.length


class OnnxPolicy:
    """A learned policy exported by ``edge-buffet export policy`` (runs without torch)."""

    def __init__(
        self, path: str | Any, detectors: Sequence[str] | None = None, name: str = "learned"
    ) -> None:
        import json
        from pathlib import Path

        from edge_buffet.onnxrt import create_session

        self.path = Path(path)
        self.session = create_session(self.path, threads=1)
        meta_map = self.session.session.get_modelmeta().custom_metadata_map
        if "edge_buffet_policy" not in meta_map:
            raise InputError(
                f"{self.path}: not an edge-buffet policy (no edge_buffet_policy metadata)"
            )
        try:
            self.meta = json.loads(meta_map["edge_buffet_policy"])
            self.actions = [str(a) for a in self.meta["actions"]]
            self.observation = str(self.meta["observation"])
        except (ValueError, KeyError, TypeError):
            raise InputError(f"{self.path}: malformed edge_buffet_policy metadata") from None
        if detectors is not None and list(detectors) != self.actions:
            raise InputError(
                f"{self.path}: the policy chooses among {self.actions}, the buffet has {list(detectors)} "
                "(same detectors in the same order needed)"
            )
        self.name = name

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(
            self.session.run({"observation": np.ascontiguousarray(observation[None])})[0][0]
        )

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        return int(np.argmax(self.q_values(observation)))

    def reset(self) -> None:
        pass
