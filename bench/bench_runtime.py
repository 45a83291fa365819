"""Runtime overheads, device-clock replay speed and memory over a long run.

    .venv/bin/python bench/bench_runtime.py [--frames 10000] [--kitti tests/data/kitti-tracking]

1. Scheduler and policy time per frame (p50 / p99; target p99 <= 2 ms) on the KITTI
   buffet (RRC + PointRCNN replayed from their recorded outputs) with the committed KITTI
   policy (ONNX, raster84 observation) and with a baseline; then the bare ONNX forward of
   the same network, and a decision's time as a multiple of it (target <= 1.2x).
2. Device-clock replay speed of a ``--frames``-frame synthetic table (3 detectors, a
   random policy, every output written to frames.jsonl): frames per second and the
   multiple of real time at 10 fps (target >= 100x).
3. RSS over that run, sampled every 1,000 frames: flat within +-5 % after warm-up.
4. The live view's cost (``run --serve``): the scheduler's time per frame on the KITTI
   replay with a 288x480 image per frame, without the view and with it and a browser-like
   client (the event stream read, the annotated frame fetched as fast as it comes), side
   by side in one run.
5. The ``sharp`` feature's cost: ``data.types.sharpness`` (the frame's Laplacian variance
   at full resolution) beside the 84x84 observation (``data.types.observation``) on one
   random frame of 480x288 and of 1280x720, best of 10 each, and their ratio.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
from speedrow import row, verdict

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.latency import load_profile, parse_profile
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.detectors.recorded import RecordedDetector
from edge_buffet.lab.build import build_from_kitti
from edge_buffet.stream.runner import FrameOutput, Runtime, Scorer, Sink, make_policy
from edge_buffet.stream.sinks import JsonlSink
from edge_buffet.stream.sources import TableSource

ROOT = Path(__file__).resolve().parent.parent


def overheads(kitti: Path) -> None:
    table = build_from_kitti(kitti, max_age=4)
    profile = load_profile("kitti-buffet")
    for spec in (str(ROOT / "examples" / "kitti" / "policy-coco.onnx"), "alternating"):
        choice = make_policy(spec, table.detector_names)
        rt = Runtime(
            [RecordedDetector(table, n) for n in table.detector_names],
            choice.policy,
            profile,
            10.0,
            observation=choice.observation,
            classes=len(table.classes),
            rank=choice.rank,
        )
        for seq in table.sequences:
            rt.run(TableSource(table, seq.name))
        pol = np.percentile(np.asarray(rt.stats.policy_ms), [50, 99])
        sch = np.percentile(np.asarray(rt.stats.overhead_ms), [50, 99])
        label = "KITTI policy (ONNX, raster84)" if spec.endswith(".onnx") else spec
        print(
            f"{label:<32} frames {rt.stats.frames:>5}  policy p50 {pol[0]:.3f} p99 {pol[1]:.3f} ms"
            f"  scheduler p50 {sch[0]:.3f} p99 {sch[1]:.3f} ms  (target p99 <= 2 ms: "
            f"{'met' if sch[1] <= 2 and pol[1] <= 2 else 'NOT met'})"
        )
        if spec.endswith(".onnx"):
            row(
                f"runtime with the KITTI policy (ONNX, raster84), {rt.stats.frames:,} frames",
                f"policy p50 {pol[0]:.2f} / p99 {pol[1]:.2f} ms a decision, scheduler p50 "
                f"{sch[0]:.2f} / p99 {sch[1]:.2f} ms a frame",
                "p99 <= 2 ms",
                verdict(sch[1] <= 2 and pol[1] <= 2, f"p99 {max(sch[1], pol[1]):.2f} ms"),
            )
        if spec.endswith(".onnx"):
            _bare_forward(choice.policy, pol)


class _WithImages(TableSource):
    """A table's sequence with one fixed RGB image per frame (the live view draws it)."""

    def __init__(
        self, table: PredictionTable, sequence: str, img: np.ndarray, limit: int | None = None
    ) -> None:
        super().__init__(table, sequence)
        self.img, self.limit = img, limit

    def __iter__(self):
        for i, cap in enumerate(super().__iter__()):
            if self.limit is not None and i >= self.limit:
                return
            cap.images = {**cap.images, "rgb": self.img}
            yield cap


