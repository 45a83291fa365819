"""`table build` with the local engine vs ``--engine ray`` with 1 and 2 workers, side by side.

    .venv/bin/python bench/bench_ray.py [--sequences 4] [--frames 16] [--workers 1,2]

Needs the [scale] extra. Renders a synthetic data set (480x288, RGB + lidar), then builds
the table of the bundled demo buffet (four ONNX detectors) on it: once here, one frame at
a time, and once on a local Ray per worker count (started once, not timed: a cluster
is already up), each checked identical to the local table array for array. Prints the
seconds and the speed-up over the local build. A Ray build pays for its actors' start
(each makes the four ONNX Runtime sessions), so small data sets favour the local build.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from speedrow import row, verdict

from edge_buffet.data import synth
from edge_buffet.data.table import differences
from edge_buffet.lab.build import build_from_portfolio

PORTFOLIO = Path(__file__).resolve().parent.parent / "edge_buffet/assets/demo/portfolio.yaml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--frames", type=int, default=16, help="frames per sequence")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    args = ap.parse_args()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    from edge_buffet.lab.scale import RayEngine

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        config = synth.configure(
            "tiny", 0, sequences=args.sequences, frames=args.frames, width=480, height=288
        )
        synth.write_dataset(config, data)
        n = args.sequences * args.frames
        start = time.perf_counter()
        local = build_from_portfolio(PORTFOLIO, data)
        rows = [("local", "-", "-", time.perf_counter() - start, True)]
        cores = len(os.sched_getaffinity(0))
        start = time.perf_counter()
        ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
        ray_start = time.perf_counter() - start
        try:
            for w in (int(v) for v in args.workers.split(",")):
                start = time.perf_counter()
                with RayEngine(workers=w) as engine:
                    table = build_from_portfolio(PORTFOLIO, data, engine=engine)
                    threads = engine.threads
                seconds = time.perf_counter() - start
                rows.append(("ray", str(w), str(threads), seconds, not differences(table, local)))
        finally:
            ray.shutdown()
    print(
        f"{n} frames ({args.sequences} x {args.frames}, 480x288), demo buffet of 4 ONNX detectors, {cores} CPUs"
    )
    print(f"local Ray start (not counted): {ray_start:.1f} s")
    print(f"{'engine':<7} {'workers':>7} {'threads':>7} {'seconds':>8} {'speed-up':>9}  identical")
    base = rows[0][3]
    for engine_name, w, t, s, same in rows:
        print(
            f"{engine_name:<7} {w:>7} {t:>7} {s:8.1f} {base / s:8.2f}x  {'yes' if same else 'NO'}"
        )
    row(
        f"`table build --engine ray` vs local, {n} synthetic 480x288 frames, the demo buffet",
        f"local {base:.1f} s; "
        + ", ".join(f"{w} worker(s) {s:.1f} s ({base / s:.2f}x)" for _, w, _, s, _ in rows[1:])
        + f"; identical tables: {'yes' if all(r[4] for r in rows[1:]) else 'NO'}",
        "identical to local",
        verdict(all(r[4] for r in rows[1:])),
    )


if __name__ == "__main__":
    main()
