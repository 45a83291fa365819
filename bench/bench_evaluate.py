"""``evaluate``'s learned-policy play: one decision at a time vs every sequence in lock-step.

    .venv/bin/python bench/bench_evaluate.py [--table build/kitti-table.npz]
        [--sequences 0007,0008,0009,0010] [--repeats 3]

For each shipped KITTI policy (``examples/kitti/policy-*.onnx``, profile ``kitti-buffet``)
on the evaluated sequences, as ``evaluate`` builds its env: :func:`edge_buffet.lab.env.play`
(one ONNX forward per decision) and :func:`edge_buffet.lab.env.play_batched` (one forward
per step for all the sequences still running), interleaved ``--repeats`` times (the
machine's drift cancels) and the best of each kept. Prints frames per second, the multiple
of real time at 10 fps (issue 19's target: >= 1000x), the speed-up, and whether the two
gave the same mean AP, action counts and schedules (they must). Also both ways on every
sequence of the table (a bigger batch). Timings on a busy machine are distorted; the
speed-up, taken in the same run, is the figure to compare.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from speedrow import row, verdict

from edge_buffet.core.latency import load_profile
from edge_buffet.data.table import PredictionTable
from edge_buffet.lab.env import BuffetEnv, play, play_batched
from edge_buffet.stream.policies import OnnxPolicy

ROOT = Path(__file__).resolve().parent.parent
TARGET = 1000.0  # x real time at 10 fps


def _timed(run: Callable[[], tuple[float, object, list[list[int]]]]) -> tuple[float, tuple]:
    t0 = time.perf_counter()
    result = run()
    return time.perf_counter() - t0, result


def compare(
    table: PredictionTable, policy_path: Path, sequences: Sequence[str] | None, repeats: int
) -> tuple[float, float, bool]:
    """Sequential and lock-step play of one policy on ``sequences``, side by side."""
    pol = OnnxPolicy(policy_path, table.detector_names, name=policy_path.stem)
    env = BuffetEnv(
        table,
        load_profile("kitti-buffet"),
        table.detector_names,
        pol.meta.text("setting", "AP@0.5:0.95"),
        observation=pol.observation,
        sequences=sequences,
    )
    frames = sum(s.length for s in env.seqs)
    first, _ = env.reset()
    pol.act_batch([first, first])  # warm up (and the batch check) before timing
    best = {"sequential": float("inf"), "lock-step": float("inf")}
    results = {}
    for _ in range(repeats):
        for label, run in (
            ("sequential", lambda: play(env, pol.act, pol.reset)),
            ("lock-step", lambda: play_batched(env, pol.act_batch)),
        ):
            wall, results[label] = _timed(run)
            best[label] = min(best[label], wall)
    seq_ap, seq_counts, seq_plan = results["sequential"]
    bat_ap, bat_counts, bat_plan = results["lock-step"]
    same = seq_ap == bat_ap and (seq_counts == bat_counts).all() and seq_plan == bat_plan
    where = f"{len(env.seqs)} sequences, {frames:,} frames"
    print(f"{policy_path.name} ({pol.observation}, {where}):")
    for label, wall in best.items():
        fps = frames / wall
        print(
            f"  {label:<10} {wall * 1e3:8.1f} ms  {fps:9,.0f} frames/s = {fps / 10:7,.0f}x real "
            f"time at 10 fps (target >= {TARGET:,.0f}x: {'met' if fps / 10 >= TARGET else 'NOT met'})"
        )
    print(
        f"  lock-step speed-up {best['sequential'] / best['lock-step']:.2f}x; same mean AP "
        f"({bat_ap:.12f}), action counts and schedules: {'yes' if same else 'NO'}"
    )
    return frames / best["lock-step"] / 10, best["sequential"] / best["lock-step"], bool(same)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", type=Path, default=ROOT / "build" / "kitti-table.npz")
    ap.add_argument("--sequences", default="0007,0008,0009,0010")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--kitti", type=Path, help="KITTI root to build the table from if --table is missing"
    )
    args = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}")
    if args.table.is_file() or args.kitti is None:
        table = PredictionTable.load(args.table)
    else:
        from edge_buffet.lab.build import build_from_kitti

        table = build_from_kitti(args.kitti)
        print(f"(no {args.table}: the table built from {args.kitti})")
    policies = sorted((ROOT / "examples" / "kitti").glob("policy-*.onnx"))
    names = {s.name for s in table.sequences}
    results = {}
    for seqs in ([s for s in args.sequences.split(",") if s in names] or None, None):
        print(f"\n--- {'the test sequences' if seqs else 'every sequence of the table'}")
        results[seqs is None] = [compare(table, path, seqs, args.repeats) for path in policies]
    test = results[False]
    low = min(r[0] for r in test)
    row(
        "`evaluate`'s policy play, all sequences in lock-step (one forward for all) vs one "
        "decision at a time, the KITTI policies on the test sequences",
        f"{low:,.0f}-{max(r[0] for r in test):,.0f}x real time at 10 fps; "
        f"{min(r[1] for r in test):.2f}-{max(r[1] for r in test):.2f}x the sequential play; "
        f"same AP, actions and schedules: {'yes' if all(r[2] for r in test) else 'NO'}",
        f">= {TARGET:,.0f}x real time, same numbers",
        verdict(
            low >= TARGET and all(r[2] for r in test), f"{low:,.0f}x: {TARGET / low:.1f}x short"
        ),
    )


if __name__ == "__main__":
    main()
