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
4. The agent's update against the same C51 update written as a plain PyTorch loop
   (:func:`plain_update`: CleanRL style, torch.optim.Adam's for-loop, separate passes, no
   autocast), on the same batch from the same weights, timed interleaved in one run; the
   agent runs with the threads and precision the training's start-up probe picks
   (:mod:`edge_buffet.rl.probe`, reported first), the plain loop in float32 with the same
   threads. Target: the agent >= 2x the plain loop. ``--compare-only`` runs only this.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
import torch
from speedrow import row
from speedrow import verdict as mark

from edge_buffet.core.latency import load_profile, parse_profile
from edge_buffet.data.synth import preset, with_overrides, write_dataset
from edge_buffet.data.table import PredictionTable
from edge_buffet.lab.build import build_from_kitti
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.rl.agent import QNetwork, RainbowConfig, make_optimizer, probe_job, update
from edge_buffet.rl.math import support
from edge_buffet.rl.probe import settle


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
    ap.add_argument("--compare-only", action="store_true", help="only part 4")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__} (1 thread)"
    )
    if args.compare_only:
        compare_with_plain(args.seconds)
        return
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
    row(
        "env steps/s, random policy",
        f"{sps_k / 1e3:.1f}k (raster84, KITTI), {sps_s / 1e3:.0f}k (rgb84, synthetic)",
        ">= 50k",
        mark(min(sps_k, sps_s) >= 50_000, f"{min(sps_k, sps_s) / 1e3:.1f}k"),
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
    _projected(rates, sps_s, acts)
    compare_with_plain(args.seconds)


def _projected(rates: dict, sps_s: float, acts: float) -> None:
    """Part 3: the paper run's projected wall time at each update rate."""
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
    for precision in ("float32", "bf16"):
        one, two = rates[1, precision], rates[2, precision]
        mins = [
            (steps / sps_s + act_steps / acts + updates / rates[t, precision]) / 60 for t in (1, 2)
        ]
        row(
            f"Rainbow updates/s (batch 32, fused Adam), {precision}"
            + (" autocast" if precision == "bf16" else ""),
            f"{one:.1f} with 1 torch thread, {two:.1f} with 2: the paper's 300k steps "
            f"({updates // 1000}k updates) in {mins[0]:.0f} / {mins[1]:.0f} min",
            "<= 45 min",
            mark(min(mins) <= 45, f"best {min(mins):.0f} min"),
        )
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


def plain_update(
    net: QNetwork,
    target: QNetwork,
    opt: torch.optim.Optimizer,
    z: torch.Tensor,
    batch: tuple[torch.Tensor, ...],
) -> float:
    """One double-Q C51 update written as a plain PyTorch loop would: three separate
    network passes, the categorical projection spelt out, backward, the same gradient-norm
    clip (10) as the agent, then ``opt`` (a default torch.optim.Adam)."""
    obs, actions, returns, discounts, next_obs = batch
    n_atoms = z.shape[0]
    lo, hi = z[0].item(), z[-1].item()
    width = (hi - lo) / (n_atoms - 1)
    rows = torch.arange(obs.shape[0])
    with torch.no_grad():
        chosen = (net(next_obs).exp() * z).sum(dim=2).argmax(dim=1)  # online net picks
        p_next = target(next_obs).exp()[rows, chosen]  # target net evaluates
        shifted = torch.clamp(returns[:, None] + discounts[:, None] * z[None, :], lo, hi)
        pos = (shifted - lo) / width  # fractional atom index of each shifted atom
        below, above = pos.floor(), pos.ceil()
        # an exact hit (below == above) would get weight 0 from both sides: give it to below
        w_below = (above - pos) + (below == above).float()
        w_above = pos - below
        m = torch.zeros_like(p_next)
        m.scatter_add_(1, below.long(), p_next * w_below)
        m.scatter_add_(1, above.long(), p_next * w_above)
    logp = net(obs)[rows, actions]
    loss = -(m * logp).sum(dim=1).mean()
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0, foreach=False)
    opt.step()
    return loss.item()


def _pair(shape: tuple[int, int, int], cfg: RainbowConfig) -> tuple[object, ...]:
    """The agent's and the plain loop's networks and optimizers, from the same weights."""
    channels, actions, atoms = shape
    torch.manual_seed(0)
    net, target = QNetwork(channels, actions, atoms), QNetwork(channels, actions, atoms)
    target.load_state_dict(net.state_dict())
    p_net, p_target = QNetwork(channels, actions, atoms), QNetwork(channels, actions, atoms)
    p_net.load_state_dict(net.state_dict())
    p_target.load_state_dict(net.state_dict())
    # on the CPU torch.optim.Adam's default is its for-loop (foreach needs CUDA or XPU)
    p_opt = torch.optim.Adam(p_net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, foreach=False)
    return net, target, make_optimizer(net, cfg), p_net, p_target, p_opt


