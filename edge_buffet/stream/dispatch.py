"""The real-time scheduler: one decision whenever the device is free, one output per frame.

Timeline (the streaming accounting of :mod:`edge_buffet.core.timeline`): a detector dispatched on
frame t that blocks k frames is ready by frame t+k's deadline (the arrival of frame
t+k+1), so frames t .. t+k-1 are answered with the latest earlier prediction carried
forward (:mod:`edge_buffet.stream.extrapolate`), frame t+k with the new one, and the device is
free again for a decision on frame t+k+1. With ``clock="device"`` k comes from a latency
profile (:class:`~edge_buffet.core.latency.LatencyModel`, the same draws as ``BuffetEnv``),
whatever the detector really took here; with ``clock="wall"`` a worker thread runs the
detector and the result is used from the first deadline it beats.

The per-frame logic is :meth:`Runtime.step` (one capture in, its :class:`FrameOutput`
out; :meth:`Runtime.run` steps a stream between :meth:`~Runtime.begin` and
:meth:`~Runtime.end`); what differs between the clocks is two small strategies,
:class:`DeviceClock` and :class:`WallClock`: when a frame is there, how many frames a
detection blocks, how it is dispatched (at once, or to the worker), when its result is
usable, and when the frame is answered. The settings a runtime schedules with are a
frozen :class:`RuntimeSettings`, which :func:`~edge_buffet.stream.runner.run` and
:class:`~edge_buffet.stream.config.RunConfig` share; every output goes to the
:class:`Sink` s, each output record carrying what a sink needs.

The paper's accounting (eq. 1) credits a decision frame with its own prediction even when
it came late; those credits are kept too (``paper`` fields), so a run can be scored both
ways. One thread (the caller's) owns every piece of scheduler state; workers only run
``detect`` and hand the result back through a queue.

Faults never cost a frame its output: a detector that raises, returns non-finite or
malformed boxes, or overruns its timeout is marked unhealthy and masked for a cool-down
(the policy's next choice is taken); the latest prediction keeps being carried forward.
A detection that overran its timeout is abandoned, not killed (Python cannot): its worker
thread is left to finish the call and a fresh worker takes the next detection. The
detector stays masked until that call has returned, whatever the cool-down (the
``_hung`` bookkeeping, shared by every runtime of the process: a detector whose call an
earlier run abandoned is masked in the next one too), so a detector that hangs is never
called again while it hangs: at most one abandoned worker per detector, and one stall of
its timeout per hang. Once the call returns, the detector comes back after its cool-down.
The default timeout is the same rule on both clocks (:func:`default_timeout_ms`).

Stopping (:meth:`Runtime.stop`, which a signal handler calls) ends the loop after the
current frame, and every wait of the loop wakes on it within
:data:`~edge_buffet.stream.sources.STOP_POLL_S`: the wait on the detector worker (a
detection under way is abandoned, not counted as a fault), the pacing sleep of
``realtime``, and the wait for a frame that is not due yet. A capture time that jumps by
more than :func:`~edge_buffet.stream.sources.max_gap` is a discontinuity: not slept
through, counted (``stats.discontinuities``) and said once on stderr.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TypedDict, TypeVar

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import LatencyModel, LatencyProfile
from edge_buffet.core.timeline import ready_frame
from edge_buffet.data.types import sharpness
from edge_buffet.detectors.base import Detector
from edge_buffet.stream.extrapolate import check_extrapolation, extrapolate
from edge_buffet.stream.observe import (
    U8,
    DecisionState,
    default_age_scale,
    observation,
    parse_observation,
    write_observation,
)
from edge_buffet.stream.policies import OnnxPolicy, Policy
from edge_buffet.stream.sources import (
    STOP_POLL_S,
    Capture,
    Counter,
    Image,
    Source,
    max_gap,
    wait_for,
)

#: the error of a decision whose detection was abandoned because the run stopped
STOPPED = "stopped"
#: the default timeout of a detector (both clocks): TIMEOUT_FACTOR x its profile p99, at
#: least TIMEOUT_FLOOR_MS (see :func:`default_timeout_ms`)
TIMEOUT_FACTOR = 5.0
TIMEOUT_FLOOR_MS = 1000.0


def default_timeout_ms(profile: LatencyProfile, name: str) -> float:
    """How long a detection of ``name`` may take before it is a ``timeout`` fault, unless
    the run sets one (``--timeout-ms``): ``max(TIMEOUT_FLOOR_MS, TIMEOUT_FACTOR x p99)``
    of the detector's timing in the profile, on both clocks.

    On the wall clock the profile is meant to describe this machine, so 5x its p99 is a
    detection that went wrong; the floor keeps scheduling jitter of a busy machine from
    timing out a detector of a few milliseconds. On the device clock the latency comes
    from the profile whatever the detection takes here, so the timeout only guards the
    run against a detector that hangs: the same rule, which costs one stall of it per
    hang (the detector is masked until the hung call returns). A machine more than 5x
    slower than the profiled device (beyond the 1 s floor) needs ``--timeout-ms``: its
    detections are ``timeout`` faults, each fault line saying the timeout used."""
    return max(TIMEOUT_FLOOR_MS, TIMEOUT_FACTOR * profile.timing(name).quantile(0.99))


def describe_fault(exc: BaseException) -> tuple[str, str]:
    """(kind, message) of a failed detection: ``malformed`` for output that failed
    validation, ``raised`` for anything else; the message is its first line."""
    kind = (
        "malformed" if isinstance(exc, ValueError) and not isinstance(exc, InputError) else "raised"
    )
    detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return kind, f"{kind}: {detail}"


def carry(
    method: str,
    latest: Prediction | None,
    before: Prediction | None,
    frame: int,
    size: tuple[float, float],
) -> Detections:
    """What ``frame`` is answered with: the latest prediction carried forward by
    ``method`` (``before`` sets the velocity), or nothing before the first one."""
    if latest is None:
        return Detections.empty()
    if method == "hold" or before is None:
        return latest.dets
    return extrapolate(method, before.dets, before.frame, latest.dets, latest.frame, frame, size)


@dataclass(frozen=True)
class Prediction:
    """A detector's result: made by action ``action`` on frame ``frame``."""

    action: int
    frame: int
    dets: Detections


