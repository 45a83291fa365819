"""Policies that pick the next detector at run time (paper §IV-C, and beyond).

A policy has one verb: ``act(observation, info) -> action``. ``info`` carries what a
baseline may look at besides the observation: the frame's ``mean_pixel`` (lighting
heuristic) and the ``row``. Baselines: a single detector, uniform random (optionally
without some detectors), alternating round-robin, and the lighting heuristic (the dark
detector when the mean pixel value is below a threshold, else the bright one).

:class:`OnnxPolicy` runs an exported Q-network (or a fitted probe) with ONNX Runtime and
:func:`pick_best` chooses among policy files by their recorded validation AP; the
hindsight oracle lives in the lab (:mod:`edge_buffet.lab.oracle`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError, shown
from edge_buffet.core.schema import Reader, json_object

if TYPE_CHECKING:
    from edge_buffet.detectors.onnxrt import Session

_T = TypeVar("_T")
#: Q-values of a batch's rows and of one-row forwards differ in the last float32 bits at
#: most; two actions closer than this, relative to the row's largest |Q| (at least 1), are
#: a near tie, decided by the one-row forward (:meth:`OnnxPolicy.act_batch`)
TIE_TOL = 1e-4

#: what a policy observes: the uint8 planes of its observation kind (None: a baseline
#: that needs no image, run where there is none)
Observation = npt.NDArray[np.uint8]
#: what a baseline may look at besides the observation (``mean_pixel``, ``row``)
Info = Mapping[str, object]


class Policy(Protocol):
    name: str

    def act(self, observation: Observation | None, info: Info | None = None) -> int: ...

    def reset(self) -> None: ...


class SinglePolicy:
    def __init__(self, action: int, name: str) -> None:
        self.action, self.name = int(action), name

    def act(self, observation: Observation | None, info: Info | None = None) -> int:
        return self.action

    def reset(self) -> None:
        pass


class RandomPolicy:
    def __init__(self, actions: Sequence[int], seed: int = 0, name: str = "random") -> None:
        if not actions:
            raise InputError("a random policy needs at least one action")
        self.actions, self.seed, self.name = list(actions), seed, name
        self.rng = np.random.default_rng(seed)

    def act(self, observation: Observation | None, info: Info | None = None) -> int:
        return int(self.actions[int(self.rng.integers(len(self.actions)))])

    def reset(self) -> None:
        pass  # one stream of draws over all sequences, reproducible from the seed


class AlternatingPolicy:
    def __init__(self, actions: Sequence[int], name: str = "alternating") -> None:
        if not actions:
            raise InputError("an alternating policy needs at least one action")
        self.actions, self.name, self._i = list(actions), name, 0

    def act(self, observation: Observation | None, info: Info | None = None) -> int:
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

    def act(self, observation: Observation | None, info: Info | None = None) -> int:
        raw = (info or {}).get("mean_pixel")
        value = float(raw) if isinstance(raw, (int, float, np.number)) else float("nan")
        if not np.isfinite(value):
            value = float(np.mean(observation[:3])) if observation is not None else float("nan")
        if not np.isfinite(value):
            raise InputError(
                "the lighting heuristic needs images (mean pixel value) for every frame"
            )
        return self.dark if value < self.threshold else self.bright

    def reset(self) -> None:
        pass


@dataclass(frozen=True)
class PolicyMeta:
    """The ``edge_buffet_policy`` metadata of a policy file, checked and typed; ``doc`` is
    the whole JSON object (for the settings it was trained with)."""

    actions: tuple[str, ...]
    observation: str
    #: the observation's planes (None: not recorded)
    channels: int | None = None
    age_scale: float | None = None
    #: the validation record (``export policy``): the policy's AP, each single's, where
    val_ap: float | None = None
    val_singles: Mapping[str, float] = field(default_factory=dict)
    val_sequences: tuple[str, ...] = ()
    doc: Mapping[str, object] = field(default_factory=dict)

    def text(self, key: str, default: str) -> str:
        """A text setting of ``doc`` (``setting``, ``accounting``, ``learner``, ...)."""
        value = self.doc.get(key, default)
        return value if isinstance(value, str) else default


def _policy_meta(text: str, path: str | Path) -> PolicyMeta:
    """The ``edge_buffet_policy`` metadata of a policy file, checked: ``actions`` (unique
    names), ``observation`` (a valid kind), ``channels`` (if given, a count) and the
    validation record ``val_ap`` / ``val_singles`` / ``val_sequences`` (if given, numbers
    and names). Anything else is a one-line InputError naming the file."""

    from edge_buffet.stream.observe import parse_observation

    r = Reader(path, "malformed edge_buffet_policy metadata", json=True)
    meta = json_object(text, lambda what: r.fail("", what))
    actions = r.names(meta.get("actions"), "actions", "unique detector names")
    kind = meta.get("observation")
    if not isinstance(kind, str):
        raise r.fail("observation", f"must be a kind such as rgb84, got {shown(kind)}")
    try:
        parse_observation(kind)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None

    def optional(key: str, read: Callable[[object, str], _T]) -> _T | None:
        return None if meta.get(key) is None else read(meta[key], key)

    singles = optional("val_singles", r.mapping) or {}
    seqs = optional("val_sequences", r.array) or []
    return PolicyMeta(
        actions,
        kind,
        optional("channels", lambda v, w: r.integer(v, w, lo=1, hi=4096)),
        optional("age_scale", lambda v, w: r.number(v, w, hi=1e6, positive=True)),
        optional("val_ap", r.number),
        {str(k): r.number(v, f"val_singles.{k}") for k, v in singles.items()},
        tuple(r.text(q, f"val_sequences[{i}]", empty_ok=True) for i, q in enumerate(seqs)),
        meta,
    )


#: the ONNX metadata entry an exported policy's document is stored under
POLICY_KEY = "edge_buffet_policy"


class OnnxPolicy:
    """A learned policy exported by ``edge-buffet export policy`` (runs without torch)."""

    def __init__(
        self,
        path: str | Path,
        detectors: Sequence[str] | None = None,
        name: str = "learned",
        providers: Sequence[str] = ("cpu",),
    ) -> None:
        from edge_buffet.detectors.onnxrt import create_session

        self.path = Path(path)
        self.session = create_session(self.path, providers, threads=1)
        meta_map = self.session.session.get_modelmeta().custom_metadata_map
        if POLICY_KEY not in meta_map:
            raise InputError(
                f"{self.path}: not an edge-buffet policy (no edge_buffet_policy metadata)"
            )
        self.meta = _policy_meta(meta_map[POLICY_KEY], self.path)
        self.actions = list(self.meta.actions)
        self.observation = self.meta.observation
        self._check_io()
        self._outputs = [self.session.session.get_outputs()[0].name]
        #: the batch session (None: not made yet; False: the model takes no batch), the
        #: buffer batches are stacked in, and whether the first batch was checked
        self._batch: Session | Literal[False] | None = None
        self._stack: Observation | None = None
        self._batch_checked = False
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
        channels = self.meta.channels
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

    def q_values(self, observation: Observation | None) -> npt.NDArray[np.float64]:
        """The policy's value of each action (float64) for one observation."""
        if observation is None:
            raise InputError(f"{self.path}: the policy needs its {self.observation} observation")
        # observation[None] is a view (no copy) of a C-contiguous observation
        out = self._run(self.session, np.ascontiguousarray(observation[None]))
        q = np.asarray(out).reshape(-1)
        if q.size != len(self.actions) or q.dtype.kind not in "biuf":
            raise InputError(
                f"{self.path}: the policy returned {q.size} values ({q.dtype}) for its "
                f"{len(self.actions)} actions"
            )
        return q.astype(np.float64, copy=False)

    def _run(self, session: Session, batch: Observation) -> object:
        """The first output of ``session`` on ``batch``; a failure is a one-line InputError."""
        try:
            return session.session.run(self._outputs, {"observation": batch})[0]
        except Exception as exc:  # onnxruntime raises its own exception types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError(f"{self.path}: running the policy failed: {first}") from None

    def act(self, observation: Observation | None, info: Info | None = None) -> int:
        return int(np.argmax(self.q_values(observation)))

    def reset(self) -> None:
        pass

    def act_batch(
        self, observations: Sequence[Observation], infos: Sequence[Info] | None = None
    ) -> list[int]:
        """:meth:`act` on each observation, in one forward of the whole batch where the
        model takes one (:meth:`q_batch`). A batch's float32 kernels may sum in another
        order than the one-row forward's, so rows whose two best values are within
        :data:`TIE_TOL` of each other are decided by :meth:`act` itself: the actions are
        always :meth:`act`'s."""
        if not observations:
            return []
        q = self.q_batch(observations)
        actions = np.argmax(q, axis=1)
        if q.shape[1] > 1:
            top = np.partition(q, -2, axis=1)[:, -2:]
            scale = np.maximum(1.0, np.abs(q).max(axis=1))
            close = ~(top[:, 1] - top[:, 0] > TIE_TOL * scale)  # NaN: close
            for i in np.flatnonzero(close).tolist():
                actions[i] = self.act(observations[i])
        return [int(a) for a in actions]

    def q_batch(self, observations: Sequence[Observation]) -> npt.NDArray[np.float64]:
        """The policy's values (N, A), float64, of N observations: one forward of the batch
        where the model takes a batch whose rows it treats apart (checked on the first
        batch of two or more rows against one forward per row), else one forward each."""
        n = len(observations)
        session = self._batch_session() if n > 1 else None
        if session is None:
            rows = [self.q_values(o) for o in observations]
            return np.stack(rows) if rows else np.zeros((0, len(self.actions)))
        shape = (n, *observations[0].shape)
        if self._stack is None or len(self._stack) < n or self._stack.shape[1:] != shape[1:]:
            self._stack = np.empty(shape, np.uint8)  # kept: the next batches reuse it
        batch = np.stack(observations, out=self._stack[:n])
        if not self._batch_checked:
            return self._check_batch(session, batch, observations)
        return np.asarray(self._run(session, batch)).astype(np.float64, copy=False)

    def _batch_session(self) -> Session | None:
        """The session that runs batches (made on first use; None: the model takes none)."""
        if self._batch is None:
            from edge_buffet.detectors.onnxrt import batch_session

            self._batch = batch_session(self.session) or False
        return self._batch or None

    def _check_batch(
        self, session: Session, batch: Observation, observations: Sequence[Observation]
    ) -> npt.NDArray[np.float64]:
        """The first batch's values where the batch runs, gives one row per observation and
        each row is the one-row forward's (to :data:`TIE_TOL` of the values' scale); else
        batching is turned off and the one-row forwards' values are returned."""
        one = np.stack([self.q_values(o) for o in observations])
        self._batch_checked = True
        try:
            q = np.asarray(self._run(session, batch))
        except InputError:  # a graph that fixes the batch inside (a Reshape to 1, say)
            q = np.zeros(0)
        if q.shape == one.shape and q.dtype.kind in "biuf":
            values = q.astype(np.float64)
            scale = max(1.0, float(np.abs(one).max()))
            if float(np.abs(values - one).max()) <= TIE_TOL * scale:
                return values
        self._batch = False
        return one