def _same_computation(nets: tuple[object, ...], z: torch.Tensor, batch: tuple) -> str:
    """The first step of both from equal weights: the losses, and the weights after it."""
    net, target, opt, p_net, p_target, p_opt = nets
    a = update(net, target, opt, z, *batch)  # type: ignore[arg-type]
    b = plain_update(p_net, p_target, p_opt, z, batch)  # type: ignore[arg-type]
    if not math.isclose(a, b, rel_tol=1e-5):
        raise SystemExit(f"not the same computation: loss {a!r} (agent) vs {b!r} (plain loop)")
    diff = max(
        float((x.detach() - y.detach()).abs().max())
        for x, y in zip(net.parameters(), p_net.parameters(), strict=True)  # type: ignore[attr-defined]
    )
    if diff > 1e-6:
        raise SystemExit(f"not the same computation: weights differ by {diff:.2e} after a step")
    return f"first-step loss {a:.7f} (agent) vs {b:.7f} (plain), weights after it within {diff:.1e}"


def compare_with_plain(seconds: float, shape: tuple[int, int, int] = (3, 4, 51)) -> None:
    """Part 4: the agent's update vs :func:`plain_update`, interleaved, on one batch."""
    cfg = RainbowConfig()
    got = settle("auto", "auto", lambda: probe_job((*shape, cfg.hidden, cfg.batch_size)))
    print(f"\nstart-up probe (what `train` would use here): {got.describe()}")
    torch.set_num_threads(got.threads)
    z = support(0, 400, shape[2])
    gen = torch.Generator().manual_seed(1)
    obs = torch.randint(
        0, 256, (2 * cfg.batch_size, shape[0], 84, 84), dtype=torch.uint8, generator=gen
    )
    batch = (
        obs[: cfg.batch_size],
        torch.randint(0, shape[1], (cfg.batch_size,), generator=gen),
        torch.rand(cfg.batch_size, generator=gen) * 4,
        torch.full((cfg.batch_size,), 0.99**3),
        obs[cfg.batch_size :],
    )
    nets = _pair(shape, cfg)
    print(_same_computation(nets, z, batch))
    net, target, opt, p_net, p_target, p_opt = nets
    bf16 = got.precision == "bf16"
    jobs = {
        "plain loop, float32": lambda: plain_update(p_net, p_target, p_opt, z, batch),
        "agent, float32": lambda: update(net, target, opt, z, *batch),
        f"agent, {got.precision} (as probed)": lambda: update(
            net, target, opt, z, *batch, bf16=bf16
        ),
    }
    if not bf16:
        del jobs["agent, float32"]  # the probe's pick is float32: one row
    rates = _interleaved_rates(jobs, seconds)
    plain = rates["plain loop, float32"]
    print(
        f"updates/s, {got.threads} thread(s), batch {cfg.batch_size}, interleaved rounds (median):"
    )
    for name, r in rates.items():
        print(f"  {name:<28} {r:>7.1f}  {r / plain:.2f}x the plain loop")
    ratio = list(rates.values())[-1] / plain  # the agent as the probe set it up
    verdict = "met" if ratio >= 2 else f"NOT met (missed by {(1 - ratio / 2) * 100:.0f} %)"
    print(f"target: the agent as probed >= 2x the plain loop: {ratio:.2f}x, {verdict}")
    row(
        "one C51 update: the agent (as `train`'s start-up probe sets it up) vs a plain PyTorch "
        "loop (CleanRL style) on the same batch, interleaved",
        f"{ratio:.2f}x the plain loop ({got.threads} thread(s), {got.precision}, as probed)",
        ">= 2x",
        verdict,
    )


def _interleaved_rates(jobs: dict, seconds: float) -> dict[str, float]:
    """Updates/s of each job: rounds of 3 updates each in turn, for about ``seconds`` a
    job; the median round (a load that comes and goes hits every job alike)."""
    for job in jobs.values():
        job()  # warm up
    times: dict[str, list[float]] = {name: [] for name in jobs}
    t_end = time.perf_counter() + seconds * len(jobs)
    while time.perf_counter() < t_end or len(times[next(iter(jobs))]) < 5:
        for name, job in jobs.items():
            t0 = time.perf_counter()
            for _ in range(3):
                job()
            times[name].append((time.perf_counter() - t0) / 3)
    return {name: 1 / float(np.median(ts)) for name, ts in times.items()}


def _as_dets(gt):  # a perfect detector: ground truth as detections
    from edge_buffet.core.detections import Detections

    keep = ~gt.ignore
    return Detections(gt.xyxy[keep], np.ones(int(keep.sum()), np.float32), gt.labels[keep])


if __name__ == "__main__":
    main()
