"""``edge-buffet run``: the buffet on a live stream (runtime dependencies only, no torch).

:func:`make_policy` turns a ``--policy`` value into a policy, :func:`summarize` reports a
run (its per-frame AP from :class:`~edge_buffet.stream.score.Scorer`), and
:func:`run` wires a source, a portfolio, a policy, a profile and the outputs together.

Before the first frame :func:`run` refuses (one-line :class:`InputError`) a policy or
buffet that cannot act on the source (:func:`check_fit`): a policy that names a detector
whose modality the source lacks, a buffet none of whose detectors the source can feed, a
``--modality-source`` of another frame size. With ``allow_fallback`` it runs the fallback
instead (the policy's next detector the source can feed; every frame answered empty;
the modality's frames scaled) and says so on stderr and in the summary (``"fallback"``).

Exit statuses of ``edge-buffet run`` (see :data:`EXIT_SOURCE_LOST`): 0 for a run that
ended (the source's end, ``--frames``, or a SIGINT/SIGTERM it handled), 2 for bad input
(before the first frame), 3 for a live source lost mid-run, 130 for a second signal.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable, Collection, Generator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, TypedDict

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError, brief, suggest
from edge_buffet.core.latency import LatencyProfile
from edge_buffet.detectors.base import Detector
from edge_buffet.stream.dispatch import (
    DEFAULT_SETTINGS,
    Decision,
    FrameOutput,
    Prediction,
    Ranker,
    Runtime,
    RuntimeSettings,
    Sink,
)
from edge_buffet.stream.observe import U8, parse_observation
from edge_buffet.stream.policies import Policy
from edge_buffet.stream.score import Scorer
from edge_buffet.stream.sources import (
    Capture,
    MergedSource,
    Reconnect,
    Source,
    SourceInfo,
    SourceLoss,
    TableSource,
    open_source,
    paced,
)

if TYPE_CHECKING:
    from typing_extensions import Unpack

    from edge_buffet.stream.sinks import RunFolder

#: a signal handler, as :func:`signal.signal` takes and returns it
_Handler = Callable[[int, FrameType | None], object] | int | signal.Handlers | None

__all__ = [
    "Capture",
    "Decision",
    "FrameOutput",
    "Prediction",
    "Runtime",
    "RuntimeSettings",
    "Scorer",
    "Sink",
    "Source",
    "can_feed",
    "check_fit",
    "check_outputs",
    "make_policy",
    "open_source",
    "run",
    "summarize",
]

POLICY_HELP = (
    "a policy ONNX file, best:A.onnx[,B.onnx...] (the best of them and the single detectors "
    "by their recorded validation AP), single:NAME, random[:SEED], alternating, "
    "lighting:DARK,BRIGHT[,THRESHOLD]"
)

#: ``edge-buffet run``'s exit status when a live source was lost mid-run (its reader
#: failed, or the stream ended without being asked to): the summary has "source_lost"
EXIT_SOURCE_LOST = 3


#: per-setting mean per-frame AP, per accounting (a summary's ``frame_ap``)
FrameAp = dict[str, dict[str, float]]


class Percentiles(TypedDict, total=False):
    p50: float
    p99: float


class LostEntry(TypedDict, total=False):
    """The summary's ``source_lost``."""

    time: float
    frames: int
    error: str


class ReconnectEntry(TypedDict, total=False):
    """One of the summary's ``reconnects``: after ``frame`` frames, ``lost_s`` seconds
    without frames, about ``missed`` frames the source sent meanwhile, on try ``tries``."""

    frame: int
    lost_s: float
    missed: int
    tries: int
    error: str


class RunSummary(TypedDict, total=False):
    """A run's summary (``summary.json``): :func:`summarize`'s counts, then how the run
    went (:func:`run`), then what :func:`~edge_buffet.stream.config.run_config` adds."""

    source: str
    clock: str
    profile: str
    latency_mode: str
    fps: float
    extrapolation: str
    detectors: list[str]
    frames: int
    outputs: int
    dropped: int
    unreadable: int
    deadline_misses: int
    decisions: int
    usage: dict[str, float]
    policy_ms: Percentiles
    scheduler_ms: Percentiles
    detector_ms: dict[str, Percentiles]
    faults: dict[str, int]
    discontinuities: int
    flushed: int
    reconnects: list[ReconnectEntry]
    missed: int
    frame_ap: FrameAp
    wall_s: float
    stopped_early: bool
    stopped_by: str
    interrupted: str
    source_lost: LostEntry
    ended_early: str
    fallback: str
    complete: bool
    error: str
    video: dict[str, object]
    mot: str
    coco: str
    policy: str
    singles: dict[str, FrameAp]


