"""``BuffetEnv``: the paper's decision problem as a gymnasium environment.

Built from a :class:`~edge_buffet.data.table.PredictionTable` and a latency profile. Each
sequence is an episode. At decision frame t the agent picks a detector (the action); with
k blocked frames (:class:`~edge_buffet.core.latency.LatencyModel`, cut to the frames left) the
next decision frame is t + k + 1 (paper Fig. 3). Rewards come from the table's AP cache,
so the inner loop never computes AP.

Accounting (which prediction each frame is credited with):

* ``paper`` (eq. 1, default): frame t gets the new prediction, frames t+1 .. t+k the
  previous one (held): ``r = AP(t, a_t) + sum_{i=1..k} AP(t+i, a_{t-1})``.
* ``streaming`` (what a real-time consumer gets, sAP-style): the new prediction is usable
  from frame t+k on, so frames t .. t+k-1 get the previous one and frame t+k the new one.

Every frame is credited exactly once, so a policy's mean per-frame AP is the sum of its
rewards divided by the number of frames. The previous prediction at the start of a
sequence is empty (AP 1 on frames without ground truth, else 0). Extrapolation
(:mod:`edge_buffet.stream.extrapolate`) is ``hold`` (copy, the paper; served from the AP cache)
or ``constant-velocity`` (the latest prediction moved on at the velocity seen since the
one before it; its AP is computed on first use and remembered, so steps are slower).

Observations: ``rgb84`` (the frame's RGB at 84x84, uint8, channels first; the paper's
state), ``raster84`` (the last available prediction drawn on 84x84, one channel per
class holding the box score, plus one channel of its age in frames, for data without
images such as KITTI), or ``both`` (concatenated channels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError, suggest
from edge_buffet.core.latency import LatencyModel, LatencyProfile
from edge_buffet.core.metrics import frame_ap_settings
from edge_buffet.core.timeline import ACCOUNTINGS, credits
from edge_buffet.data.table import PredictionTable, image_size
from edge_buffet.stream.extrapolate import EXTRAPOLATIONS, constant_velocity
from edge_buffet.stream.observe import (
    OBS_SIZE,
    DecisionState,
    default_age_scale,
    parse_observation,
    raster_cells,
    state_planes,
)

try:  # training uses gymnasium; evaluation and the runtime work without it
    import gymnasium as gym

    _Base: Any = gym.Env
except ImportError:  # pragma: no cover - exercised where gymnasium is not installed
    gym = None  # type: ignore[assignment]

    class _Base:  # type: ignore[no-redef]
        """The little of ``gymnasium.Env`` that BuffetEnv uses: seeded ``np_random``."""

        np_random: np.random.Generator = np.random.default_rng()

        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
            if seed is not None:
                self.np_random = np.random.default_rng(seed)


class _Discrete:
    def __init__(self, n: int) -> None:
        self.n = n


class _Box:
    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape, self.dtype = shape, np.uint8


#: constant-velocity AP values remembered at most (then the memo starts afresh)
CV_MEMO = 1_000_000


@dataclass(frozen=True)
class FrameCredit:
    """Which prediction a frame was credited with: made by ``detector`` on ``pred_row``
    (``detector`` -1: the empty prediction at the start of a sequence); ``before`` is the
    (detector, row) of the prediction before it, which sets constant-velocity motion
    ((-1, -1): none)."""

    row: int
    detector: int
    pred_row: int
    ap: float
    new: bool
    before: tuple[int, int] = (-1, -1)


@dataclass
class _Episode:
    """What :meth:`BuffetEnv.step` reads and moves on in one episode: the sequence, the
    decision frame, the sequence's end row, the last two predictions and the credits."""

    seq: int
    t: int
    end: int
    prev: tuple[int, int]
    prev2: tuple[int, int]
    credits: list[FrameCredit]


def _check_choices(accounting: str, extrapolation: str) -> None:
    """Refuse an unknown accounting or extrapolation, suggesting the nearest name."""
    for value, allowed, what in (
        (accounting, ACCOUNTINGS, "accounting"),
        (extrapolation, EXTRAPOLATIONS, "extrapolation"),
    ):
        if value not in allowed:
            raise InputError(
                f"unknown {what} {value!r}{suggest(value, allowed)}; use {', '.join(allowed)}"
            )


