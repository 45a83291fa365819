"""How strongly must the conditions separate the detectors for a policy to take half the gap?

A what-if on a built table, no rendering and no training of detectors: each scenario
scales the per-frame AP (every age, so blocking and holding follow) of one modality's
detectors on the frames of one condition, e.g. ``rgb:night=0.6`` (the camera models keep
60 % of their AP at night) or ``lidar:rain=0.5``, then fits on the training sequences and
scores on the validation ones (never the test ones: this is a design tool), at each IoU
setting (paper accounting, hold, Jetson AGX Xavier profile):

* the best single detector and the hindsight oracle of the validation sequences;
* the lighting heuristic (every lidar-when-dark / RGB-when-bright pair, its threshold
  and pair chosen on the training sequences; ``-`` without both modalities);
* known conditions (a detector per true lighting x weather x glare x motion cell, fitted
  on the training sequences; ``--groups motion --groups lighting,motion`` reports one
  column per set of groups instead, to see which conditions carry what it takes);
* the linear learner on ``--observation`` (default: the probe's features, ``none+state``
  on a table with images; ``train --learner linear``'s fit: policy
  iteration on the training sequences, its round picked on the validation ones, as
  ``run.sh`` reports it);

each with its share of the best-single-to-oracle gap. A multiplicative scale is a crude
model of a sensor that degrades (a real one loses the far and small objects first), so a
scenario says how far the world would have to move, not what a rebuilt world and buffet
would score.

``--smooth K`` then averages every detector's per-frame AP (every age) over the 2K+1
prediction frames around it in its sequence: its frame-to-frame flicker goes, its trend by
condition, motion and scene stays. What it takes from the oracle is the part of the gap
that is hindsight on that flicker (a policy chooses before the detector runs, and its own
AP hardly moves with K).

``--steady K`` adds a yardstick between the two: the oracle's schedule on the K-smoothed
table (hindsight on what lasts 2K+1 frames, blind to one frame's flicker), played on the
table as it is, with the linear learner's share of *that* gap beside it (with
``--smooth S`` too, on the S-smoothed table: the schedule then comes from smoothing it
again by K).

``--ignore-under PX`` first rescores the table (about 2 min on 2 cores for the demo
table) with every ground-truth box under PX pixels tall made an ignore region, as KITTI's
benchmark leaves boxes under 25 of its 375 rows out of its moderate class: a what-if of
the evaluation, not of the world, to see how much of the gap the smallest boxes carry.

    python examples/synthetic/contrast_pilot.py --table build/demo-table.npz \\
        --scenario none --scenario rgb:night=0.6 \\
        --scenario rgb:night=0.5,rgb:glare=0.5,lidar:rain=0.5,lidar:fog=0.5
        # about 2 min a scenario on 2 cores
    python examples/synthetic/contrast_pilot.py --smooth 2 --groups motion \\
        --groups lighting,motion --groups lighting,weather,glare,motion
    python examples/synthetic/contrast_pilot.py --steady 1 --ignore-under 19

The default split is ``run.sh``'s (40 training, 16 validation sequences).
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

import numpy as np

TRAIN = ",".join(f"policy-train-{i:03d}" for i in (*range(16, 32), *range(56, 80)))
VAL = ",".join(f"policy-train-{i:03d}" for i in (*range(48, 56), *range(80, 88)))


def parse_scenario(
    text: str, conditions: dict[str, Any], modalities: set[str]
) -> list[tuple[str, str, float]]:
    """``MODALITY:CONDITION=SCALE,...`` (``none``: unchanged) as (modality, condition,
    scale) triples; a modality is one of the table's detectors', a condition any value of
    its condition groups."""
    from edge_buffet.core.errors import InputError

    if text == "none":
        return []
    values = {str(v) for arr in conditions.values() for v in np.unique(arr)}
    out: list[tuple[str, str, float]] = []
    for part in text.split(","):
        try:
            head, scale = part.split("=")
            modality, cond = head.split(":")
            value = float(scale)
        except ValueError:
            raise InputError(
                f"scenario part {part!r}: use MODALITY:CONDITION=SCALE (rgb:night=0.6)"
            ) from None
        if modality not in modalities:
            raise InputError(
                f"scenario part {part!r}: the table has no {modality!r} detector; "
                f"its modalities: {', '.join(sorted(modalities))}"
            )
        if cond not in values:
            raise InputError(
                f"scenario part {part!r}: the table has no condition {cond!r}; "
                f"it has {', '.join(sorted(values))}"
            )
        if not 0 <= value <= 1:  # NaN fails too
            raise InputError(f"scenario part {part!r}: the scale must lie in [0, 1]")
        out.append((modality, cond, value))
    return out


def scaled(table: Any, scenario: list[tuple[str, str, float]], modality_of: dict[str, str]) -> Any:
    """A copy of ``table`` whose per-frame AP is scaled as ``scenario`` says, by the frame
    the prediction was made on (a blocked detector keeps the conditions of its input):
    the AP cache, and the older ages the table scores on demand. ``table`` is untouched."""
    import copy

    factor = np.ones((len(table.detector_names), table.num_frames))
    for modality, cond, value in scenario:
        rows = np.zeros(table.num_frames, bool)
        for arr in table.conditions.values():
            rows |= arr == cond
        for d, name in enumerate(table.detector_names):
            if modality_of[name] == modality:
                factor[d, rows] *= value
    out = copy.copy(table)
    out.ap_cache = table.ap_cache * factor[None, :, :, None]
    unscaled = table.ap

    def ap(detector: Any, pred_row: int, eval_row: int, setting: Any = "AP@0.5:0.95") -> float:
        value = unscaled(detector, pred_row, eval_row, setting)
        return float(value * factor[table.detector(detector), pred_row])

    out.ap = ap
    return out


def sequence_window(
    table: Any, before: int, after: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per table row: the first and the last row of the window from ``before`` rows before
    it to ``after`` rows after it, cut to its own sequence (last < first: an empty window,
    as ``after`` -1 gives on a sequence's first row), and the end of that sequence."""
    seq_of = table.sequence_of_rows()
    starts = np.array([q.start for q in table.sequences])[seq_of]
    ends = np.array([q.start + q.length for q in table.sequences])[seq_of]
    rows = np.arange(table.num_frames)
    return np.maximum(rows - before, starts), np.minimum(rows + after, ends - 1), ends


