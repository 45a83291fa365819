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
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from edge_buffet.core.timeline import credits
from edge_buffet.errors import InputError, shown
from edge_buffet.fileio import finite_number, json_object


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


def run_policy(
    env: Any, policy: Policy, frame_ap: npt.NDArray[np.float64] | None = None
) -> tuple[float, np.ndarray, list[list[int]]]:
    """Mean per-frame AP of ``policy`` over every sequence of ``env`` (a BuffetEnv), the
    action counts, and the actions per sequence; ``frame_ap`` (one entry per table row)
    receives each frame's credited AP (see :func:`edge_buffet.env.play`)."""
    from edge_buffet.env import play

    return play(env, policy.act, policy.reset, frame_ap)


@dataclass
class ActionValues:
    """Every state of one sequence and the value of every action there (see :func:`q_sweep`).

    States are (decision frame t, latest prediction p, the one before it q); ``keys`` are
    their observation keys (:meth:`BuffetEnv.key`), ``q[i, a]`` the total AP from frame t to
    the sequence end when action a is taken at state i and the continuation is followed
    after it, ``index[t - start, p, qi]`` a state's row (-1: not a state), ``value[i]`` the
    continuation's own value (the max for the oracle)."""

    keys: npt.NDArray[np.int64]  # (N, 4)
    q: npt.NDArray[np.float64]  # (N, A)
    value: npt.NDArray[np.float64]  # (N,)
    index: npt.NDArray[np.int64]  # (width, A + 1, n_q)
    start: int
    first: int  # the sequence's start state


def q_sweep(env: Any, sequence: int, follow: Any = None) -> ActionValues:
    """Exact action values of every state of one sequence of ``env``, by dynamic programming.

    ``follow`` is the continuation: None for the best one in hindsight (the oracle, Q*), an
    array of one action per state, as laid out by :func:`states`, or one action for all
    (the exact Q of that policy: policy evaluation). The state is (decision frame t, previous detector p), and
    with constant-velocity extrapolation also the detector q before p (its boxes set the
    velocity): with blocked frames fixed per detector, the previous prediction's frame is
    t - k_p - 1 and the one before it t - k_p - k_q - 2, so that is the whole state.
    """
    if env.fixed_k is None:
        raise InputError("exact action values need fixed latencies (latency mode quantile or mean)")
    seq = env.seqs[sequence]
    start, end = seq.start, seq.start + seq.length
    n_act = len(env.names)
    none = n_act  # "no prediction yet"
    ks = [int(k) for k in env.fixed_k]
    dets = [int(d) for d in env.det_index] + [-1]
    two = env.extrapolation != "hold"
    index, keys, pq = _state_index(env, sequence)
    n = len(keys)
    q_all = np.zeros((n, n_act))
    value = np.zeros(n)
    if isinstance(follow, (int, np.integer)):  # one action for every state
        follow = np.full(n, int(follow), np.int64)
    if follow is not None:
        follow = np.asarray(follow, np.int64)
        if follow.shape != (n,):
            raise ValueError(f"follow needs one action per state ({n}), got {follow.shape}")

    def sweep(credit: Any) -> None:
        for i in range(n - 1, -1, -1):  # states are ordered by t: successors come later
            t, _, prow, _ = (int(v) for v in keys[i])
            p, qq = int(pq[i, 0]), int(pq[i, 1])
            pdet, qdet = dets[p], dets[qq]
            qrow = (prow - ks[qq] - 1) if (p != none and qq != none) else -1
            memo: dict[tuple[int, tuple[int, int], tuple[int, int]], float] = {}
            for a in range(n_act):  # the held frames' credits are shared by the actions
                covered = credits(
                    env.accounting, t, ks[a], end, (dets[a], t), (pdet, prow), (qdet, qrow)
                )
                r = 0.0
                for row, pred, old, _ in covered:
                    got = memo.get((row, pred, old))
                    if got is None:
                        got = memo[row, pred, old] = credit(*pred, *old, row)
                    r += got
                nxt = covered[-1][0] + 1
                if nxt < end:
                    j = int(index[nxt - start, a, p if two else 0])
                    r += value[j]
                q_all[i, a] = r
            value[i] = q_all[i].max() if follow is None else q_all[i, follow[i]]

    if two:  # one batch for every AP the sweep needs, instead of one AP at a time
        needed: list[tuple[int, ...]] = []

        def record(*key: int) -> float:
            needed.append(key)
            return 0.0

        sweep(record)
        env.prefetch(needed)
    sweep(env.credit_ap)
    first = int(index[0, none, none if two else 0])
    return ActionValues(keys, q_all, value, index, start, first)


