"""A whole ``edge-buffet run`` from its settings: the source, the buffet, the policy, the run
and the ``--compare`` replay (:func:`run_config`), in the pieces a library user can call
alone (:func:`open_stream`, :func:`build_buffet`, :func:`default_policy`).

With no source and no table it is the bundled demo: a synthetic day-to-night stream with
RGB and lidar, the demo portfolio and policy (:data:`DEMO_DIR`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

from edge_buffet.core.errors import InputError
from edge_buffet.stream.dispatch import RuntimeSettings

if TYPE_CHECKING:
    from edge_buffet.core.classes import ClassList
    from edge_buffet.core.latency import LatencyProfile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.detectors.base import Detector
    from edge_buffet.stream.dispatch import Sink
    from edge_buffet.stream.runner import RunSummary, StreamOptions
    from edge_buffet.stream.sources import LiveOptions, Source

#: the bundled demo's portfolio and policy
DEMO_DIR = Path(__file__).parent.parent / "assets" / "demo"
#: the demo stream's length when ``frames`` is not given
DEMO_FRAMES = 600


class Outputs(TypedDict):
    """The optional outputs, as :func:`~edge_buffet.stream.runner.run` takes them."""

    mot: Path | None
    coco: Path | None
    video: Path | None
    overwrite: bool


@dataclass
class RunConfig:
    """What a run needs: the options of ``edge-buffet run`` (the same names and defaults;
    the runtime's settings, :class:`~edge_buffet.stream.dispatch.RuntimeSettings`, come
    from them by :meth:`settings`)."""

    source: str | None = None
    """video, camera, URL, image folder or data set; None (and no ``table``): the demo"""
    modality_source: Sequence[str] = ()
    """``MODALITY=SOURCE`` items: a second source per modality, paired frame by frame"""
    sequence: str | None = None
    table: Path | None = None
    """a prediction table: replay its detectors' outputs"""
    portfolio: Path | None = None
    """portfolio YAML (default: the demo buffet, or the table's recorded detectors)"""
    policy: str | None = None
    """a ``--policy`` value (None: :func:`default_policy`)"""
    profile: str = "jetson-agx-xavier"
    clock: str = "device"
    """``device[:PROFILE]`` or ``wall``"""
    latency_mode: str = "quantile"
    extrapolate: str = "hold"
    fps: float | None = None
    frames: int | None = None
    realtime: bool = False
    timeout_ms: float | None = None
    cooldown: int = 50
    providers: Sequence[str] = field(default_factory=lambda: ["cpu"])
    out: Path = Path("edge-buffet-out")
    overwrite: bool = False
    mot: Path | None = None
    coco: Path | None = None
    video: Path | None = None
    seed: int = 0
    compare: bool | None = None
    """replay the stream with each detector alone (None: for the demo and table sources)"""
    allow_fallback: bool = False
    console: bool = True
    """the live console line"""
    reconnect: int = 3
    """a live source's reconnect tries (0: none)"""
    stall_timeout: float = 5.0
    """seconds without a frame from a stream URL that count as a stall (then reconnect)"""
    rtsp_transport: str | None = None
    """``tcp`` or ``udp`` for an ``rtsp://`` source (None: FFmpeg's default)"""
    serve: str | None = None
    """``[HOST:]PORT``: serve the live view there (:mod:`edge_buffet.stream.view`)"""

    @property
    def demo(self) -> bool:
        """No source and no table: the bundled demo."""
        return self.source is None and self.table is None

    def outputs(self) -> Outputs:
        """The optional outputs, as :func:`~edge_buffet.stream.runner.run` takes them."""
        return Outputs(mot=self.mot, coco=self.coco, video=self.video, overwrite=self.overwrite)

    def live(self) -> LiveOptions:
        """How a live source is read: reconnects, stall timeout, RTSP transport."""
        from edge_buffet.stream.sources import LiveOptions

        return LiveOptions(self.reconnect, self.stall_timeout, rtsp_transport=self.rtsp_transport)

    def settings(self) -> RuntimeSettings:
        """The runtime's settings: the clock (its profile aside), the latency mode, the
        seed, the extrapolation, the timeout, the cool-down, ``realtime``."""
        return RuntimeSettings(
            clock=self.clock_and_profile()[0],
            latency_mode=self.latency_mode,
            seed=self.seed,
            extrapolation=self.extrapolate,
            timeout_ms=self.timeout_ms,
            cooldown=self.cooldown,
            realtime=self.realtime,
        )

    def clock_and_profile(self) -> tuple[str, str]:
        """``clock`` split into the clock and the profile it names (else ``profile``)."""
        clock, _, clock_profile = self.clock.partition(":")
        if clock not in ("wall", "device"):
            raise InputError(f"--clock {self.clock}: use wall or device[:PROFILE]")
        return clock, clock_profile or self.profile


