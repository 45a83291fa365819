"""Latency profiles: recorded device timings and the frames a detector blocks.

A profile (``profiles/*.yaml``) says how long each detector (and the policy network)
takes on one device. :func:`blocked_frames` turns a latency into the number of frames a
detector blocks at a frame rate; :class:`LatencyModel` picks the latency per dispatch
(``quantile``, ``mean`` or ``sampled``). This is how CPU-only CI stands in for a Jetson.
A dispatch costs the end-to-end latency (pre- and post-processing included) where the
profile has one, else the model-only latency.

Schema (``schema: edge-buffet-profile/1``; unknown keys are errors)::

    schema: edge-buffet-profile/1
    device:
      name: jetson-agx-xavier          # required
      kind: jetson                     # free text: jetson, gpu, cpu, ...
      description: ...                 # free text
      provenance:
        type: recorded                 # recorded (from a publication) | measured
        source: "paper, Fig. 2"        # recorded: where the numbers come from
        date: 2026-12-13               # measured: when
        fingerprint: {cpu: ..., ...}   # measured: what machine
        assumed: ["what was assumed", ...]
        incomplete: false              # measured: calibration was interrupted
    policy:                            # optional: the Q-network's forward time
      summary: {mean: 1.5, ...}
    detectors:
      NAME:
        samples_ms: [...]              # optional: raw per-run latencies
        summary: {mean, std, min, p50, p90, p99, max, n}   # optional if samples given
        end_to_end_samples_ms: [...]   # optional: with pre/post-processing
        end_to_end: {mean, ...}        # optional summary of those
        input_size: [H, W]             # optional
        provider: CUDAExecutionProvider
        assumed: [std, p99, ...]       # which numbers are assumptions, not measurements
        extra: {power_w: 15.0}         # optional free-form numbers

Latencies are milliseconds; all must be finite and >= 0. Where samples exist they are
the truth and the summary is recomputed from them; otherwise the summary needs at least
``mean``. Missing summary fields are derived from a lognormal with that mean and ``std``
(``std`` 0 when absent) and listed as assumed.
"""

from __future__ import annotations

import datetime
import itertools
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.errors import InputError, shown, suggest
from edge_buffet.core.fileio import atomic_write
from edge_buffet.core.schema import Reader, finite_number, whole_number

SCHEMA = "edge-buffet-profile/1"
MODES = ("quantile", "mean", "sampled")
DEFAULT_QUANTILE = 0.99
SUMMARY_KEYS = ("mean", "std", "min", "p50", "p90", "p99", "max", "n")
_PERCENTILES = {"p50": 0.50, "p90": 0.90, "p99": 0.99}
#: the largest latency a profile may give (ms): a day. Larger numbers are typos or
#: hostile (1e308 ms overflows to inf as soon as two are added)
MAX_LATENCY_MS = 86_400_000.0
#: the largest std / mean ratio a summary may give (the lognormal's parameters overflow
#: for ratios near 1e154; no measured latency is anywhere near a million)
MAX_STD_RATIO = 1e6
#: the largest input size side a profile may give (pixels)
MAX_INPUT_SIDE = 65_536
#: how far below an integer a latency/period ratio may fall and still count as that
#: integer (float noise, e.g. 100 ms at 10 fps is 1.0000000000000002 periods)
_EPS = 1e-9


# ------------------------------------------------------------------------------ blocking


def blocked_frames(latency_ms: float, fps: float) -> int:
    """Frames a detector blocks: ``k = ceil(L / T) - 1``, never below 0.

    Dispatched on frame t with latency L at period T = 1/fps, frames t+1 .. t+k arrive
    while it runs and its result is available for the decision at frame t+k+1. A latency
    of exactly n periods blocks n-1 frames (the result is there when frame t+n arrives).
    """
    if not (math.isfinite(latency_ms) and latency_ms >= 0):
        raise InputError(f"latency must be a finite number >= 0 ms, got {latency_ms}")
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"frame rate must be a positive number, got {fps}")
    periods = latency_ms * fps / 1000.0
    return max(0, math.ceil(periods - _EPS) - 1)