#: a browser-like client, in its own process as a browser is: it reads the event stream
#: and fetches the annotated frame after each event it reads (one request at a time, as the
#: page does); prints what it got when the stream ends
_CLIENT = """
import sys, threading, urllib.request
address, got = sys.argv[1], {"events": 0, "frames": 0}
new = threading.Event()
def frames():
    while True:
        new.wait(); new.clear()
        try:
            with urllib.request.urlopen(address + "frame.jpg") as r:
                got["frames"] += r.status == 200 and bool(r.read())
        except OSError:
            return
threading.Thread(target=frames, daemon=True).start()
try:
    with urllib.request.urlopen(address + "events") as r:
        for line in r:
            if line.startswith(b"data:"):
                got["events"] += 1
                new.set()
except OSError:
    pass
print(got["events"], got["frames"])
"""


def _served_run(rt: Runtime, source: TableSource, got: dict[str, int]) -> None:
    """One run with a live view (a sink of ``rt`` for this run) and a client reading it."""
    import subprocess
    import sys

    from edge_buffet.stream.view import LiveView

    view = LiveView("127.0.0.1", 0, rt.names)
    rt.sinks = [view]
    view.start(rt)
    client = subprocess.Popen(
        [sys.executable, "-c", _CLIENT, view.address], stdout=subprocess.PIPE, text=True
    )
    time.sleep(0.3)  # connected before the first frame
    try:
        rt.run(source)
    finally:
        out, _ = client.communicate(timeout=30)
        events, frames = (int(v) for v in out.split())
        got["events"] += events
        got["frames"] += frames
        rt.sinks = []


def live_view(kitti: Path) -> None:
    """The scheduler's time with and without ``--serve`` (and a client), interleaved: as
    fast as the replay goes (a request per frame, the worst case), then paced at a
    camera's 30 fps for 20 s."""
    from edge_buffet.stream.dispatch import RuntimeSettings

    table = build_from_kitti(kitti, max_age=4)
    profile = load_profile("kitti-buffet")
    img = np.random.default_rng(0).integers(0, 255, (288, 480, 3), dtype=np.uint8)
    spec = str(ROOT / "examples" / "kitti" / "policy-coco.onnx")
    longest = max(table.sequences, key=lambda s: s.length)
    cases = (
        ("as fast as it goes", 10.0, RuntimeSettings(), table.sequences, None),
        ("paced at 30 fps", 30.0, RuntimeSettings(realtime=True), [longest], 600),
    )
    for label, fps, settings, seqs, limit in cases:
        result: dict[bool, list[np.ndarray]] = {False: [], True: []}
        got = {"events": 0, "frames": 0}
        for served in (False, True, False, True):  # interleaved: the machine's drift cancels
            choice = make_policy(spec, table.detector_names)
            rt = Runtime(
                [RecordedDetector(table, n) for n in table.detector_names],
                choice.policy,
                profile,
                fps,
                settings,
                observation=choice.observation,
                classes=len(table.classes),
                rank=choice.rank,
            )
            for seq in seqs:
                source = _WithImages(table, seq.name, img, limit)
                _served_run(rt, source, got) if served else rt.run(source)
            result[served].append(np.percentile(np.asarray(rt.stats.overhead_ms), [50, 99]))
        for served, runs in result.items():
            p50, p99 = np.mean(runs, axis=0)
            what = (
                f"with --serve and a client ({got['events']} events read, {got['frames']} "
                "annotated frames fetched)"
                if served
                else "without the live view"
            )
            print(f"live view, {label}: scheduler p50 {p50:.3f} p99 {p99:.3f} ms  {what}")
        (off50, off99), (on50, on99) = (np.mean(result[k], axis=0) for k in (False, True))
        row(
            f"the live view (`--serve`, a client in another process), {label}: scheduler "
            "time a frame with vs without it",
            f"p50 {on50:.3f} vs {off50:.3f} ms, p99 {on99:.2f} vs {off99:.2f} ms",
        )


