"""Per-frame AP throughput: edge-buffet vs a pycocotools per-image loop, side by side.

Inputs: (1) 1000 synthetic frames x 10 ground-truth boxes x 50 detections (seeded),
(2) the KITTI tracking frames with the recorded RRC detections. For each, the same
(gt, prediction) pairs go through pycocotools' COCOeval one image at a time (evaluate +
accumulate with imgIds=[image], as the paper's metric needs) and through
``edge_buffet.core.metrics`` one call per frame and batched. Prints ms/frame, the speed-up
ratios and the largest absolute difference from pycocotools. Target: batched >= 4x.

    .venv/bin/python bench/bench_ap.py [--kitti DIR] [--frames 1000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from coco_ref import build_coco, coco_frame_ap
from speedrow import row, verdict

from edge_buffet import Detections, GroundTruth
from edge_buffet.core.metrics import COCO_IOU_THRESHOLDS, frame_ap, frame_ap_batch


def synthetic(n: int, n_gt: int = 10, n_dt: int = 50, seed: int = 0):
    rng = np.random.default_rng(seed)
    gts, preds = [], []
    for _ in range(n):
        xy = rng.uniform(0, 600, (n_gt, 2))
        wh = rng.uniform(10, 120, (n_gt, 2))
        g = np.concatenate([xy, xy + wh], 1)
        labels = rng.integers(0, 3, n_gt)
        gts.append(GroundTruth(g, labels, rng.random(n_gt) < 0.1))
        pick = rng.integers(0, n_gt, n_dt)
        d = g[pick] + rng.normal(0, 8, (n_dt, 4))
        d[:, 2:] = np.maximum(d[:, 2:], d[:, :2] + 1)
        lab = np.where(rng.random(n_dt) < 0.8, labels[pick], rng.integers(0, 3, n_dt))
        preds.append(Detections(d, rng.random(n_dt), lab))
    return gts, preds, 3


def kitti(root: Path):
    from edge_buffet.data.kitti import read_kitti_detections, read_kitti_tracking

    ds = read_kitti_tracking(root)
    p = read_kitti_detections(root, "rrc", ds)
    return [f.gt for f in ds.frames()], [d for s in ds for d in p.for_sequence(s)], len(ds.classes)


def pycocotools_loop(gts, preds, num_classes: int) -> tuple[float, np.ndarray]:
    cg, cd = build_coco(gts, preds, num_classes)
    out = np.empty(len(gts))
    t0 = time.perf_counter()
    for i in range(len(gts)):
        out[i] = coco_frame_ap(cg, cd, i + 1, COCO_IOU_THRESHOLDS)
    return time.perf_counter() - t0, out


def best_of(repeat: int, fn):
    best, result = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def run(name: str, gts, preds, num_classes: int, repeat: int) -> dict[str, float]:
    n = len(gts)
    t_ref, ref = pycocotools_loop(gts, preds, num_classes)
    t_one, one = best_of(
        repeat, lambda: np.array([frame_ap(g, p) for g, p in zip(gts, preds, strict=True)])
    )
    t_batch, batch = best_of(repeat, lambda: frame_ap_batch(gts, preds, "coco"))
    diff = float(max(np.abs(one - ref).max(), np.abs(batch - ref).max()))
    print(
        f"\n{name}: {n} frames, {sum(len(g) for g in gts) / n:.1f} gt and "
        f"{sum(len(p) for p in preds) / n:.1f} detections per frame, AP@[.5:.95]"
    )
    print(f"  {'method':<34}{'ms/frame':>10}{'vs pycocotools':>16}")
    print(f"  {'pycocotools COCOeval per image':<34}{1e3 * t_ref / n:>10.3f}{1.0:>15.1f}x")
    print(
        f"  {'edge_buffet frame_ap per frame':<34}{1e3 * t_one / n:>10.3f}{t_ref / t_one:>15.1f}x"
    )
    print(
        f"  {'edge_buffet frame_ap_batch':<34}{1e3 * t_batch / n:>10.3f}{t_ref / t_batch:>15.1f}x"
    )
    print(f"  max |difference| from pycocotools: {diff:.2e}   mean AP {ref.mean():.4f}")
    return {"ratio_single": t_ref / t_one, "ratio_batch": t_ref / t_batch, "max_diff": diff}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--kitti", type=Path, help="KITTI tracking root (e.g. tests/data/kitti-tracking)"
    )
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="edge-buffet timings: best of N")
    args = ap.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}, numpy {np.__version__}"
    )
    print(f"COCO thresholds: {COCO_IOU_THRESHOLDS.size}")
    results = [run("synthetic", *synthetic(args.frames), args.repeat)]
    if args.kitti:
        results.append(run(f"KITTI {args.kitti}", *kitti(args.kitti), args.repeat))
    ok = all(r["ratio_batch"] >= 4 and r["max_diff"] <= 1e-9 for r in results)
    print(f"\ntarget (batched >= 4x pycocotools, difference <= 1e-9): {'met' if ok else 'NOT met'}")
    names = ["synthetic", "KITTI"][: len(results)]
    worst = min(r["ratio_batch"] for r in results)
    row(
        "per-frame AP, `frame_ap_batch` vs pycocotools' `COCOeval` per image (AP@[.5:.95])",
        ", ".join(f"{r['ratio_batch']:.1f}x ({n})" for r, n in zip(results, names, strict=True))
        + f"; equal within {max(r['max_diff'] for r in results):.0e}",
        ">= 4x, difference <= 1e-9",
        verdict(ok, f"{worst:.1f}x"),
    )
    row(
        "`frame_ap` one frame at a time vs pycocotools",
        ", ".join(f"{r['ratio_single']:.1f}x ({n})" for r, n in zip(results, names, strict=True)),
    )


if __name__ == "__main__":
    main()