# --------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class LatencySummary:
    """Summary statistics of a latency distribution, in ms."""

    mean: float
    std: float
    min: float
    p50: float
    p90: float
    p99: float
    max: float
    n: int

    @classmethod
    def of(cls, samples: Sequence[float]) -> LatencySummary:
        a = np.asarray(samples, np.float64)
        if a.size == 0:
            raise InputError("no latency samples")
        return cls(
            mean=float(a.mean()),
            std=float(a.std(ddof=1)) if a.size > 1 else 0.0,
            min=float(a.min()),
            p50=float(np.quantile(a, 0.50)),
            p90=float(np.quantile(a, 0.90)),
            p99=float(np.quantile(a, 0.99)),
            max=float(a.max()),
            n=int(a.size),
        )

    def to_dict(self) -> dict[str, float | int]:
        return {k: (int(v) if k == "n" else round(float(v), 4)) for k, v in vars(self).items()}


@dataclass(frozen=True)
class Timing:
    """The latency of one model (a detector or the policy) on the profile's device."""

    name: str
    summary: LatencySummary
    samples_ms: tuple[float, ...] = ()
    end_to_end: LatencySummary | None = None
    end_to_end_samples_ms: tuple[float, ...] = ()
    input_size: tuple[int, int] | None = None
    provider: str | None = None
    assumed: tuple[str, ...] = ()
    extra: Mapping[str, float] = field(default_factory=dict)

    @property
    def dispatch(self) -> tuple[LatencySummary, tuple[float, ...]]:
        """What one dispatch costs: the end-to-end timing (pre- and post-processing
        included) when it was measured, else the model-only timing."""
        if self.end_to_end is not None:
            return self.end_to_end, self.end_to_end_samples_ms
        return self.summary, self.samples_ms

    @property
    def basis(self) -> str:
        return "end-to-end" if self.end_to_end is not None else "model"

    def mean(self) -> float:
        return self.dispatch[0].mean

    def quantile(self, q: float) -> float:
        """The q-quantile of a dispatch's latency in ms (samples, else summary, else lognormal)."""
        if not 0.0 <= q <= 1.0:
            raise InputError(f"quantile must lie in [0, 1], got {q}")
        summary, samples = self.dispatch
        if samples:
            return float(np.quantile(np.asarray(samples), q))
        for key, level in _PERCENTILES.items():
            if abs(q - level) < 1e-12:
                return float(getattr(summary, key))
        if q == 0.0:
            return summary.min
        if q == 1.0:
            return summary.max
        return _lognormal_quantile(summary.mean, summary.std, q)

    def sample(self, rng: np.random.Generator) -> float:
        """One dispatch's latency: a recorded sample, else the summary's lognormal."""
        summary, samples = self.dispatch
        if samples:
            return float(samples[int(rng.integers(len(samples)))])
        mu, sigma = _lognormal_params(summary.mean, summary.std)
        return float(rng.lognormal(mu, sigma)) if sigma > 0 else summary.mean


@dataclass(frozen=True)
class Provenance:
    type: str  # "recorded" | "measured"
    source: str = ""
    date: str = ""
    fingerprint: Mapping[str, Any] = field(default_factory=dict)
    assumed: tuple[str, ...] = ()
    incomplete: bool = False


@dataclass(frozen=True)
class Device:
    name: str
    kind: str = ""
    description: str = ""
    provenance: Provenance = field(default_factory=lambda: Provenance("recorded"))


@dataclass(frozen=True)
class LatencyProfile:
    """Timings of a set of detectors (and optionally the policy) on one device."""

    device: Device
    detectors: Mapping[str, Timing]
    policy: Timing | None = None
    path: Path | None = None

    @property
    def name(self) -> str:
        return self.device.name

    def timing(self, detector: str) -> Timing:
        try:
            return self.detectors[detector]
        except KeyError:
            raise InputError(
                f"profile {self.name} has no timing for detector {detector!r}"
                f"{suggest(detector, self.detectors)}; it has: {', '.join(self.detectors)}"
            ) from None

    def require(self, detectors: Iterable[str]) -> None:
        """Fail with a one-line error naming the first detector the profile lacks."""
        for d in detectors:
            self.timing(d)

    def blocked_frames(
        self, detector: str, fps: float, mode: str = "quantile", quantile: float = DEFAULT_QUANTILE
    ) -> int:
        """Frames blocked in a deterministic mode (``quantile`` or ``mean``)."""
        if mode == "sampled":
            raise InputError("sampled mode draws per dispatch: use LatencyModel")
        return LatencyModel(self, fps, mode, quantile).blocked_frames(detector)