@dataclass
class FrameOutput:
    """What one frame was answered with, at its deadline, and everything a sink needs to
    write it (the record travels alone: a sink never reads the runtime)."""

    frame: int
    capture_time: float
    emit_time: float
    dets: Detections
    #: the prediction carried (None: none yet), its age, whether it was moved/held
    source: Prediction | None
    decision: int | None  # action dispatched on this frame, if any
    blocked: int | None
    late: bool  # emitted after its deadline (wall clock)
    #: the capture answered (its images, ground truth and size)
    capture: Capture | None = None
    #: the name of the detector whose prediction is carried (None: none yet)
    detector: str | None = None
    #: the name of the detector dispatched on this frame (None: no decision)
    decision_name: str | None = None
    #: the decision dispatched on this frame: its record, which the wall clock completes
    #: later (its result, error and ``used_from``)
    dispatched: Decision | None = None
    #: the decision whose result became usable at this frame (None: none did)
    ready: Decision | None = None

    @property
    def age(self) -> int | None:
        return None if self.source is None else self.frame - self.source.frame


class FaultEvent(TypedDict):
    """A detector fault, as the summary's events and ``frames.jsonl``'s fault lines hold it."""

    frame: int
    detector: str
    fault: str
    detail: str
    masked_until: int


_S = TypeVar("_S", bound="Sink")


class Sink:
    """What a runtime hands every frame's output to (a file writer, a scorer, a display),
    on the scheduler's thread, in order: :meth:`start` before the first frame,
    :meth:`append` once per frame, :meth:`event` per detector fault, :meth:`close` after
    the last frame (also when the run raises). Every hook but :meth:`write` does nothing
    here; a subclass writes each output in :meth:`write`.

    A sink is also a context manager, for use without a runtime::

        with JsonlSink(path, names) as sink:
            sink.append(output)

    Leaving the block closes it; an exception before the first :meth:`append` discards
    it instead (:meth:`discard`: a file sink removes what it wrote)."""

    #: outputs appended so far
    appended: int = 0

    def start(self, runtime: Runtime) -> None:
        """The run is about to start (a sink that needs to stop it may keep ``runtime``)."""

    def append(self, out: FrameOutput) -> None:
        """One frame's output: counted, then :meth:`write`."""
        self.appended += 1
        self.write(out)

    def write(self, out: FrameOutput) -> None:
        """Write one frame's output (nothing here)."""

    def event(self, event: FaultEvent) -> None:
        """A detector fault (nothing here)."""

    def close(self) -> None:
        """After the last frame (nothing here)."""

    def discard(self) -> None:
        """A run that failed before its first frame: remove what was written (here: the
        same as :meth:`close`)."""
        self.close()

    def __enter__(self: _S) -> _S:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is not None and not self.appended:
            self.discard()
        else:
            self.close()


@dataclass(frozen=True)
class RuntimeSettings:
    """How a runtime schedules, whatever the buffet and the policy: what
    :class:`Runtime`, :func:`~edge_buffet.stream.runner.run` and
    :class:`~edge_buffet.stream.config.RunConfig` share."""

    #: ``device`` (latencies drawn from the profile) or ``wall`` (real inference times)
    clock: str = "device"
    latency_mode: str = "quantile"
    quantile: float = 0.99
    seed: int = 0
    extrapolation: str = "hold"
    #: one timeout for every detector (None: each one's :func:`default_timeout_ms`)
    timeout_ms: float | None = None
    #: frames a faulty detector stays masked
    cooldown: int = 50
    #: device clock: pace at the frame rate
    realtime: bool = False


#: the settings of a runtime given none
DEFAULT_SETTINGS = RuntimeSettings()


@dataclass
class Decision:
    frame: int
    action: int
    blocked: int
    latency_ms: float
    policy_ms: float
    result: Prediction | None = None
    error: str | None = None
    #: frame from which the result is used (streaming); None if it never is
    used_from: int | None = None