class StreamOptions(TypedDict, total=False):
    """What :func:`run` and :func:`compare_singles` read of the stream besides the
    runtime's settings."""

    fps: float | None
    class_names: tuple[str, ...] | None
    limit: int | None
    allow_fallback: bool


@dataclass
class PolicyChoice:
    policy: Policy
    observation: str  # what the policy looks at: rgb84, raster84, both or none
    #: actions in preference order for an observation (masking takes the next one)
    rank: Ranker | None = None
    #: the age feature's scale the policy was trained with (None: the buffet's own)
    age_scale: float | None = None
    #: a line for the user (the pick of --policy best, a policy that lost on validation)
    note: str | None = None
    #: the detectors (actions) the policy names and relies on (single:NAME, lighting:A,B)
    named: tuple[int, ...] = ()
    #: the --policy value it was made from (for messages)
    spec: str = ""


def make_policy(
    spec: str, names: Sequence[str], seed: int = 0, providers: Sequence[str] = ("cpu",)
) -> PolicyChoice:
    """A policy from ``--policy``: an exported ONNX policy (run on ``providers``, the
    detectors' by default in ``run``) or a baseline by name."""
    names = list(names)
    kind, _, arg = spec.partition(":")
    if kind == "best":
        return _best_policy(spec, arg, names, seed, providers)
    if spec.endswith(".onnx") or Path(spec).is_file():
        return _onnx_policy(spec, names, providers)
    if kind == "single" and arg:
        return _single_policy(spec, arg, names)
    if kind == "random":
        return _random_policy(spec, arg, names, seed)
    if kind == "alternating" and not arg:
        return _alternating_policy(spec, names)
    if kind == "lighting" and arg:
        return _lighting_policy(spec, arg, names)
    raise InputError(f"unknown --policy {spec!r}: use {POLICY_HELP}")


def _detector_index(spec: str, name: str, names: list[str]) -> int:
    """The action of the detector ``name`` that ``--policy spec`` names (else an
    :class:`InputError` with the buffet's detectors)."""
    if name not in names:
        raise InputError(
            f"--policy {spec}: no detector {name!r} in the buffet{suggest(name, names)}; "
            f"detectors: {', '.join(names)}"
        )
    return names.index(name)


def _best_policy(
    spec: str, arg: str, names: list[str], seed: int, providers: Sequence[str]
) -> PolicyChoice:
    """``best:A.onnx[,B.onnx...]``: the best of those policies and the single detectors by
    their recorded validation AP, with the pick as its note."""
    from edge_buffet.stream.policies import pick_best

    chosen, _, line = pick_best([a for a in arg.split(",") if a], names)
    choice = make_policy(chosen, names, seed, providers)
    choice.note = line
    choice.spec = f"{spec} (picked {chosen})"
    return choice


def _onnx_policy(spec: str, names: list[str], providers: Sequence[str]) -> PolicyChoice:
    """An exported ONNX policy (warmed up before the first frame) that ranks the actions by
    its Q-values; its note warns when it lost to a single detector on validation, or when
    a half-precision policy made for a GPU runs on the CPU."""
    from edge_buffet.stream.policies import OnnxPolicy, lost_on_validation

    pol = OnnxPolicy(spec, names, providers=providers)
    channels = pol.meta.channels or 3
    pol.q_values(np.zeros((channels, 84, 84), np.uint8))  # warm up before the first frame

    def rank(obs: U8 | None, info: dict[str, float], allowed: npt.NDArray[np.bool_]) -> list[int]:
        assert obs is not None  # an ONNX policy always observes
        q = pol.q_values(obs)
        return [int(a) for a in np.argsort(-q, kind="stable")]

    scale = pol.meta.age_scale
    loser = lost_on_validation(pol.meta)
    note = (
        f"warning: {spec} lost to {loser} alone on its own validation sequences "
        f"({pol.meta.val_ap or 0.0:.4f} < {pol.meta.val_singles[loser]:.4f}); "
        f"--policy single:{loser} or best:{spec} would do better there"
        if loser
        else None
    )
    runs_on = pol.session.active[0] if pol.session.active else "CPUExecutionProvider"
    if pol.meta.text("provider", "") == "gpu" and runs_on == "CPUExecutionProvider":
        gpu = (
            f"warning: {spec} is a {pol.meta.text('precision', 'fp16')} policy for GPU "
            "providers and runs on the CPU here (slowly): give --providers cuda,cpu or "
            "export it in fp32"
        )
        note = f"{note}; {gpu}" if note else gpu
    return PolicyChoice(pol, pol.observation, rank, scale, note, spec=spec)