class LatencyModel:
    """Latency per dispatch and the frames it blocks, for one profile, frame rate and mode.

    ``quantile`` (default, q = 0.99: the paper's "reliably") and ``mean`` are fixed per
    detector; ``sampled`` draws each dispatch from the recorded samples (or the summary's
    lognormal) with a seeded generator, so runs are reproducible. The policy network's
    forward time (its own quantile/mean/draw) is added to every dispatch.
    """

    def __init__(
        self,
        profile: LatencyProfile,
        fps: float,
        mode: str = "quantile",
        quantile: float = DEFAULT_QUANTILE,
        seed: int | None = 0,
        include_policy: bool = True,
    ) -> None:
        if mode not in MODES:
            raise InputError(
                f"unknown latency mode {mode!r}{suggest(mode, MODES)}; use one of {', '.join(MODES)}"
            )
        blocked_frames(0.0, fps)  # validates fps
        if not 0.0 <= quantile <= 1.0:
            raise InputError(f"quantile must lie in [0, 1], got {quantile}")
        self.profile, self.fps, self.mode, self.q = profile, float(fps), mode, float(quantile)
        self.include_policy = include_policy and profile.policy is not None
        self.rng = np.random.default_rng(seed)

    def _one(self, t: Timing) -> float:
        if self.mode == "quantile":
            return t.quantile(self.q)
        if self.mode == "mean":
            return t.mean()
        return t.sample(self.rng)

    def latency_ms(self, detector: str) -> float:
        """Latency of one dispatch of ``detector``, policy forward time included."""
        value = self._one(self.profile.timing(detector))
        if self.include_policy:
            assert self.profile.policy is not None
            value += self._one(self.profile.policy)
        return value

    def blocked_frames(self, detector: str) -> int:
        return blocked_frames(self.latency_ms(detector), self.fps)

    def table(self) -> dict[str, int]:
        """Blocked frames of every detector (one draw each in sampled mode)."""
        return {name: self.blocked_frames(name) for name in self.profile.detectors}


# ------------------------------------------------------------------------------ lognormal


def _lognormal_params(mean: float, std: float) -> tuple[float, float]:
    if mean <= 0:
        return (-math.inf, 0.0)
    sigma2 = math.log1p((std / mean) ** 2)
    return math.log(mean) - sigma2 / 2, math.sqrt(sigma2)


def _lognormal_quantile(mean: float, std: float, q: float) -> float:
    from statistics import NormalDist

    mu, sigma = _lognormal_params(mean, std)
    if sigma == 0 or q in (0.0, 1.0):
        return mean if sigma == 0 else (0.0 if q == 0 else math.inf)
    return math.exp(mu + sigma * NormalDist().inv_cdf(q))


def summary_from_moments(mean: float, std: float) -> tuple[LatencySummary, tuple[str, ...]]:
    """A summary from mean and std alone, the other fields from the lognormal (assumed)."""
    lo = _lognormal_quantile(mean, std, 0.001) if std > 0 else mean
    hi = _lognormal_quantile(mean, std, 0.999) if std > 0 else mean
    s = LatencySummary(
        mean=mean,
        std=std,
        min=lo,
        p50=_lognormal_quantile(mean, std, 0.5),
        p90=_lognormal_quantile(mean, std, 0.9),
        p99=_lognormal_quantile(mean, std, 0.99),
        max=hi,
        n=0,
    )
    return s, ("min", "p50", "p90", "p99", "max")


# ------------------------------------------------------------------------------- loading