def recorded_singles(doc: Mapping[str, object]) -> dict[str, float]:
    """The numeric entries of a metadata document's ``val_singles`` record (each single
    detector's AP on the policy's validation sequences); empty when there is none."""
    raw = doc.get("val_singles")
    return {
        str(k): float(v)
        for k, v in (raw.items() if isinstance(raw, Mapping) else ())
        if isinstance(v, (int, float))
    }


def lost_on_validation(meta: PolicyMeta | Mapping[str, object]) -> str | None:
    """The single detector that beat a policy on the policy's own validation sequences
    (as recorded in its metadata by ``export policy``: a policy's :class:`PolicyMeta`, or
    the metadata document being written), or None."""
    if isinstance(meta, PolicyMeta):
        val, singles, learner = meta.val_ap, dict(meta.val_singles), meta.text("learner", "")
    else:
        raw_val = meta.get("val_ap")
        val = float(raw_val) if isinstance(raw_val, (int, float)) else None
        singles = recorded_singles(meta)
        learner = str(meta.get("learner", ""))
    if not singles or val is None or learner == "single":
        return None
    best = max(singles, key=lambda n: singles[n])
    return best if singles[best] > val else None


def pick_best(paths: Sequence[str | Path], detectors: Sequence[str]) -> tuple[str, float, str]:
    """``--policy best:A,B,...``: among the policies and the single detectors, the best by
    the validation AP recorded in the policies' metadata. Returns (a policy path or
    ``single:NAME``, its validation AP, a line saying what was picked and why)."""
    if not paths:
        raise InputError("--policy best: name at least one policy file (best:A.onnx,B.onnx)")
    candidates: list[tuple[float, str, str]] = []
    where: set[tuple[str, ...]] = set()
    for p in paths:
        pol = OnnxPolicy(p, detectors)
        val = pol.meta.val_ap
        if val is None or not pol.meta.val_singles:
            raise InputError(
                f"{p}: no validation record in its metadata (export it again with this "
                "version's export policy)"
            )
        where.add(pol.meta.val_sequences)
        candidates.append((val, str(p), f"{Path(p).name} ({pol.meta.text('learner', 'rainbow')})"))
        for name, ap in pol.meta.val_singles.items():
            candidates.append((ap, f"single:{name}", f"{name} alone"))
    if len(where) > 1:
        raise InputError(
            "--policy best: the policies were validated on different sequences; their records "
            f"are not comparable ({' vs '.join(','.join(w) for w in sorted(where))})"
        )
    val, spec, label = max(candidates, key=lambda c: c[0])  # first of equals: a policy
    others = ", ".join(f"{lab} {v:.4f}" for v, sp, lab in dict.fromkeys(candidates) if sp != spec)
    return spec, val, f"--policy best: {label}, validation AP {val:.4f} (beside {others})"
