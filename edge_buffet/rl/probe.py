"""The update settings a machine runs fastest: torch threads and precision, by a short probe.

``threads: auto`` and ``precision: auto`` (:class:`~edge_buffet.rl.agent.RainbowConfig`)
are settled here before the first update, by timing a few C51 updates of the run's own
network shape (channels, actions, atoms, hidden size, batch) under each candidate: 1, 2
and all the CPUs this process may use for threads; float32 and bf16 for precision. Which
is faster differs by machine: bf16 autocast was 10x slower than float32 on a Xeon without
AMX and faster on one with AMX-BF16; 2 threads were 1.5x faster than 1 on an idle 2-core
VM and slower on a busy one.

float32 updates are bit-reproducible on one machine with the same thread count; bf16 ones
are not. So auto picks bf16 only where it is at least :data:`BF16_GAIN` (1.3x) faster than
the best float32, and more threads only where they are at least :data:`THREADS_GAIN`
(1.1x) faster than fewer. A probe times a loaded machine too: give both settings
explicitly (e.g. ``threads: 1``, ``precision: float32``) for runs that must repeat bit for
bit.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

#: how much faster bf16 must be than float32 for auto to give up bit-reproducibility
BF16_GAIN = 1.3
#: how much faster one more thread count must be than a smaller one for auto to take it
THREADS_GAIN = 1.1


@dataclass
class Settings:
    """What the updates run with, and how it was decided."""

    threads: int
    precision: str
    how: str
    """``given`` (both explicit), ``probed`` (at least one was auto) or ``resumed``"""
    ms: dict[str, float] = field(default_factory=dict)
    """the probe's best time of an update per candidate, ``"THREADS/PRECISION"``"""

    def record(self) -> dict[str, Any]:
        """The run metadata's entry."""
        return {
            "threads": self.threads,
            "precision": self.precision,
            "how": self.how,
            "ms": self.ms,
        }

    def describe(self) -> str:
        """One line for the console: what was chosen, from which timings."""
        text = f"updates: {self.threads} torch thread{'s' * (self.threads > 1)}, {self.precision}"
        if self.ms:
            shown = ", ".join(f"{k} {v:.1f}" for k, v in self.ms.items())
            text += f" (probe, ms per update: {shown})"
        return f"{text} [{self.how}]"


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def candidates(threads: int | str, precision: str) -> list[tuple[int, str]]:
    """The (threads, precision) pairs to time: a given value is the only one of its kind."""
    if threads == "auto":
        cpus = usable_cpus()
        counts = sorted({1, min(2, cpus), cpus})
    else:
        counts = [int(threads)]
    kinds = ["float32", "bf16"] if precision == "auto" else [precision]
    return [(t, p) for p in kinds for t in counts]


def choose(ms: dict[tuple[int, str], float]) -> tuple[int, str]:
    """The pick from the probe's times: per precision the fewest threads not beaten by
    :data:`THREADS_GAIN`; bf16 only where it beats float32 by :data:`BF16_GAIN`."""
    best: dict[str, tuple[int, float]] = {}
    for (t, p), v in sorted(ms.items()):
        if p not in best or v * THREADS_GAIN <= best[p][1]:
            best[p] = (t, v)
    if "float32" in best and "bf16" in best:
        f32, bf16 = best["float32"], best["bf16"]
        return (bf16[0], "bf16") if f32[1] >= BF16_GAIN * bf16[1] else (f32[0], "float32")
    p, (t, _) = next(iter(best.items()))
    return t, p


def settle(
    threads: int | str,
    precision: str,
    make_job: Callable[[], Callable[[bool], object]],
    rounds: int = 3,
) -> Settings:
    """``threads`` and ``precision`` with any ``auto`` settled by timing ``job(bf16)``,
    one update of the run's network (``make_job()`` builds it, only when there is
    something to probe; :func:`edge_buffet.rl.agent.probe_job`): every candidate once to
    warm up, then ``rounds`` rounds of one update each, interleaved (a load that comes and
    goes hits all alike); a candidate over 2x the best so far is dropped early. The torch
    random state and thread count are as they were afterwards."""
    pairs = candidates(threads, precision)
    if len(pairs) == 1:
        return Settings(pairs[0][0], pairs[0][1], "given")
    before = torch.get_num_threads()
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            ms = _interleaved(make_job(), pairs, rounds)
    finally:
        torch.set_num_threads(before)
    t, p = choose(ms)
    return Settings(t, p, "probed", {f"{k[0]}/{k[1]}": round(v * 1e3, 2) for k, v in ms.items()})


def _interleaved(
    job: Any, pairs: list[tuple[int, str]], rounds: int
) -> dict[tuple[int, str], float]:
    """The best time of ``job`` per (threads, precision) over interleaved rounds."""
    best: dict[tuple[int, str], float] = {}
    live = list(pairs)
    for r in range(rounds + 1):
        for t, p in live:
            torch.set_num_threads(t)
            t0 = time.perf_counter()
            job(p == "bf16")
            took = time.perf_counter() - t0
            if r:  # round 0 warms up (first-call allocations, oneDNN kernel choice)
                best[t, p] = min(took, best.get((t, p), took))
        if best:  # one over 2x the fastest (bf16 without AMX: 10x) is not timed again
            fastest = min(best.values())
            live = [c for c in live if best[c] <= 2 * fastest]
    return best
