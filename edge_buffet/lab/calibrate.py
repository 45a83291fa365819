"""``edge-buffet calibrate``: measure a latency profile on the device at hand.

Each ONNX model is loaded with the providers asked for (the one that really runs is read
back from the session), warmed up, then timed ``runs`` times with ``perf_counter_ns``:

* **model only**: ``session.run`` on a prepared input;
* **end to end**: pre-processing of an RGB frame (resize to the model's input, layout,
  scaling), ``session.run`` and conversion of the outputs to numpy. Real frames are used
  when ``inputs`` is given, else a random frame of the model's input size. Models whose
  input is not image-like get model-only timings.

Models are timed in turn in one process (this is how their relative cost is fair on a
shared machine). A model that fails to load or run is reported by name and the others are
still calibrated; Ctrl-C returns what was measured so far, marked incomplete.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import (
    Device,
    LatencyProfile,
    LatencySummary,
    Provenance,
    Timing,
)
from edge_buffet.detectors.onnxrt import (
    Session,
    create_session,
    image_feed,
    image_input_layout,
    provider_name,
    synthetic_feed,
)

Progress = Callable[[Iterable[Any], int, str], Iterable[Any]]


@dataclass(frozen=True)
class PolicyTiming:
    """One policy's decision forward time beside the others (:func:`compare_policies`)."""

    path: str
    summary: LatencySummary
    provider: str | None
    #: its p50 over the first policy's
    ratio: float


@dataclass
class CalibrationResult:
    profile: LatencyProfile | None
    failures: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    incomplete: bool = False
    #: the policies timed side by side (two or more --policy)
    policies: list[PolicyTiming] = field(default_factory=list)


def device_fingerprint() -> dict[str, Any]:
    """What machine this is: CPU, cores, RAM, OS, Python, onnxruntime; Jetson board and
    power mode when readable."""
    import psutil

    from edge_buffet.detectors.onnxrt import import_ort

    ort = import_ort()

    fp: dict[str, Any] = {
        "cpu": cpu_model(),
        "machine": platform.machine(),
        "logical_cores": os.cpu_count(),
        "physical_cores": psutil.cpu_count(logical=False),
        "ram_gib": round(psutil.virtual_memory().total / 2**30, 1),
        "os": platform.platform(),
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "onnxruntime_providers": list(ort.get_available_providers()),
    }
    model = Path("/proc/device-tree/model")
    if model.is_file():
        try:
            fp["board"] = model.read_bytes().rstrip(b"\0").decode(errors="replace").strip()
        except OSError:
            pass
    if shutil.which("nvpmodel"):
        try:
            out = subprocess.run(["nvpmodel", "-q"], capture_output=True, text=True, timeout=5)
            lines = [ln.strip() for ln in out.stdout.splitlines() if ln.strip()]
            if out.returncode == 0 and lines:
                fp["power_mode"] = lines[0]
        except (OSError, subprocess.SubprocessError):
            pass
    return fp


