"""How much of a policy's lead over the best single detector is beyond the sequences' noise?

Replays the schedules ``edge-buffet evaluate`` wrote (``schedules.json``: per policy label
and sequence, ``[frame in the sequence, action, frames it covers]`` of every decision, the
action an index into evaluate's buffet) on the prediction table, with evaluate's scoring
(paper accounting and hold extrapolation by default, the Jetson AGX Xavier profile), and
prints per sequence the mean per-frame AP of the policy, of every single detector (blocking
counted, as evaluate plays them) and of the hindsight oracle of the policy's IoU setting
(where the file holds its schedule). Then, over the sequences taken (every one of the
schedule, or ``--sequences``): the policy minus the best single detector (the best chosen
on those sequences, as evaluate chooses it on the ones it evaluates), a paired
bootstrap over the sequences (the sequences drawn with replacement, the same draw for the
policy, the single and the oracle; frame-weighted means) with the 90 % interval of that
difference and of the share of the best-single-to-oracle gap, the share of draws where the
difference is above 0, and on how many sequences the policy beats the best single.

The buffet (which detector each action is) is evaluate's: ``--detectors``, else the
``detectors`` of the ``results.json`` beside the schedules, else the table's. Each
decision's frames covered must be what the profile blocks, so a wrong buffet or profile is
refused. Where the schedules' sequences are all evaluated, every mean over frames is
checked against that ``results.json``'s rows (to 3 decimals), with a warning where one
differs.

    python examples/synthetic/seq_spread.py --table build/demo-table.npz \\
        --schedules examples/synthetic/results-4models/schedules.json \\
        --policy 'learned policy-coco (AP@0.5:0.95)'              # ~2 s on 2 cores
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

#: evaluate's rows for the oracle and the lighting heuristic (their schedules' labels
#: name the setting instead)
ORACLE_ROW = "oracle (hindsight bound)"
LIGHTING_PREFIX = "lighting heuristic ("
#: a mean over frames that differs from results.json's by more than this is warned about
TOLERANCE = 5e-4


def read_schedules(path: str | Path) -> dict[str, dict[str, list[list[int]]]]:
    """``schedules.json``: policy label -> sequence -> [frame, action, frames covered] rows."""
    from edge_buffet.core.errors import InputError

    try:
        doc = json.loads(Path(path).read_text())
    except ValueError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not all(isinstance(v, dict) for v in doc.values()):
        raise InputError(f"{path}: not an evaluate schedules.json (policy -> sequence -> rows)")
    return doc


def read_results(path: Path) -> dict[str, Any] | None:
    """evaluate's ``results.json`` at ``path`` (None where there is none)."""
    from edge_buffet.core.errors import InputError

    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except ValueError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("rows"), dict):
        raise InputError(f"{path}: not an evaluate results.json (no rows)")
    return doc


def setting_of(label: str, table: Any, where: str) -> str:
    """The IoU setting a schedule label names in its last parentheses (``... (AP@0.5)``)."""
    from edge_buffet.core.errors import InputError

    m = re.search(r"\(([^()]*)\)\s*$", label)
    if m is None:
        raise InputError(f"{where}: policy {label!r} names no IoU setting in parentheses")
    try:
        return str(table.settings[table.setting(m.group(1))])
    except InputError:
        raise InputError(
            f"{where}: policy {label!r}: {m.group(1)!r} is not an IoU setting of the table "
            f"({', '.join(table.settings)})"
        ) from None


def check_label(schedules: dict[str, Any], label: str, where: str) -> None:
    """Refuse a policy label ``schedules`` does not hold, listing those it does."""
    from edge_buffet.core.errors import InputError, suggest

    if label not in schedules:
        raise InputError(
            f"{where}: no policy {label!r}{suggest(label, schedules)}; it has: "
            + "; ".join(schedules)
        )