def open_stream(cfg: RunConfig, table: PredictionTable | None = None) -> Source:
    """The run's source (opened anew at each call): the demo stream, or ``cfg.source``
    merged with its ``modality_source`` items."""
    from edge_buffet.stream.runner import open_source

    if cfg.source is None and table is None:  # the demo: day-to-night, both modalities
        from edge_buffet.data import synth
        from edge_buffet.stream.sources import SynthStreamSource

        config = synth.with_overrides(
            synth.preset("stream", cfg.seed), frames=cfg.frames or DEMO_FRAMES
        )
        return SynthStreamSource(config)
    source = open_source(cfg.source, cfg.fps, cfg.sequence, table, live=cfg.live())
    if cfg.modality_source:
        from edge_buffet.stream.sources import MergedSource

        extra: dict[str, Source] = {}
        for item in cfg.modality_source:
            modality, sep, spec = item.partition("=")
            if not sep or not modality or not spec:
                raise InputError(f"--modality-source {item!r}: use MODALITY=SOURCE, e.g. lidar=DIR")
            extra[modality] = open_source(spec, cfg.fps, modality=modality, live=cfg.live())
        source = MergedSource(source, extra)
    return source


def build_buffet(
    cfg: RunConfig, profile: LatencyProfile, source: Source, table: PredictionTable | None = None
) -> tuple[list[Detector], ClassList | None]:
    """The detectors and the class list: a table's recorded detectors (no portfolio
    given), else the portfolio's (the demo's by default), checked against ``profile``."""
    if table is not None and cfg.portfolio is None:
        from edge_buffet.detectors.recorded import RecordedDetector

        return [RecordedDetector(table, n) for n in table.detector_names], table.classes
    from edge_buffet.core.classes import ClassList
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.detectors.portfolio import load_portfolio

    portfolio = load_portfolio(cfg.portfolio or DEMO_DIR / "portfolio.yaml")
    portfolio.check_profile(profile)
    detectors = build_portfolio(portfolio, cfg.providers, table=table)
    return detectors, ClassList(portfolio.classes) if portfolio.classes else source.info.classes


def default_policy(
    cfg: RunConfig,
    detectors: Sequence[Detector],
    source: Source,
    table: PredictionTable | None,
) -> str:
    """The policy when none is given: the demo's (demo buffet, no table), else the lighting
    heuristic where the source feeds both its detectors, else the first detector it feeds."""
    from edge_buffet.stream.runner import can_feed

    demo_policy = DEMO_DIR / "policy.onnx"
    fed = [d.name for d in detectors if can_feed(d, source.info)] or [d.name for d in detectors]
    if cfg.portfolio is None and table is None and demo_policy.is_file():
        return str(demo_policy)
    if {"fbnet-lidar", "resnet50-fpn-rgb"} <= set(fed):
        return "lighting:fbnet-lidar,resnet50-fpn-rgb"
    return f"single:{fed[0]}"


def run_config(cfg: RunConfig, report: Callable[[str], None] | None = None) -> RunSummary:
    """Run the buffet as ``cfg`` says and return the summary (also in ``cfg.out``/
    summary.json), with ``"policy"`` (the policy run) and, with the comparison,
    ``"singles"`` (:func:`~edge_buffet.stream.runner.compare_singles`). The outputs are checked
    before anything is read; ``report`` gets the policy's note, if any."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.stream.runner import check_outputs, compare_singles, make_policy, run
    from edge_buffet.stream.sinks import finish_run

    # the outputs first: nothing is read (source, table) before they are known to be fine
    check_outputs(cfg.out, **cfg.outputs())
    settings = cfg.settings()
    profile = load_profile(cfg.clock_and_profile()[1])
    table = None
    if cfg.table is not None:
        from edge_buffet.data.table import PredictionTable

        table = PredictionTable.load(cfg.table)
    source = open_stream(cfg, table)
    compare = cfg.compare if cfg.compare is not None else (cfg.demo or table is not None)
    if compare and source.info.live:
        raise InputError(
            f"--compare replays the stream, and {source.info.name} is live: it cannot be read twice"
        )
    detectors, classes = build_buffet(cfg, profile, source, table)
    policy = cfg.policy if cfg.policy is not None else default_policy(cfg, detectors, source, table)
    choice = make_policy(policy, [d.name for d in detectors], cfg.seed, cfg.providers)
    if choice.note and report is not None:
        report(choice.note)
    stream: StreamOptions = {
        "fps": cfg.fps,
        "allow_fallback": cfg.allow_fallback,
        "class_names": classes.names if classes is not None else None,
        "limit": None if cfg.demo else cfg.frames,
    }
    # finish=False: the RUNNING marker stays until the summary (with the comparison) is in
    outputs = cfg.outputs()
    views = _live_view(cfg, [d.name for d in detectors], report)
    doc = run(
        source,
        detectors,
        choice,
        profile,
        cfg.out,
        settings,
        console=cfg.console,
        finish=False,
        sinks=views,
        **outputs,
        **stream,
    )
    doc["policy"] = policy
    try:
        if compare and doc.get("frame_ap") and not doc["stopped_early"]:
            doc["singles"] = compare_singles(
                lambda: open_stream(cfg, table), detectors, profile, settings, **stream
            )
    finally:
        finish_run(cfg.out, doc)
    return doc


def _live_view(
    cfg: RunConfig, names: Sequence[str], report: Callable[[str], None] | None
) -> list[Sink]:
    """The ``--serve`` live view (none without it), its address said through ``report``."""
    if cfg.serve is None:
        return []
    from edge_buffet.stream.view import LiveView, parse_serve

    view = LiveView(*parse_serve(cfg.serve), names)
    if report is not None:
        report(f"edge-buffet: live view on {view.address}")
    return [view]