#: timings kept for percentiles (the latest ones): memory stays flat on endless streams
KEEP = 100_000


def _recent() -> deque[float]:
    return deque(maxlen=KEEP)


@dataclass
class Stats:
    frames: int = 0
    deadline_misses: int = 0
    decisions: int = 0
    usage: dict[int, int] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    #: jumps in capture times not slept through (see sources.max_gap)
    discontinuities: int = 0
    events: deque[FaultEvent] = field(default_factory=lambda: deque(maxlen=1000))
    overhead_ms: deque[float] = field(default_factory=_recent)
    policy_ms: deque[float] = field(default_factory=_recent)
    latency_ms: dict[str, deque[float]] = field(default_factory=dict)

    def latency(self, name: str, ms: float) -> None:
        self.latency_ms.setdefault(name, _recent()).append(ms)


class Health:
    """Per-action health: unhealthy actions are masked until their cool-down ends."""

    def __init__(self, n: int, cooldown: int) -> None:
        self.until = np.full(n, -1, np.int64)
        self.cooldown = cooldown

    def fail(self, action: int, frame: int) -> None:
        self.until[action] = frame + self.cooldown

    def ok(self, frame: int) -> npt.NDArray[np.bool_]:
        return self.until < frame


#: a detection a worker runs, and what it gives back: (ticket, its boxes or exception, ms)
Job = Callable[[], Detections]
Result = tuple[int, "Detections | Exception", float]


