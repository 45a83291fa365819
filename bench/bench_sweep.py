"""`train --sweep` with the local engine vs ``--engine ray`` on the same trials, side by side.

    .venv/bin/python bench/bench_sweep.py [--kitti ../shared/data/kitti-tracking] [--trials 4]

Needs the [scale] extra. Builds the KITTI table (the bundled subset of tests/data when the
full folder is not given), writes a sweep of ``--trials`` guided trials (examples/kitti's
guided-oracle options, seeds 0, 1, ..., AP@0.5:0.95, one thread each), and runs it twice
through the command line into fresh folders: one trial after another here, then as Ray
Tune trials of one CPU on a local Ray of this machine's CPUs (started inside the timed
command, as a user's first sweep does). Prints each run's seconds, the speed-up, and
whether every trial's validation AP and exported policy are the same on both engines.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from speedrow import row, verdict

TRAIN = ["0000", "0001", "0002", "0003", "0004"]
VAL = ["0005", "0006"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", type=Path, default=Path("tests/data/kitti-tracking"))
    ap.add_argument("--trials", type=int, default=4)
    args = ap.parse_args()
    from edge_buffet.lab.build import build_from_kitti

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        table = build_from_kitti(args.kitti)
        table.save(d / "k.npz")
        names = [s.name for s in table.sequences]
        train = [s for s in TRAIN if s in names] or names[:-1]
        val = [s for s in VAL if s in names]
        if not val:  # the bundled subset: hold out its last training sequence
            train, val = train[:-1], train[-1:]
        sweep = d / "sweep.yaml"
        sweep.write_text(
            "table: k.npz\nprofile: kitti-buffet\niou: coco\n"
            f"train_sequences: {json.dumps(train)}\nval_sequences: {json.dumps(val)}\n"
            "observation: raster84+state-noimage\nlearner: guided\ntarget: oracle\nthreads: 1\n"
            f"grid:\n  seed: {json.dumps(list(range(args.trials)))}\n"
        )
        print(
            f"machine: {os.cpu_count()} cores (bench/report.py names the CPU); table {args.kitti}, "
            f"{args.trials} guided trials (3 rounds x 12 epochs, 5 members), training "
            f"{', '.join(train)}, validation {', '.join(val)}"
        )
        secs, results = {}, {}
        for engine in ("local", "ray"):
            out = d / engine
            env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}
            cmd = [sys.executable, "-m", "edge_buffet", "train", "--sweep", str(sweep)]
            start = time.perf_counter()
            subprocess.run(
                [*cmd, "--out", str(out), "--engine", engine, "--quiet"],
                check=True,
                env=env,
                stdout=subprocess.DEVNULL,
            )
            secs[engine] = time.perf_counter() - start
            manifest = json.loads((out / "sweep.json").read_text())
            results[engine] = {
                t["name"]: (t["val_ap"], (out / t["policy"]).read_bytes())
                for t in manifest["trials"]
            }
        same_ap = all(results["ray"][n][0] == v[0] for n, v in results["local"].items())
        same_files = all(results["ray"][n][1] == v[1] for n, v in results["local"].items())
        print(f"local engine, one trial after another   {secs['local']:7.1f} s")
        print(
            f"--engine ray, one CPU a trial            {secs['ray']:7.1f} s   "
            f"{secs['local'] / secs['ray']:.2f}x"
        )
        print(
            f"validation AP of every trial equal on both engines: {same_ap}; "
            f"exported policies byte-identical: {same_files}"
        )
        row(
            f"`train --sweep`, {args.trials} guided trials on KITTI: `--engine ray` (1 CPU a "
            "trial) vs local",
            f"local {secs['local']:.0f} s, Ray {secs['ray']:.0f} s ({secs['local'] / secs['ray']:.2f}x, "
            "Ray's start included); same validation AP: "
            f"{'yes' if same_ap else 'NO'}, byte-identical policies: {'yes' if same_files else 'NO'}",
            "same results",
            verdict(same_ap),
        )


if __name__ == "__main__":
    main()