class BuffetEnv(_Base):
    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012  (an instance attribute in gymnasium)

    def __init__(
        self,
        table: PredictionTable,
        profile: LatencyProfile,
        detectors: Sequence[str] | None = None,
        setting: str = "AP@0.5:0.95",
        accounting: str = "paper",
        observation: str = "rgb84",
        extrapolation: str = "hold",
        latency_mode: str = "quantile",
        quantile: float = 0.99,
        sequences: Sequence[str] | None = None,
        fps: float | None = None,
        shuffle: bool = False,
        record: bool = False,
        age_scale: float | None = None,
    ) -> None:
        if gym is not None:
            super().__init__()
        self.obs_spec = parse_observation(observation)
        observation = self.obs_spec.name
        _check_choices(accounting, extrapolation)
        self.table = table
        names = list(detectors) if detectors is not None else list(table.detector_names)
        self.det_index = np.array([table.detector(n) for n in names], np.int64)
        self.names = names
        profile.require(names)
        self.profile = profile
        self.s = table.setting(setting)
        self.setting_name = table.settings[self.s]
        self.accounting, self.observation_kind, self.extrapolation = (
            accounting,
            observation,
            extrapolation,
        )
        self.seqs = self._select_sequences(sequences)
        self.fps = self._frame_rate(fps)
        self._set_latency(latency_mode, quantile)
        self._check_images()
        self.classes = len(table.classes)
        channels = self.obs_spec.channels(self.classes, len(names))
        #: the age feature's scale (a policy's own value when it is evaluated)
        self.age_scale = (
            float(age_scale)
            if age_scale is not None
            else default_age_scale(profile, self.fps, names, quantile)
        )
        self._set_transition_k(quantile)
        self._set_spaces(channels)
        self._cache = table.ap_cache[self.s]  # (D, F, A + 1)
        self._max_age = table.max_age
        self._sizes = [self._image_size(s) for s in self.seqs]
        self.shuffle, self.record = shuffle, record
        self._init_episode_state()

    # ---------------------------------------------------------------- construction

    def _select_sequences(self, sequences: Sequence[str] | None) -> list[Any]:
        """The table's sequences named in ``sequences`` (all of them for None); at least one."""
        table = self.table
        seqs = (
            [table.sequence(n) for n in sequences]
            if sequences is not None
            else list(table.sequences)
        )
        if not seqs:
            raise InputError("BuffetEnv needs at least one sequence")
        return seqs

    def _frame_rate(self, fps: float | None) -> float:
        """``fps``, else the sequences' common frame rate (an error where they differ)."""
        rates = {s.fps for s in self.seqs}
        value = float(fps) if fps is not None else float(next(iter(rates)))
        if fps is None and len(rates) > 1:
            raise InputError(f"sequences have different frame rates {sorted(rates)}: pass fps")
        return value

    def _set_latency(self, latency_mode: str, quantile: float) -> None:
        """The latency model and, unless it is sampled, each action's fixed blocked frames."""
        self.latency = LatencyModel(self.profile, self.fps, latency_mode, quantile)
        self.fixed_k = (
            None
            if latency_mode == "sampled"
            else np.array([self.latency.blocked_frames(n) for n in self.names])
        )

    def _check_images(self) -> None:
        """Refuse an image observation where a frame of the sequences has no image."""
        if not self.obs_spec.needs_images:
            return
        observation = self.observation_kind
        rows = np.concatenate([s.rows for s in self.seqs])
        if (self.table.obs_index[rows] < 0).any():
            raise InputError(
                f"observation {observation} needs an image for every frame; this table has frames "
                "without one (use raster84, with the features prev, age and boxes at most)"
            )
        if "sharp" in self.obs_spec.features:
            self.table.require_sharpness(
                rows, f"observation {observation} reads 'sharp'", "this table"
            )

    def _set_transition_k(self, quantile: float) -> None:
        """Blocked frames of each action for transition() (fixed, or at the quantile) and
        the map from table detector index to action (-1: not in this buffet)."""
        quantile_k = LatencyModel(self.profile, self.fps, "quantile", quantile)
        self._fixed_or_quantile_k = (
            self.fixed_k
            if self.fixed_k is not None
            else np.array([quantile_k.blocked_frames(n) for n in self.names])
        )
        self._action_of = np.full(len(self.table.detector_names), -1, np.int64)
        self._action_of[self.det_index] = np.arange(len(self.names))

    def _set_spaces(self, channels: int) -> None:
        """The action space (one action per detector) and the observation space."""
        n = len(self.names)
        self.action_space: Any = gym.spaces.Discrete(n) if gym else _Discrete(n)
        self.obs_shape = (channels, OBS_SIZE, OBS_SIZE)
        self.observation_space: Any = (
            gym.spaces.Box(0, 255, self.obs_shape, np.uint8) if gym else _Box(self.obs_shape)
        )

    def _init_episode_state(self) -> None:
        """Caches and the state of the episode in progress (none yet)."""
        self._raster_cache: dict[
            int, tuple[np.ndarray, list[tuple[int, int, int, int, int, int]]]
        ] = {}
        self._episode = -1
        self._seq = 0
        self._t = 0
        self._end = 0
        self._prev = (-1, -1)  # (table detector index, row) of the last available prediction
        self._prev2 = (-1, -1)  # and of the one before it (for constant-velocity)
        self._cv_memo: dict[tuple[int, int, int, int, int], float] = {}
        self._row_seq = self.table.sequence_of_rows()
        self._table_sizes: list[tuple[float, float]] | None = None
        self.credits: list[FrameCredit] = []

    # ---------------------------------------------------------------- helpers

    def _image_size(self, seq: Any) -> tuple[float, float]:
        return image_size(self.table, seq)

    def _ap(self, det: int, pred_row: int, row: int) -> float:
        if det < 0:
            return float(self.table.empty_ap[row])
        age = row - pred_row
        if age <= self._max_age:
            return float(self._cache[det, pred_row, age])
        return self.table.ap(det, pred_row, row, self.s)

    def _needs_cv(self, det: int, pred_row: int, det0: int, row: int) -> bool:
        return not (self.extrapolation == "hold" or det < 0 or det0 < 0 or row == pred_row)

    def credit_ap(self, det: int, pred_row: int, det0: int, pred_row0: int, row: int) -> float:
        """AP on ``row`` of the latest prediction (``det`` on ``pred_row``) carried forward
        by the env's extrapolation, ``(det0, pred_row0)`` being the prediction before it
        (-1: none)."""
        if not self._needs_cv(det, pred_row, det0, row):
            return self._ap(det, pred_row, row)
        key = (det, pred_row, det0, pred_row0, row)
        value = self._cv_memo.get(key)
        if value is None:
            self.prefetch([key])
            value = self._cv_memo[key]
        return value

    def prefetch(self, keys: Sequence[tuple[int, int, int, int, int]], chunk: int = 4096) -> None:
        """Compute the constant-velocity APs of many :meth:`credit_ap` argument tuples in
        batches and remember them (hold needs nothing: it reads the table's cache)."""
        todo = list(
            dict.fromkeys(
                k for k in keys if self._needs_cv(k[0], k[1], k[2], k[4]) and k not in self._cv_memo
            )
        )
        if not todo:
            return
        if self._table_sizes is None:
            self._table_sizes = [self._image_size(s) for s in self.table.sequences]
        t = self.table
        if len(self._cv_memo) + len(todo) > CV_MEMO:
            self._cv_memo.clear()
        for i in range(0, len(todo), chunk):
            part = todo[i : i + chunk]
            moved = [
                constant_velocity(
                    t.prediction(d0, g0),
                    g0,
                    t.prediction(d, g),
                    g,
                    row,
                    self._table_sizes[int(self._row_seq[row])],
                )
                for d, g, d0, g0, row in part
            ]
            gts = [t.gt(k[4]) for k in part]
            values = frame_ap_settings(gts, moved, [t.thresholds[self.s]])[0]
            self._cv_memo.update(zip(part, values.tolist(), strict=True))

    def _obs(self) -> npt.NDArray[np.uint8]:
        return self.observe(self.key())

    def key(self) -> tuple[int, int, int, int]:
        """What the current observation is made of: (row, previous detector, its row,
        sequence). A replay buffer stores these four integers instead of images."""
        return (self._t, self._prev[0], self._prev[1], self._seq)

    def observe(self, key: tuple[int, int, int, int]) -> npt.NDArray[np.uint8]:
        """The observation for a :meth:`key` (a new array)."""
        row, det, prow, seq = key
        parts = []
        base = self.obs_spec.base
        if base in ("rgb84", "both"):
            obs = self.table.observation(row)
            assert obs is not None
            parts.append(obs)
        if base in ("raster84", "both"):
            parts.append(self._raster(row, det, prow, seq))
        if self.obs_spec.features:
            parts.append(state_planes(self.obs_spec, self.decision_state(key)))
        return np.concatenate(parts) if len(parts) > 1 else parts[0].copy()

    def decision_state(self, key: tuple[int, int, int, int]) -> DecisionState:
        """What the decision-state features of :meth:`key` are made of."""
        row, det, prow, seq = key
        t = self.table
        has = det >= 0
        first = row == self.seqs[seq].start  # a sequence's first frame has no frame before it
        offsets = t.pred_rows[det].offsets if has else None
        return DecisionState(
            actions=len(self.names),
            age_scale=self.age_scale,
            prev_action=int(self._action_of[det]) if has else -1,
            age=row - prow if has else 0,
            boxes=int(offsets[prow + 1] - offsets[prow]) if offsets is not None else 0,
            mean_pixel=float(t.mean_pixel[row]),
            sharpness=float(t.sharpness[row]),
            rgb84=t.observation(row),
            prev_rgb84=t.observation(prow) if has else None,
            last_rgb84=None if first else t.observation(row - 1),
        )

    def _raster_boxes(
        self, det: int
    ) -> tuple[np.ndarray, list[tuple[int, int, int, int, int, int]]]:
        """Every box of a detector, drawn once in 84x84 cells: per-row offsets and
        (class, y1, y2, x1, x2, value) in drawing order (the highest score last)."""
        cached = self._raster_cache.get(det)
        if cached is not None:
            return cached
        rows = self.table.pred_rows[det]
        xyxy, scores, labels = rows.fields["xyxy"], rows.fields["scores"], rows.fields["labels"]
        box_row = np.repeat(np.arange(self.table.num_frames), np.diff(rows.offsets))
        seq_of = self.table.sequence_of_rows()[box_row]
        sizes = np.array([self._image_size(s) for s in self.table.sequences], np.float32).reshape(
            -1, 2
        )
        wh = (
            np.concatenate([sizes[seq_of], sizes[seq_of]], axis=1)
            if len(box_row)
            else np.zeros((0, 4), np.float32)
        )
        x1, y1, x2, y2, vals = raster_cells(xyxy, wh, scores)
        items: list[tuple[int, int, int, int, int, int]] = []
        for r in range(self.table.num_frames):
            a, e = int(rows.offsets[r]), int(rows.offsets[r + 1])
            for k in a + np.argsort(scores[a:e], kind="stable"):  # the highest score wins overlaps
                items.append(
                    (int(labels[k]), int(y1[k]), int(y2[k]), int(x1[k]), int(x2[k]), int(vals[k]))
                )
        cached = (rows.offsets, items)
        self._raster_cache[det] = cached
        return cached

    def _raster(self, row_now: int, det: int, row: int, seq: int) -> npt.NDArray[np.uint8]:
        out = np.zeros((self.classes + 1, OBS_SIZE, OBS_SIZE), np.uint8)
        if det >= 0:
            offsets, items = self._raster_boxes(det)
            for c, y1, y2, x1, x2, v in items[int(offsets[row]) : int(offsets[row + 1])]:
                if 0 <= c < self.classes:
                    out[c, y1:y2, x1:x2] = v
            out[-1] = min(255, row_now - row)
        else:
            out[-1] = 255  # no prediction yet
        return out

    def blocked(self, action: int) -> int:
        if self.fixed_k is not None:
            return int(self.fixed_k[action])
        return self.latency.blocked_frames(self.names[action])

    def _timeline(
        self,
        t: int,
        end: int,
        det: int,
        blocked: int,
        prev: tuple[int, int],
        prev2: tuple[int, int],
    ) -> list[tuple[int, int, int, int, int, bool]]:
        """Each frame a decision at ``t`` covers: (frame, the prediction it is credited with
        (detector, row), the one before that, new?), under the env's accounting; ``end``:
        the sequence's end row."""
        return [
            (row, d, g, d0, g0, new)
            for row, (d, g), (d0, g0), new in credits(
                self.accounting, t, blocked, end, (det, t), prev, prev2
            )
        ]

    def transition(
        self, key: tuple[int, int, int, int], action: int
    ) -> tuple[float, tuple[int, int, int, int], bool, int]:
        """What ``action`` at the state of ``key`` gives, without moving the env: (reward,
        next key, done, frames covered). Latencies at their fixed value (the quantile or
        mean; sampled latencies at the profile's quantile); hold extrapolation only, whose
        reward depends on the key alone."""
        if self.extrapolation != "hold":
            raise InputError(
                "transition() needs hold extrapolation (constant velocity needs more than the key)"
            )
        row, pdet, prow, seq = key
        a = int(action)
        det = int(self.det_index[a])
        blocked = int(self._fixed_or_quantile_k[a])
        end = self.seqs[seq].start + self.seqs[seq].length
        frames = self._timeline(row, end, det, blocked, (pdet, prow), (-1, -1))
        reward = sum(self.credit_ap(d, g, d0, g0, r) for r, d, g, d0, g0, _ in frames)
        nxt = row + len(frames)
        done = nxt >= end
        return reward, ((nxt, det, row, seq) if not done else key), done, len(frames)

    def episode(self) -> _Episode:
        """The state of the episode in progress (see :meth:`resume`)."""
        return _Episode(self._seq, self._t, self._end, self._prev, self._prev2, self.credits)

    def resume(self, episode: _Episode) -> None:
        """Go on with an episode saved by :meth:`episode` (:func:`play_batched` keeps one
        per sequence and steps them in turn)."""
        e = episode
        self._seq, self._t, self._end, self._prev, self._prev2, self.credits = (
            e.seq,
            e.t,
            e.end,
            e.prev,
            e.prev2,
            e.credits,
        )

    # -------------------------------------------------------------------- API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.uint8], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:  # a seed restarts the schedule: same seed, same episodes
            self.latency.rng = np.random.default_rng(seed)
            self._episode = -1
        if options and "sequence" in options:
            names = [s.name for s in self.seqs]
            if options["sequence"] not in names:
                raise InputError(
                    f"no sequence {options['sequence']!r} in this env{suggest(str(options['sequence']), names)}"
                )
            self._seq = names.index(options["sequence"])
        elif self.shuffle:
            self._seq = int(self.np_random.integers(len(self.seqs)))
        else:
            self._episode += 1
            self._seq = self._episode % len(self.seqs)
        seq = self.seqs[self._seq]
        self._t, self._end = seq.start, seq.start + seq.length
        self._prev = self._prev2 = (-1, -1)
        self.credits = []
        return self._obs(), {"row": self._t, "sequence": seq.name}

    def step(self, action: int) -> tuple[npt.NDArray[np.uint8], float, bool, bool, dict[str, Any]]:
        a = int(action)
        if not 0 <= a < len(self.names):
            raise InputError(f"action {action} out of range 0..{len(self.names) - 1}")
        det = int(self.det_index[a])
        t = self._t
        blocked = self.blocked(a)
        k = min(blocked, self._end - t - 1)
        reward = 0.0
        for row, d, g, d0, g0, new in self._timeline(
            t, self._end, det, blocked, self._prev, self._prev2
        ):
            ap = self.credit_ap(d, g, d0, g0, row)
            reward += ap
            if self.record:
                self.credits.append(FrameCredit(row, d, g, ap, new, (d0, g0)))
        self._prev, self._prev2 = (det, t), self._prev
        self._t = t + k + 1
        terminated = self._t >= self._end
        obs = self._obs() if not terminated else np.zeros(self.obs_shape, np.uint8)
        return (
            obs,
            reward,
            terminated,
            False,
            {"row": t, "blocked": k, "frames": k + 1, "detector": self.names[a]},
        )