class Worker:
    """One thread that runs one detection at a time (the device) and queues the result."""

    def __init__(self) -> None:
        self.jobs: queue.Queue[tuple[int, Job] | None] = queue.Queue(maxsize=1)
        self.results: queue.Queue[Result] = queue.Queue()
        #: the action of the detection submitted and not returned yet (None: idle)
        self.action: int | None = None
        self._closing = False
        self.thread = threading.Thread(target=self._loop, daemon=True, name="edge-buffet-worker")
        self.thread.start()

    def _loop(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            ticket, fn = job
            t0 = time.perf_counter()
            try:
                out: Detections | Exception = fn()
            except Exception as exc:  # any detector failure is a fault, not a crash
                out = exc
            self.action = None  # before the result: whoever gets it may submit the next job
            self.results.put((ticket, out, (time.perf_counter() - t0) * 1e3))
            if self._closing:
                return

    def submit(self, ticket: int, action: int, fn: Job) -> None:
        self.action = action
        self.jobs.put((ticket, fn))

    def stop(self) -> None:
        """Let the thread end after its current job, or now if it has none (a hung job
        keeps it alive until the call returns; it is a daemon, and the runtime masks that
        detector until then)."""
        self._closing = True
        try:
            self.jobs.put_nowait(None)
        except queue.Full:  # a job not taken yet: the thread ends after it
            pass

    @property
    def running(self) -> bool:
        """Whether a submitted detection has not returned yet."""
        return self.action is not None and self.thread.is_alive()


#: detections abandoned (timed out, or the run stopped) whose call has not returned, by
#: detector: ``id(detector) -> (detector, its worker)``. Shared by every runtime of the
#: process (a comparison runs the same detector objects again): a detector in here is
#: masked until its call returns, so it never has more than one abandoned worker.
_ABANDONED: dict[int, tuple[Detector, Worker]] = {}
_ABANDONED_LOCK = threading.Lock()


def abandoned_worker(detector: Detector) -> Worker | None:
    """The worker of ``detector``'s abandoned detection, while that call has not
    returned (None once it has, or if none was abandoned)."""
    with _ABANDONED_LOCK:
        entry = _ABANDONED.get(id(detector))
        if entry is None or entry[0] is not detector:
            return None
        if entry[1].running:
            return entry[1]
        del _ABANDONED[id(detector)]
        return None


def check_detections(dets: object, size: tuple[float, float] | None) -> Detections:
    """A detector's output, or ValueError saying what is wrong with it."""
    if not isinstance(dets, Detections):
        raise ValueError(f"returned {type(dets).__name__}, not Detections")
    if len(dets) and size is not None:
        w, h = size
        if (dets.xyxy[:, 2] > w * 4 + 1).any() or (dets.xyxy[:, 3] > h * 4 + 1).any():
            raise ValueError("returned boxes far outside the image")
    return dets


#: a policy's actions in preference order for an observation, given the decision's info
#: and the allowed actions (masking takes the first allowed one)
Ranker = Callable[["U8 | None", dict[str, float], "npt.NDArray[np.bool_]"], list[int]]


class DeviceClock:
    """The device clock: a detection's blocked frames come from the latency profile, it
    runs at once (on the worker, under its timeout) and its result is used from its ready
    frame; with ``realtime`` each frame is answered no earlier than one period after its
    capture (paced from the first capture time, discontinuities not slept through)."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        self.t_start = time.perf_counter()
        self.first_time: float | None = None
        self.prev_time: float | None = None
        self.bound = max_gap(rt.fps)

    def arrive(self, cap: Capture) -> None:
        """Before the frame's decision: the pacing's reference times."""
        rt = self.rt
        if self.first_time is None:
            self.first_time = cap.capture_time
        if rt.settings.realtime and self.prev_time is not None:
            gap = cap.capture_time - self.prev_time
            if abs(gap) > self.bound:  # paced one period after the frame before
                rt.discontinuity(cap, gap)
                self.first_time += gap - 1 / rt.fps
        self.prev_time = cap.capture_time

    def blocked(self, name: str) -> int:
        return self.rt.latency.blocked_frames(name)

    def dispatch(self, made: Decision, cap: Capture) -> float:
        """Run the detection now; returns the milliseconds it took (not the scheduler's)."""
        rt = self.rt
        dets, error, ms = rt._dispatch_sync(made.action, cap)
        made.latency_ms = ms
        if error != STOPPED:  # abandoned by the stop: no fault, no timing
            rt.stats.latency(rt.names[made.action], ms)
        if error == "timeout":
            made.error = error
            rt._fault(made.action, cap.index, "timeout", rt._timeout_detail(made.action))
        elif error:
            made.error = error
            if error != STOPPED:
                rt._fault(made.action, cap.index, error.split(":")[0], error)
        else:
            assert dets is not None
            made.result = Prediction(made.action, cap.index, dets)
            rt._pending = made
        return ms

    def collect(self, cap: Capture) -> Decision | None:
        """The pending decision whose result is usable from this frame, if any."""
        pending = self.rt._pending
        # >=: a frame number the source skipped (unreadable, dropped) must not stall it
        if pending is not None and ready_frame(pending.frame, pending.blocked) <= cap.index:
            self.rt._use(pending, cap.index)
            return pending
        return None

    def answer(self, cap: Capture) -> tuple[float, bool]:
        """The frame's emit time (its deadline), after the ``realtime`` pacing."""
        rt = self.rt
        if rt.settings.realtime:
            assert self.first_time is not None
            elapsed = time.perf_counter() - self.t_start
            wait = (cap.capture_time - self.first_time) + 1 / rt.fps - elapsed
            if wait > 0:
                wait_for(rt._stop, wait)
        return cap.capture_time + 1 / rt.fps, False

    def finish(self) -> None:
        """After the last frame: nothing is in flight on the device clock."""


class WallClock:
    """The wall clock: a worker thread runs the detection and its result is used from the
    first deadline it beats. Deadlines and emit times are seconds since the run started,
    the base of the sources' capture times (paced files, live readers); a frame is
    ``late`` when it is answered more than half a period after its deadline. A capture
    more than ``max_gap`` ahead of the clock (an unpaced source whose times jump) is a
    discontinuity: the clock is moved to it instead of sleeping."""

    def __init__(self, rt: Runtime) -> None:
        self.rt = rt
        rt._worker = Worker()
        self.period = 1 / rt.fps
        self.t0 = time.monotonic()
        self.bound = max_gap(rt.fps)
        self.last = -1  # the latest frame's index
        self.deadline = 0.0  # the latest frame's deadline (monotonic)
        self.started = 0.0  # when the pending detection was submitted

    def arrive(self, cap: Capture) -> None:
        """A frame is not there before its time: wait for it, or move the clock to it."""
        self.last = cap.index
        early = self.t0 + cap.capture_time - time.monotonic()
        if early > self.bound:  # a jump in an unpaced source's times: not slept through
            self.rt.discontinuity(cap, early)
            self.t0 -= early
        elif early > 0:  # a source that is not paced: a frame is not there before its time
            wait_for(self.rt._stop, early)
        # one period after its capture, or after now for a frame that came over a period late
        now = time.monotonic() - self.t0
        self.deadline = self.t0 + max(cap.capture_time, now - self.period) + self.period

    def blocked(self, name: str) -> int:
        return 0  # known when the result comes

    def dispatch(self, made: Decision, cap: Capture) -> float:
        """Submit the detection to the worker; returns 0 (the scheduler does not wait)."""
        rt = self.rt
        assert rt._worker is not None
        rt._ticket += 1
        rt._worker.submit(rt._ticket, made.action, rt._run_detector(made.action, cap))
        rt._pending, self.started = made, time.monotonic()
        return 0.0

    def collect(self, cap: Capture) -> Decision | None:
        """Wait for the pending result until this frame's deadline: the decision whose
        result is usable from this frame, if it came (a fault or a timeout: none)."""
        rt = self.rt
        pending = rt._pending
        if pending is None:
            return None
        assert rt._worker is not None
        got = rt._result(rt._worker, max(0.0, self.deadline - time.monotonic()))
        if got is None:
            if not rt._stop.is_set() and (
                time.monotonic() - self.started > rt.timeouts_s[pending.action]
            ):
                rt._timed_out(pending, cap.index)
                rt._pending = None
            return None
        rt._pending = None
        pending.blocked = cap.index - pending.frame
        if not rt._returned(pending, got[1], got[2], cap.index):
            return None
        rt._use(pending, cap.index)
        return pending

    def answer(self, cap: Capture) -> tuple[float, bool]:
        """The frame's emit time (now, since the start) and whether it is late."""
        now = time.monotonic()
        return now - self.t0, now > self.deadline + 0.5 * self.period

    def finish(self) -> None:
        """The source ended with a detection in flight: :meth:`Runtime._drain` it."""
        if self.rt._pending is not None:
            self.rt._drain(self.rt._pending, self.started, self.last)
            self.rt._pending = None


class Runtime:
    """Schedules a buffet over a stream of captures (see the module docstring): the
    per-frame logic is :meth:`step` (one capture in, its output out), whose timing is
    the clock's (:class:`DeviceClock`, :class:`WallClock`); :meth:`run` steps a stream."""

    def __init__(
        self,
        detectors: Sequence[Detector],
        policy: Policy,
        profile: LatencyProfile,
        fps: float,
        settings: RuntimeSettings = DEFAULT_SETTINGS,
        *,
        observation: str = "raster84",
        classes: int = 1,
        rank: Ranker | None = None,
        age_scale: float | None = None,
        sinks: Iterable[Sink] = (),
        keep_outputs: bool = False,
    ) -> None:
        if settings.clock not in ("device", "wall"):
            raise InputError(f"unknown clock {settings.clock!r}; use device or wall")
        self.detectors = list(detectors)
        self.names = [d.name for d in self.detectors]
        profile.require(self.names)
        self.settings = settings
        self.policy, self.profile, self.fps = policy, profile, float(fps)
        self.clock, self.realtime = settings.clock, settings.realtime
        self.latency = LatencyModel(
            profile, self.fps, settings.latency_mode, settings.quantile, seed=settings.seed
        )
        self.extrapolation = check_extrapolation(settings.extrapolation)
        self.observation, self.classes = observation, classes
        self._spec = parse_observation(observation) if observation != "none" else None
        self._check_channels()
        self._obs_buf = self._observation_buffer()
        #: the age feature's scale: the policy's recorded one, else the buffet's largest
        #: blocked frames + 1 at the profile's quantile (as BuffetEnv computes it)
        self.age_scale = (
            float(age_scale)
            if age_scale is not None
            else default_age_scale(profile, self.fps, self.names, settings.quantile)
        )
        #: 84x84 RGB of the latest decision frames (the motion feature's reference)
        self._rgb84_at: dict[int, U8] = {}
        #: the flow feature's reference: the 84x84 RGB of the frame handled before
        self._flow = self._spec is not None and "flow" in self._spec.features
        self._last_rgb84: U8 | None = None
        self._seen_rgb84: tuple[int, U8 | None] = (-1, None)  # the latest one _observe made
        self.sinks = list(sinks)
        self.rank = rank
        self.health = Health(len(self.detectors), settings.cooldown)
        #: per action: the timeout in seconds (``timeout_ms`` for every detector, or each
        #: one's default_timeout_ms), and whether it is the default (for the fault lines)
        self.timeouts_s = [
            (default_timeout_ms(profile, n) if settings.timeout_ms is None else settings.timeout_ms)
            / 1e3
            for n in self.names
        ]
        self._default_timeouts = settings.timeout_ms is None
        self.stats = Stats()
        #: the latest decisions (all of them with ``keep_outputs``)
        self.decisions: deque[Decision] = deque(maxlen=None if keep_outputs else 64)
        self.outputs: list[FrameOutput] = []
        self.keep_outputs = keep_outputs
        self.counter: Counter | None = None  # the source's skipped-frame counter
        self._init_scheduler()

    def _check_channels(self) -> None:
        """Refuse a policy that observes another number of channels than this buffet's."""
        meta = self.policy.meta if isinstance(self.policy, OnnxPolicy) else None
        want = meta.channels if meta is not None and self._spec is not None else None
        if self._spec is not None and want is not None:
            have = self._spec.channels(self.classes, len(self.detectors))
            if want != have:
                raise InputError(
                    f"{getattr(self.policy, 'path', 'the policy')}: observes {want} channels "
                    f"of {self.observation}, which for {self.classes} classes and "
                    f"{len(self.detectors)} detectors has {have} (a policy of another buffet "
                    "or class list)"
                )

    def _observation_buffer(self) -> U8 | None:
        """The (1, C, 84, 84) observation a decision draws into, reused: an ONNX policy
        keeps no observation, so its decisions allocate none (others get a new array)."""
        if self._spec is None or not isinstance(self.policy, OnnxPolicy):
            return None
        return self._new_observation()[None]

    def _new_observation(self) -> U8:
        """An unfilled (C, 84, 84) observation of the policy's kind."""
        assert self._spec is not None
        channels = self._spec.channels(self.classes, len(self.detectors))
        return np.empty((channels, 84, 84), np.uint8)

    def _init_scheduler(self) -> None:
        """The scheduler's state: the predictions carried, the detection in flight, the
        workers (and the hung ones, from the process's _ABANDONED), the stop."""
        #: the latest prediction usable, and the one before it (the velocity's)
        self._latest: Prediction | None = None
        self._before: Prediction | None = None
        #: the decision dispatched whose result is not usable yet
        self._pending: Decision | None = None
        #: the clock's strategy, made when the run starts (:meth:`begin`)
        self._timing: DeviceClock | WallClock | None = None
        #: workers abandoned with a detection that has not returned, by action: the
        #: action is masked until it returns (seeded from the process's _ABANDONED)
        self._hung: dict[int, Worker] = {}
        for a, d in enumerate(self.detectors):
            if (w := abandoned_worker(d)) is not None:
                self._hung[a] = w
        self._worker: Worker | None = None
        self._ticket = 0
        self._stop = threading.Event()
        #: say the first discontinuity on stderr (run() turns it off for comparisons)
        self.log = True

    # ------------------------------------------------------------------ helpers

    @property
    def hung(self) -> list[str]:
        """The detectors whose abandoned detection has not returned (masked until it
        does)."""
        self._forget_returned()
        return [self.names[a] for a in sorted(self._hung)]

    def _forget_returned(self) -> None:
        for a in [a for a, w in self._hung.items() if not w.running]:
            del self._hung[a]

    def _abandon(self, action: int, worker: Worker) -> None:
        """Leave ``worker`` to finish ``action``'s detection (it ends after it): the
        action is masked until the call returns."""
        worker.stop()
        if worker.running:
            self._hung[action] = worker
            with _ABANDONED_LOCK:
                _ABANDONED[id(self.detectors[action])] = (self.detectors[action], worker)

    def _timeout_detail(self, action: int) -> str:
        ms = self.timeouts_s[action] * 1e3
        rule = (
            f" (the default: {TIMEOUT_FACTOR:g}x its profile p99, at least "
            f"{TIMEOUT_FLOOR_MS:g} ms; --timeout-ms sets it)"
            if self._default_timeouts
            else ""
        )
        return f"timeout: no result within {ms:g} ms{rule}; masked until the call returns"

    def stop(self) -> None:
        """Ask the loop to finish after the current frame (signal handlers call this); a
        wait under way (detector, pacing, a live source sharing the event) wakes on it."""
        self._stop.set()

    @property
    def stop_event(self) -> threading.Event:
        """The event :meth:`stop` sets (sources and pacing wait on it too)."""
        return self._stop

    def discontinuity(self, cap: Capture, gap: float) -> None:
        """A jump of ``gap`` seconds in capture times before ``cap``, not slept through:
        counted, and the first one said on stderr."""
        self.stats.discontinuities += 1
        if self.stats.discontinuities == 1 and self.log:
            print(
                f"edge-buffet: the capture time jumps by {gap:+.6g} s before frame {cap.index} "
                f"(more than {max_gap(self.fps):g} s): a discontinuity, not slept through "
                "(later ones are counted in the summary, not said)",
                file=sys.stderr,
            )

    def _result(self, worker: Worker, timeout: float) -> Result | None:
        """The worker's next result within ``timeout`` seconds, or None (timed out, or the
        run was stopped: the wait looks at the stop every STOP_POLL_S)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            try:
                return worker.results.get(timeout=max(0.0, min(left, STOP_POLL_S)))
            except queue.Empty:
                if left <= STOP_POLL_S or self._stop.is_set():
                    return None

    def _allowed(self, cap: Capture) -> npt.NDArray[np.bool_]:
        """The actions that may run on ``cap``: healthy, not hung, and fed by it."""
        self._forget_returned()
        return self.health.ok(cap.index) & np.array(
            [
                a not in self._hung
                and (
                    (cap.frame is not None)
                    if getattr(d, "replays", False)
                    else d.modality in cap.images
                )
                for a, d in enumerate(self.detectors)
            ]
        )

    def _choose(self, cap: Capture, latest: Prediction | None) -> tuple[int, float]:
        """The action the policy picks for ``cap`` (-1: none is allowed), and the
        milliseconds the choice took."""
        t0 = time.perf_counter()
        allowed = self._allowed(cap)
        if not allowed.any():
            return -1, (time.perf_counter() - t0) * 1e3
        rgb = cap.images.get("rgb")
        mean = cap.mean_pixel  # the sources compute it from the RGB frame they read
        if not np.isfinite(mean) and rgb is not None:  # RGB from a second source
            mean = float(rgb.mean())
        obs = self._observe(cap, latest, rgb, mean) if self._spec is not None else None
        info: dict[str, float] = {"row": cap.index, "mean_pixel": mean}
        if self.rank is not None:
            order = self.rank(obs, info, allowed)
        else:
            order = [int(self.policy.act(obs, info))]
        if len(order) < len(self.detectors):
            order += [a for a in range(len(self.detectors)) if a not in order]
        action = next(a for a in order if allowed[a])
        return action, (time.perf_counter() - t0) * 1e3

    def _observe(
        self, cap: Capture, latest: Prediction | None, rgb: Image | None, mean: float
    ) -> U8:
        """The policy's observation of ``cap`` (its decision state from ``latest``)."""
        assert self._spec is not None
        age = 0 if latest is None else cap.index - latest.frame
        state = None
        rgb84 = cap.rgb84
        if self._spec.features:
            if self._spec.needs_images:
                rgb84 = self._frame_rgb84(cap)
            self._seen_rgb84 = (cap.index, rgb84)
            if rgb84 is not None and "motion" in self._spec.features:
                self._rgb84_at[cap.index] = rgb84
                for old in [f for f in self._rgb84_at if f < cap.index - 4 * self.age_scale]:
                    del self._rgb84_at[old]
            state = DecisionState(
                actions=len(self.detectors),
                age_scale=self.age_scale,
                prev_action=-1 if latest is None else latest.action,
                age=age,
                boxes=0 if latest is None else len(latest.dets),
                mean_pixel=mean,
                sharpness=(
                    self._frame_sharpness(cap) if "sharp" in self._spec.features else np.nan
                ),
                rgb84=rgb84,
                prev_rgb84=None if latest is None else self._rgb84_at.get(latest.frame),
                last_rgb84=self._last_rgb84,
            )
        spec = self._spec
        out = self._obs_buf[0] if self._obs_buf is not None else self._new_observation()
        dets = None if latest is None else latest.dets
        return write_observation(out, spec, rgb, dets, cap.size, self.classes, age, rgb84, state)

    def _fault(self, action: int, frame: int, kind: str, detail: str) -> None:
        self.health.fail(action, frame)
        self.stats.faults[kind] = self.stats.faults.get(kind, 0) + 1
        event = FaultEvent(
            frame=frame,
            detector=self.names[action],
            fault=kind,
            detail=detail,
            masked_until=int(self.health.until[action]),
        )
        self.stats.events.append(event)
        for s in self.sinks:
            s.event(event)

    def _run_detector(self, action: int, cap: Capture) -> Job:
        det = self.detectors[action]
        # a recorded detector replays the data set frame even where the source read the
        # images too (as _allowed says); any other takes its modality's image
        image = None if getattr(det, "replays", False) else cap.images.get(det.modality)
        target = cap.frame if image is None else image
        size = cap.size

        def job() -> Detections:
            return check_detections(det.detect(target), size)  # type: ignore[arg-type]

        return job

    def _dispatch_sync(self, action: int, cap: Capture) -> tuple[Detections | None, str, float]:
        """Device clock: run the detection now (on the worker, under the timeout)."""
        if self._worker is None:
            self._worker = Worker()
        self._ticket += 1
        self._worker.submit(self._ticket, action, self._run_detector(action, cap))
        t0 = time.perf_counter()
        got = self._result(self._worker, self.timeouts_s[action])
        if got is None:
            self._abandon(action, self._worker)
            self._worker = None  # abandoned: a fresh worker takes the next job
            if self._stop.is_set():
                return None, STOPPED, (time.perf_counter() - t0) * 1e3
            return None, "timeout", self.timeouts_s[action] * 1e3
        _, out, ms = got
        if isinstance(out, Exception):
            return None, describe_fault(out)[1], ms
        return out, "", ms

    # --------------------------------------------------------------------- loop

    def begin(self) -> None:
        """Start the run: the sinks' :meth:`Sink.start`, then the clock (its reference
        times; the wall clock's worker). :meth:`step` calls it if it was not."""
        self._latest = self._before = self._pending = None  # a run starts afresh
        self._last_rgb84, self._seen_rgb84 = None, (-1, None)
        for s in self.sinks:
            s.start(self)
        self._timing = DeviceClock(self) if self.clock == "device" else WallClock(self)

    def step(self, cap: Capture) -> FrameOutput:
        """One frame, on the clock's time: a decision when the device is free (the
        detection dispatched), the result that became usable by this frame's deadline,
        then the frame's output (handed to the sinks, and returned)."""
        if self._timing is None:
            self.begin()
        timing = self._timing
        assert timing is not None
        timing.arrive(cap)
        tick = time.perf_counter()
        made = None
        blocking_ms = 0.0
        if self._pending is None:
            made = self._decide(cap, timing)
            if made is not None:
                blocking_ms = timing.dispatch(made, cap)
        self.stats.overhead_ms.append((time.perf_counter() - tick) * 1e3 - blocking_ms)
        ready = timing.collect(cap)
        emit_time, late = timing.answer(cap)
        if self._flow:
            self._remember_frame(cap)
        return self._emit(cap, made, ready, emit_time, late)

    def _remember_frame(self, cap: Capture) -> None:
        """The flow feature: keep this frame's 84x84 RGB for the next frame's decision
        (the one a decision here already made, else made now)."""
        index, rgb84 = self._seen_rgb84
        self._last_rgb84 = rgb84 if index == cap.index else self._frame_rgb84(cap)

    @staticmethod
    def _frame_sharpness(cap: Capture) -> float:
        """``cap``'s sharpness: the source's, else measured on its RGB frame (NaN
        without one)."""
        if np.isfinite(cap.sharpness):
            return cap.sharpness
        rgb = cap.images.get("rgb")
        return float("nan") if rgb is None else sharpness(rgb)

    @staticmethod
    def _frame_rgb84(cap: Capture) -> U8 | None:
        """``cap``'s 84x84 RGB observation: the source's, else made from its RGB frame
        (None without one)."""
        if cap.rgb84 is not None:
            return cap.rgb84
        rgb = cap.images.get("rgb")
        return None if rgb is None else observation(rgb)

    def end(self) -> None:
        """End the run: a detection in flight when the source ended is waited for
        (the wall clock), one still under way is abandoned, and the sinks are closed."""
        try:
            if self._timing is not None:
                self._timing.finish()
        finally:
            self._release()

    def _release(self) -> None:
        """Abandon a detection still under way, stop the worker, close the sinks."""
        if self._worker is not None:  # a detection still under way is abandoned
            action = self._worker.action
            if action is not None:
                self._abandon(action, self._worker)
            self._worker.stop()
            self._worker = None
        self._timing = None  # a later step begins a new run
        for s in self.sinks:
            s.close()

    def run(self, captures: Iterable[Capture]) -> None:
        """Process every capture; returns when the source ends or :meth:`stop` is called
        (a :class:`Source` passed here waits on this runtime's stop)."""
        if isinstance(captures, Source):
            captures.link_stop(self._stop)
        self.begin()
        try:
            for cap in captures:
                self.step(cap)
                if self._stop.is_set():
                    break
            assert self._timing is not None
            self._timing.finish()
        finally:
            self._release()

    def _use(self, decision: Decision, frame: int) -> None:
        """``decision``'s result is usable from ``frame`` on: the latest prediction."""
        decision.used_from = frame
        assert decision.result is not None
        self._before, self._latest = self._latest, decision.result
        self._pending = None

    def _emit(
        self,
        cap: Capture,
        made: Decision | None,
        ready: Decision | None,
        emit_time: float,
        late: bool,
    ) -> FrameOutput:
        latest = self._latest
        dets = carry(self.extrapolation, latest, self._before, cap.index, cap.size)
        out = FrameOutput(
            cap.index,
            cap.capture_time,
            emit_time,
            dets,
            latest,
            None if made is None else made.action,
            None if made is None else made.blocked,
            late,
            capture=cap,
            detector=None if latest is None else self.names[latest.action],
            decision_name=None if made is None else self.names[made.action],
            dispatched=made,
            ready=ready,
        )
        self.stats.frames += 1
        self.stats.deadline_misses += int(late)
        if self.keep_outputs:
            self.outputs.append(out)
        for s in self.sinks:
            s.append(out)
        return out

    def _decide(self, cap: Capture, timing: DeviceClock | WallClock) -> Decision | None:
        action, policy_ms = self._choose(cap, self._latest)
        self.stats.policy_ms.append(policy_ms)
        if action < 0:
            return None
        d = Decision(cap.index, action, timing.blocked(self.names[action]), 0.0, policy_ms)
        self.decisions.append(d)
        self.stats.decisions += 1
        self.stats.usage[action] = self.stats.usage.get(action, 0) + 1
        return d

    def _drain(self, pending: Decision, started: float, last: int) -> None:
        """The source ended with ``pending`` in flight: wait for it within its timeout (the
        paper accounting still credits its own frame), timing it and counting its fault
        like any other call; ``last`` is the last frame's index. A stopped run does not
        wait: a result already there is still taken, none is no fault ("unfinished")."""
        worker = self._worker
        assert worker is not None
        stopped = self._stop.is_set()
        limit = self.timeouts_s[pending.action]
        left = limit - (time.monotonic() - started)
        got = self._result(worker, 0.0 if stopped else max(0.0, left))
        if got is None:
            if stopped or self._stop.is_set():
                pending.error = pending.error or "unfinished"
            else:
                self._timed_out(pending, last)
            return
        self._returned(pending, got[1], got[2], last)

    def _timed_out(self, pending: Decision, frame: int) -> None:
        """``pending`` overran its timeout (seen on ``frame``): timed at the timeout,
        counted as a fault, its worker abandoned to the call and a fresh one started."""
        assert self._worker is not None
        limit = self.timeouts_s[pending.action]
        pending.error, pending.latency_ms = "timeout", limit * 1e3
        self.stats.latency(self.names[pending.action], pending.latency_ms)
        self._fault(pending.action, frame, "timeout", self._timeout_detail(pending.action))
        self._abandon(pending.action, self._worker)
        self._worker = Worker()

    def _returned(
        self, pending: Decision, out: Detections | Exception, ms: float, frame: int
    ) -> bool:
        """``pending``'s call returned ``out`` after ``ms`` (seen on ``frame``): timed, and
        either its result kept (True) or its exception counted as a fault (False)."""
        pending.latency_ms = ms
        self.stats.latency(self.names[pending.action], ms)
        if isinstance(out, Exception):
            kind, pending.error = describe_fault(out)
            self._fault(pending.action, frame, kind, pending.error)
            return False
        pending.result = Prediction(pending.action, pending.frame, out)
        return True
