"""Synthetic world: generation speed on one core, and how hard the data is.

    .venv/bin/python bench/bench_synth.py [--frames 150] [--width 480 --height 288]
        [--traffic 1] [--lidar-beams 32]   (the demo preset: --lidar-beams 8)

1. Frames per second of rendering (RGB + lidar + ground truth) per condition (and at
   night with a 33 ms longest exposure, whose motion blur costs up to 8 image samples a
   pixel, at night with the lamps' veiling glare at 16, and on a rainy night with drops
   on the windshield covering up to 0.4 of the image), on one core (OpenCV and
   BLAS limited to one thread; the fastest of --repeats passes), and of the full write
   path (PNG or, as the demo preset writes, JPEG encoding, and annotations). Targets at
   480x288:
   >= 50 frames/s rendering, >= 30 rendering and writing JPEG.
2. The same scenes rendered by day, at dusk and by night (same seed: same road, same
   objects, only the light differs): the lidar connected-components baseline's AP@0.5
   and the fraction of objects each sensor can see (edge_buffet.data.difficulty).
3. The drive: the share of frames the ego is stopped and its mean speed over 1,000 drawn
   12 s sequences; over the demo preset's sequences 16-47 (16 policy-train, 16 test), the
   pedestrian labels per car and what blocking costs a perfect detector: the per-frame
   AP of the ground truth of k frames ago (k = 1..3), and of a big model's credit under
   eq. 1 at 10 Hz on the Xavier profile (it blocks 3 frames: a decision frame gets its
   own boxes, the next 3 the previous decision's), while moving and while stopped.
4. The lidar's beams: over the demo preset's policy-train sequences 16-23 (every 4th
   frame), the lidar returns inside each labelled (not ignored) box, by box height, for
   a 16- and an 8-beam sensor (the same scenes: the beam count changes only the lidar).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import tempfile
import time
from collections.abc import Callable

import cv2
import numpy as np
from speedrow import row, verdict

from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.metrics import frame_ap_settings
from edge_buffet.core.report import format_rows
from edge_buffet.data.difficulty import baseline_report
from edge_buffet.data.synth import (
    SYNTH_CLASSES,
    Conditions,
    SynthConfig,
    ego_motion,
    generate,
    preset,
    with_overrides,
    write_dataset,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=288)
    ap.add_argument(
        "--traffic", type=float, default=1.0, help="SynthConfig.traffic for part 1 (default 1)"
    )
    ap.add_argument(
        "--lidar-beams",
        type=int,
        default=32,
        help="SynthConfig.lidar_beams for part 1 (default 32, SynthConfig's; the demo preset's 8)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="passes over each condition's frames for the render and JPEG figures; the "
        "fastest counts (default 3: on a shared VM a single pass can be slowed by its neighbours)",
    )
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores (1 used), Python {platform.python_version()}"
    )
    conditions = {
        "day": Conditions(),
        "night": Conditions(((0.0, "night"),)),
        "fog": Conditions(((0.0, "day"),), "fog"),
        "rain, dusk": Conditions(((0.0, "dusk"),), "rain"),
        # the motion blur of a long exposure (dataset synth --max-exposure; off by default)
        "night, 33 ms exposure": Conditions(((0.0, "night"),)),
        # the veiling glare of oncoming headlights (dataset synth --lamp-glare; off by default)
        "night, lamp glare 16": Conditions(((0.0, "night"),)),
        # rain on the windshield (dataset synth --wet-glass; 0.4 in the demo and stream presets)
        "rain, night, wet glass 0.4": Conditions(((0.0, "night"),), "rain"),
    }
    traffic = "" if args.traffic == 1 else f", traffic {args.traffic:g}"
    traffic += "" if args.lidar_beams == 32 else f", {args.lidar_beams} lidar beams"
    rows = []
    for name, cond in conditions.items():
        cfg = SynthConfig(
            1,
            args.frames,
            1,
            args.width,
            args.height,
            conditions=(cond,),
            traffic=args.traffic,
            lidar_beams=args.lidar_beams,
            max_exposure=0.033 if "exposure" in name else 0.0,
            lamp_glare=16.0 if "lamp glare" in name else 0.0,
            wet_glass=0.4 if "wet glass" in name else 0.0,
        )
        n = args.frames
        render = n / best_time(lambda cfg=cfg: sum(1 for _ in generate(cfg)), args.repeats)
        writes = []
        for fmt, repeats in (("png", 1), ("jpg", args.repeats)):  # lossless; the demo's JPEG
            fmt_cfg = with_overrides(cfg, rgb_format=fmt)
            writes.append(n / best_time(lambda c=fmt_cfg: write_to_temp(c), repeats))
        rows.append([name, n, render, *writes])
    print(
        f"\ngeneration at {args.width}x{args.height}{traffic} (targets: >= 50 frames/s rendering, >= 30 "
        "rendering and writing with the demo preset's JPEG)"
    )
    print(
        format_rows(
            ["condition", "frames", "render fps", "+write png fps", "+write jpg fps"],
            rows,
            digits=1,
        )
    )
    worst, worst_jpg = min(r[2] for r in rows), min(r[4] for r in rows)
    met = worst >= 50 and worst_jpg >= 30
    print(
        f"slowest condition renders at {worst:.1f} frames/s, {worst_jpg:.1f} written as JPEG: "
        f"target {'met' if met else 'NOT met'}"
    )
    row(
        f"synthetic world at {args.width}x{args.height}{traffic}, one core",
        f"render {worst:.0f}-{max(r[2] for r in rows):.0f} frames/s by condition; render and "
        f"write {min(r[3] for r in rows):.0f}-{max(r[3] for r in rows):.0f} (PNG), "
        f"{worst_jpg:.0f}-{max(r[4] for r in rows):.0f} (JPEG)",
        "render >= 50, render and write (JPEG) >= 30",
        verdict(met, f"{worst:.1f} / {worst_jpg:.1f}"),
    )

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for level in ("day", "dusk", "night"):
            cfg = SynthConfig(
                2, 40, 21, args.width, args.height, conditions=(Conditions(((0.0, level),)),)
            )
            ds = write_dataset(cfg, os.path.join(tmp, level))
            r = baseline_report(ds)
            d = r["detectability"]
            rows.append(
                [
                    level,
                    r["frames"],
                    d["objects"],
                    r["lidar_components_ap50"],
                    d["rgb_sees"],
                    d["lidar_sees"],
                ]
            )
    print("\nthe same scenes by day, at dusk and by night")
    print(
        format_rows(
            ["light", "frames", "objects", "lidar-CC AP@0.5", "RGB sees", "lidar sees"], rows
        )
    )
    drive()
    beams()


def best_time(work: Callable[[], object], repeats: int) -> float:
    """The fastest of ``repeats`` runs of ``work``, s (the least disturbed one)."""
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        work()
        times.append(time.perf_counter() - t0)
    return min(times)


def write_to_temp(cfg: SynthConfig) -> None:
    """Render ``cfg`` and write it, images and annotations, to a folder then removed."""
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(cfg, tmp)


def beams() -> None:
    rows = []
    for n in (16, 8):
        counts: dict[str, list[float]] = {}
        for f in generate(with_overrides(preset("demo"), sequences=24, lidar_beams=n)):
            if f.tags["split"] == "detector-train" or f.index % 4:
                continue
            hit = f.lidar.any(-1)
            for box, ignore in zip(f.gt.xyxy, f.gt.ignore, strict=True):
                if ignore:
                    continue
                x0, y0, x1, y1 = np.round(box).astype(int)
                h = y1 - y0
                band = (
                    "< 15 px"
                    if h < 15
                    else "15-30 px"
                    if h < 30
                    else "30-60 px"
                    if h < 60
                    else ">= 60 px"
                )
                # each return is drawn 2 pixels wide
                counts.setdefault(band, []).append(hit[y0 : y1 + 1, x0 : x1 + 1].sum() / 2)
        for band in ("< 15 px", "15-30 px", "30-60 px", ">= 60 px"):
            c = np.array(counts.get(band, [np.nan]))
            rows.append([n, band, len(c), float(np.median(c)), float((c >= 3).mean())])
    print("\nlidar returns per labelled object, demo preset sequences 16-23, every 4th frame")
    print(format_rows(["beams", "box height", "objects", "median returns", ">= 3 returns"], rows))


def _held(gt: GroundTruth) -> Detections:
    keep = ~gt.ignore
    return Detections(gt.xyxy[keep], np.ones(int(keep.sum()), np.float32), gt.labels[keep])


def drive() -> None:
    motions = [ego_motion(np.random.default_rng(seed), 120) for seed in range(1000)]
    stopped = np.mean([(m.v < 0.5).mean() for m in motions])
    speed = np.mean([m.v.mean() for m in motions])
    print(
        f"\nthe drive (default Driving, 1,000 sequences of 12 s): {100 * stopped:.1f} % of frames "
        f"stopped, mean speed {speed:.2f} m/s ({3.6 * speed:.1f} km/h)"
    )
    # the demo preset's sequences 16-47 (16 policy-train, 16 test; not 48-55, added later)
    by: dict[str, list] = {}
    for f in generate(with_overrides(preset("demo"), sequences=48)):
        if f.tags["split"] != "detector-train":
            by.setdefault(f.sequence, []).append((f.gt, f.tags["ego_speed"] < 0.5))
    gts = [g for seq in by.values() for g, _ in seq]
    stop = np.array([st for seq in by.values() for _, st in seq])
    people = sum(int((g.labels == SYNTH_CLASSES.label("pedestrian")).sum()) for g in gts)
    cars = sum(int((g.labels == SYNTH_CLASSES.label("car")).sum()) for g in gts)
    print(
        f"\nthe demo preset's sequences 16-47 ({len(gts)} frames, "
        f"{100 * stop.mean():.1f} % stopped): {people / cars:.2f} pedestrian labels per car"
    )
    rows = []
    # a perfect detector's boxes of k frames ago; and the eq. 1 credit of a big model on
    # the Xavier profile at 10 Hz (blocks 3 frames): a decision frame gets its own boxes,
    # the 3 frames after it the previous decision's (5-7 frames old)
    patterns = {f"held {k}": (lambda i, k=k: i - k) for k in (1, 2, 3)}
    patterns["eq. 1, period 4"] = lambda i: i if i % 4 == 0 else i - i % 4 - 4
    fresh = frame_ap_settings(gts, [_held(g) for g in gts], ("coco", 0.5, 0.7))
    for name, back in patterns.items():
        pairs = [
            (seq[i][0], _held(seq[back(i)][0]), seq[i][1])
            for seq in by.values()
            for i in range(len(seq))
            if back(i) >= 0
        ]
        st = np.array([p[2] for p in pairs])
        aps = frame_ap_settings([p[0] for p in pairs], [p[1] for p in pairs], ("coco", 0.5, 0.7))
        for ap, iou in zip(aps, ("AP@0.5:0.95", "AP@0.5", "AP@0.7"), strict=True):
            rows.append([name, iou, ap[~st].mean(), ap[st].mean(), ap.mean()])
    print(
        "a perfect detector's boxes held (fresh: "
        + ", ".join(f"{v.mean():.3f}" for v in fresh)
        + " at AP@0.5:0.95 / 0.5 / 0.7)"
    )
    print(format_rows(["credit", "setting", "moving", "stopped", "all"], rows))


if __name__ == "__main__":
    main()