def _bare_forward(policy: object, decision: np.ndarray) -> None:
    """The same Q-network's bare ONNX forward on one observation, timed right after the
    decisions above: what a decision costs beyond the network (issue 19's ratio; target
    <= 1.2x)."""
    from edge_buffet.stream.policies import OnnxPolicy

    assert isinstance(policy, OnnxPolicy)
    channels = policy.meta.channels or 3
    feed = {"observation": np.zeros((1, channels, 84, 84), np.uint8)}
    run = policy.session.session.run
    times = []
    for _ in range(2000):
        t0 = time.perf_counter()
        run(None, feed)
        times.append((time.perf_counter() - t0) * 1e3)
    bare = np.percentile(np.asarray(times), [50, 99])
    print(
        f"  the bare forward of the same network: p50 {bare[0]:.3f} p99 {bare[1]:.3f} ms; "
        f"a decision / the bare forward: p50 {decision[0] / bare[0]:.2f}x "
        f"p99 {decision[1] / bare[1]:.2f}x (target <= 1.2x: "
        f"{'met' if decision[0] / bare[0] <= 1.2 else 'NOT met'})"
    )
    ratio = decision[0] / bare[0]
    row(
        "a decision (observation, forward, masking) / the bare ONNX forward of the same network",
        f"p50 {ratio:.2f}x ({decision[0]:.3f} vs {bare[0]:.3f} ms), p99 {decision[1] / bare[1]:.2f}x",
        "<= 1.2x",
        verdict(ratio <= 1.2, f"{ratio:.2f}x"),
    )


def quantized(kitti: Path) -> None:
    """The KITTI policy in float and int8 (``export policy --quantize int8`` on the table of
    ``kitti``, with its gate on the policy's validation sequences), each decision forward
    timed side by side (``calibrate --policy``'s interleaved timing; issue 19's target:
    int8 >= 2x faster at equal argmax)."""
    import tempfile

    from edge_buffet.lab.calibrate import compare_policies
    from edge_buffet.rl.export import export_policy
    from edge_buffet.rl.quantize import Reduction

    src = ROOT / "examples" / "kitti" / "policy-coco.onnx"
    table = build_from_kitti(kitti)
    with tempfile.TemporaryDirectory() as tmp:
        table.save(Path(tmp) / "k.npz")
        red = Reduction("int8", "fp32", 1024, 0, 0.99, 0.002, Path(tmp) / "k.npz", "kitti-buffet")
        dst = Path(tmp) / "int8.onnx"
        try:
            doc = export_policy(src, dst, reduction=red)
        except Exception as exc:  # the bundled subset lacks the validation sequences
            print(f"int8 vs float: not measured ({str(exc).splitlines()[0]})")
            return
        flt, q8 = compare_policies([src, dst], runs=3000, warmup=200)
        check = doc["reduction"]
        speed = flt.summary.p50 / q8.summary.p50
        met = "met" if speed >= 2 else f"NOT met (missed by {(1 - speed / 2) * 100:.0f} %)"
        print(
            f"KITTI policy, decision forward (1 thread, interleaved): float p50 "
            f"{flt.summary.p50:.3f} ms, int8 p50 {q8.summary.p50:.3f} ms = {speed:.2f}x faster "
            f"(target >= 2x: {met}); argmax agreement {100 * check['argmax_agreement']:.1f} % "
            f"of {check['validation_observations']} validation observations, validation AP "
            f"{check['val_ap_float']:.4f} float vs {check['val_ap']:.4f} int8"
        )
        row(
            "KITTI policy int8 (`export policy --quantize int8`) vs float, decision forward",
            f"{speed:.2f}x faster (p50 {q8.summary.p50:.3f} vs {flt.summary.p50:.3f} ms); argmax "
            f"{100 * check['argmax_agreement']:.1f} % equal, validation AP "
            f"{check['val_ap'] - check['val_ap_float']:+.4f}",
            ">= 2x at equal argmax",
            verdict(speed >= 2, f"{speed:.2f}x"),
        )


def synthetic_table(frames: int) -> PredictionTable:
    rng = np.random.default_rng(0)
    names = ("fast", "mid", "slow")
    seq_frames, preds = [], {n: [] for n in names}
    start, vel = rng.uniform(0, 400, (6, 2)), rng.uniform(-3, 3, (6, 2))
    for i in range(frames):
        xy = (start + vel * (i % 500)) % 600
        boxes = np.concatenate([xy, xy + 50], axis=1).astype(np.float32)
        labels = np.arange(6) % 2
        seq_frames.append(Frame("long", i, i / 10, GroundTruth(boxes, labels)))
        for j, n in enumerate(names):
            b = boxes + rng.normal(0, 1 + 3 * (2 - j), boxes.shape).astype(np.float32)
            b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
            preds[n].append(Detections(b, rng.uniform(0.3, 1, 6), labels))
    ds = Dataset(
        ClassList(("car", "pedestrian")), (Sequence("long", 10.0, tuple(seq_frames), 700, 700),)
    )
    sets = [PredictionSet(n, "rgb", {"long": tuple(preds[n])}) for n in names]
    return PredictionTable.build(ds, sets, max_age=0, images=False)


