"""Policies that pick the next detector, and the hindsight oracle (paper §IV-C, and beyond).

A policy has one verb: ``act(observation, info) -> action``. ``info`` carries what a
baseline may look at besides the observation: the frame's ``mean_pixel`` (lighting
heuristic) and the ``row``. Baselines: a single detector, uniform random (optionally
without some detectors), alternating round-robin, and the lighting heuristic (the dark
detector when the mean pixel value is below a threshold, else the bright one).

:func:`oracle` is the best schedule in hindsight for one sequence, by dynamic programming
over (decision frame, previous detector) under the same accounting and blocked frames;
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

    Dynamic programming over (decision frame t, previous detector d): with blocked frames
    fixed per detector, the previous prediction's frame is t - k_d - 1, so (t, d) is the
    whole state. Returns (total AP, actions, frames).
    """
    if env.fixed_k is None:
        raise InputError("the oracle needs fixed latencies (latency mode quantile or mean)")
    seq = env.seqs[sequence]
    start, end = seq.start, seq.start + seq.length
    n_act = len(env.names)
    ks = [int(k) for k in env.fixed_k]
    dets = [int(d) for d in env.det_index]
    # V[t][p] for t in start..end, p in 0..n_act (n_act: "no prediction yet")
    width = end - start + 1
    value = np.zeros((width, n_act + 1))
    choice = np.zeros((width, n_act + 1), np.int64)
    for t in range(end - 1, start - 1, -1):
        for p in range(n_act + 1):
            if p == n_act:
                if t != start:
                    continue
                pdet, prow = -1, -1
            else:
                prow = t - ks[p] - 1
                if prow < start:
                    continue
                pdet = dets[p]
            best, arg = -np.inf, 0
            for a in range(n_act):
                k = min(ks[a], end - t - 1)
                if env.accounting == "paper":
                    r = env._ap(dets[a], t, t) + sum(
                        env._ap(pdet, prow, t + i) for i in range(1, k + 1)
                    )
                elif ks[a] > end - t - 1:  # the result would come after the sequence ends
                    r = sum(env._ap(pdet, prow, t + i) for i in range(k + 1))
                else:
                    r = sum(env._ap(pdet, prow, t + i) for i in range(k)) + env._ap(
                        dets[a], t, t + k
                    )
                nxt = t + k + 1
                v = r + (value[nxt - start, a] if nxt < end else 0.0)
                if v > best:
                    best, arg = v, a
            value[t - start, p], choice[t - start, p] = best, arg
    actions, t, p = [], start, n_act
    while t < end:
        a = int(choice[t - start, p])
        actions.append(a)
        t, p = t + min(ks[a], end - t - 1) + 1, a
    return float(value[0, n_act]), actions, seq.length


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