def check_rows(env: Any, sequence: int, rows: Any, where: str) -> list[int]:
    """The actions of the schedule rows of ``env``'s sequence ``sequence``, each row checked
    against what ``env`` gives (its frame follows the last decision's cover; the cover is
    the profile's blocked frames + 1, cut at the sequence end), as evaluate wrote them."""
    from edge_buffet.core.errors import InputError

    seq = env.seqs[sequence]
    t, actions = 0, []
    for i, row in enumerate(rows if isinstance(rows, list) else [None]):
        if not (
            isinstance(row, list)
            and len(row) == 3
            and all(isinstance(v, int) and not isinstance(v, bool) for v in row)
        ):
            raise InputError(f"{where}: decision {i} is not [frame, action, frames]: {row!r}")
        frame, a, covered = row
        if not 0 <= a < len(env.names):
            raise InputError(
                f"{where}: decision {i} takes action {a}, the buffet has {len(env.names)} "
                f"({', '.join(env.names)}; pass --detectors)"
            )
        want = min(env.blocked(a), seq.length - t - 1) + 1
        if frame != t or covered != want:
            raise InputError(
                f"{where}: decision {i} {row} does not replay here (expected "
                f"[{t}, {a}, {want}]: {env.names[a]} blocks {env.blocked(a)} frames under this "
                "profile); another buffet (--detectors), profile or table?"
            )
        actions.append(a)
        t += covered
    if t != seq.length:
        raise InputError(f"{where}: the decisions cover {t} of the sequence's {seq.length} frames")
    return actions


def spread(
    table: Any,
    profile: Any,
    names: list[str],
    schedules: dict[str, dict[str, Any]],
    label: str,
    *,
    sequences: list[str] | None = None,
    accounting: str = "paper",
    extrapolation: str = "hold",
    draws: int = 10_000,
    seed: int = 0,
    where: str = "schedules",
) -> dict[str, Any]:
    """Per-sequence and overall mean per-frame AP of the policy ``label`` of ``schedules``,
    of every single of ``names`` and of its setting's oracle (where ``schedules`` has it),
    the policy's difference to the best single and its bootstrap
    (:func:`edge_buffet.lab.spread.lead_spread`).
    ``sequences``: the schedule's sequences to take (default all of them)."""
    from edge_buffet.core.errors import InputError
    from edge_buffet.lab.env import BuffetEnv
    from edge_buffet.lab.oracle import run_policy
    from edge_buffet.lab.regime import schedule_scores
    from edge_buffet.lab.spread import lead_spread, sequence_sums
    from edge_buffet.stream.policies import SinglePolicy

    check_label(schedules, label, where)
    setting = setting_of(label, table, where)
    plan = schedules[label]
    table_names = {s.name for s in table.sequences}
    for name in plan:
        if name not in table_names:
            raise InputError(f"{where}: {label!r} has sequence {name!r}, which the table has not")
    chosen = list(plan) if sequences is None else sequences
    for name in chosen:
        if name not in plan:
            raise InputError(f"{where}: {label!r} has no schedule for sequence {name!r}")
    order = [s.name for s in table.sequences if s.name in set(chosen)]  # the table's order

    env = BuffetEnv(  # evaluate's env, but the observation is never read: a cheap one
        table,
        profile,
        names,
        setting,
        accounting,
        observation="none+prev",
        extrapolation=extrapolation,
        sequences=order,
    )
    spans = [(s.start, s.length) for s in env.seqs]
    frames = np.array([float(n) for _, n in spans])

    def replayed(lab: str) -> np.ndarray:  # per-frame AP, one entry per table row
        plans = [
            check_rows(env, i, schedules[lab].get(q), f"{where}: {lab!r}, sequence {q!r}")
            for i, q in enumerate(order)
        ]
        return schedule_scores(env, plans)

    policy_pf = replayed(label)
    singles_pf = {}
    for i, n in enumerate(names):
        singles_pf[n] = np.full(table.num_frames, np.nan)
        run_policy(env, SinglePolicy(i, n), singles_pf[n])
    oracle_label = f"oracle ({setting})"
    oracle_pf = None
    if oracle_label in schedules and all(q in schedules[oracle_label] for q in order):
        oracle_pf = replayed(oracle_label)
    policy = sequence_sums(policy_pf, spans)
    singles = {n: sequence_sums(pf, spans) for n, pf in singles_pf.items()}
    oracle = None if oracle_pf is None else sequence_sums(oracle_pf, spans)
    total = float(frames.sum())
    means = {n: float(v.sum() / total) for n, v in singles.items()}
    best = max(names, key=lambda n: means[n])  # evaluate's max: the first of equal ones
    info = lead_spread(policy_pf, singles_pf[best], oracle_pf, spans, draws, seed)
    gap = None if oracle is None else oracle - singles[best]
    return {
        "label": label,
        "setting": setting,
        "sequences": order,
        "frames": frames.tolist(),
        "policy": (policy / frames).tolist(),
        "singles": {n: (v / frames).tolist() for n, v in singles.items()},
        "oracle": None if oracle is None else (oracle / frames).tolist(),
        "mean": {
            "policy": float(policy.sum() / total),
            **{f"single {n}": m for n, m in means.items()},
            **({} if oracle is None else {"oracle": float(oracle.sum() / total)}),
        },
        "best_single": best,
        "diff": info["lead"],
        "share": (
            info["lead"] * total / float(gap.sum()) if gap is not None and gap.sum() > 0 else None
        ),
        "wins": info["wins"],
        "ties": info["ties"],
        "bootstrap": {k: v for k, v in info.items() if k not in ("lead", "wins", "ties")},
    }


