"""Environment steps/s, agent updates/s, and the projected time of the paper's 300k-step run.

    .venv/bin/python bench/bench_rl.py [--kitti tests/data/kitti-tracking] [--seconds 5]

1. BuffetEnv steps per second with a random policy (one core), for the raster84
   observation on a KITTI table and the rgb84 observation on a synthetic table.
2. Rainbow updates per second (batch 32, C51 double Q, fused Adam) on the rgb84 shape
   (3 x 84 x 84) with 1 and 2 torch threads, float32 and bf16 autocast, side by side;
   acting (one forward pass, 1 thread) per second.
3. The projected wall time of the paper's configuration for each of those: 300k steps,
   70k updates (one per 4 steps after 20k), i.e. steps / act-and-step rate + updates /
   update rate.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch

from edge_buffet.core.latency import load_profile, parse_profile
from edge_buffet.data.synth import preset, with_overrides, write_dataset
from edge_buffet.data.table import PredictionTable
from edge_buffet.lab.build import build_from_kitti
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.rl.agent import QNetwork, RainbowConfig, make_optimizer, update
from edge_buffet.rl.math import support


def steps_per_s(env: BuffetEnv, seconds: float) -> float:
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, done, _, _ = env.step(int(rng.integers(env.action_space.n)))  # type: ignore[attr-defined]
        n += 1
        if done:
            env.reset()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", type=Path, default=Path("tests/data/kitti-tracking"))
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} (1 thread)"
    )
    kitti = build_from_kitti(args.kitti, max_age=15)
    env_k = BuffetEnv(kitti, load_profile("kitti-buffet"), observation="raster84")
    with tempfile.TemporaryDirectory() as tmp:
        ds = write_dataset(with_overrides(preset("tiny"), frames=60), tmp)
        from edge_buffet.data.types import PredictionSet

        sets = [
            PredictionSet(n, "rgb", {s.name: tuple(_as_dets(f.gt) for f in s) for s in ds})
            for n in ("a", "b")
        ]
        synth = PredictionTable.build(ds, sets, max_age=15)
    prof = parse_profile(
        {
            "device": {"name": "b", "provenance": {"type": "recorded"}},
            "detectors": {"a": {"samples_ms": [50.0]}, "b": {"samples_ms": [340.0]}},
        }
    )
    env_s = BuffetEnv(synth, prof, observation="rgb84")
    sps_k, sps_s = steps_per_s(env_k, args.seconds), steps_per_s(env_s, args.seconds)
    print(
        f"\nenv steps/s, random policy: raster84 on KITTI {sps_k:,.0f}; rgb84 on synthetic {sps_s:,.0f} (target 50,000)"
    )

    rates = {}
    for threads, precision in ((1, "float32"), (1, "bf16"), (2, "float32"), (2, "bf16")):
        rates[threads, precision] = updates_per_s(threads, precision, args.seconds)
    torch.set_num_threads(1)
    net = QNetwork(3, 4, 51)
    one = torch.randint(0, 256, (1, 3, 84, 84), dtype=torch.uint8)
    n, t0 = 0, time.perf_counter()
    with torch.no_grad():
        while time.perf_counter() - t0 < args.seconds / 2:
            net(one)
            n += 1
    acts = n / (time.perf_counter() - t0)
    print(f"agent: greedy actions/s (1 thread): {acts:.0f}")
    steps, updates = 300_000, (300_000 - 20_000) // 4
    act_steps = steps * 0.5  # epsilon decays linearly from 1 to 0.01: about half are greedy
    print(
        f"\nRainbow updates (batch 32, fused Adam) and the projected paper run ({updates:,} updates):"
    )
    print("threads  precision  updates/s  projected min  target 45 min")
    for (threads, precision), ups in rates.items():
        total = steps / sps_s + act_steps / acts + updates / ups
        verdict = "met" if total <= 45 * 60 else "NOT met"
        print(f"{threads:>7}  {precision:<9}  {ups:>9.1f}  {total / 60:>13.1f}  {verdict}")
    print(
        f"(acting {act_steps / acts / 60:.1f} min and env {steps / sps_s / 60:.1f} min of each total; "
        f"bf16 runs the network passes under CPU bfloat16 autocast)"
    )


def updates_per_s(threads: int, precision: str, seconds: float) -> float:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = RainbowConfig(threads=threads, precision=precision)
    z = support(0, 400, 51)
    net, target = QNetwork(3, 4, 51), QNetwork(3, 4, 51)
    opt = make_optimizer(net, cfg)
    obs = torch.randint(0, 256, (32, 3, 84, 84), dtype=torch.uint8)
    batch = (obs, torch.randint(0, 4, (32,)), torch.rand(32) * 4, torch.full((32,), 0.99**3), obs)
    bf16 = precision == "bf16"
    for _ in range(3):
        update(net, target, opt, z, *batch, bf16=bf16)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        update(net, target, opt, z, *batch, bf16=bf16)
        n += 1
    return n / (time.perf_counter() - t0)


def _as_dets(gt):  # a perfect detector: ground truth as detections
    from edge_buffet.core.detections import Detections

    keep = ~gt.ignore
    return Detections(gt.xyxy[keep], np.ones(int(keep.sum()), np.float32), gt.labels[keep])


if __name__ == "__main__":
    main()