class RssProbe(Sink):
    def __init__(self, every: int = 1000) -> None:
        self.every, self.proc, self.samples = every, psutil.Process(), []

    def write(self, out: FrameOutput) -> None:
        if out.frame % self.every == 0:
            self.samples.append(self.proc.memory_info().rss / 2**20)


def replay(frames: int) -> None:
    t0 = time.perf_counter()
    table = synthetic_table(frames)
    built = time.perf_counter() - t0
    profile = parse_profile(
        {
            "device": {"name": "bench", "provenance": {"type": "recorded", "source": "bench"}},
            "detectors": {
                "fast": {"samples_ms": [60.0]},
                "mid": {"samples_ms": [180.0]},
                "slow": {"samples_ms": [330.0]},
            },
        }
    )
    probe = RssProbe()
    with tempfile.TemporaryDirectory() as tmp:
        sinks = [JsonlSink(Path(tmp) / "frames.jsonl", table.classes.names), Scorer("hold"), probe]
        choice = make_policy("random", table.detector_names)
        rt = Runtime(
            [RecordedDetector(table, n) for n in table.detector_names],
            choice.policy,
            profile,
            10.0,
            observation="none",
            sinks=sinks,
        )
        t0 = time.perf_counter()
        rt.run(TableSource(table, "long"))
        wall = time.perf_counter() - t0
        lines = sum(1 for _ in (Path(tmp) / "frames.jsonl").open())
    fps = rt.stats.frames / wall
    print(
        f"\ndevice-clock replay of {rt.stats.frames:,} frames (table built in {built:.0f} s): "
        f"{fps:,.0f} frames/s = {fps / 10:,.0f}x real time at 10 fps (target >= 100x: "
        f"{'met' if fps / 10 >= 100 else 'NOT met'}); {lines:,} lines in frames.jsonl"
    )
    figure = f"{fps:,.0f} frames/s, {fps / 10:,.0f}x real time at 10 fps"
    target, ok = ">= 100x", fps / 10 >= 100
    rss = np.array(probe.samples)
    if len(rss) > 2:
        ref = rss[1]
        drift = float((rss[1:].max() - rss[1:].min()) / ref * 100)
        print(
            "RSS every 1,000 frames (MiB): "
            + " ".join(f"{v:.0f}" for v in rss)
            + f"; spread after the first sample {drift:.1f} % (target within +-5 %: "
            f"{'met' if drift <= 10 and abs(rss[-1] - ref) / ref <= 0.05 else 'NOT met'})"
        )
        figure += f"; RSS {rss.min():.0f}-{rss.max():.0f} MiB throughout ({drift:.1f} % spread)"
        target += ", RSS +-5 %"
        ok = ok and drift <= 10 and abs(rss[-1] - ref) / ref <= 0.05
    row(f"device-clock replay, {rt.stats.frames:,} frames", figure, target, verdict(ok))


def sharp_cost() -> None:
    """Part 5: sharpness() beside observation() on the same frame, best of 10."""
    from edge_buffet.data.types import observation, sharpness

    rng = np.random.default_rng(0)
    for h, w in ((288, 480), (720, 1280)):
        frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        best = {}
        for name, fn in (("sharpness", sharpness), ("84x84 observation", observation)):
            fn(frame)  # warm-up: the first call loads OpenCV's kernels
            times = []
            for _ in range(10):
                t0 = time.perf_counter()
                fn(frame)
                times.append(time.perf_counter() - t0)
            best[name] = min(times) * 1e3
        print(
            f"sharp feature, {w}x{h}: sharpness {best['sharpness']:.2f} ms, 84x84 observation "
            f"{best['84x84 observation']:.2f} ms (x{best['sharpness'] / best['84x84 observation']:.1f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--kitti", type=Path, default=ROOT / "tests" / "data" / "kitti-tracking")
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}")
    overheads(args.kitti)
    quantized(args.kitti)
    replay(args.frames)
    live_view(args.kitti)
    sharp_cost()


if __name__ == "__main__":
    main()
