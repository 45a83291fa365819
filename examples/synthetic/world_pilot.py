"""A pilot world: would a change to the synthetic world's driving give a policy more to take?

Generates a small data set of the demo preset's 8 condition mixes (3 policy-train and 2
test sequences each, 12 s, seed 7) with the given driving, runs the bundled demo buffet
over it (``table build --portfolio``), and prints ``evaluate``'s rows on the test
sequences with the probe and the known-conditions yardstick fitted on the policy-train
ones, and the share of frames stopped in each split. The detectors are the shipped
ones, trained on the demo preset's world: a pilot says where to look, not what a
retrained buffet would score.

    python examples/synthetic/world_pilot.py --stop-probability 0.9 --start-stopped 0.6 \\
        --out build/pilot-stops      # ~16 min on 2 cores (2 to render, 14 for the table)

Reruns reuse the data and the table in ``--out``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stop-probability", type=float, default=0.6)
    ap.add_argument("--start-stopped", type=float, default=0.4)
    ap.add_argument("--traffic", type=float, default=2.0)  # the demo preset's
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)

    from edge_buffet.core.latency import load_profile
    from edge_buffet.core.report import format_rows
    from edge_buffet.data.synth import DEMO_PLAN, Driving, SynthConfig, write_dataset
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.evaluate import conditions_line, evaluate

    data, table_path = args.out / "data", args.out / "table.npz"
    if not (data / "annotations.json").exists():
        n = len(DEMO_PLAN)
        splits = ("policy-train",) * 3 * n + ("test",) * 2 * n
        driving = Driving(stop_probability=args.stop_probability, start_stopped=args.start_stopped)
        cfg = SynthConfig(
            len(splits), 120, args.seed, 480, 288, splits, DEMO_PLAN * 5,
            rgb_format="jpg", lidar_beams=8, driving=driving, traffic=args.traffic,
        )  # fmt: skip
        write_dataset(cfg, data)
    if not table_path.exists():
        subprocess.run(
            [
                sys.executable, "-m", "edge_buffet", "table", "build", "--quiet",
                "--portfolio", str(ROOT / "edge_buffet/assets/demo/portfolio.yaml"),
                "--data", str(data), "--engine", "ray", "--workers", str(args.workers),
                "--out", str(table_path),
            ],
            check=True,
        )  # fmt: skip
    table = PredictionTable.load(table_path)
    test = [q.name for q in table.sequences if q.name.startswith("test-")]
    train = [q.name for q in table.sequences if q.name.startswith("policy-train-")]
    stopped = table.conditions["motion"] == "stopped"
    for name, seqs in (("policy-train", train), ("test", test)):
        rows = [r for q in table.sequences if q.name in seqs for r in q.rows]
        print(
            f"{name}: {len(seqs)} sequences, {100 * stopped[rows].mean():.0f} % of frames stopped"
        )
    res = evaluate(
        table,
        load_profile("jetson-agx-xavier"),
        sequences=test,
        probe_train=train,
        probe_squares=True,
        lighting=("resnet50-fpn-lidar", "resnet50-fpn-rgb"),
    )
    settings = res["settings"]
    print(
        format_rows(
            ["policy", *settings], [[k, *(v[s] for s in settings)] for k, v in res["rows"].items()]
        )
    )
    print(conditions_line(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