def check_against(res: dict[str, Any], results: dict[str, Any]) -> tuple[int, list[str], str]:
    """Each mean over frames of ``res`` against evaluate's row in ``results`` (to
    :data:`TOLERANCE`): how many match, a line for each that differs, and the policy's
    label where ``results`` has no row for it (a schedule evaluate did not write), else ""."""
    rows, s, label = results["rows"], res["setting"], res["label"]
    if label.startswith(LIGHTING_PREFIX):  # evaluate's row says where it was tuned
        row = next((k for k in rows if k.startswith(LIGHTING_PREFIX) and s in rows[k]), label)
    elif label == f"oracle ({s})":
        row = ORACLE_ROW
    else:
        row = label
    pairs = [(label, row, res["mean"]["policy"])]
    pairs += [(n, n, res["mean"][f"single {n}"]) for n in res["singles"]]
    if "oracle" in res["mean"]:
        pairs.append((f"oracle ({s})", ORACLE_ROW, res["mean"]["oracle"]))
    matched, differs, missing = 0, [], ""
    for what, key, value in pairs:
        ref = rows.get(key, {}).get(s)
        if ref is None:
            if what == label:
                missing = label
            else:
                differs.append(f"{what}: results.json has no row {key!r} at {s}")
        elif abs(value - ref) > TOLERANCE:
            differs.append(f"{what}: {value:.4f} here, {ref:.4f} in results.json ({key!r})")
        else:
            matched += 1
    return matched, differs, missing