def window_mean(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The mean of ``values`` along its last axis (one entry per table row) over each
    row's window ``lo``..``hi`` (:func:`sequence_window`), NaN entries left out; NaN where
    the window holds none."""
    have = np.isfinite(values)
    zero = np.zeros((*values.shape[:-1], 1))
    total = np.concatenate([zero, np.cumsum(np.where(have, values, 0.0), axis=-1)], axis=-1)
    count = np.concatenate([zero, np.cumsum(have, axis=-1)], axis=-1)
    n = count[..., hi + 1] - count[..., lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (total[..., hi + 1] - total[..., lo]) / n, np.nan)


def smoothed(table: Any, k: int) -> Any:
    """A copy of ``table`` whose per-frame AP, at every age, is the mean over the prediction
    frames within ``k`` of it in the same sequence (where that age is still in the
    sequence): each detector's frame-to-frame flicker averaged away, its trend by
    condition, motion and scene kept, as if each frame held about 2k+1 times the objects
    (an upper bound of that: neighbouring frames show the same objects). It covers the AP
    that hold credits (the pilot's extrapolation): constant velocity scores moved boxes
    anew. ``k`` 0 returns ``table``; it is untouched."""
    import copy

    if k <= 0:
        return table
    lo, hi, ends = sequence_window(table, k, k)
    cache = table.ap_cache  # (settings, detectors, rows, ages): the rows' axis last
    mean = np.moveaxis(window_mean(np.moveaxis(cache, 2, -1), lo, hi), -1, 2)
    out = copy.copy(table)
    out.ap_cache = np.where(np.isfinite(cache), mean, np.nan)  # past its sequence: unscored
    inner = table.ap

    def ap(detector: Any, pred_row: int, eval_row: int, setting: Any = "AP@0.5:0.95") -> float:
        age = eval_row - pred_row
        if age < 0 or eval_row >= ends[pred_row]:
            return float(inner(detector, pred_row, eval_row, setting))  # its own error
        if age <= table.max_age:
            value = float(out.ap_cache[table.setting(setting), table.detector(detector),
                                       pred_row, age])  # fmt: skip
            if np.isfinite(value):
                return value
        near = [r for r in range(lo[pred_row], hi[pred_row] + 1) if r + age < ends[pred_row]]
        return float(np.mean([inner(detector, r, r + age, setting) for r in near]))

    out.ap = ap
    return out


def ignoring_small(table: Any, px: float) -> Any:
    """A copy of ``table`` whose ground-truth boxes under ``px`` pixels tall are ignore
    regions (what is ignored already stays so), its AP rescored at every age of the cache
    (older ages are scored on demand against the new ground truth). ``px`` 0 returns
    ``table``; it is untouched."""
    import copy
    from dataclasses import replace as dc_replace

    from edge_buffet.core.errors import InputError

    if px <= 0:
        return table
    if "ap" in vars(table):  # a scenario's or smoothing's ap would score the old boxes
        raise InputError("ignoring_small takes a table as loaded, before any scenario")
    fields = dict(table.gt_rows.fields)
    tall = fields["xyxy"][:, 3] - fields["xyxy"][:, 1]
    fields["ignore"] = np.asarray(fields["ignore"], bool) | (tall < px)
    out = copy.copy(table)
    out.gt_rows = dc_replace(table.gt_rows, fields=fields)
    out._extra = {}  # the on-demand scores of the old ground truth are not this table's
    out.ap_cache = np.full_like(table.ap_cache, np.nan)
    gts = [out.gt(i) for i in range(table.num_frames)]
    out.empty_ap = np.array([1.0 if g.num_evaluated == 0 else 0.0 for g in gts])
    preds = [
        [table.prediction(d, i) for i in range(table.num_frames)]
        for d in range(len(table.detector_names))
    ]
    out._fill_ap_cache(gts, preds, lambda it, total, desc: it)
    return out


def steady_oracle(env: Any, steady_env: Any) -> float:
    """The mean per-frame AP on ``env`` of the oracle's schedule on ``steady_env`` (the
    same sequences of a smoothed copy of the table)."""
    from edge_buffet.lab.env import play
    from edge_buffet.lab.oracle import oracle

    schedules = [oracle(steady_env, i)[1] for i in range(len(steady_env.seqs))]
    at = {"seq": -1, "step": 0}
    used: list[int] = []

    def reset() -> None:
        if at["seq"] >= 0:
            used.append(at["step"])
        at["seq"] += 1
        at["step"] = 0

    def act(obs: Any, info: Any) -> int:
        a = schedules[at["seq"]][at["step"]]
        at["step"] += 1
        return a

    got = play(env, act, reset)[0]
    used.append(at["step"])
    if used != [len(s) for s in schedules]:  # the two envs must take the same decisions
        raise RuntimeError(f"steady oracle: schedules of {[len(s) for s in schedules]} "
                           f"decisions, {used} played")  # fmt: skip
    return got


def measure(
    table: Any,
    prof: Any,
    setting: str,
    train: list[str],
    val: list[str],
    pair_sets: tuple[list[int], list[int]],
    observation: str | None,
    cells: dict[str, Any],
    steady: Any = None,
    l2: float = 1e-3,
) -> dict[str, float]:
    """The validation figures of one table at one setting (see the module docstring);
    ``pair_sets``: the detectors the lighting heuristic may use when dark, and when bright
    (NaN when either is empty); ``cells``: each row's condition cell (known conditions),
    by the name of the column it is reported in; ``steady``: the smoothed copy of
    ``table`` whose oracle schedule is the steady oracle (None: not measured); ``l2``:
    the linear learner's weight penalty."""
    from edge_buffet.lab.env import BuffetEnv, play
    from edge_buffet.lab.evaluate import LIGHTING_THRESHOLDS
    from edge_buffet.lab.learn import fit_probe, probe_spec
    from edge_buffet.lab.oracle import oracle
    from edge_buffet.lab.regime import fit_condition_policy
    from edge_buffet.stream.policies import LightingPolicy

    def env_of(seqs: list[str], obs: str = "none+prev") -> Any:
        return BuffetEnv(table, prof, None, setting, sequences=seqs, observation=obs)

    tr, va = env_of(train), env_of(val)
    n = len(table.detector_names)
    best = max(play(va, lambda o, i, a=a: a)[0] for a in range(n))
    orc = sum(oracle(va, i)[0] for i in range(len(va.seqs))) / sum(q.length for q in va.seqs)
    # the lighting heuristic: its pair and threshold chosen on the training sequences
    cands = [
        (play(tr, LightingPolicy(d, b, float(th)).act)[0], d, b, float(th))
        for d in pair_sets[0]
        for b in pair_sets[1]
        for th in LIGHTING_THRESHOLDS
    ]
    light = float("nan")
    if cands:
        _, d, b, th = max(cands)
        light = play(va, LightingPolicy(d, b, th).act)[0]
    known = {}
    for name, cell in cells.items():
        pol, _ = fit_condition_policy(tr, cell)
        known[name] = play(va, pol.act, pol.reset)[0]
    obs = observation or probe_spec(tr)
    _, history = fit_probe(env_of(train, obs), env_of(val, obs), squares=True, spec=obs, l2=l2)
    got = {"best single": best, "oracle": orc, "lighting": light, **known}
    got["linear"] = max(r.val_ap for r in history)
    if steady is not None:
        got["steady oracle"] = steady_oracle(
            va, BuffetEnv(steady, prof, None, setting, sequences=val, observation="none+prev")
        )
    return got


def _cell(v: float, best: float, orc: float) -> str:
    """A figure and its share of the best-single-to-oracle gap (``-``: not measured)."""
    if not np.isfinite(v):
        return "-"
    shown = f"{round(100 * (v - best) / (orc - best))} %" if orc > best else "no gap"
    return f"{v:.3f} ({shown})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", default="build/demo-table.npz")
    ap.add_argument("--scenario", action="append", default=None)
    ap.add_argument("--train", default=TRAIN)
    ap.add_argument("--val", default=VAL)
    ap.add_argument("--profile", default="jetson-agx-xavier")
    ap.add_argument(
        "--smooth",
        type=int,
        default=0,
        metavar="K",
        help="after each scenario, average every detector's per-frame AP over the 2K+1 "
        "prediction frames around it in its sequence (default 0: as built)",
    )
    ap.add_argument(
        "--steady",
        type=int,
        default=None,
        metavar="K",
        help="add the steady oracle: the oracle's schedule on the table averaged over 2K+1 "
        "frames (as --smooth K), played on the table itself",
    )
    ap.add_argument(
        "--l2",
        type=float,
        default=1e-3,
        help="the linear learner's weight penalty (default 1e-3, train --learner linear's)",
    )
    ap.add_argument(
        "--ignore-under",
        type=float,
        default=0.0,
        metavar="PX",
        help="first rescore the table with every ground-truth box under PX pixels tall an "
        "ignore region (default 0: as built)",
    )
    ap.add_argument(
        "--observation",
        default=None,
        help="the linear learner's, none+FEATURE... (default: the probe's, none+state on a "
        "table with images)",
    )
    ap.add_argument(
        "--groups",
        action="append",
        default=None,
        metavar="G,G",
        help="the condition groups of a known-conditions column, e.g. motion or "
        "lighting,motion (repeat for more columns; default: every group the table has, "
        "the column 'conditions')",
    )
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = ap.parse_args(argv)

    from edge_buffet.core.errors import InputError
    from edge_buffet.core.latency import load_profile
    from edge_buffet.core.report import format_rows
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.learn import split_sequences
    from edge_buffet.lab.regime import CONDITION_CELLS, condition_cells
    from edge_buffet.stream.observe import parse_observation

    if args.smooth < 0:
        raise InputError(f"--smooth must be >= 0 frames, got {args.smooth}")
    if not (math.isfinite(args.l2) and args.l2 >= 0):
        raise InputError(f"--l2 must be a finite penalty >= 0, got {args.l2}")
    if args.steady is not None and args.steady < 1:
        raise InputError(f"--steady must be >= 1 frame, got {args.steady}")
    if not (math.isfinite(args.ignore_under) and args.ignore_under >= 0):
        raise InputError(
            f"--ignore-under must be a finite height >= 0 pixels, got {args.ignore_under}"
        )
    if args.observation is not None and parse_observation(args.observation).base != "none":
        raise InputError(
            f"--observation {args.observation!r}: the linear learner reads features only "
            "(none+FEATURE..., e.g. none+state+sharp)"
        )
    base = ignoring_small(PredictionTable.load(args.table), args.ignore_under)
    prof = load_profile(args.profile)
    names = list(base.detector_names)
    modality_of = {d.name: d.modality for d in base.detectors}
    train, val, _ = split_sequences(base, args.train.split(","), args.val.split(","))
    if "lighting" not in base.conditions:  # (then the default groups hold it at least)
        raise InputError(f"{args.table}: its frames carry no condition tags")
    cells = {}
    for text in args.groups or [",".join(g for g in CONDITION_CELLS if g in base.conditions)]:
        groups = [g for g in text.split(",") if g]
        for g in groups:
            if g not in base.conditions:
                raise InputError(
                    f"--groups {text!r}: the table has no condition group {g!r}; it has "
                    f"{', '.join(sorted(base.conditions))}"
                )
        if not groups:
            raise InputError("--groups: name at least one condition group")
        name = "conditions" if args.groups is None else "conditions: " + "+".join(groups)
        if name in cells:
            raise InputError(f"--groups {text!r}: given twice")
        cells[name] = condition_cells(base.conditions, groups)
    has_images = bool(np.isfinite(base.mean_pixel).all())
    dark = [i for i, n in enumerate(names) if modality_of[n] == "lidar" and has_images]
    bright = [i for i, n in enumerate(names) if modality_of[n] == "rgb" and has_images]
    res: dict[str, dict[str, dict[str, float]]] = {}
    rows: list[list[object]] = []
    modalities = set(modality_of.values())
    scenarios = [
        (t, parse_scenario(t, base.conditions, modalities)) for t in args.scenario or ["none"]
    ]
    for text, scenario in scenarios:  # every scenario parsed before the first is measured
        table = smoothed(scaled(base, scenario, modality_of), args.smooth)
        steady = None if args.steady is None else smoothed(table, args.steady)
        for si, setting in enumerate(table.settings):
            got = measure(
                table, prof, setting, train, val, (dark, bright), args.observation, cells,
                steady, args.l2,
            )  # fmt: skip
            res.setdefault(text, {})[setting] = got
            best, orc = got["best single"], got["oracle"]
            rows.append(
                [text if si == 0 else "", setting, f"{best:.3f}", f"{orc:.3f}"]
                + [_cell(got[k], best, orc) for k in ("lighting", *cells, "linear")]
                + (
                    []
                    if steady is None
                    else [
                        _cell(got["steady oracle"], best, orc),
                        _cell(got["linear"], best, got["steady oracle"]),
                    ]
                )
            )
    if args.json:
        clean = {k: {s: {n: (v if np.isfinite(v) else None) for n, v in d.items()}
                     for s, d in per.items()} for k, per in res.items()}  # fmt: skip
        doc = {"table": args.table, "ignore_under": args.ignore_under, "steady": args.steady}
        print(json.dumps({**doc, "scenarios": clean}, indent=2))
        return 0
    print(
        f"{args.table}: fitted on {len(train)} training sequences, scored on {len(val)} "
        "validation ones (share of the best-single-to-oracle gap"
        + ("" if args.steady is None else "; last column: of the gap to the steady oracle")
        + ")"
        + (f"; ground truth under {args.ignore_under:g} px ignored" if args.ignore_under else "")
    )
    steady_heads = [] if args.steady is None else [f"steady oracle ({args.steady})", "linear"]
    print(
        format_rows(
            [
                "scenario",
                "setting",
                "best single",
                "oracle",
                "lighting",
                *cells,
                "linear",
                *steady_heads,
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "contrast_pilot.py"))