def play(
    env: BuffetEnv,
    act: Any,
    on_episode: Any = None,
    frame_ap: npt.NDArray[np.float64] | None = None,
) -> tuple[float, np.ndarray, list[list[int]]]:
    """Run ``act(observation, info) -> action`` once over every sequence of ``env``, in order.

    ``info`` holds the decision ``row`` and that frame's ``mean_pixel``; ``on_episode()``
    is called before each sequence. Returns the mean per-frame AP (every frame is credited
    once, so it is the sum of rewards over the number of frames), the action counts and the
    actions of each sequence. ``frame_ap`` (one entry per table row), when given, receives
    each played frame's credited AP.
    """
    record = env.record
    env.record = record or frame_ap is not None
    total, frames = 0.0, 0
    counts = np.zeros(len(env.names), np.int64)
    schedules: list[list[int]] = []
    for seq in env.seqs:
        obs, _ = env.reset(options={"sequence": seq.name})
        if on_episode is not None:
            on_episode()
        done, actions = False, []
        while not done:
            a = int(act(obs, _info(env, env._t)))
            counts[a] += 1
            actions.append(a)
            obs, r, done, _, info = env.step(a)
            total += r
            frames += info["frames"]
        schedules.append(actions)
        if frame_ap is not None:
            for c in env.credits:
                frame_ap[c.row] = c.ap
    env.record = record
    return total / max(frames, 1), counts, schedules


