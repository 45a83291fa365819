"""The hindsight oracle and exact action values (paper §IV-C, and beyond).

:func:`oracle` is the best schedule in hindsight for one sequence, by dynamic programming
over (decision frame, previous detector) under the same accounting, blocked frames and
extrapolation; no policy can beat it, so it tells how much is left to gain.
:func:`q_sweep` gives the value of every action in every state under any continuation;
:func:`run_policy` plays a policy over every sequence of an env.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError
from edge_buffet.core.timeline import credits
from edge_buffet.stream.policies import Policy


def run_policy(
    env: Any, policy: Policy, frame_ap: npt.NDArray[np.float64] | None = None
) -> tuple[float, np.ndarray, list[list[int]]]:
    """Mean per-frame AP of ``policy`` over every sequence of ``env`` (a BuffetEnv), the
    action counts, and the actions per sequence; ``frame_ap`` (one entry per table row)
    receives each frame's credited AP (see :func:`edge_buffet.lab.env.play`). A policy with
    an ``act_batch`` method (a stateless one, such as an ONNX policy) plays every sequence
    in lock-step, one call a step for all of them (:func:`edge_buffet.lab.env.play_batched`,
    the same result), where the env's latencies are fixed; else one decision at a time."""
    from edge_buffet.lab.env import play, play_batched

    act_batch = getattr(policy, "act_batch", None)
    if act_batch is not None and env.fixed_k is not None:
        return play_batched(env, act_batch, frame_ap)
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
    sweep = _Sweep.of(env, sequence, follow)
    if sweep.two:  # one batch for every AP the sweep needs, instead of one AP at a time
        needed: list[tuple[int, ...]] = []

        def record(*key: int) -> float:
            needed.append(key)
            return 0.0

        sweep.run(record)
        env.prefetch(needed)
    sweep.run(env.credit_ap)
    first = int(sweep.index[0, sweep.none, sweep.none if sweep.two else 0])
    return ActionValues(sweep.keys, sweep.q, sweep.value, sweep.index, sweep.start, first)


@dataclass
class _Sweep:
    """The dynamic programme of :func:`q_sweep` over the states of one sequence: ``q`` and
    ``value`` are filled by :meth:`run`."""

    env: Any
    start: int
    end: int
    none: int  # the "no prediction yet" detector
    ks: list[int]  # blocked frames per action
    dets: list[int]  # table detector per action, and -1 for none
    two: bool  # constant-velocity extrapolation: the state holds q too
    index: npt.NDArray[np.int64]
    keys: npt.NDArray[np.int64]
    pq: npt.NDArray[np.int64]
    follow: npt.NDArray[np.int64] | None
    q: npt.NDArray[np.float64]
    value: npt.NDArray[np.float64]

    @classmethod
    def of(cls, env: Any, sequence: int, follow: Any) -> _Sweep:
        seq = env.seqs[sequence]
        start, end = seq.start, seq.start + seq.length
        n_act = len(env.names)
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
        return cls(env, start, end, n_act, ks, dets, two, index, keys, pq, follow, q_all, value)

    def run(self, credit: Any) -> None:
        """One backward pass, ``credit(pred_det, pred_row, old_det, old_row, row)`` giving a
        frame's AP."""
        env, start, end, none, ks, dets, two = (
            self.env,
            self.start,
            self.end,
            self.none,
            self.ks,
            self.dets,
            self.two,
        )
        index, keys, pq, follow, q_all, value = (
            self.index,
            self.keys,
            self.pq,
            self.follow,
            self.q,
            self.value,
        )
        n_act = q_all.shape[1]
        for i in range(len(keys) - 1, -1, -1):  # states are ordered by t: successors come later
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