def _state_index(
    env: Any, sequence: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """The valid states of one sequence in frame order: their index array, observation keys
    and (p, q) pairs (q = none without constant-velocity extrapolation)."""
    seq = env.seqs[sequence]
    start, end = seq.start, seq.start + seq.length
    n_act = len(env.names)
    none = n_act
    ks = [int(k) for k in env.fixed_k]
    dets = [int(d) for d in env.det_index] + [-1]
    two = env.extrapolation != "hold"
    n_q = n_act + 1 if two else 1
    index = np.full((end - start + 1, n_act + 1, n_q), -1, np.int64)
    keys: list[tuple[int, int, int, int]] = []
    pq: list[tuple[int, int]] = []

    def row_of(t: int, p: int) -> int:
        return -1 if p == none else t - ks[p] - 1

    for t in range(start, end):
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
                index[t - start, p, qi] = len(keys)
                keys.append((t, dets[p], prow, sequence))
                pq.append((p, q))
    return index, np.array(keys, np.int64).reshape(-1, 4), np.array(pq, np.int64).reshape(-1, 2)


def states(env: Any, sequence: int) -> npt.NDArray[np.int64]:
    """The observation keys of every state of one sequence, in :func:`q_sweep`'s order."""
    return _state_index(env, sequence)[1]


def oracle(env: Any, sequence: int) -> tuple[float, list[int], int]:
    """Best total AP for one sequence of ``env`` and the schedule reaching it
    (:func:`q_sweep` with the best continuation). Returns (total AP, actions, frames)."""
    av = q_sweep(env, sequence)
    actions = [a for _, a in follow_schedule(env, sequence, av, None)]
    return float(av.value[av.first]), actions, env.seqs[sequence].length


def follow_schedule(
    env: Any, sequence: int, av: ActionValues, follow: Any
) -> list[tuple[int, int]]:
    """(state, action) of each decision from the sequence start when ``follow`` (one action
    per state; None: the greedy one of ``av``) is followed."""
    seq = env.seqs[sequence]
    end = seq.start + seq.length
    ks = [int(k) for k in env.fixed_k]
    two = env.extrapolation != "hold"
    n_act = len(env.names)
    actions: list[tuple[int, int]] = []
    t, p, qi = seq.start, n_act, (n_act if two else 0)
    while t < end:
        i = int(av.index[t - seq.start, p, qi])
        a = int(np.argmax(av.q[i])) if follow is None else int(follow[i])
        actions.append((i, a))
        t, p, qi = t + min(ks[a], end - t - 1) + 1, a, (p if two else 0)
    return actions


def _policy_meta(text: str, path: Any) -> dict[str, Any]:
    """The ``edge_buffet_policy`` metadata of a policy file, checked: ``actions`` (unique
    names), ``observation`` (a valid kind), ``channels`` (if given, a count) and the
    validation record ``val_ap`` / ``val_singles`` / ``val_sequences`` (if given, numbers
    and names). Anything else is a one-line InputError naming the file."""

    from edge_buffet.observe import parse_observation

    def fail(what: str) -> InputError:
        return InputError(f"{path}: malformed edge_buffet_policy metadata: {what}")

    number = finite_number
    meta = json_object(text, fail)
    actions = meta.get("actions")
    if (
        not isinstance(actions, list)
        or not actions
        or not all(isinstance(a, str) and a for a in actions)
        or len(set(actions)) != len(actions)
    ):
        raise fail(f"actions must be a list of unique detector names, got {shown(actions)}")
    kind = meta.get("observation")
    if not isinstance(kind, str):
        raise fail(f"observation must be a kind such as rgb84, got {shown(kind)}")
    try:
        parse_observation(kind)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    channels = meta.get("channels")
    if channels is not None and not (
        isinstance(channels, int) and not isinstance(channels, bool) and 1 <= channels <= 4096
    ):
        raise fail(f"channels must be a whole number in [1, 4096], got {shown(channels)}")
    scale = meta.get("age_scale")
    if scale is not None and not (number(scale) and 0 < scale <= 1e6):
        raise fail(f"age_scale must be a positive number, got {shown(scale)}")
    val = meta.get("val_ap")
    if val is not None and not number(val):
        raise fail(f"val_ap must be a number, got {shown(val)}")
    singles = meta.get("val_singles")
    if singles is not None and not (
        isinstance(singles, dict) and all(number(v) for v in singles.values())
    ):
        raise fail(f"val_singles must map detector names to numbers, got {shown(singles)}")
    seqs = meta.get("val_sequences")
    if seqs is not None and not (isinstance(seqs, list) and all(isinstance(q, str) for q in seqs)):
        raise fail(f"val_sequences must be a list of names, got {shown(seqs)}")
    return meta


class OnnxPolicy:
    """A learned policy exported by ``edge-buffet export policy`` (runs without torch)."""

    def __init__(
        self, path: str | Any, detectors: Sequence[str] | None = None, name: str = "learned"
    ) -> None:
        from pathlib import Path

        from edge_buffet.onnxrt import create_session

        self.path = Path(path)
        self.session = create_session(self.path, threads=1)
        meta_map = self.session.session.get_modelmeta().custom_metadata_map
        if "edge_buffet_policy" not in meta_map:
            raise InputError(
                f"{self.path}: not an edge-buffet policy (no edge_buffet_policy metadata)"
            )
        self.meta = _policy_meta(meta_map["edge_buffet_policy"], self.path)
        self.actions = list(self.meta["actions"])
        self.observation = str(self.meta["observation"])
        self._check_io()
        if detectors is not None and list(detectors) != self.actions:
            raise InputError(
                f"{self.path}: the policy chooses among {self.actions}, the buffet has {list(detectors)} "
                "(same detectors in the same order needed)"
            )
        self.name = name

    def _check_io(self) -> None:
        """The graph takes one uint8 ``observation`` (1, C, 84, 84) and returns one value
        per action, where its declared shapes say."""
        inputs, outputs = self.session.inputs, list(self.session.session.get_outputs())
        if len(inputs) != 1 or inputs[0].name != "observation" or not outputs:
            raise InputError(
                f"{self.path}: a policy takes one input 'observation' and returns Q values; this "
                f"model takes {[i.name for i in inputs]} and returns {[o.name for o in outputs]}"
            )
        inp, shape = inputs[0], list(inputs[0].shape)
        channels = self.meta.get("channels")
        fixed = [v if isinstance(v, int) and v > 0 else None for v in shape]
        if (
            inp.type != "tensor(uint8)"
            or len(shape) != 4
            or fixed[0] not in (None, 1)
            or fixed[2] not in (None, 84)
            or fixed[3] not in (None, 84)
            or (fixed[1] is not None and channels is not None and fixed[1] != channels)
        ):
            raise InputError(
                f"{self.path}: input 'observation' is {inp.type} {shape}; the metadata's "
                f"{self.observation} observation needs uint8 [1, {channels or 'C'}, 84, 84]"
            )
        out = list(outputs[0].shape) if outputs[0].shape is not None else []
        last = out[-1] if out else None
        if isinstance(last, int) and last > 0 and last != len(self.actions):
            raise InputError(
                f"{self.path}: the model returns {last} values a decision, the metadata names "
                f"{len(self.actions)} actions"
            )

    def q_values(self, observation: np.ndarray) -> np.ndarray:
        try:
            out = self.session.run({"observation": np.ascontiguousarray(observation[None])})[0]
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{self.path}: running the policy failed: {first}") from None
        q = np.asarray(out).reshape(-1)
        if q.size != len(self.actions) or q.dtype.kind not in "biuf":
            raise InputError(
                f"{self.path}: the policy returned {q.size} values ({q.dtype}) for its "
                f"{len(self.actions)} actions"
            )
        return q

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        return int(np.argmax(self.q_values(observation)))

    def reset(self) -> None:
        pass


def lost_on_validation(meta: dict[str, Any]) -> str | None:
    """The single detector that beat a policy on the policy's own validation sequences
    (as recorded in its metadata by ``export policy``), or None."""
    singles = meta.get("val_singles") or {}
    val = meta.get("val_ap")
    if not singles or val is None or meta.get("learner") == "single":
        return None
    best = max(singles, key=lambda n: singles[n])
    return str(best) if float(singles[best]) > float(val) else None


def pick_best(paths: Sequence[str | Any], detectors: Sequence[str]) -> tuple[str, float, str]:
    """``--policy best:A,B,...``: among the policies and the single detectors, the best by
    the validation AP recorded in the policies' metadata. Returns (a policy path or
    ``single:NAME``, its validation AP, a line saying what was picked and why)."""
    from pathlib import Path

    if not paths:
        raise InputError("--policy best: name at least one policy file (best:A.onnx,B.onnx)")
    candidates: list[tuple[float, str, str]] = []
    where: set[tuple[str, ...]] = set()
    for p in paths:
        pol = OnnxPolicy(p, detectors)
        val = pol.meta.get("val_ap")
        if val is None or not pol.meta.get("val_singles"):
            raise InputError(
                f"{p}: no validation record in its metadata (export it again with this "
                "version's export policy)"
            )
        where.add(tuple(pol.meta.get("val_sequences") or ()))
        candidates.append(
            (float(val), str(p), f"{Path(p).name} ({pol.meta.get('learner', 'rainbow')})")
        )
        for name, ap in pol.meta["val_singles"].items():
            candidates.append((float(ap), f"single:{name}", f"{name} alone"))
    if len(where) > 1:
        raise InputError(
            "--policy best: the policies were validated on different sequences; their records "
            f"are not comparable ({' vs '.join(','.join(w) for w in sorted(where))})"
        )
    val, spec, label = max(candidates, key=lambda c: c[0])  # first of equals: a policy
    others = ", ".join(f"{lab} {v:.4f}" for v, sp, lab in dict.fromkeys(candidates) if sp != spec)
    return spec, val, f"--policy best: {label}, validation AP {val:.4f} (beside {others})"
