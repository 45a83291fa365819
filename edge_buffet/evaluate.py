"""``edge-buffet evaluate``: every policy's mean per-frame AP, in the layout of paper Table III.

For each IoU setting (AP@0.7, AP@0.5, AP@0.5:0.95): every single detector, random and
alternating (also without a named detector, as the paper drops ResNet lidar), the
lighting heuristic (dark detector below a mean-pixel threshold; the best of 10 evenly
spaced thresholds in [0, 255], **tuned on the evaluated data**, as in the paper), and the
hindsight oracle, an upper bound. The report says which accounting it uses.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.env import BuffetEnv
from edge_buffet.errors import InputError
from edge_buffet.policies import (
    AlternatingPolicy,
    LightingPolicy,
    RandomPolicy,
    SinglePolicy,
    oracle,
    run_policy,
)
from edge_buffet.profiles import LatencyProfile
from edge_buffet.report import format_rows
from edge_buffet.table import PredictionTable

LIGHTING_THRESHOLDS = np.linspace(0, 255, 10)


def evaluate(
    table: PredictionTable,
    profile: LatencyProfile,
    detectors: Sequence[str] | None = None,
    accounting: str = "paper",
    without: str | None = None,
    lighting: tuple[str, str] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Results per policy and setting; ``lighting`` = (dark detector, bright detector)."""
    names = list(detectors) if detectors else list(table.detector_names)
    has_images = bool(np.isfinite(table.mean_pixel).all())
    out: dict[str, Any] = {
        "accounting": accounting,
        "detectors": names,
        "settings": list(table.settings),
        "rows": {},
    }
    for s in table.settings:
        env = BuffetEnv(table, profile, names, s, accounting, observation="raster84")
        res: dict[str, Any] = {}
        for i, n in enumerate(names):
            res[n] = run_policy(env, SinglePolicy(i, n))[0]
        res["random"] = run_policy(env, RandomPolicy(range(len(names)), seed))[0]
        res["alternating"] = run_policy(env, AlternatingPolicy(range(len(names))))[0]
        if without is not None and without in names and len(names) > 2:
            keep = [i for i, n in enumerate(names) if n != without]
            res[f"random w/o {without}"] = run_policy(env, RandomPolicy(keep, seed))[0]
            res[f"alternating w/o {without}"] = run_policy(env, AlternatingPolicy(keep))[0]
        if lighting is not None and has_images:
            dark, bright = names.index(lighting[0]), names.index(lighting[1])
            scores = [
                run_policy(env, LightingPolicy(dark, bright, float(th)))[0]
                for th in LIGHTING_THRESHOLDS
            ]
            best = int(np.argmax(scores))
            res["lighting heuristic (tuned on this data)"] = scores[best]
            out.setdefault("lighting_threshold", {})[s] = float(LIGHTING_THRESHOLDS[best])
        totals = [oracle(env, q) for q in range(len(env.seqs))]
        res["oracle (hindsight bound)"] = sum(t[0] for t in totals) / sum(t[2] for t in totals)
        for policy, value in res.items():
            out["rows"].setdefault(policy, {})[s] = float(value)
    best_single = {s: max(out["rows"][n][s] for n in names) for s in table.settings}
    out["best_single"] = best_single
    return out


def format_results(res: dict[str, Any]) -> str:
    settings = res["settings"]
    rows = [[name, *(vals[s] for s in settings)] for name, vals in res["rows"].items()]
    head = f"Mean per-frame AP, {res['accounting']} accounting, detectors {', '.join(res['detectors'])}"
    return head + "\n" + format_rows(["policy", *settings], rows)


def write_results(res: dict[str, Any], out: str | Path) -> list[Path]:
    """results.json, results.csv and results.md in ``out``."""
    import json

    from edge_buffet.fileio import atomic_write

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = res["settings"]
    paths = [out / "results.json", out / "results.csv", out / "results.md"]
    with atomic_write(paths[0]) as fh:
        json.dump(res, fh, indent=2)
    with atomic_write(paths[1]) as fh:
        fh.write("policy," + ",".join(settings) + "\n")
        for name, vals in res["rows"].items():
            fh.write(f'"{name}",' + ",".join(f"{vals[s]:.6f}" for s in settings) + "\n")
    with atomic_write(paths[2]) as fh:
        fh.write(f"Mean per-frame AP ({res['accounting']} accounting)\n\n")
        fh.write("| policy | " + " | ".join(settings) + " |\n|---|" + "---|" * len(settings) + "\n")
        for name, vals in res["rows"].items():
            fh.write(f"| {name} | " + " | ".join(f"{vals[s]:.3f}" for s in settings) + " |\n")
    return paths


def check_detectors(table: PredictionTable, names: Sequence[str]) -> None:
    for n in names:
        table.detector(n)
    if len(names) < 1:
        raise InputError("evaluate needs at least one detector")
