"""Prediction-table load time: a 10k-frame table with 4 detectors and 84x84 observations.

    .venv/bin/python bench/bench_table.py [--frames 10000] [--detectors 4]

Builds a synthetic table (random boxes, every frame with an observation, AP cache for
ages 0..15), saves it, and prints the file size and the best-of-5 load time.
Target: well under a second.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from speedrow import row, verdict

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.data.ragged import pack_dets, pack_gt
from edge_buffet.data.table import DEFAULT_MAX_AGE, PredictionTable
from edge_buffet.data.types import DetectorInfo, SequenceInfo


def synthetic_table(n: int, n_det: int, seed: int = 0) -> PredictionTable:
    rng = np.random.default_rng(seed)

    def boxes(k: int) -> np.ndarray:
        xy = rng.uniform(0, 400, (k, 2))
        return np.concatenate([xy, xy + rng.uniform(5, 80, (k, 2))], 1)

    gts = [GroundTruth(boxes(8), rng.integers(0, 3, 8)) for _ in range(n)]
    preds = [
        [Detections(boxes(20), rng.random(20), rng.integers(0, 3, 20)) for _ in range(n)]
        for _ in range(n_det)
    ]
    seq_len = 200
    seqs = tuple(
        SequenceInfo(f"{i:04d}", 10.0, s, min(seq_len, n - s))
        for i, s in enumerate(range(0, n, seq_len))
    )
    return PredictionTable(
        classes=ClassList(("car", "pedestrian", "cyclist")),
        sequences=seqs,
        detectors=tuple(DetectorInfo(f"det{i}", "rgb") for i in range(n_det)),
        settings=("AP@0.7", "AP@0.5", "AP@0.5:0.95"),
        thresholds=(np.array([0.7]), np.array([0.5]), np.linspace(0.5, 0.95, 10)),
        frame_index=np.concatenate([np.arange(s.length) for s in seqs]),
        timestamp=np.concatenate([np.arange(s.length) / 10.0 for s in seqs]),
        mean_pixel=rng.uniform(0, 255, n).astype(np.float32),
        sharpness=rng.uniform(0, 5000, n).astype(np.float32),
        obs_index=np.arange(n),
        obs=rng.integers(0, 256, (n, 3, 84, 84), dtype=np.uint8),
        gt_rows=pack_gt(gts),
        pred_rows=tuple(pack_dets(p) for p in preds),
        ap_cache=rng.random((3, n_det, n, DEFAULT_MAX_AGE + 1)),
        empty_ap=np.zeros(n),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--detectors", type=int, default=4)
    args = ap.parse_args()
    table = synthetic_table(args.frames, args.detectors)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "table.npz"
        t0 = time.perf_counter()
        table.save(path)
        t_save = time.perf_counter() - t0
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            loaded = PredictionTable.load(path)
            times.append(time.perf_counter() - t0)
        size = path.stat().st_size / 2**20
    assert loaded.num_frames == args.frames
    print(f"table: {args.frames} frames, {args.detectors} detectors, observations on every frame")
    print(
        f"  file size {size:.1f} MiB, save {t_save:.2f} s, load best {min(times) * 1e3:.0f} ms "
        f"(median {sorted(times)[2] * 1e3:.0f} ms); target well under 1 s: "
        f"{'met' if min(times) < 0.5 else 'NOT met'}"
    )
    row(
        f"prediction table of {args.frames:,} frames, {args.detectors} detectors, an "
        f"observation on every frame ({size:.0f} MiB)",
        f"save {t_save:.2f} s, load {min(times) * 1e3:.0f} ms (best of 5)",
        "load well under 1 s (< 0.5 s)",
        verdict(min(times) < 0.5, f"{min(times):.2f} s"),
    )


if __name__ == "__main__":
    main()