class _Reader(Reader):
    """A :class:`~edge_buffet.core.schema.Reader` with a latency profile's own values:
    latencies in ms, sample lists, summaries and timings."""

    def text(self, value: Any, where: str, name: str = "", empty_ok: bool = True) -> str:
        """Text, where YAML may have written a number or a date unquoted (``date: 2026-12-13``)."""
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        if value is None:
            return ""
        if isinstance(value, (datetime.date, datetime.datetime)):
            return value.isoformat()
        if not isinstance(value, str):
            raise self.fail(where, f"must be text, got {type(value).__name__}")
        return value

    def latency(self, value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(where, f"must be a number of ms, got {shown(value)}")
        try:
            v = float(value)
        except OverflowError:  # an integer of hundreds of digits
            v = math.inf if value > 0 else -math.inf
        if not math.isfinite(v):
            raise self.fail(where, f"must be finite, got {shown(value)}")
        if v < 0:
            raise self.fail(where, f"must be >= 0 ms, got {shown(value)}")
        if v > MAX_LATENCY_MS:
            raise self.fail(where, f"must be at most {MAX_LATENCY_MS:.0f} ms (a day), got {v:g}")
        return v

    def samples(self, value: Any, where: str) -> tuple[float, ...]:
        if not isinstance(value, list) or not value:
            raise self.fail(where, "must be a non-empty list of latencies in ms")
        return tuple(self.latency(v, f"{where}[{i}]") for i, v in enumerate(value))

    def text_list(self, value: Any, where: str) -> tuple[str, ...]:
        if value is None:
            return ()
        if isinstance(value, str):
            return (value,)
        if not isinstance(value, list):
            raise self.fail(where, "must be a list of text")
        return tuple(self.text(v, f"{where}[{i}]") for i, v in enumerate(value))

    def summary(self, value: Any, where: str) -> tuple[LatencySummary, tuple[str, ...]]:
        m = self.mapping(value, where, SUMMARY_KEYS, required=("mean",))
        mean = self.latency(m["mean"], f"{where}.mean")
        std = self.latency(m.get("std", 0.0), f"{where}.std")
        if mean > 0 and std > MAX_STD_RATIO * mean:
            raise self.fail(
                f"{where}.std",
                f"{std:g} ms is more than {MAX_STD_RATIO:g} times the mean {mean:g} ms",
            )
        base, derived = summary_from_moments(mean, std)
        fields: dict[str, Any] = vars(base).copy()
        assumed = [k for k in derived if k not in m]
        if "std" not in m:
            assumed.append("std")
        for key in ("min", "p50", "p90", "p99", "max"):
            if key in m:
                fields[key] = self.latency(m[key], f"{where}.{key}")
        n = m.get("n", 0)
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < 2**63:
            raise self.fail(f"{where}.n", f"must be a whole number >= 0, got {shown(n)}")
        fields["n"] = n
        order = [fields[k] for k in ("min", "p50", "p90", "p99", "max")]
        if any(b < a - 1e-9 for a, b in itertools.pairwise(order)):
            raise self.fail(where, f"needs min <= p50 <= p90 <= p99 <= max, got {order}")
        return LatencySummary(**fields), tuple(assumed)

    def timing(self, name: str, value: Any, where: str) -> Timing:
        keys = (
            "samples_ms",
            "summary",
            "end_to_end_samples_ms",
            "end_to_end",
            "input_size",
            "provider",
            "assumed",
            "extra",
        )
        m = self.mapping(value, where, keys)
        samples = self.samples(m["samples_ms"], f"{where}.samples_ms") if "samples_ms" in m else ()
        assumed = list(self.text_list(m.get("assumed"), f"{where}.assumed"))
        if samples:
            summary = LatencySummary.of(samples)  # samples are the truth
        elif "summary" in m:
            summary, derived = self.summary(m["summary"], f"{where}.summary")
            assumed += [k for k in derived if k not in assumed]
        else:
            raise self.fail(where, "needs samples_ms or a summary with at least a mean")
        e2e_samples = (
            self.samples(m["end_to_end_samples_ms"], f"{where}.end_to_end_samples_ms")
            if "end_to_end_samples_ms" in m
            else ()
        )
        e2e = LatencySummary.of(e2e_samples) if e2e_samples else None
        if e2e is None and "end_to_end" in m:
            e2e, _ = self.summary(m["end_to_end"], f"{where}.end_to_end")
        size = self.input_size(m.get("input_size"), f"{where}.input_size")
        extra = self.extra(m.get("extra"), f"{where}.extra")
        provider = (
            self.text(m["provider"], f"{where}.provider") if m.get("provider") is not None else None
        )
        return Timing(
            name, summary, samples, e2e, e2e_samples, size, provider, tuple(assumed), extra
        )

    def input_size(self, raw: Any, where: str) -> tuple[int, int] | None:
        """``[height, width]`` in pixels, or None."""
        if raw is None:
            return None
        if not (
            isinstance(raw, list)
            and len(raw) == 2
            and all(whole_number(v, 1, MAX_INPUT_SIDE) for v in raw)
        ):
            raise self.fail(
                where,
                f"must be [height, width] in pixels (1..{MAX_INPUT_SIDE}), got {shown(raw)}",
            )
        return int(raw[0]), int(raw[1])

    def extra(self, value: Any, where: str) -> dict[str, float]:
        """Named extra figures (a mapping of name to finite number)."""
        if value is None:
            return {}
        if not isinstance(value, Mapping):
            raise self.fail(where, "must be a mapping of name to number")
        out: dict[str, float] = {}
        for k, v in value.items():
            if not finite_number(v):
                raise self.fail(f"{where}.{k}", f"must be a finite number, got {shown(v)}")
            out[str(k)] = float(v)
        return out


def parse_profile(doc: Any, path: Path | str = "<profile>") -> LatencyProfile:
    """Validate a parsed YAML document into a :class:`LatencyProfile`."""
    r = _Reader(path)
    top = r.mapping(
        doc,
        "top level",
        ("schema", "device", "policy", "detectors"),
        required=("device", "detectors"),
    )
    if top.get("schema", SCHEMA) != SCHEMA:
        raise r.fail("schema", f"expected {SCHEMA!r}, got {top.get('schema')!r}")
    dev = r.mapping(
        top["device"], "device", ("name", "kind", "description", "provenance"), required=("name",)
    )
    name = r.text(dev["name"], "device.name").strip()
    if not name:
        raise r.fail("device.name", "must not be empty")
    prov_raw = dev.get("provenance") or {"type": "recorded"}
    prov = r.mapping(
        prov_raw,
        "device.provenance",
        ("type", "source", "date", "fingerprint", "assumed", "incomplete"),
        required=("type",),
    )
    ptype = r.text(prov["type"], "device.provenance.type")
    if ptype not in ("recorded", "measured"):
        raise r.fail(
            "device.provenance.type",
            f"must be 'recorded' or 'measured'{suggest(ptype, ['recorded', 'measured'])}, got {ptype!r}",
        )
    incomplete = prov.get("incomplete", False)
    if not isinstance(incomplete, bool):
        raise r.fail(
            "device.provenance.incomplete", f"must be true or false, got {shown(incomplete)}"
        )
    fingerprint = prov.get("fingerprint") or {}
    if not isinstance(fingerprint, Mapping):
        raise r.fail("device.provenance.fingerprint", "must be a mapping")
    provenance = Provenance(
        type=ptype,
        source=r.text(prov.get("source"), "device.provenance.source"),
        date=r.text(prov.get("date"), "device.provenance.date"),
        fingerprint=dict(fingerprint),
        assumed=r.text_list(prov.get("assumed"), "device.provenance.assumed"),
        incomplete=incomplete,
    )
    device = Device(
        name,
        r.text(dev.get("kind"), "device.kind"),
        r.text(dev.get("description"), "device.description"),
        provenance,
    )
    dets = top["detectors"]
    if not isinstance(dets, Mapping) or not dets:
        raise r.fail("detectors", "must be a non-empty mapping of detector name to timing")
    timings = {str(k): r.timing(str(k), v, f"detectors.{k}") for k, v in dets.items()}
    policy = r.timing("policy", top["policy"], "policy") if top.get("policy") is not None else None
    return LatencyProfile(
        device, timings, policy, Path(path) if not isinstance(path, Path) else path
    )


def profile_search_path() -> list[Path]:
    """Where profile names are looked up: ``$EDGE_BUFFET_PROFILE_PATH`` (os.pathsep-separated),
    ``./profiles``, then the profiles that ship with the package (``edge_buffet/assets/
    profiles``, which the source tree's ``profiles/`` links to)."""
    dirs = [Path(p) for p in os.environ.get("EDGE_BUFFET_PROFILE_PATH", "").split(os.pathsep) if p]
    dirs += [
        Path.cwd() / "profiles",
        Path(__file__).resolve().parent.parent / "assets" / "profiles",
    ]
    seen, out = set(), []
    for d in dirs:
        key = d.resolve() if d.exists() else d
        if key not in seen:
            seen.add(key)
            out.append(d)
    return out


def available_profiles() -> dict[str, Path]:
    """Profile name -> file, first match on the search path wins."""
    found: dict[str, Path] = {}
    for d in profile_search_path():
        if d.is_dir():
            for p in sorted(d.glob("*.yaml")):
                found.setdefault(p.stem, p)
    return found


def resolve_profile(name_or_path: str | Path) -> Path:
    """A profile file from a path or a name on the search path."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix in (".yaml", ".yml") or os.sep in str(name_or_path):
        raise InputError(f"profile file not found: {name_or_path}")
    names = available_profiles()
    if str(name_or_path) in names:
        return names[str(name_or_path)]
    raise InputError(
        f"no profile named {str(name_or_path)!r}{suggest(str(name_or_path), names)}; "
        f"known: {', '.join(names) or 'none'} (search path: {', '.join(map(str, profile_search_path()))})"
    )


def load_profile(name_or_path: str | Path) -> LatencyProfile:
    """Load a profile by name (on the search path) or by file path, with ``yaml.safe_load``."""
    from edge_buffet.core.fileio import load_yaml

    path = resolve_profile(name_or_path)
    return parse_profile(load_yaml(path), path)


# ------------------------------------------------------------------------------- writing


def _timing_doc(t: Timing) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    if t.samples_ms:
        doc["samples_ms"] = [round(v, 4) for v in t.samples_ms]
    doc["summary"] = t.summary.to_dict()
    if t.end_to_end_samples_ms:
        doc["end_to_end_samples_ms"] = [round(v, 4) for v in t.end_to_end_samples_ms]
    if t.end_to_end is not None:
        doc["end_to_end"] = t.end_to_end.to_dict()
    if t.input_size is not None:
        doc["input_size"] = list(t.input_size)
    if t.provider:
        doc["provider"] = t.provider
    if t.assumed:
        doc["assumed"] = list(t.assumed)
    if t.extra:
        doc["extra"] = dict(t.extra)
    return doc


def profile_to_doc(profile: LatencyProfile) -> dict[str, Any]:
    prov = profile.device.provenance
    p: dict[str, Any] = {"type": prov.type}
    for key in ("source", "date"):
        if getattr(prov, key):
            p[key] = getattr(prov, key)
    if prov.fingerprint:
        p["fingerprint"] = dict(prov.fingerprint)
    if prov.assumed:
        p["assumed"] = list(prov.assumed)
    if prov.incomplete:
        p["incomplete"] = True
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "device": {
            "name": profile.device.name,
            "kind": profile.device.kind,
            "description": profile.device.description,
            "provenance": p,
        },
    }
    if profile.policy is not None:
        doc["policy"] = _timing_doc(profile.policy)
    doc["detectors"] = {name: _timing_doc(t) for name, t in profile.detectors.items()}
    return doc


def save_profile(profile: LatencyProfile, path: str | Path) -> None:
    """Write a profile as YAML (atomically)."""
    import yaml

    with atomic_write(path) as fh:
        yaml.safe_dump(profile_to_doc(profile), fh, sort_keys=False, width=100)


def profile_rows(
    profile: LatencyProfile,
    fps_list: Sequence[float],
    mode: str = "quantile",
    quantile: float = DEFAULT_QUANTILE,
) -> list[dict[str, Any]]:
    """What ``edge-buffet profile show`` prints: summary and blocked frames per detector."""
    if mode == "sampled":
        raise InputError("profile show uses a fixed latency: choose --mode quantile or mean")
    models = {fps: LatencyModel(profile, fps, mode, quantile) for fps in fps_list}
    rows = []
    for name, t in profile.detectors.items():
        s = t.summary
        rows.append(
            {
                "detector": name,
                "mean_ms": s.mean,
                "std_ms": s.std,
                "p50_ms": s.p50,
                "p99_ms": s.p99,
                "max_ms": s.max,
                "n": s.n,
                "e2e_p50_ms": t.end_to_end.p50 if t.end_to_end else None,
                "e2e_p99_ms": t.end_to_end.p99 if t.end_to_end else None,
                "basis": t.basis,
                "latency_used_ms": models[fps_list[0]].latency_ms(name) if fps_list else None,
                "blocked_frames": {
                    f"{fps:g}": models[fps].blocked_frames(name) for fps in fps_list
                },
                "provider": t.provider,
                "assumed": list(t.assumed),
            }
        )
    return rows