def _single_policy(spec: str, arg: str, names: list[str]) -> PolicyChoice:
    """``single:NAME``: that detector on every frame."""
    from edge_buffet.stream.policies import SinglePolicy

    i = _detector_index(spec, arg, names)
    return PolicyChoice(SinglePolicy(i, arg), "none", named=(i,), spec=spec)


def _random_policy(spec: str, arg: str, names: list[str], seed: int) -> PolicyChoice:
    """``random[:SEED]``: a detector at random per decision (the run's seed by default)."""
    from edge_buffet.stream.policies import RandomPolicy

    try:
        number = int(arg, 10) if arg else seed
    except ValueError:
        number = -1
    if not 0 <= number <= 2**63 - 1 or not (arg.isascii() or not arg):
        raise InputError(
            f"--policy {brief(spec)}: random:SEED takes a seed in [0, 2**63 - 1], "
            f"got {brief(arg)!r}"
        )
    policy = RandomPolicy(range(len(names)), number)
    return PolicyChoice(policy, "none", spec=spec)


def _alternating_policy(spec: str, names: list[str]) -> PolicyChoice:
    """``alternating``: the detectors in turn."""
    from edge_buffet.stream.policies import AlternatingPolicy

    return PolicyChoice(AlternatingPolicy(range(len(names))), "none", spec=spec)


def _lighting_policy(spec: str, arg: str, names: list[str]) -> PolicyChoice:
    """``lighting:DARK,BRIGHT[,THRESHOLD]``: DARK below the mean pixel value THRESHOLD
    (85 by default), BRIGHT otherwise."""
    from edge_buffet.stream.policies import LightingPolicy

    parts = arg.split(",")
    if len(parts) not in (2, 3):
        raise InputError(f"--policy {spec}: use lighting:DARK,BRIGHT[,THRESHOLD]")
    try:
        threshold = float(parts[2]) if len(parts) == 3 else 85.0
    except ValueError:
        threshold = math.nan
    if not 0.0 <= threshold <= 255.0:  # a mean pixel value; nan fails too
        raise InputError(
            f"--policy {spec}: the threshold must be a mean pixel value in 0..255, got {parts[2]!r}"
        )
    dark, bright = _detector_index(spec, parts[0], names), _detector_index(spec, parts[1], names)
    return PolicyChoice(
        LightingPolicy(dark, bright, threshold),
        "none",
        named=tuple(dict.fromkeys((dark, bright))),
        spec=spec,
    )


# ---------------------------------------------------------------------------- summary