def cpu_model() -> str:
    """This machine's CPU as /proc/cpuinfo names it (else what platform says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware", "cpu model")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_name() -> str:
    """This machine as run records name it: the CPU model with the architecture before it
    unless the model already starts with it (``x86_64 AMD EPYC 7B13``)."""
    cpu, arch = cpu_model(), platform.machine()
    return cpu if cpu.startswith(arch) else f"{arch} {cpu}"


def _time_runs(
    fn: Callable[[], Any], runs: int, progress: Progress | None, desc: str
) -> list[float]:
    samples: list[float] = []
    loop: Iterable[Any] = range(runs)
    if progress is not None:
        loop = progress(loop, runs, desc)
    try:
        for _ in loop:
            t0 = time.perf_counter_ns()
            fn()
            samples.append((time.perf_counter_ns() - t0) / 1e6)
    except KeyboardInterrupt as exc:
        exc.args = (samples,)  # hand the partial samples up
        raise
    return samples


def _end_to_end(session: Session, frame: npt.NDArray[np.uint8]) -> Callable[[], Any]:
    def run() -> Any:
        feed = image_feed(session, frame)
        assert feed is not None
        return [np.asarray(o) for o in session.run(feed)]

    return run


def _input_size(session: Session) -> tuple[int, int] | None:
    shape = list(session.inputs[0].shape) if session.inputs else []
    layout = image_input_layout(shape)
    if layout is None:
        return None
    h, w = (shape[2], shape[3]) if layout[0] == "nchw" else (shape[1], shape[2])
    return (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None


def calibrate_model(
    name: str,
    path: Path,
    runs: int,
    warmup: int,
    frames: Sequence[npt.NDArray[np.uint8]],
    providers: Sequence[str],
    image_size: tuple[int, int] | None,
    progress: Progress | None,
) -> tuple[Timing, list[str]]:
    """Time one model; raises InputError if it cannot be loaded or run."""
    session = create_session(path, providers)
    try:
        return _calibrate_session(session, name, runs, warmup, frames, image_size, progress)
    except (InputError, KeyboardInterrupt):
        raise
    except Exception as exc:  # onnxruntime raises its own exception types; OpenCV its own
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"running {path} failed: {first}") from None


def _calibrate_session(
    session: Session,
    name: str,
    runs: int,
    warmup: int,
    frames: Sequence[npt.NDArray[np.uint8]],
    image_size: tuple[int, int] | None,
    progress: Progress | None,
) -> tuple[Timing, list[str]]:
    """:func:`calibrate_model` on a loaded session (any failure propagates)."""
    feed = synthetic_feed(session, image_size)
    for _ in range(warmup):
        session.run(feed)
    model_only = _time_runs(lambda: session.run(feed), runs, progress, f"{name} model")
    e2e: list[float] = []
    size = _input_size(session) or image_size
    image_like = (
        len(session.inputs) == 1 and image_input_layout(list(session.inputs[0].shape)) is not None
    )
    if image_like:
        h, w = size or (480, 640)
        pool = list(frames) or [
            np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
        ]
        pos = [0]

        def one() -> Any:
            frame = pool[pos[0] % len(pool)]
            pos[0] += 1
            return _end_to_end(session, frame)()

        for _ in range(min(warmup, len(pool))):
            one()
        try:
            e2e = _time_runs(one, runs, progress, f"{name} end-to-end")
        except KeyboardInterrupt as exc:
            partial = exc.args[0] if exc.args else []
            exc.args = (
                Timing(
                    name,
                    LatencySummary.of(model_only),
                    tuple(model_only),
                    LatencySummary.of(partial) if partial else None,
                    tuple(partial),
                    size,
                    session.provider,
                ),
            )
            raise
    timing = Timing(
        name=name,
        summary=LatencySummary.of(model_only),
        samples_ms=tuple(model_only),
        end_to_end=LatencySummary.of(e2e) if e2e else None,
        end_to_end_samples_ms=tuple(e2e),
        input_size=size,
        provider=session.provider,
    )
    return timing, [f"{name}: {w}" for w in session.warnings]


def models_to_time(
    specs: Sequence[str] = (),
    portfolio: str | Path | None = None,
    report: Callable[[str], None] | None = None,
) -> dict[str, str]:
    """The models to calibrate, by name: each ``NAME=PATH.onnx`` of ``specs``, then every
    ONNX detector of the ``portfolio`` YAML not named already (each other kind is reported
    as not calibrated)."""
    models: dict[str, str] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise InputError(f"--model {spec!r} must look like NAME=PATH.onnx")
        if name.strip() in models:
            raise InputError(f"--model name {name.strip()!r} given twice")
        models[name.strip()] = path.strip()
    if portfolio is not None:
        from edge_buffet.detectors.portfolio import load_portfolio

        for det in load_portfolio(portfolio).detectors:
            if det.kind == "onnx" and det.model is not None:
                models.setdefault(det.name, str(det.model))
            elif report is not None:
                report(f"note: {det.name} ({det.kind}) is not an ONNX model; not calibrated")
    return models


def calibrate(
    models: Mapping[str, str | Path],
    device_name: str,
    runs: int = 50,
    warmup: int = 5,
    inputs: str | Path | None = None,
    providers: Sequence[str] = ("cpu",),
    policy: str | Path | Sequence[str | Path] | None = None,
    image_size: tuple[int, int] | None = None,
    description: str = "",
    progress: Progress | None = None,
    report: Callable[[str], None] | None = None,
) -> CalibrationResult:
    """Measure every model and return a ``measured`` profile (None if nothing was measured).
    ``policy``: one policy file or several; the first is the profile's policy, and two or
    more are also timed side by side (:func:`compare_policies`)."""
    _check_settings(models, runs, warmup)
    policies = [policy] if isinstance(policy, (str, Path)) else list(policy or [])
    providers = [provider_name(p) for p in providers]  # a typo fails before any timing
    say = report or (lambda msg: None)
    frames = _calibration_frames(inputs)

    def time_one(name: str, path: Path) -> tuple[Timing, list[str]]:
        return calibrate_model(name, path, runs, warmup, frames, providers, image_size, progress)

    result = CalibrationResult(None)
    jobs: list[tuple[str, Path]] = [(n, Path(p)) for n, p in models.items()]
    if policies:
        jobs.append(("policy", Path(policies[0])))
    timings, policy_timing = _time_jobs(jobs, time_one, result, say)
    if len(policies) > 1 and not result.incomplete:
        try:
            result.policies = compare_policies(policies, runs, warmup, providers, progress)
        except InputError as exc:
            result.failures["policies"] = str(exc)
            say(f"policies side by side: FAILED: {exc}")
        except KeyboardInterrupt:
            result.incomplete = True
    if timings:
        result.profile = _measured_profile(
            device_name, description, timings, policy_timing, result.incomplete
        )
    return result


def compare_policies(
    paths: Sequence[str | Path],
    runs: int,
    warmup: int,
    providers: Sequence[str] = ("cpu",),
    progress: Progress | None = None,
    observations: int = 16,
) -> list[PolicyTiming]:
    """Time one decision's forward (``session.run`` on one observation, one thread, as the
    runtime's policy runs it) of each policy, interleaved: each of ``runs`` rounds feeds
    the same observation (one of ``observations`` random uint8 ones) to every policy, in an
    order that rotates, so that a busy machine slows them alike. The policies must take
    the same input."""
    sessions = [create_session(p, providers, threads=1) for p in paths]
    first = sessions[0].inputs[0] if sessions[0].inputs else None
    for p, sess in zip(paths, sessions, strict=True):
        inp = sess.inputs[0] if len(sess.inputs) == 1 else None
        if first is None or inp is None or (inp.type, inp.shape) != (first.type, first.shape):
            raise InputError(
                f"--policy {p}: the policies timed side by side must take the same one input "
                f"(the first takes {first.type if first else '?'} {first.shape if first else '?'})"
            )
    feeds = [synthetic_feed(sessions[0], seed=i) for i in range(observations)]
    for sess in sessions:
        for i in range(warmup):
            sess.run(feeds[i % len(feeds)])
    samples: list[list[float]] = [[] for _ in sessions]
    loop: Iterable[Any] = range(runs)
    if progress is not None:
        loop = progress(loop, runs, "policies")
    for i in loop:
        feed = feeds[i % len(feeds)]
        for k in range(len(sessions)):
            j = (i + k) % len(sessions)
            t0 = time.perf_counter_ns()
            sessions[j].run(feed)
            samples[j].append((time.perf_counter_ns() - t0) / 1e6)
    base = LatencySummary.of(samples[0]).p50
    out = []
    for p, sess, got in zip(paths, sessions, samples, strict=True):
        summary = LatencySummary.of(got)
        out.append(PolicyTiming(str(p), summary, sess.provider, summary.p50 / base))
    return out


def format_policies(timings: Sequence[PolicyTiming]) -> str:
    """The side-by-side policy timings as ``calibrate`` prints them."""
    from edge_buffet.core.report import format_rows

    rows = [
        [
            Path(t.path).name,
            t.summary.p50,
            t.summary.p99,
            t.summary.mean,
            t.summary.n,
            t.ratio,
            t.provider or "-",
        ]
        for t in timings
    ]
    header = ["policy", "p50", "p99", "mean", "n", "p50 / first", "provider"]
    return (
        "Policy decision forward [ms], side by side (same observations, interleaved, 1 thread)\n"
        + format_rows(header, rows, digits=3)
    )


def _check_settings(models: Mapping[str, str | Path], runs: int, warmup: int) -> None:
    if runs < 1:
        raise InputError(f"--runs must be >= 1, got {runs}")
    if warmup < 0:
        raise InputError(f"--warmup must be >= 0, got {warmup}")
    if not models:
        raise InputError("nothing to calibrate: give --model NAME=PATH.onnx or --portfolio FILE")


def _calibration_frames(inputs: str | Path | None) -> list[npt.NDArray[np.uint8]]:
    """Up to 16 real frames from ``inputs`` (none without it)."""
    if inputs is None:
        return []
    from edge_buffet.data.images import load_frames

    return load_frames(inputs, limit=16)


def _time_jobs(
    jobs: Sequence[tuple[str, Path]],
    time_one: Callable[[str, Path], tuple[Timing, list[str]]],
    result: CalibrationResult,
    say: Callable[[str], None],
) -> tuple[dict[str, Timing], Timing | None]:
    """Time each (name, path) in turn: the detectors' timings and the policy's. A failure
    goes to ``result.failures``; Ctrl-C keeps what the interrupted model measured and
    stops, marking ``result`` incomplete."""
    timings: dict[str, Timing] = {}
    policy_timing: Timing | None = None
    for name, path in jobs:
        try:
            timing, warnings = time_one(name, path)
        except InputError as exc:
            result.failures[name] = str(exc)
            say(f"{name}: FAILED: {exc}")
            continue
        except KeyboardInterrupt as exc:
            result.incomplete = True
            partial = _interrupted_timing(name, exc)
            if partial is not None and name == "policy":
                policy_timing = partial
            elif partial is not None:
                timings[name] = partial
            break
        result.warnings += warnings
        for w in warnings:
            say(f"warning: {w}")
        if name == "policy":
            policy_timing = timing
        else:
            timings[name] = timing
    return timings, policy_timing


def _interrupted_timing(name: str, exc: KeyboardInterrupt) -> Timing | None:
    """What a model measured before Ctrl-C: the Timing or the samples handed up in
    ``exc.args`` (None when nothing was measured)."""
    partial = exc.args[0] if exc.args else None
    if isinstance(partial, Timing):
        return partial
    if partial:
        return Timing(name, LatencySummary.of(partial), tuple(partial))
    return None


def _measured_profile(
    device_name: str,
    description: str,
    timings: dict[str, Timing],
    policy_timing: Timing | None,
    incomplete: bool,
) -> LatencyProfile:
    """The ``measured`` profile of this machine from the timings."""
    provenance = Provenance(
        type="measured",
        source="edge-buffet calibrate",
        date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        fingerprint=device_fingerprint(),
        assumed=(),
        incomplete=incomplete,
    )
    fp = provenance.fingerprint
    desc = (
        description
        or f"{fp.get('cpu', '?')}, {fp.get('logical_cores', '?')} cores, onnxruntime {fp.get('onnxruntime', '?')}"
    )
    kind = _device_kind(fp, timings)
    return LatencyProfile(Device(device_name, kind, desc, provenance), timings, policy_timing)


def _device_kind(fp: Mapping[str, Any], timings: Mapping[str, Timing]) -> str:
    """``jetson`` on a Jetson board, ``gpu`` when a model ran on another provider than the
    CPU, else ``cpu``."""
    if "board" in fp and "jetson" in str(fp["board"]).lower():
        return "jetson"
    if any(t.provider and "CPU" not in t.provider for t in timings.values()):
        return "gpu"
    return "cpu"


def plot_latencies(profile: LatencyProfile, path: str | Path) -> None:
    """A latency histogram per model (needs matplotlib: pip install 'edge-buffet[plot]')."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("--plot needs matplotlib: pip install 'edge-buffet[plot]'") from None
    items = [(n, t) for n, t in profile.detectors.items() if t.samples_ms]
    if profile.policy is not None and profile.policy.samples_ms:
        items.append(("policy", profile.policy))
    if not items:
        raise InputError(f"profile {profile.name} has no latency samples to plot")
    fig, axes = plt.subplots(len(items), 1, figsize=(7, 2.2 * len(items)), squeeze=False)
    for ax, (name, t) in zip(axes[:, 0], items, strict=True):
        ax.hist(t.samples_ms, bins=30, alpha=0.8, label="model only")
        if t.end_to_end_samples_ms:
            ax.hist(t.end_to_end_samples_ms, bins=30, alpha=0.6, label="end to end")
        ax.axvline(t.summary.p99, color="k", linestyle="--", linewidth=1, label="p99 (model)")
        ax.set_title(f"{name} ({t.provider or '?'})", fontsize=9)
        ax.set_xlabel("latency [ms]")
        ax.legend(fontsize=7)
    fig.suptitle(f"{profile.name}: latency per run", fontsize=10)
    fig.tight_layout()
    from edge_buffet.core.fileio import atomic_write

    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)
