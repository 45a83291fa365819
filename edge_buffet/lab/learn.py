"""Learning from the whole lookup table: exact action values for every state, approximate
policy iteration on them, and the learnability probe (issue 14; beyond the paper).

The environment is a lookup table, so at every state the reward and successor of *every*
action are known, and :func:`~edge_buffet.stream.policies.q_sweep` gives the exact action values
of every state under any continuation. A learner here fits a policy to those values:

* ``target="rollout"`` (approximate policy iteration): round 0 fits the action values of
  the best single detector (Q of "run it always"), each later round those of the previous
  round's policy, evaluated exactly; a policy that picks the argmax of a policy's exact Q
  is never worse than that policy, so the rounds start from the best single and climb;
* ``target="oracle"``: the hindsight values Q* (what the oracle would get from each state
  on), with DAgger-style rounds that weight the states the learner itself visits.

The loss is cost-sensitive classification (:func:`weighted_ce`): cross-entropy toward each
state's best action, weighted by what the choice is worth there (the mean regret of the
other actions), so a state where every action is as good weighs nothing and one where the
wrong choice loses much weighs much. The round is picked on validation sequences, never
on the ones reported. :class:`ProbePolicy` is the smallest such learner: a model linear in
the decision-state features (optionally their squares too; no image), fitted in NumPy,
so ``evaluate`` runs it without torch; it tells a user whether any headroom above the best single detector is
learnable from what a policy can observe before they spend compute on a network.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError, suggest
from edge_buffet.lab.oracle import ActionValues, q_sweep
from edge_buffet.stream.observe import (
    ALIASES,
    IMAGE_FEATURES,
    DecisionState,
    parse_observation,
    state_values,
)

F64 = npt.NDArray[np.float64]
#: extra feature columns at observation keys (N, 4) -> (N, M), for :func:`fit_probe`
Extra = Callable[[npt.NDArray[np.int64]], F64]
TARGETS = ("rollout", "oracle")


@dataclass
class StateSet:
    """Every state of an env's sequences with its exact action values."""

    keys: npt.NDArray[np.int64]  # (N, 4) observation keys
    q: F64  # (N, A)
    values: list[ActionValues] = field(default_factory=list)

    @property
    def regret(self) -> F64:
        """(N, A): what each action loses against the best one at its state."""
        return self.q.max(axis=1, keepdims=True) - self.q


def action_values(env: Any, follow: Sequence[Any] | None = None) -> StateSet:
    """Exact action values of every state of every sequence of ``env``; ``follow``: per
    sequence, one action per state or one action for all (None: the oracle's
    continuation)."""
    avs = [q_sweep(env, i, None if follow is None else follow[i]) for i in range(len(env.seqs))]
    return StateSet(np.concatenate([a.keys for a in avs]), np.concatenate([a.q for a in avs]), avs)


def split_by_sequence(states: StateSet) -> list[slice]:
    """The rows of each sequence (states are stored sequence after sequence)."""
    bounds = np.concatenate([[0], np.cumsum([len(a.keys) for a in states.values])])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def visits(states: StateSet, env: Any, actions: npt.NDArray[np.int64]) -> F64:
    """Which states a policy that takes ``actions`` (one per state) visits (0/1)."""
    from edge_buffet.lab.oracle import follow_schedule

    out = np.zeros(len(states.keys))
    for i, sl in enumerate(split_by_sequence(states)):
        for j, _ in follow_schedule(env, i, states.values[i], actions[sl]):
            out[sl.start + j] = 1.0
    return out


def state_weights(regret: F64) -> F64:
    """What a state's choice is worth: the mean regret of the actions that are not its best
    (0 where every action is as good)."""
    n = regret.shape[1]
    return regret.sum(axis=1) / max(n - 1, 1)