def summarize(rt: Runtime, source: Source, scorer: Scorer | None = None) -> RunSummary:
    """The run's summary: counts, usage, overheads, faults, and per-frame AP in both
    accountings when the source has ground truth (from ``scorer``)."""
    usage = np.array([rt.stats.usage.get(i, 0) for i in range(len(rt.names))])

    def pct(values: Collection[float]) -> Percentiles:
        if not values:
            return {}
        p50, p99 = np.percentile(np.asarray(values), [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}

    doc: RunSummary = {
        "source": source.info.name,
        "clock": rt.clock,
        "profile": rt.profile.name,
        "latency_mode": rt.latency.mode,
        "fps": rt.fps,
        "extrapolation": rt.extrapolation,
        "detectors": rt.names,
        "frames": rt.stats.frames + source.counter.dropped + source.counter.unreadable,
        "outputs": rt.stats.frames,
        "dropped": source.counter.dropped,
        "unreadable": source.counter.unreadable,
        "deadline_misses": rt.stats.deadline_misses,
        "decisions": rt.stats.decisions,
        "usage": {
            n: round(float(u / max(1, usage.sum())), 4)
            for n, u in zip(rt.names, usage, strict=True)
        },
        "policy_ms": pct(rt.stats.policy_ms),
        "scheduler_ms": pct(rt.stats.overhead_ms),
        "detector_ms": {n: pct(v) for n, v in rt.stats.latency_ms.items()},
        "faults": dict(rt.stats.faults),
        "discontinuities": rt.stats.discontinuities,
    }
    if source.info.live:  # what the live reader skipped: a stale start, reconnects
        doc["flushed"] = source.counter.flushed
        doc["reconnects"] = [_reconnect_entry(r) for r in source.counter.reconnects]
        doc["missed"] = sum(r.missed for r in source.counter.reconnects)
    ap = scorer.result() if scorer is not None else None
    if ap is not None:
        doc["frame_ap"] = ap
    return doc


def _reconnect_entry(r: Reconnect) -> ReconnectEntry:
    entry = ReconnectEntry(frame=r.frame, lost_s=r.lost_s, missed=r.missed, tries=r.tries)
    if r.error:
        entry["error"] = r.error
    return entry


def format_summary(doc: RunSummary) -> str:
    lines = [
        f"{doc['outputs']} outputs for {doc['frames']} frames of {doc['source']} "
        f"({doc['clock']} clock, profile {doc['profile']}, {doc['extrapolation']} extrapolation)",
        f"decisions {doc['decisions']}; usage "
        + ", ".join(f"{n} {100 * u:.0f}%" for n, u in doc["usage"].items()),
        f"dropped {doc['dropped']}, unreadable {doc['unreadable']}, deadline misses "
        f"{doc['deadline_misses']}, faults {sum(doc['faults'].values())}"
        + (
            f" ({', '.join(f'{k} {v}' for k, v in doc['faults'].items())})" if doc["faults"] else ""
        ),
    ]
    if doc.get("discontinuities"):
        lines.append(
            f"{doc['discontinuities']} discontinuities in the capture times (not slept through)"
        )
    if doc.get("flushed"):
        lines.append(
            f"{doc['flushed']} frames the live source had buffered before frame 0 were skipped"
        )
    if doc.get("reconnects"):
        gone = sum(r["lost_s"] for r in doc["reconnects"])
        lines.append(
            f"reconnected {len(doc['reconnects'])} times: {gone:.1f} s without frames, "
            f"about {doc.get('missed', 0)} frames missed"
        )
    if doc.get("fallback"):
        lines.append(f"fallback (--allow-fallback): {doc['fallback']}")
    if doc.get("source_lost"):
        lost = doc["source_lost"]
        lines.append(
            f"SOURCE LOST after {lost['frames']} frames ({lost['time']:.1f} s)"
            + (f": {lost['error']}" if lost.get("error") else "")
        )
    if doc.get("ended_early"):
        lines.append(f"ended early: {doc['ended_early']}")
    if doc.get("stopped_by"):
        lines.append(
            f"stopped by {doc['stopped_by']}"
            + (" (then a second signal: ended at once)" if doc.get("interrupted") else "")
        )
    if doc["policy_ms"]:
        lines.append(
            f"policy {doc['policy_ms']['p50']:.2f} / {doc['policy_ms']['p99']:.2f} ms, "
            f"scheduler {doc['scheduler_ms']['p50']:.2f} / {doc['scheduler_ms']['p99']:.2f} ms "
            "per frame (p50 / p99)"
        )
    for accounting, vals in doc.get("frame_ap", {}).items():
        lines.append(
            f"mean per-frame AP, {accounting} accounting: "
            + ", ".join(f"{s} {v:.3f}" for s, v in vals.items())
        )
    return "\n".join(lines)


# -------------------------------------------------------------------------------- run


def check_outputs(
    out_dir: Path,
    *,
    mot: Path | None = None,
    coco: Path | None = None,
    video: Path | None = None,
    overwrite: bool = False,
) -> None:
    """Check a run's outputs before anything is read or written (what :func:`run` checks
    first; the CLI calls it before it opens the source): a one-line :class:`InputError` for
    a folder or file that cannot be written, two outputs on one file, an unknown video
    format, or an earlier run's outputs without ``overwrite``."""
    from edge_buffet.stream.sinks import RunFolder

    RunFolder(out_dir, mot=mot, coco=coco, video=video, overwrite=overwrite)


def can_feed(detector: Detector, info: SourceInfo) -> bool:
    """Whether a source (its :class:`~edge_buffet.stream.sources.SourceInfo`) gives
    ``detector`` its input: a recorded detector replays data set frames, any other needs
    its modality."""
    if getattr(detector, "replays", False):
        return bool(info.dataset_frames)
    return detector.modality in info.modalities


def _takes(detector: Detector) -> str:
    return (
        "a data set's frames (a recorded detector)"
        if getattr(detector, "replays", False)
        else str(detector.modality)
    )


def check_fit(
    source: Source,
    detectors: Sequence[Detector],
    choice: PolicyChoice,
    allow_fallback: bool = False,
) -> list[str]:
    """Whether the buffet and the policy can act on ``source``, before the first frame: a
    one-line :class:`InputError` for a buffet none of whose detectors the source can feed,
    a policy that names a detector the source cannot feed (``single:NAME``,
    ``lighting:DARK,BRIGHT``), or a :class:`MergedSource` whose declared frame sizes
    differ. With ``allow_fallback`` each is a note instead (returned; the run says them)
    and the fallback runs: the masking takes the first detector the source can feed,
    every frame is answered empty, the modality's frames are scaled to the main source's
    size (``source.resize``)."""
    info = source.info
    names = [d.name for d in detectors]
    have = ", ".join(info.modalities) or "no images"
    usable = [i for i, d in enumerate(detectors) if can_feed(d, info)]
    notes: list[str] = []

    def refuse(problem: str, fix: str, fallback: str) -> None:
        if not allow_fallback:
            raise InputError(f"{problem}; {fix}, or --allow-fallback to run anyway ({fallback})")
        notes.append(f"{problem}: {fallback}")

    if not usable:
        takes = ", ".join(f"{d.name} {_takes(d)}" for d in detectors)
        refuse(
            f"no detector of the buffet can run on {info.name}: it has {have}; the detectors "
            f"take: {takes}",
            "give a source with their modality (--modality-source MODALITY=SOURCE adds one)",
            "every frame answered with no boxes",
        )
    else:
        for a in choice.named:
            if a in usable:
                continue
            refuse(
                f"--policy {choice.spec or names[a]}: {names[a]} takes {_takes(detectors[a])}, "
                f"which {info.name} does not have (it has {have})",
                f"choose a detector it can feed ({', '.join(names[i] for i in usable)})",
                f"{names[usable[0]]} runs where the policy picks {names[a]}",
            )
    if isinstance(source, MergedSource):
        for m, got, main in source.size_mismatches():
            refuse(
                f"--modality-source {m}: its frames are {got[0]}x{got[1]}, the main source's "
                f"{main[0]}x{main[1]} (boxes on {m} would be in another frame's pixels)",
                "give frames of one size",
                f"{m} frames scaled to {main[0]}x{main[1]}",
            )
        source.resize = allow_fallback  # sizes not declared: checked (or scaled) per frame
    return notes


def run(
    source: Source,
    detectors: Sequence[Detector],
    choice: PolicyChoice,
    profile: LatencyProfile,
    out_dir: Path,
    settings: RuntimeSettings = DEFAULT_SETTINGS,
    *,
    fps: float | None = None,
    mot: Path | None = None,
    coco: Path | None = None,
    video: Path | None = None,
    console: bool = True,
    class_names: tuple[str, ...] | None = None,
    classes: int | None = None,
    limit: int | None = None,
    overwrite: bool = False,
    finish: bool = True,
    sinks: Sequence[Sink] = (),
    allow_fallback: bool = False,
    log: bool = True,
) -> RunSummary:
    """Run the buffet over ``source`` as ``settings`` say; writes ``out_dir``/frames.jsonl
    and summary.json (plus the optional outputs) and returns the summary.

    The run owns ``out_dir`` (see :class:`~edge_buffet.stream.sinks.RunFolder`): every
    output is checked before the first frame (an earlier run's outputs are refused unless
    ``overwrite``, which removes exactly them), a ``RUNNING`` marker stays while the run
    goes, and the summary is written at the end, ``"complete": false`` when the run was
    stopped (a signal, :meth:`Runtime.stop`), failed, lost its live source
    (``"source_lost"``) or ran out of a ``--modality-source`` (``"ended_early"``), then the
    marker is removed. With ``finish=False`` the run's end (stopped or not) leaves both to
    the caller (:func:`~edge_buffet.stream.sinks.finish_run`); a run that raises still
    finishes itself. Extra ``sinks`` get every frame too (after the files, before the
    scorer). :func:`check_fit` first refuses a buffet or policy that cannot act on the
    source (``allow_fallback``: runs the fallback, noted in ``"fallback"``).

    SIGINT/SIGTERM stop the run after the current frame (``"stopped_by"``), a second one
    where it is stuck (``"interrupted"``; see :class:`_RunLifecycle`). ``log``: say the
    fallbacks, the first discontinuity and a lost source on stderr."""
    from edge_buffet.stream.sinks import ConsoleSink, RunFolder

    folder = RunFolder(out_dir, mot=mot, coco=coco, video=video, overwrite=overwrite)
    notes = _check_source(source, detectors, choice, video, allow_fallback)
    rate = fps or source.info.fps
    names = class_names or (source.info.classes.names if source.info.classes else None)
    n_classes = classes or (len(names) if names else 1)
    rt = _runtime(source, detectors, choice, profile, rate, settings, n_classes, log)
    if log:
        _say_fallbacks(source, notes)
    folder.claim()  # from here on the folder is this run's
    files = _open_files(folder, names, rate, mot=mot, coco=coco, video=video)
    scorer = Scorer(settings.extrapolation)
    shown = [ConsoleSink(rt.stats, rt.names, rt.counter)] if console else []
    rt.sinks = [*files, *shown, *sinks, scorer]
    stream = _frames(source, rt, rate, limit, settings.clock == "wall" and not source.info.live)
    with _RunLifecycle(rt, source, scorer, files, notes) as life:
        # the handlers stay until the summary is written: a signal then cannot lose it
        life.drive(stream, folder)
        return life.conclude(folder, finish=finish, log=log)


def _check_source(
    source: Source,
    detectors: Sequence[Detector],
    choice: PolicyChoice,
    video: Path | None,
    allow_fallback: bool,
) -> list[str]:
    """Check the run against its source before the first frame: refuse (one-line
    :class:`InputError`) a policy that looks at the RGB frame of a source without one,
    ``--video`` for a source with no images to draw on, then :func:`check_fit` (its
    fallback notes are returned)."""
    if (
        choice.observation != "none"
        and parse_observation(choice.observation).needs_images
        and not ({"rgb", "rgb84"} & set(source.info.modalities))
    ):
        raise InputError(
            f"the policy looks at the RGB frame ({choice.observation}), the source "
            f"{source.info.name} has none (modalities: {', '.join(source.info.modalities) or 'none'})"
        )
    reads_sharp = (
        choice.observation != "none" and "sharp" in parse_observation(choice.observation).features
    )
    if reads_sharp and isinstance(source, TableSource):
        q = source.seq
        source.table.require_sharpness(
            np.arange(q.start, q.start + q.length),
            f"the policy reads 'sharp' ({choice.observation})",
            f"the table of {source.info.name}",
        )
    if video and not set(source.info.modalities) - {"rgb84"}:
        raise InputError(
            f"--video {video}: the source {source.info.name} has no images to draw the boxes on"
        )
    return check_fit(source, detectors, choice, allow_fallback)


def _runtime(
    source: Source,
    detectors: Sequence[Detector],
    choice: PolicyChoice,
    profile: LatencyProfile,
    rate: float,
    settings: RuntimeSettings,
    classes: int,
    log: bool,
) -> Runtime:
    """The run's :class:`Runtime` for the policy ``choice``, counting with the source's
    counter (``log``: it says the first discontinuity); a live source's wait wakes on its
    stop."""
    rt = Runtime(
        detectors,
        choice.policy,
        profile,
        rate,
        settings,
        observation=choice.observation,
        classes=classes,
        rank=choice.rank,
        age_scale=choice.age_scale,
    )
    rt.counter = source.counter
    rt.log = log
    source.link_stop(rt.stop_event)  # a live source's wait wakes on the run's stop
    return rt


def _say_fallbacks(source: Source, notes: Sequence[str]) -> None:
    """Say on stderr the fallbacks :func:`check_fit` chose and each ``--modality-source``
    shorter than the main source (the run ends after it)."""
    for note in notes:
        print(f"edge-buffet: fallback (--allow-fallback): {note}", file=sys.stderr)
    if isinstance(source, MergedSource):
        for m, s in source.extra.items():
            if source.info.frames and s.info.frames and s.info.frames < source.info.frames:
                print(
                    f"edge-buffet: warning: --modality-source {m} has {s.info.frames} frames, "
                    f"the main source {source.info.frames}: the run ends after "
                    f"{s.info.frames}",
                    file=sys.stderr,
                )


def _open_files(
    folder: RunFolder,
    names: tuple[str, ...] | None,
    rate: float,
    *,
    mot: Path | None,
    coco: Path | None,
    video: Path | None,
) -> list[Sink]:
    """The run's file sinks (frames.jsonl, then the optional MOT, COCO and video outputs);
    if one cannot be opened, those opened are discarded and the folder abandoned."""
    from edge_buffet.stream.sinks import CocoSink, JsonlSink, MotSink, VideoSink

    files: list[Sink] = []
    try:
        files.append(JsonlSink(folder.frames, names))
        if mot:
            files.append(MotSink(mot))
        if coco:
            files.append(CocoSink(coco))
        if video:
            files.append(VideoSink(video, rate))
    except BaseException:
        for sink in files:
            sink.discard()
        folder.abandon()
        raise
    return files


def _frames(
    source: Source, rt: Runtime, rate: float, limit: int | None, pace: bool
) -> Generator[Capture, None, None]:
    """The source's frames, at most ``limit``, paced to ``rate`` when ``pace`` (a recorded
    source on the wall clock); the source's reader is closed when the stream ends."""
    base = iter(source)
    it = base
    if limit:
        import itertools

        it = itertools.islice(it, limit)
    if pace:
        it = paced(it, rate, source.counter, rt.stop_event, rt.discontinuity)
    try:
        yield from it
    finally:  # a live reader ends now (not when garbage collected): --frames is no loss
        close = getattr(base, "close", None)
        if close is not None:
            close()


class _RunLifecycle:
    """A run's signal handling and summary (what :func:`run` does around
    :meth:`Runtime.run`): a context manager that installs the SIGINT/SIGTERM handlers (in
    the main thread) and starts the run's clocks, and restores the handlers on exit.

    The first signal stops the run after the current frame; a second one, while the run
    goes, raises :class:`KeyboardInterrupt` where it is stuck (``interrupted``); once the
    summary is being written (``finishing``) a signal only counts."""

    def __init__(
        self,
        rt: Runtime,
        source: Source,
        scorer: Scorer,
        files: Sequence[Sink],
        notes: Sequence[str],
    ) -> None:
        """The run's pieces the summary reads (``notes``: :func:`check_fit`'s fallbacks)."""
        self.rt, self.source, self.scorer = rt, source, scorer
        self.files, self.notes = files, notes
        self.signals: list[str] = []  # the signals the run got, in order
        #: the loop is over, the summary is being written (a signal only counts)
        self.finishing = False
        #: a second signal ended the run where it was stuck
        self.interrupted = False
        self.previous: dict[signal.Signals, _Handler] = {}
        self.start = self.start_mono = 0.0

    def __enter__(self) -> _RunLifecycle:
        """Install the handlers (in the main thread only), then start the run's clocks."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.previous[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # not the main thread: no signal handling
                pass
        self.start = time.perf_counter()
        self.start_mono = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        """Restore the handlers that were there before the run."""
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        """The handler: the first signal stops the run, a second one ends it at once."""
        self.signals.append(signal.Signals(signum).name)
        if self.finishing:  # the summary is being written: the run ends at once anyway
            return
        if len(self.signals) > 1:  # a second signal: the run is stuck somewhere; end it there
            self.interrupted = True
            raise KeyboardInterrupt(f"second signal ({self.signals[-1]})")
        self.rt.stop()

    def drive(self, stream: Generator[Capture, None, None], folder: RunFolder) -> None:
        """Run the runtime over ``stream``, then close the stream and the source; a run
        that raises writes the summary it got to (with its error) before raising on."""
        try:
            self.rt.run(stream)
        except BaseException as exc:
            self.finishing = True
            # the sinks are closed (Runtime.run); the summary says how far it got, if it
            # can be written (if not, the marker stays: a reader sees an unfinished run)
            with contextlib.suppress(Exception):
                folder.finish(self.summary(exc))
            raise
        finally:
            self.finishing = True
            stream.close()
            self.source.close()

    def summary(self, error: BaseException | None = None) -> RunSummary:
        """:func:`summarize` plus how the run went: its wall time, how it stopped, a lost
        source, an ended ``--modality-source``, the fallbacks, whether it is complete, its
        error, and the optional outputs."""
        rt, source = self.rt, self.source
        doc = summarize(rt, source, self.scorer)
        doc["wall_s"] = round(time.perf_counter() - self.start, 3)
        doc["stopped_early"] = rt._stop.is_set()
        if self.signals and rt._stop.is_set():
            doc["stopped_by"] = self.signals[0]
        if self.interrupted:
            doc["interrupted"] = "second signal"
        lost = source.lost
        if lost is not None:
            doc["source_lost"] = _lost_entry(lost, self.start_mono)
        ended = _ended_early(source)
        if ended:
            doc["ended_early"] = ended
        fallback = _fallbacks(source, self.notes)
        if fallback:
            doc["fallback"] = "; ".join(fallback)
        doc["complete"] = error is None and not rt._stop.is_set() and lost is None and not ended
        if error is not None and not self.interrupted:
            doc["error"] = f"{type(error).__name__}: {error}".rstrip(": ").splitlines()[0]
        _add_outputs(doc, self.files)
        return doc

    def conclude(self, folder: RunFolder, *, finish: bool, log: bool) -> RunSummary:
        """The summary of a run that ended (``log``: its lost source or ended modality said
        on stderr), written when ``finish``; a run that read no frame is written anyway
        and refused (:class:`InputError`)."""
        doc = self.summary()
        if log:
            _say_end(doc, self.source)
        empty = _mark_empty(doc, self.rt, self.source)
        if finish or empty:  # "a run that raises still finishes itself"
            folder.finish(doc)
        if empty:
            raise InputError(doc["error"])
        return doc


def _lost_entry(lost: SourceLoss, start_mono: float) -> LostEntry:
    """The summary's ``"source_lost"``: when (seconds into the run), after how many
    frames, and the reader's error if any."""
    entry: LostEntry = {
        "time": round(max(0.0, lost.at - start_mono), 3),
        "frames": lost.frames,
    }
    if lost.error:
        entry["error"] = lost.error
    return entry


def _ended_early(source: Source) -> str | None:
    """The summary's ``"ended_early"``: a ``--modality-source`` that ended before the main
    source (None if none did)."""
    ended = getattr(source, "ended", None)
    if not ended:
        return None
    return (
        f"--modality-source {ended['modality']} ended after {ended['frames']} frames, "
        "before the main source"
    )


def _fallbacks(source: Source, notes: Sequence[str]) -> list[str]:
    """The fallbacks the run took: :func:`check_fit`'s notes, then each
    ``--modality-source`` whose frames were scaled without a note of their own."""
    fallback = list(notes)
    for m, n in getattr(source, "resized", {}).items():
        if not any(note.startswith(f"--modality-source {m}:") for note in notes):
            fallback.append(
                f"--modality-source {m}: {n} frames of another size scaled to the main source's"
            )
    return fallback


def _add_outputs(doc: RunSummary, files: Sequence[Sink]) -> None:
    """The summary's entries for the optional outputs: the video's summary, the MOT and
    COCO files' paths (in the order of the sinks)."""
    from edge_buffet.stream.sinks import CocoSink, MotSink, VideoSink

    for sink in files:
        if isinstance(sink, VideoSink):
            doc["video"] = sink.summary()
        elif isinstance(sink, MotSink):
            doc["mot"] = str(sink.path)
        elif isinstance(sink, CocoSink):
            doc["coco"] = str(sink.path)


def _say_end(doc: RunSummary, source: Source) -> None:
    """Say on stderr a ``--modality-source`` that ended the run early and a live source
    that was lost."""
    if doc.get("ended_early"):
        print(f"edge-buffet: {doc['ended_early']}: the run ended there", file=sys.stderr)
    lost = source.lost
    if lost is not None:
        print(
            f"edge-buffet: the live source {source.info.name} was lost after "
            f"{lost.frames} frames ({doc['source_lost']['time']:.1f} s): "
            f"{lost.error or 'the stream ended'}; the run is not complete",
            file=sys.stderr,
        )


def _mark_empty(doc: RunSummary, rt: Runtime, source: Source) -> bool:
    """Whether the run read no frame (not stopped, source not lost): a file that opens but
    holds no frame it can read is no run, so ``doc`` is marked incomplete with the error."""
    empty = doc["frames"] == 0 and not rt._stop.is_set() and source.lost is None
    if empty:
        skipped = f" ({doc['unreadable']} unreadable)" if doc.get("unreadable") else ""
        doc["complete"] = False
        doc["error"] = f"no frame could be read from {source.info.name}{skipped}"
    return empty


def compare_singles(
    reopen: Callable[[], Source],
    detectors: Sequence[Detector],
    profile: LatencyProfile,
    settings: RuntimeSettings = DEFAULT_SETTINGS,
    **stream: Unpack[StreamOptions],
) -> dict[str, FrameAp]:
    """Each detector alone on the same stream, through the same runtime, clock, profile
    and seed (``reopen()`` gives the stream again from its start; ``settings`` and
    ``stream`` as for :func:`run`, without console or extra outputs): per detector, the
    mean per-frame AP of each accounting and IoU setting, as in a run's summary. A
    detector the stream cannot feed (:func:`can_feed`) is left out; a stop (a signal)
    ends the comparison with the detectors done so far."""
    import tempfile

    names = [d.name for d in detectors]
    out: dict[str, FrameAp] = {}
    with tempfile.TemporaryDirectory(prefix="edge-buffet-compare-") as tmp:
        for det, name in zip(detectors, names, strict=True):
            source = reopen()
            if not can_feed(det, source.info):
                source.close()
                continue
            doc = run(
                source,
                detectors,
                make_policy(f"single:{name}", names),
                profile,
                Path(tmp) / name,
                settings,
                console=False,
                log=False,
                **stream,
            )
            if doc["stopped_early"]:
                break
            out[name] = doc.get("frame_ap", {})
    return out


def format_comparison(
    doc: RunSummary, singles: dict[str, FrameAp], accounting: str = "paper"
) -> str:
    """The run's mean per-frame AP beside each single detector's on the same stream."""
    from edge_buffet.core.report import format_rows

    mine = doc.get("frame_ap", {}).get(accounting)
    if not mine or not singles:
        return ""
    settings = list(mine)
    rows = [["this run (" + str(doc.get("policy", "policy")) + ")", *mine.values()]]
    rows += [
        [f"{n} alone", *(v.get(accounting, {}).get(s, float("nan")) for s in settings)]
        for n, v in singles.items()
    ]
    lines = [
        f"The same {doc['frames']} frames with each detector alone (same clock, profile and "
        f"seed; {accounting} accounting: blocked frames keep the held prediction):",
        format_rows(["policy", *settings], rows),
    ]
    for s in settings:
        best = max(singles, key=lambda n: singles[n].get(accounting, {}).get(s, float("-inf")))
        gain = mine[s] - singles[best][accounting][s]
        lines.append(f"{s}: {gain:+.3f} over the best single detector ({best})")
    return "\n".join(lines)