def play_batched(
    env: BuffetEnv,
    act_batch: Any,
    frame_ap: npt.NDArray[np.float64] | None = None,
) -> tuple[float, np.ndarray, list[list[int]]]:
    """:func:`play` with every sequence of ``env`` in lock-step: at each step the
    sequences still running are observed and ``act_batch(observations, infos) -> actions``
    is asked once for all of them (one batched forward of a Q-network, say). For a
    stateless policy the result is :func:`play`'s, bit for bit: rewards are summed
    sequence by sequence in :func:`play`'s order. Needs fixed latencies (sampled ones draw
    from the env's generator, whose order lock-step would change: there use :func:`play`).
    """
    if env.fixed_k is None:
        raise InputError("lock-step play needs fixed latencies (latency mode quantile or mean)")
    record = env.record
    env.record = record or frame_ap is not None
    obs: list[npt.NDArray[np.uint8]] = []
    episodes: list[_Episode] = []
    for seq in env.seqs:
        o, _ = env.reset(options={"sequence": seq.name})
        obs.append(o)
        episodes.append(env.episode())
    n = len(episodes)
    rewards: list[list[float]] = [[] for _ in range(n)]
    schedules: list[list[int]] = [[] for _ in range(n)]
    frames = [0] * n
    live = list(range(n))
    while live:
        infos = [_info(env, episodes[i].t) for i in live]
        actions = [int(a) for a in act_batch([obs[i] for i in live], infos)]
        if len(actions) != len(live):
            raise ValueError(
                f"act_batch returned {len(actions)} actions for {len(live)} observations"
            )
        running = []
        for i, a in zip(live, actions, strict=True):
            env.resume(episodes[i])
            obs[i], r, done, _, info = env.step(a)
            episodes[i] = env.episode()
            rewards[i].append(r)
            schedules[i].append(a)
            frames[i] += info["frames"]
            if not done:
                running.append(i)
        live = running
    env.resume(episodes[-1])  # where play() leaves the env: at the last sequence's end
    env.record = record
    return _totals(env, rewards, frames, schedules, episodes, frame_ap)


def _info(env: BuffetEnv, row: int) -> dict[str, Any]:
    """What a policy is told besides the observation at decision frame ``row``."""
    return {"row": row, "mean_pixel": float(env.table.mean_pixel[row])}


def _totals(
    env: BuffetEnv,
    rewards: list[list[float]],
    frames: list[int],
    schedules: list[list[int]],
    episodes: list[_Episode],
    frame_ap: npt.NDArray[np.float64] | None,
) -> tuple[float, np.ndarray, list[list[int]]]:
    """:func:`play_batched`'s result from each sequence's rewards, frames and actions, summed
    in :func:`play`'s order (so the mean is the same float)."""
    total = 0.0
    counts = np.zeros(len(env.names), np.int64)
    for rs, actions, ep in zip(rewards, schedules, episodes, strict=True):
        for r in rs:
            total += r
        for a in actions:
            counts[a] += 1
        if frame_ap is not None:
            for c in ep.credits:
                frame_ap[c.row] = c.ap
    return total / max(sum(frames), 1), counts, schedules