def format_spread(res: dict[str, Any]) -> str:
    """One policy's table per sequence, its means over frames and the bootstrap lines."""
    from edge_buffet.core.report import format_rows

    names = list(res["singles"])
    has_oracle = res["oracle"] is not None
    best = res["best_single"]
    head = ["sequence", "frames", "policy", *names, *(["oracle"] if has_oracle else [])]
    head.append("policy - best")
    rows: list[list[Any]] = []
    for i, q in enumerate(res["sequences"]):
        cells = [res["policy"][i], *(res["singles"][n][i] for n in names)]
        if has_oracle:
            cells.append(res["oracle"][i])
        rows.append(
            [q, int(res["frames"][i]), *cells, f"{cells[0] - res['singles'][best][i]:+.3f}"]
        )
    m = res["mean"]
    tail = [m["policy"], *(m[f"single {n}"] for n in names), *([m["oracle"]] if has_oracle else [])]
    rows.append(["mean over frames", int(sum(res["frames"])), *tail, f"{res['diff']:+.3f}"])
    b = res["bootstrap"]
    n = len(res["sequences"])
    lines = [
        f"{res['label']}: mean per-frame AP per sequence at {res['setting']} (blocking counted)",
        format_rows(head, rows),
        f"best single on the whole split: {best} {m[f'single {best}']:.4f}; policy "
        f"{m['policy']:.4f}, {res['diff']:+.4f}"
        + (
            f"; closes {100 * res['share']:.0f} % of the gap to the oracle {m['oracle']:.4f}"
            if res["share"] is not None
            else ("; the oracle has no lead over it" if has_oracle else "; no oracle schedule")
        ),
        f"paired bootstrap over the {n} sequences ({b['draws']:,} draws, seed {b['seed']}, "
        f"frame-weighted): policy - best single 90 % in [{b['diff'][0]:+.4f}, "
        f"{b['diff'][1]:+.4f}], above 0 in {100 * b['above_zero']:.1f} % of draws",
    ]
    if b["share"] is not None:
        left = f"; {b['no_gap_draws']} draws without a gap left out" if b["no_gap_draws"] else ""
        lines.append(
            f"  share of the best-single-to-oracle gap 90 % in [{100 * b['share'][0]:.0f} %, "
            f"{100 * b['share'][1]:.0f} %]{left}"
        )
    lines.append(
        f"the policy beats {best} on {res['wins']} of {n} sequences"
        + (f" ({res['ties']} tied)" if res["ties"] else "")
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--table", required=True, help="the prediction table evaluate scored")
    ap.add_argument("--schedules", required=True, help="evaluate's schedules.json")
    ap.add_argument(
        "--policy", action="append", required=True, help="a label of schedules.json; repeat"
    )
    ap.add_argument("--profile", default="jetson-agx-xavier")
    ap.add_argument("--accounting", default="paper")
    ap.add_argument("--extrapolate", default="hold")
    ap.add_argument(
        "--detectors",
        default=None,
        help="evaluate's buffet, comma-separated (default: results.json's beside the "
        "schedules, else the table's)",
    )
    ap.add_argument(
        "--sequences",
        default=None,
        help="these of the schedule's sequences only: names or prefixes ending in *, "
        "comma-separated (default all)",
    )
    ap.add_argument("--results", default=None, help="results.json to check against")
    ap.add_argument("--draws", type=int, default=10_000, help="bootstrap draws (default 10000)")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = ap.parse_args(argv)

    from edge_buffet.core.errors import InputError
    from edge_buffet.core.latency import load_profile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.learn import expand_sequences

    if args.draws < 1:
        raise InputError(f"--draws must be >= 1, got {args.draws}")
    schedules = read_schedules(args.schedules)
    for label in args.policy:  # before anything is loaded or played
        check_label(schedules, label, args.schedules)
    results_path = (
        Path(args.results) if args.results else Path(args.schedules).with_name("results.json")
    )
    results = read_results(results_path)
    if args.results and results is None:
        raise InputError(f"{args.results}: no such file")
    table = PredictionTable.load(args.table)
    profile = load_profile(args.profile)
    if args.detectors:
        names = [n.strip() for n in args.detectors.split(",") if n.strip()]
    elif results is not None and isinstance(results.get("detectors"), list):
        names = [str(n) for n in results["detectors"]]
    else:
        names = list(table.detector_names)
    for n in names:
        if n not in table.detector_names:
            raise InputError(
                f"detector {n!r} is not in {args.table} ({', '.join(table.detector_names)})"
            )
    notes: list[str] = []
    if results is not None:
        for what, used in (("accounting", args.accounting), ("extrapolation", args.extrapolate)):
            if results.get(what, used) != used:
                notes.append(f"warning: {results_path} used {results[what]} {what}, here {used}")
    wanted = [q.strip() for q in args.sequences.split(",")] if args.sequences else None
    out, texts = [], []
    for label in args.policy:
        chosen = None
        if wanted is not None:
            chosen = [q for q in expand_sequences(table, wanted) if q in schedules[label]]
            if not chosen:
                raise InputError(f"--sequences {args.sequences}: none has a schedule of {label!r}")
        res = spread(
            table,
            profile,
            names,
            schedules,
            label,
            sequences=chosen,
            accounting=args.accounting,
            extrapolation=args.extrapolate,
            draws=args.draws,
            seed=args.seed,
            where=args.schedules,
        )
        text = format_spread(res)
        if results is not None and len(res["sequences"]) == len(schedules[label]):
            matched, bad, missing = check_against(res, results)
            res["check"] = {"results": str(results_path), "matched": matched, "differs": bad}
            text += "".join(f"\nwarning: {line}" for line in bad)
            text += f"\ncheck: {matched} means over frames match {results_path} to 3 decimals"
            if missing:
                text += f" ({results_path} has no row for {missing!r})"
        elif results is not None:
            text += f"\nno check against {results_path}: it scored all of the schedule's sequences"
        out.append(res)
        texts.append(text)
    if args.json:
        print(json.dumps({"table": args.table, "notes": notes, "policies": out}, indent=2))
        return 0
    print(f"{args.table}, {args.schedules}: buffet {', '.join(names)}")
    for line in notes:
        print(line)
    print("\n\n".join(texts))
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "seq_spread.py"))
