"""``edge-buffet evaluate``: every policy's mean per-frame AP, in the layout of paper Table III.

For each IoU setting (AP@0.7, AP@0.5, AP@0.5:0.95): every single detector, random and
alternating (also without a named detector, as the paper drops ResNet lidar), the
lighting heuristic (dark detector below a mean-pixel threshold; the best of 10 evenly
spaced thresholds in [0, 255], tuned on the probe's training sequences where
``probe_train`` names some, else **on the evaluated data**, as in the paper; its label
says which), and the hindsight oracle, an upper bound. The report says which accounting it uses. Where the
table's frames carry conditions (lighting, weather, moving / stopped), it also breaks every
policy down by condition, with the best single and the best fixed pattern of each
(:mod:`edge_buffet.lab.regime`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.errors import InputError, shown, suggest
from edge_buffet.core.latency import LatencyProfile
from edge_buffet.core.report import format_rows, markdown_table
from edge_buffet.data.table import PredictionTable
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.lab.oracle import oracle, run_policy
from edge_buffet.stream.policies import (
    AlternatingPolicy,
    LightingPolicy,
    RandomPolicy,
    SinglePolicy,
)

LIGHTING_THRESHOLDS = np.linspace(0, 255, 10)


def _schedules(env: BuffetEnv, plans: Sequence[Sequence[int]]) -> dict[str, list[list[int]]]:
    """Per sequence, [frame in the sequence, action, frames it covers] of each decision."""
    out: dict[str, list[list[int]]] = {}
    for seq, actions in zip(env.seqs, plans, strict=True):
        t, end, rows = seq.start, seq.start + seq.length, []
        for a in actions:
            k = min(env.blocked(int(a)), end - t - 1)
            rows.append([t - seq.start, int(a), k + 1])
            t += k + 1
        out[seq.name] = rows
    return out


#: the row of the lighting heuristic, its threshold tuned on the evaluated data (where no
#: other sequences are given to tune it on: ``--probe-train``)
LIGHTING_ROW = "lighting heuristic (tuned on this data)"
ORACLE_ROW = "oracle (hindsight bound)"
#: the privileged condition policy's row starts so (then: the cells' groups, the training)
CONDITION_ROW = "known conditions"

#: evaluate's own per-frame columns beside the learned policies' (the by-condition tables'
#: columns, the bootstrap's oracle)
OWN_COLUMNS = ("lighting", "probe", "conditions", "oracle")
#: per IoU setting: each frame's credited AP under the singles, patterns and other policies
PerFrame = dict[str, dict[str, dict[str, np.ndarray]]]
#: per policy and sequence: [frame, action, frames covered] of every decision
Schedules = dict[str, dict[str, list[list[int]]]]


@dataclass(frozen=True)
class _Buffet:
    """What every environment of one evaluation shares (all but the setting and observation)."""

    table: PredictionTable
    profile: LatencyProfile
    names: list[str]
    accounting: str
    extrapolation: str
    sequences: Sequence[str] | None
    #: draws of the sequence bootstrap of each policy's lead (0: none; :mod:`.spread`)
    draws: int = 0
    seed: int = 0

    def env(self, setting: str, observation: str = "raster84") -> BuffetEnv:
        """The evaluated sequences at IoU ``setting``, seen as ``observation``."""
        return BuffetEnv(
            self.table,
            self.profile,
            self.names,
            setting,
            self.accounting,
            observation=observation,
            extrapolation=self.extrapolation,
            sequences=self.sequences,
        )

    def frames(self) -> np.ndarray:
        """A per-frame AP array to fill (NaN where a frame is not evaluated)."""
        return np.full(self.table.num_frames, np.nan)


def evaluate(
    table: PredictionTable,
    profile: LatencyProfile,
    detectors: Sequence[str] | None = None,
    accounting: str = "paper",
    without: str | None = None,
    lighting: tuple[str, str] | None = None,
    seed: int = 0,
    policies: Sequence[str | Path] = (),
    sequences: Sequence[str] | None = None,
    extrapolation: str = "hold",
    probe_train: Sequence[str] | str | None = None,
    probe_squares: bool = False,
    lighting_train: Sequence[str] | str | None = None,
    bootstrap: int = 0,
) -> dict[str, Any]:
    """Results per policy and setting; ``lighting`` = (dark detector, bright detector).

    ``policies`` are exported ONNX policies: each is evaluated at its own IoU setting and
    observation (as trained), with its detector usage (paper Table IV) and the share of the
    gap between the best single detector and the oracle that it closes.

    ``probe_train``: the sequences the learnability probe (:func:`edge_buffet.lab.learn.fit_probe`)
    is fitted on (every fifth of them validates), ``"rest"`` for the table's sequences that
    are not evaluated, None for no probe row; ``probe_squares``: the probe also weighs each
    feature's square (:func:`edge_buffet.lab.learn.fit_probe`); ``lighting_train``: the
    sequences the lighting heuristic's threshold is tuned on, like ``probe_train`` (default:
    ``probe_train``'s; with none that are not evaluated, the evaluated ones);
    ``bootstrap``: draws of a paired bootstrap over the evaluated sequences of the lead of
    each learned policy and of the lighting heuristic over the best single detector
    (:mod:`edge_buffet.lab.spread`; ``spread`` in the results, 0 for none)."""
    if bootstrap < 0:
        raise InputError(f"--bootstrap must be >= 0 draws, got {bootstrap}")
    names = list(detectors) if detectors else list(table.detector_names)
    buffet = _Buffet(table, profile, names, accounting, extrapolation, sequences, bootstrap, seed)
    has_images = bool(np.isfinite(table.mean_pixel).all())
    regime = bool(table.conditions)
    out: dict[str, Any] = {
        "accounting": accounting,
        "extrapolation": extrapolation,
        "detectors": names,
        "settings": list(table.settings),
        "rows": {},
    }
    schedules: Schedules = {}
    per_frame: PerFrame = {}
    for s in table.settings:
        pf = per_frame[s] = {"singles": {}, "fixed": {}, "others": {}}
        env = buffet.env(s)
        res = _baseline_rows(buffet, env, seed, without, pf, regime)
        if lighting is not None and has_images:
            tune = _training_sequences(table, env, lighting_train or probe_train)
            label, value = _lighting_row(buffet, env, lighting, pf, out, schedules, tune)
            res[label] = value
        res.update(_fitted_rows(buffet, env, probe_train, pf, out, regime, probe_squares))
        # the oracle's per-frame AP: for the condition breakdown, or the share of the gap
        # in the bootstrap of a learned policy or the lighting heuristic
        keep_oracle = regime or (bootstrap > 0 and bool(policies or lighting))
        res[ORACLE_ROW] = _oracle_row(env, pf, schedules, keep_oracle)
        for policy, value in res.items():
            out["rows"].setdefault(policy, {})[s] = float(value)
        if bootstrap and "lighting" in pf["others"]:
            _spread(buffet, env, out, f"lighting heuristic ({s})", pf, pf["others"]["lighting"])
    if probe_train is not None and "probe" not in out:
        out.setdefault("notes", []).append(
            "no probe row: it needs at least 2 training sequences that are not evaluated "
            "(evaluate a subset with --sequences, or name them with --probe-train)"
        )
    out["best_single"] = {s: max(out["rows"][n][s] for n in names) for s in table.settings}
    for s, info in out.get("conditions", {}).items():
        info["gap_closed"] = _gap_closed(out, s, info["ap"])
    for path in policies:
        chosen = _pick_best(buffet, str(path), out) if str(path).startswith("best:") else path
        if chosen is not None:
            _learned_row(buffet, chosen, out, per_frame, schedules)
    if regime:
        out["regime"] = _regime(table, per_frame)
    out["schedules"] = schedules
    return out


def _baseline_rows(
    buffet: _Buffet,
    env: BuffetEnv,
    seed: int,
    without: str | None,
    pf: dict[str, dict[str, np.ndarray]],
    regime: bool,
) -> dict[str, float]:
    """Every single detector, random and alternating (also without ``without``, where that
    leaves at least two detectors) on ``env``; fills ``pf``'s singles (and, with ``regime``,
    its fixed patterns)."""
    from edge_buffet.lab.regime import pattern_scores

    names = buffet.names
    res: dict[str, float] = {}
    for i, n in enumerate(names):
        pf["singles"][n] = buffet.frames()
        res[n] = run_policy(env, SinglePolicy(i, n), pf["singles"][n])[0]
    if regime:
        pf["fixed"] = pattern_scores(env)
    res["random"] = run_policy(env, RandomPolicy(range(len(names)), seed))[0]
    res["alternating"] = run_policy(env, AlternatingPolicy(range(len(names))))[0]
    if without is not None and without in names and len(names) > 2:
        keep = [i for i, n in enumerate(names) if n != without]
        res[f"random w/o {without}"] = run_policy(env, RandomPolicy(keep, seed))[0]
        res[f"alternating w/o {without}"] = run_policy(env, AlternatingPolicy(keep))[0]
    return res


def _lighting_row(
    buffet: _Buffet,
    env: BuffetEnv,
    lighting: tuple[str, str],
    pf: dict[str, dict[str, np.ndarray]],
    out: dict[str, Any],
    schedules: Schedules,
    tune: Sequence[str] = (),
) -> tuple[str, float]:
    """The lighting heuristic at the best of :data:`LIGHTING_THRESHOLDS` on the sequences
    ``tune`` (the probe's training sequences), scored on ``env``'s; with none, tuned on
    ``env``'s own (:data:`LIGHTING_ROW`, said in its label). Records its threshold,
    per-frame AP and schedule; returns the row's label and value."""
    names, s = buffet.names, env.setting_name
    dark, bright = names.index(lighting[0]), names.index(lighting[1])
    on = env
    if tune:
        kw: dict[str, Any] = dict(accounting=buffet.accounting, extrapolation=buffet.extrapolation)
        on = BuffetEnv(
            buffet.table,
            buffet.profile,
            names,
            s,
            observation="raster84",
            sequences=list(tune),
            **kw,
        )
    scores = [
        run_policy(on, LightingPolicy(dark, bright, float(th)))[0] for th in LIGHTING_THRESHOLDS
    ]
    best = int(np.argmax(scores))
    out.setdefault("lighting_threshold", {})[s] = float(LIGHTING_THRESHOLDS[best])
    pf["others"]["lighting"] = buffet.frames()
    ap, _, plan = run_policy(
        env, LightingPolicy(dark, bright, LIGHTING_THRESHOLDS[best]), pf["others"]["lighting"]
    )
    schedules[f"lighting heuristic ({s})"] = _schedules(env, plan)
    label = f"lighting heuristic (tuned on {len(tune)} other sequences)" if tune else LIGHTING_ROW
    return label, float(ap)


def _oracle_row(
    env: BuffetEnv, pf: dict[str, dict[str, np.ndarray]], schedules: Schedules, regime: bool
) -> float:
    """The hindsight oracle's mean per-frame AP on ``env``; records its schedule (and, with
    ``regime``, its per-frame AP: for the condition breakdown or the bootstrap)."""
    from edge_buffet.lab.regime import schedule_scores

    totals = [oracle(env, q) for q in range(len(env.seqs))]
    schedules[f"oracle ({env.setting_name})"] = _schedules(env, [t[1] for t in totals])
    if regime:
        pf["others"]["oracle"] = schedule_scores(env, [t[1] for t in totals])
    return sum(t[0] for t in totals) / sum(t[2] for t in totals)


def _pick_best(buffet: _Buffet, spec: str, out: dict[str, Any]) -> str | None:
    """``best:A.onnx,B.onnx``: the best of the policies and the singles by their recorded
    validation (noted in ``out``); a single detector gets its row here (then None), a
    policy's path is returned to be evaluated."""
    from edge_buffet.stream.policies import OnnxPolicy, pick_best

    paths = spec[5:]
    chosen, _, line = pick_best([a for a in paths.split(",") if a], buffet.names)
    out.setdefault("notes", []).append(line)
    if not chosen.startswith("single:"):
        return chosen
    table = buffet.table
    first = OnnxPolicy(paths.split(",")[0], buffet.names)
    s = table.settings[table.setting(first.meta.text("setting", ""))]
    single = chosen.split(":", 1)[1]
    out["rows"].setdefault(f"best by validation: {single} ({s})", {})[s] = out["rows"][single][s]
    return None


def _learned_row(
    buffet: _Buffet,
    path: str | Path,
    out: dict[str, Any],
    per_frame: PerFrame,
    schedules: Schedules,
) -> None:
    """An exported policy at its own IoU setting and observation: its row, detector usage and
    share of the best-single-to-oracle gap closed, its schedule and per-frame AP, and notes
    where it lost on validation or was trained with other accounting or extrapolation."""
    from edge_buffet.stream.policies import OnnxPolicy, lost_on_validation

    table, names = buffet.table, buffet.names
    pol = OnnxPolicy(path, names, name=Path(path).stem)
    loser = lost_on_validation(pol.meta)
    if loser:
        out.setdefault("notes", []).append(
            f"warning: {path} lost to {loser} alone on its own validation sequences"
        )
    evaluated = set(buffet.sequences or [q.name for q in table.sequences])
    for role in ("train", "val"):
        listed = pol.meta.doc.get(f"{role}_sequences")
        seen = sorted(evaluated & {str(x) for x in listed}) if isinstance(listed, list) else []
        if seen:
            what = "trained" if role == "train" else "validated (its checkpoint was picked)"
            out.setdefault("notes", []).append(
                f"warning: {path} was {what} on {len(seen)} of the evaluated sequences "
                f"({', '.join(seen[:3])}{', ...' if len(seen) > 3 else ''}): evaluate it on others"
            )
    trained_at = pol.meta.text("setting", "")
    if not trained_at:
        raise InputError(f"{path}: its metadata names no IoU setting (export it again)")
    s = table.settings[table.setting(trained_at)]
    for what, used in (("accounting", buffet.accounting), ("extrapolation", buffet.extrapolation)):
        trained = pol.meta.text(what, "hold")
        if trained != used:
            out.setdefault("notes", []).append(f"{path}: trained with {trained} {what}")
    env = buffet.env(s, pol.observation)
    pf_learned = buffet.frames()
    value, counts, plan = run_policy(env, pol, pf_learned)
    label = f"learned {pol.name} ({s})"
    # its per-frame column, named as the file; a name evaluate's own columns take (a policy
    # saved as oracle.onnx), or another policy's at this setting, gets a number
    others, column, k = per_frame[s]["others"], pol.name, 2
    while column in others or column in OWN_COLUMNS:
        column, k = f"{pol.name} #{k}", k + 1
    if column != pol.name:
        label = f"learned {column} ({s})"
    others[column] = pf_learned
    schedules[label] = _schedules(env, plan)
    out["rows"].setdefault(label, {})[s] = float(value)
    out.setdefault("learned", {})[label] = {
        "setting": s,
        "ap": float(value),
        "usage": {n: float(c / max(1, counts.sum())) for n, c in zip(names, counts, strict=True)},
        "gap_closed": _gap_closed(out, s, float(value)),
    }
    if buffet.draws:
        _spread(buffet, env, out, label, per_frame[s], pf_learned)


def _spread(
    buffet: _Buffet,
    env: BuffetEnv,
    out: dict[str, Any],
    label: str,
    pf: dict[str, dict[str, np.ndarray]],
    policy: np.ndarray,
) -> None:
    """``out["spread"][label]``: the lead of per-frame AP ``policy`` over the best single
    at ``env``'s setting (the first of the buffet with the highest mean, as ``best_single``)
    with its bootstrap over ``env``'s sequences (:func:`edge_buffet.lab.spread.lead_spread`)."""
    from edge_buffet.lab.spread import lead_spread

    s = env.setting_name
    best = max(buffet.names, key=lambda n: out["rows"][n][s])
    info = lead_spread(
        policy,
        pf["singles"][best],
        pf["others"].get("oracle"),
        [(q.start, q.length) for q in env.seqs],
        buffet.draws,
        buffet.seed,
    )
    out.setdefault("spread", {})[label] = {"setting": s, "best_single": best, **info}


def _gap_closed(out: dict[str, Any], s: str, value: float) -> float:
    """(value - best single) / (oracle - best single) at setting ``s`` (NaN: no gap)."""
    best_single = out["best_single"][s]
    gap = out["rows"][ORACLE_ROW][s] - best_single
    return float((value - best_single) / gap) if gap > 0 else float("nan")


def conditions_line(res: dict[str, Any]) -> str:
    """One line: the share of the gap the known-conditions policy closes per setting
    ("" without that row)."""
    info = res.get("conditions", {})
    if not info:
        return ""
    parts = ", ".join(
        f"{s} {100 * v['gap_closed']:.0f} %" if np.isfinite(v["gap_closed"]) else f"{s} no gap"
        for s, v in info.items()
    )
    return (
        f"known conditions, share of the best-single-to-oracle gap: {parts} (about what a "
        "policy that recognised lighting, weather, glare and stops perfectly could take)"
    )


def _regime(table: PredictionTable, per_frame: PerFrame) -> dict[str, Any]:
    """Per setting, every policy's AP by condition (:func:`edge_buffet.lab.regime.by_condition`)."""
    from edge_buffet.lab.regime import by_condition

    return {
        s: by_condition(table.conditions, v["singles"], v["fixed"], v["others"])
        for s, v in per_frame.items()
    }


def _fitted_rows(
    buffet: _Buffet,
    env: BuffetEnv,
    probe_train: Sequence[str] | str | None,
    pf: dict[str, dict[str, np.ndarray]],
    out: dict[str, Any],
    regime: bool,
    squares: bool = False,
) -> dict[str, float]:
    """The rows fitted on ``probe_train``, where they can be: the probe's
    (:func:`_probe_row`) and, with ``regime``, the known-conditions policy's
    (:func:`_condition_row`); their details and per-frame AP recorded."""
    b, s = buffet, env.setting_name
    res: dict[str, float] = {}
    probe = _probe_row(
        b.table, b.profile, b.names, s, b.accounting, b.extrapolation, env, probe_train, squares
    )
    if probe is not None:
        out.setdefault("probe", {})[s] = probe[2]
        pf["others"]["probe"] = probe[3]
        res[probe[0]] = probe[1]
    if regime:
        res.update(_condition_row(buffet, env, probe_train, pf, out))
    return res


def _condition_row(
    buffet: _Buffet,
    env: BuffetEnv,
    probe_train: Sequence[str] | str | None,
    pf: dict[str, Any],
    out: dict[str, Any],
) -> dict[str, float]:
    """The privileged condition policy's row (:class:`edge_buffet.lab.regime.ConditionPolicy`),
    fitted on the probe's training sequences (all of them) and scored on ``env``'s; its
    choice per cell and per-frame AP recorded. None where the probe has no training
    sequences or the table no lighting or motion tags."""
    from edge_buffet.lab.regime import CONDITION_CELLS, condition_cells, fit_condition_policy

    table = buffet.table
    cells = condition_cells(table.conditions)
    train = _training_sequences(table, env, probe_train)
    if cells is None or len(train) < 2:
        return {}
    kw: dict[str, Any] = dict(accounting=buffet.accounting, extrapolation=buffet.extrapolation)
    s = env.setting_name
    tr = BuffetEnv(
        table, buffet.profile, buffet.names, s, observation="none+prev", sequences=train, **kw
    )
    pol, train_ap = fit_condition_policy(tr, cells)
    pf["others"]["conditions"] = buffet.frames()
    ap = run_policy(env, pol, pf["others"]["conditions"])[0]
    out.setdefault("conditions", {})[s] = {
        "ap": float(ap),
        "train_ap": train_ap,
        "choice": {c: buffet.names[a] for c, a in pol.choice.items()},
    }
    groups = " x ".join(g for g in CONDITION_CELLS if g in table.conditions)
    label = f"{CONDITION_ROW} (privileged: true {groups}, fitted on {len(train)} other sequences)"
    return {label: float(ap)}


def _training_sequences(
    table: PredictionTable, env: BuffetEnv, probe_train: Sequence[str] | str | None
) -> list[str]:
    """``probe_train`` as sequence names, less the ones ``env`` evaluates (``"rest"``: every
    other sequence of the table; None: none)."""
    if probe_train is None:
        return []
    evaluated = {s.name for s in env.seqs}
    if isinstance(probe_train, str):
        probe_train = [s.name for s in table.sequences]
    return [n for n in probe_train if n not in evaluated]


def _probe_row(
    table: PredictionTable,
    profile: LatencyProfile,
    names: Sequence[str],
    setting: str,
    accounting: str,
    extrapolation: str,
    env: BuffetEnv,
    probe_train: Sequence[str] | str | None,
    squares: bool = False,
) -> tuple[str, float, dict[str, Any], np.ndarray] | None:
    """The learnability probe's row: fitted on the training sequences, scored on ``env``'s
    (label, mean per-frame AP, details, each table row's credited AP)."""
    from edge_buffet.lab.env import play
    from edge_buffet.lab.learn import ProbePolicy, fit_probe, probe_spec, split_sequences

    probe_train = _training_sequences(table, env, probe_train)
    if len(probe_train) < 2:
        return None
    train, val, _ = split_sequences(table, probe_train, None)
    kw: dict[str, Any] = dict(accounting=accounting, extrapolation=extrapolation)
    spec = probe_spec(env)
    tr = BuffetEnv(table, profile, names, setting, observation=spec, sequences=train, **kw)
    va = BuffetEnv(table, profile, names, setting, observation=spec, sequences=val, **kw)
    model, history = fit_probe(tr, va, squares=squares)
    scores = np.full(table.num_frames, np.nan)
    ap, counts, _ = play(env, ProbePolicy(model, env).act, frame_ap=scores)
    info = {
        "features": spec,
        "squares": squares,
        "train_sequences": train,
        "val_sequences": val,
        "val_ap": max(r.val_ap for r in history),
        "usage": {n: float(c / max(1, counts.sum())) for n, c in zip(names, counts, strict=True)},
    }
    what = "features and their squares" if squares else "features"
    label = f"probe ({what}, fitted on {len(train) + len(val)} other sequences)"
    return label, float(ap), info, scores


#: a sweep folder's list of its trials (written by ``train --sweep``)
SWEEP_MANIFEST = "sweep.json"


def read_sweep(folder: str | Path) -> dict[str, Any]:
    """A sweep folder's ``sweep.json`` (a one-line error if it is not one)."""
    import json

    path = Path(folder) / SWEEP_MANIFEST
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        doc = None
    if not isinstance(doc, dict) or not isinstance(doc.get("trials"), list):
        raise InputError(
            f"{folder}: not a sweep folder (no readable {SWEEP_MANIFEST}; run train --sweep)"
        )
    return doc


def sweep_policies(folder: str | Path, manifest: dict[str, Any]) -> list[Path]:
    """The exported policy of every finished trial of a sweep."""
    return [Path(folder) / t["policy"] for t in manifest["trials"] if t.get("done")]


def sweep_rows(manifest: dict[str, Any], res: dict[str, Any]) -> list[dict[str, Any]]:
    """``evaluate --sweep``: per trial of a sweep's manifest (``train --sweep``'s
    ``sweep.json``), its setting, what varied, its validation AP, the AP evaluated here
    (``res`` holds its policy's row) and whether it is the one picked by validation."""
    best = {b["trial"] for b in manifest.get("best", {}).values()}
    rows = []
    for trial in manifest["trials"]:
        if not trial.get("done"):
            rows.append({"trial": trial["name"], "done": False})
            continue
        s = trial["setting"]
        label = f"learned {Path(trial['policy']).stem} ({s})"
        ap = res.get("learned", {}).get(label, {}).get("ap")
        rows.append(
            {
                "trial": trial["name"],
                "done": True,
                "setting": s,
                "varied": trial.get("varied", {}),
                "val_ap": trial["val_ap"],
                "ap": ap,
                "vs_best_single": None if ap is None else ap - res["best_single"][s],
                "picked": trial["name"] in best,
            }
        )
    return rows


def format_sweep(rows: list[dict[str, Any]]) -> str:
    """The sweep's trials as one table (``*``: the trial picked by validation)."""
    table = []
    for r in rows:
        if not r["done"]:
            table.append([r["trial"], "-", "not finished", "-", "-", "-"])
            continue
        varied = ", ".join(f"{k} {v}" for k, v in r["varied"].items())
        table.append(
            [
                ("* " if r["picked"] else "  ") + r["trial"],
                r["setting"],
                varied or "-",
                f"{r['val_ap']:.4f}",
                "-" if r["ap"] is None else f"{r['ap']:.4f}",
                "-" if r["ap"] is None else f"{r['vs_best_single']:+.4f}",
            ]
        )
    head = [
        "trial (* picked by validation)",
        "setting",
        "varied",
        "validation AP",
        "AP here",
        "vs best single",
    ]
    return "Sweep trials\n" + format_rows(head, table)


def format_results(res: dict[str, Any]) -> str:
    settings = res["settings"]
    rows = [[name, *(vals.get(s, "-") for s in settings)] for name, vals in res["rows"].items()]
    head = (
        f"Mean per-frame AP, {res['accounting']} accounting, {res.get('extrapolation', 'hold')} "
        f"extrapolation, detectors {', '.join(res['detectors'])}"
    )
    text = head + "\n" + format_rows(["policy", *settings], rows)
    for label, info in res.get("learned", {}).items():
        usage = ", ".join(f"{n} {100 * u:.0f}%" for n, u in info["usage"].items())
        text += f"\n{label}: usage {usage}; closes {100 * info['gap_closed']:.0f}% of the best-single-to-oracle gap"
    text += spread_lines(res)
    line = conditions_line(res)
    if line:
        text += "\n" + line
    for note in res.get("notes", []):
        text += f"\nnote: {note}"
    from edge_buffet.lab.regime import format_regime

    for s, rows in res.get("regime", {}).items():
        text += "\n\n" + format_regime(rows, f"By condition, {s} (blocking counted)")
    if "sweep" in res:
        text += "\n\n" + format_sweep(res["sweep"])
    return text


def spread_lines(res: dict[str, Any]) -> str:
    """A line per policy with a bootstrap of its lead (``res["spread"]``), "" without."""
    from edge_buffet.lab.spread import spread_text

    spread = res.get("spread", {})
    return "".join(f"\n{label}: {spread_text(info)}" for label, info in spread.items())


def write_results(res: dict[str, Any], out: str | Path) -> list[Path]:
    """results.json, results.csv, results.md and schedules.json (every decision of the
    learned, lighting and oracle schedules, compact) in ``out``."""
    import json

    from edge_buffet.core.fileio import atomic_write

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = res["settings"]
    paths = [out / "results.json", out / "results.csv", out / "results.md", out / "schedules.json"]
    with atomic_write(paths[0]) as fh:
        json.dump({k: v for k, v in res.items() if k != "schedules"}, fh, indent=2)
    with atomic_write(paths[3]) as fh:
        json.dump(res.get("schedules", {}), fh, separators=(",", ":"))
    with atomic_write(paths[1]) as fh:
        fh.write("policy," + ",".join(settings) + "\n")
        for name, vals in res["rows"].items():
            fh.write(
                f'"{name}",'
                + ",".join(f"{vals[s]:.6f}" if s in vals else "" for s in settings)
                + "\n"
            )
    with atomic_write(paths[2]) as fh:
        fh.write(markdown_results(res))
    return paths


def markdown_results(res: dict[str, Any]) -> str:
    """results.md: the AP table (paper Table III, or Table V for a subset of detectors),
    then each learned policy's detector usage and gap closed (Table IV)."""
    settings = res["settings"]
    text = (
        f"Mean per-frame AP ({res['accounting']} accounting, "
        f"{res.get('extrapolation', 'hold')} extrapolation)\n\n"
        f"Detectors: {', '.join(res['detectors'])}\n\n"
    )
    text += markdown_table(
        ["policy", *settings],
        [
            [name, *(f"{vals[s]:.3f}" if s in vals else "-" for s in settings)]
            for name, vals in res["rows"].items()
        ],
    )
    learned = res.get("learned", {})
    if learned:
        text += "\nDetector usage of the learned policies, share of decisions (paper Table IV)\n\n"
        text += markdown_table(
            ["policy", *res["detectors"], "gap closed"],
            [
                [
                    label,
                    *(f"{100 * info['usage'].get(d, 0.0):.1f} %" for d in res["detectors"]),
                    f"{100 * info['gap_closed']:.0f} %",
                ]
                for label, info in learned.items()
            ],
        )
        text += (
            "\nGap closed: (learned - best single detector) / (oracle - best single detector), "
            "at the policy's own IoU setting.\n"
        )
    spread = res.get("spread", {})
    if spread:
        first = next(iter(spread.values()))
        text += (
            "\nLead over the best single detector, with a paired bootstrap over the "
            f"{first['sequences']} evaluated sequences ({first['draws']:,} draws: 90 % "
            "intervals)\n\n"
        )
        text += markdown_table(
            [
                "policy",
                "best single",
                "lead",
                "90 % interval",
                "share of the gap, 90 %",
                "ahead on",
            ],
            [
                [
                    label,
                    info["best_single"],
                    f"{info['lead']:+.3f}",
                    "{:+.3f} to {:+.3f}".format(*info["diff"]),
                    "-"
                    if info["share"] is None
                    else "{:.0f} to {:.0f} %".format(*(100 * v for v in info["share"])),
                    f"{info['wins']} of {info['sequences']}"
                    + (f" ({info['ties']} tied)" if info["ties"] else ""),
                ]
                for label, info in spread.items()
            ],
        )
    line = conditions_line(res)
    if line:
        text += "\n" + line + ".\n"
    from edge_buffet.lab.regime import markdown_regime

    for s, rows in res.get("regime", {}).items():
        text += "\n" + markdown_regime(rows, f"By condition, {s} (blocking counted)")
    return text


def lighting_pair(items: Sequence[str] | None, names: Sequence[str]) -> tuple[str, str] | None:
    """``--lighting DARK,BRIGHT``: the detector for dark frames, then the one for bright ones,
    both of the buffet ``names`` (None: no lighting heuristic)."""
    if not items:
        return None
    if len(items) != 2:
        raise InputError(
            "--lighting takes DARK,BRIGHT: the detector for dark frames, then for bright ones"
        )
    for name in items:
        if name not in names:
            raise InputError(
                f"--lighting {shown(name)}: not a detector of the buffet ({', '.join(names)})"
                f"{suggest(name, names)}"
            )
    return items[0], items[1]


def table_regime(
    path: str | Path,
    profile: str | Path,
    lighting: Sequence[str] | None = None,
    sequences: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The buffet's regime per condition on the table at ``path`` (paper accounting, hold,
    the probe fitted on the table's other sequences): :func:`evaluate`'s results, whose
    ``"regime"`` holds it. ``lighting``: DARK,BRIGHT (:func:`lighting_pair`); ``sequences``:
    names or globs (default all). A table whose frames carry no conditions is refused."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.lab.learn import expand_sequences

    table = PredictionTable.load(path)
    if not table.conditions:
        raise InputError(
            f"{path}: its frames carry no conditions (lighting, weather, ego speed); "
            "build it from a data set whose frames are tagged, e.g. `dataset synth`"
        )
    return evaluate(
        table,
        load_profile(profile),
        lighting=lighting_pair(lighting, table.detector_names),
        sequences=expand_sequences(table, sequences) if sequences else None,
        probe_train="rest",
    )