def weighted_ce(scores: F64, regret: F64, weights: F64) -> tuple[float, F64]:
    """Cost-sensitive classification: cross-entropy toward each state's best action,
    weighted by :func:`state_weights` x ``weights``; loss and its gradient in ``scores``.
    (The expected regret of a softmax would rank the same, but its gradient vanishes on a
    state it is confidently wrong about: a policy that always picks the best single never
    learns out of it.)"""
    z = scores - scores.max(axis=1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    best = regret.argmin(axis=1)
    w = state_weights(regret) * weights
    w = w / max(float(w.sum()), 1e-12)
    rows = np.arange(len(scores))
    grad = np.exp(logp)
    grad[rows, best] -= 1.0
    return float(-(w * logp[rows, best]).sum()), grad * w[:, None]


@dataclass
class Round:
    round: int
    target: str
    train_ap: float  # exact, of the policy fitted in this round, on the training sequences
    val_ap: float
    usage: list[int]


def policy_iteration(
    env: Any,
    val_env: Any,
    fit: Callable[[npt.NDArray[np.int64], F64, F64, Any], Any],
    act_keys: Callable[[Any, npt.NDArray[np.int64]], npt.NDArray[np.int64]],
    make_policy: Callable[[Any], Any],
    target: str = "rollout",
    rounds: int = 3,
    base: int | None = None,
    log: Callable[[Round], None] | None = None,
) -> tuple[Any, list[Round]]:
    """Fit ``rounds`` policies to exact action values on ``env``'s sequences; return the one
    with the best mean per-frame AP on ``val_env`` (greedy) and every round's record.

    ``fit(keys, regret, weights, previous_model) -> model``; ``act_keys(model, keys)``:
    its actions at those states of ``env``; ``make_policy(model)``: a policy (``act``) for ``play``.
    ``base`` (rollout): the detector whose values round 0 fits (default: the best single
    on the training sequences)."""
    from edge_buffet.lab.env import play

    if target not in TARGETS:
        raise InputError(f"unknown target {target!r}; use {', '.join(TARGETS)}")
    if rounds < 1:
        raise InputError(f"rounds must be >= 1, got {rounds}")
    if base is None:
        singles = [play(env, lambda o, i, a=a: a)[0] for a in range(len(env.names))]
        base = int(np.argmax(singles))
    states = action_values(env, [base] * len(env.seqs) if target == "rollout" else None)
    weights = np.ones(len(states.keys))
    model, best, best_ap, history = None, None, -np.inf, []
    for r in range(rounds):
        model = fit(states.keys, states.regret, weights, model)
        actions = act_keys(model, states.keys)
        pol = make_policy(model)
        val_ap, counts, _ = play(val_env, pol.act, getattr(pol, "reset", None))
        sl = split_by_sequence(states)
        if target == "rollout":  # the new policy's exact values: next round's targets
            follow = [actions[s] for s in sl]
            states = action_values(env, follow)
            train_ap = sum(float(a.value[a.first]) for a in states.values)
        else:
            seen = visits(states, env, actions)
            weights = weights + seen * len(seen) / max(seen.sum(), 1.0)
            mine = action_values(env, [actions[s] for s in sl])
            train_ap = sum(float(a.value[a.first]) for a in mine.values)
        train_ap /= sum(s.length for s in env.seqs)
        rec = Round(r, target, train_ap, float(val_ap), counts.tolist())
        history.append(rec)
        if log is not None:
            log(rec)
        if val_ap > best_ap:
            best, best_ap = model, float(val_ap)
    return best, history


# ------------------------------------------------------------------------- the splits

#: with no validation sequences named, every VAL_EVERY-th training sequence validates
VAL_EVERY = 5


def expand_sequences(table: Any, items: Sequence[str]) -> list[str]:
    """Sequence names from names or prefixes ending in ``*``, in table order per item."""
    return match_sequences([s.name for s in table.sequences], items)


def match_sequences(
    names: Sequence[str], items: Iterable[str], prefix: str = "", where: str = " in the table"
) -> list[str]:
    """Those of ``names`` that ``items`` name, each item a name or a prefix ending in
    ``*``, in ``names`` order per item; an item that matches none is an
    :class:`InputError` (``prefix`` + "no sequence ..." + ``where``)."""
    out: list[str] = []
    for it in items:
        hit = [n for n in names if n == it or (it.endswith("*") and n.startswith(it[:-1]))]
        if not hit:
            raise InputError(
                f"{prefix}no sequence {it!r}{where} (a name, or a prefix ending in *)"
                f"{suggest(it, names)}"
            )
        out += [n for n in hit if n not in out]
    return out


def split_sequences(
    table: Any, train: Sequence[str] | None, val: Sequence[str] | None
) -> tuple[list[str], list[str], str]:
    """Training and validation sequences, never overlapping, and a line saying how they
    were chosen. Without ``val``, every :data:`VAL_EVERY`-th of the training sequences (at
    least one, the last) is held out: a policy is never picked on the frames it learned
    from."""
    names = [s.name for s in table.sequences]
    val_names = expand_sequences(table, val) if val else []
    train_names = (
        expand_sequences(table, train) if train else [n for n in names if n not in val_names]
    )
    if set(train_names) & set(val_names):
        raise InputError(
            f"sequences in both training and validation: {sorted(set(train_names) & set(val_names))}"
        )
    how = "as given"
    if not val_names:
        if len(train_names) < 2:
            raise InputError(
                f"validation needs a sequence that training does not use; there is only "
                f"{train_names} to train on: name validation sequences, or use a table with "
                "more sequences"
            )
        val_names = train_names[VAL_EVERY - 1 :: VAL_EVERY] or train_names[-1:]
        train_names = [n for n in train_names if n not in val_names]
        how = f"every {VAL_EVERY}th training sequence held out (at least one)"
    if not train_names:
        raise InputError("no training sequences left")
    return train_names, val_names, how


# ---------------------------------------------------------------------------- the probe


def probe_spec(env: Any) -> str:
    """The probe's observation: every decision-state feature of ``+state`` the env's
    table supports (what a policy can observe without an image model). Not ``sharp``: on
    the demo world with ``--wet-glass 0.4`` (the buffet of 2026-12-18, its RGB models trained
    with a dry windshield; fitted on the 40
    training sequences, squares on) it did not help on the 16 validation ones: 0.206 /
    0.371 / 0.183 at AP@0.7 / 0.5 / 0.5:0.95 with it against 0.213 / 0.377 / 0.185
    without (at half and quarter resolution 0.216 / 0.366 / 0.186 and 0.219 / 0.376 /
    0.182); pass ``spec`` to fit it on ``sharp`` too."""
    has_images = bool(np.isfinite(env.table.mean_pixel).all())
    feats = [f for f in ALIASES["state"] if has_images or f not in IMAGE_FEATURES]
    return "none+" + "+".join(feats)


@dataclass
class LinearModel:
    """Softmax-linear scores over the features (and, with ``squares``, their squares),
    expanded per previous action (:func:`_design`)."""

    spec: str
    actions: int
    mean: F64
    scale: F64
    w: F64  # (D, A)
    squares: bool = False

    def design(self, raw: F64) -> F64:
        return _design(raw, self.mean, self.scale, self.spec, self.actions, self.squares)

    def scores(self, raw: F64) -> F64:
        return self.design(raw) @ self.w


def feature_split(spec: str, actions: int) -> tuple[int, int]:
    """How many of observation ``spec``'s feature planes are the previous action's one-hot
    and how many are the other features (the ones a :class:`LinearModel` standardizes)."""
    s = parse_observation(spec)
    n_prev = actions if "prev" in s.features else 0
    return n_prev, s.feature_channels(actions) - n_prev


def design_rows(spec: str, actions: int, squares: bool = False) -> int:
    """The width of :func:`_design`'s matrix (the rows of a :class:`LinearModel`'s
    weights): per previous-action group (each action and 'none'), a bias and each
    non-``prev`` feature (and, with ``squares``, its square)."""
    n_prev, other = feature_split(spec, actions)
    return (n_prev + 1) * (1 + other * (2 if squares else 1))


def _design(raw: F64, mean: F64, scale: F64, spec: str, actions: int, squares: bool = False) -> F64:
    """[prev one-hot (with 'none'), prev one-hot x standardized other features (and, with
    ``squares``, their squares - 1)]. The squares let one feature send both of its ends
    to the same detector: the darkest frames (night) and the brightest (a low sun's
    glare) both to lidar, which no linear rule in ``bright`` does. Chosen on validation (on the
    synthetic world before the urban one, CHANGELOG): fitted on the demo table's 40 training
    sequences of ``examples/synthetic/run.sh``, the probe scored
    0.207 / 0.394 / 0.196 at AP@0.7 / 0.5 / 0.5:0.95 on its 16 validation sequences with
    the squares and 0.203 / 0.392 / 0.181 without."""
    n_prev, _ = feature_split(spec, actions)
    prev = raw[:, :n_prev] > 127 if n_prev else np.zeros((len(raw), 0), bool)
    group = np.concatenate([prev, ~prev.any(axis=1, keepdims=True)], axis=1).astype(np.float64)
    other = (raw[:, n_prev:] - mean) / scale
    terms = [np.ones((len(raw), 1)), other, *([other**2 - 1] if squares else [])]
    full = np.concatenate(terms, 1)
    inter = group[:, :, None] * full[:, None, :]
    return inter.reshape(len(raw), -1)


def features(env: Any, spec: str, keys: npt.NDArray[np.int64]) -> F64:
    """The probe's raw feature values (0..255) at each observation key."""
    s = parse_observation(spec)
    out = np.zeros((len(keys), s.channels(0, len(env.names))), np.float64)
    for i, k in enumerate(keys):
        out[i] = state_values(s, env.decision_state(tuple(int(v) for v in k)))
    return out


def fit_linear(
    raw: F64,
    regret: F64,
    weights: F64,
    spec: str,
    actions: int,
    l2: float = 1e-3,
    steps: int = 400,
    lr: float = 0.05,
    init: LinearModel | None = None,
    squares: bool = False,
) -> LinearModel:
    """Full-batch Adam on the expected regret (+ l2) of a softmax-linear policy."""
    n_prev, _ = feature_split(spec, actions)
    mean = raw[:, n_prev:].mean(axis=0)
    scale = raw[:, n_prev:].std(axis=0) + 1e-6
    x = _design(raw, mean, scale, spec, actions, squares)
    w = np.zeros((x.shape[1], actions)) if init is None or init.w.shape[0] != x.shape[1] else init.w
    m, v = np.zeros_like(w), np.zeros_like(w)
    for t in range(1, steps + 1):
        _, g = weighted_ce(x @ w, regret, weights)
        grad = x.T @ g + l2 * w
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        w = w - lr * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
    return LinearModel(spec, actions, mean, scale, w, squares)


class ProbePolicy:
    """A fitted :class:`LinearModel` as a policy over its env's observation keys."""

    def __init__(
        self, model: LinearModel, env: Any, name: str = "probe", extra: Extra | None = None
    ) -> None:
        self.model, self.env, self.name, self.extra = model, env, name, extra
        self.spec = parse_observation(model.spec)

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        key = self.env.key()
        st: DecisionState = self.env.decision_state(key)
        raw = state_values(self.spec, st).astype(np.float64)[None]
        if self.extra is not None:
            raw = np.concatenate([raw, self.extra(np.asarray([key], np.int64))], axis=1)
        return int(np.argmax(self.model.scores(raw)[0]))

    def reset(self) -> None:
        pass


def fit_probe(
    env: Any,
    val_env: Any,
    target: str = "rollout",
    rounds: int = 3,
    log: Callable[[Round], None] | None = None,
    squares: bool = False,
    spec: str | None = None,
    l2: float = 1e-3,
    extra: Extra | None = None,
) -> tuple[LinearModel, list[Round]]:
    """The learnability probe: a policy linear in the decision-state features (and, with
    ``squares``, their squares), fitted by :func:`policy_iteration` on ``env``'s
    sequences, its round picked on ``val_env``'s. ``spec``: the observation whose features
    it reads (``none+FEATURE...``; default :func:`probe_spec`, all the table supports);
    ``l2``: :func:`fit_linear`'s weight penalty; ``extra``: more feature columns at each
    observation key (a research hook for values no observation carries, such as
    ``examples/synthetic/feature_pilot.py``'s privileged yardsticks; the model then acts
    only with the same columns, through ``ProbePolicy(..., extra=extra)``)."""
    spec = probe_spec(env) if spec is None else spec
    cache: dict[bytes, F64] = {}  # every round sees the same states: features once

    def raw_of(keys: npt.NDArray[np.int64]) -> F64:
        tag = keys.tobytes()
        if tag not in cache:
            cache.clear()
            raw = features(env, spec, keys)
            cache[tag] = raw if extra is None else np.concatenate([raw, extra(keys)], axis=1)
        return cache[tag]

    def fit(keys: Any, regret: F64, weights: F64, prev: Any) -> LinearModel:
        n = len(env.names)
        return fit_linear(raw_of(keys), regret, weights, spec, n, l2=l2, init=prev, squares=squares)

    def act_keys(model: LinearModel, keys: Any) -> npt.NDArray[np.int64]:
        return np.argmax(model.scores(raw_of(keys)), axis=1).astype(np.int64)

    model, history = policy_iteration(
        env,
        val_env,
        fit,
        act_keys,
        lambda m: ProbePolicy(m, val_env, extra=extra),
        target=target,
        rounds=rounds,
        log=log,
    )
    return model, history
