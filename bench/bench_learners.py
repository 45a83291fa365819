"""Training time of every learner on the same KITTI table, side by side in one run.

    .venv/bin/python bench/bench_learners.py [--kitti ../shared/data/kitti-tracking] [--steps 3000]

The fixed split of examples/kitti (train 0000-0004, validate 0005-0006; the bundled subset
of tests/data when the full folder is not given), AP@0.5:0.95, `raster84+state-noimage`:

1. the learnability probe (`edge_buffet.lab.learn.fit_probe`, 3 rounds), whole fit;
2. the guided learner (`train --learner guided` defaults: 3 rounds of 12 epochs), whole fit;
3. Rainbow (`--learner rainbow`, 1 torch thread) and the all-action Rainbow
   (`--learner rainbow-all`): ``--steps`` environment steps with the examples/kitti
   schedule scaled to them, timed, then projected to the 60k steps of examples/kitti and
   the paper's 300k at the same rate.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from speedrow import row

from edge_buffet.core.latency import load_profile
from edge_buffet.lab.build import build_from_kitti
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.lab.learn import fit_probe
from edge_buffet.rl.agent import RainbowConfig, train
from edge_buffet.rl.guided import GuidedConfig, train_guided

TRAIN = ["0000", "0001", "0002", "0003", "0004"]
VAL = ["0005", "0006"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", type=Path, default=Path("tests/data/kitti-tracking"))
    ap.add_argument("--steps", type=int, default=3000, help="Rainbow steps timed per learner")
    args = ap.parse_args()
    table = build_from_kitti(args.kitti)
    names = [s.name for s in table.sequences]
    train_seqs = [s for s in TRAIN if s in names] or names[:-1]
    val_seqs = [s for s in VAL if s in names]
    if not val_seqs:  # the bundled subset: hold out its last training sequence
        train_seqs, val_seqs = train_seqs[:-1], train_seqs[-1:]
    profile = load_profile("kitti-buffet")
    kw = dict(setting="AP@0.5:0.95", observation="raster84+state-noimage")
    env = BuffetEnv(table, profile, sequences=train_seqs, shuffle=True, **kw)
    val = BuffetEnv(table, profile, sequences=val_seqs, **kw)
    frames = sum(s.length for s in env.seqs)
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (bench/report.py names the CPU)")
    print(
        f"table: {args.kitti}, training {', '.join(train_seqs)} ({frames} frames), validation {', '.join(val_seqs)}"
    )
    rows = []
    t0 = time.perf_counter()
    fit_probe(env, val)
    rows.append(("probe (3 rounds)", time.perf_counter() - t0, "whole fit"))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train_guided(env, val, GuidedConfig(threads=1), Path(tmp) / "g")
        rows.append(("guided (3 rounds x 12 epochs)", time.perf_counter() - t0, "whole fit"))
        base = RainbowConfig.from_file(Path("examples/kitti/config.yaml"))
        for label, targets in (("rainbow", "taken"), ("rainbow-all", "all")):
            cfg = RainbowConfig(**{**base.__dict__, "targets": targets}).scaled(args.steps)
            t0 = time.perf_counter()
            train(env, val, cfg, Path(tmp) / label)
            dt = time.perf_counter() - t0
            rate = args.steps / dt
            rows.append(
                (
                    f"{label} ({args.steps} steps, 1 thread)",
                    dt,
                    f"{rate:.0f} steps/s: 60k steps {60_000 / rate / 60:.1f} min, "
                    f"300k {300_000 / rate / 60:.1f} min",
                )
            )
    print(f"\n{'learner':<36} {'seconds':>8}  note")
    for label, secs, note in rows:
        print(f"{label:<36} {secs:>8.1f}  {note}")
    rates = [r[2].split(" steps/s")[0] for r in rows[2:]]
    row(
        f"learners on the KITTI split ({frames:,} training frames)",
        f"probe {rows[0][1]:.1f} s; guided (5 members, 3 rounds x 12 epochs) {rows[1][1]:.0f} s; "
        f"Rainbow {rates[0]} and the all-action Rainbow {rates[1]} steps/s with one thread",
    )


if __name__ == "__main__":
    main()
