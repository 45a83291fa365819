"""``edge-buffet train``: one run (:func:`train_command`), or ``--sweep SWEEP.yaml``: each
trial of the file checked as ``train``'s own command line is (the same option names,
choices and ranges), then run by :mod:`edge_buffet.rl.sweep` (:func:`train_sweep`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any

from edge_buffet import cli_options as opts
from edge_buffet.cli_types import Parser, from_args, one_line, progress
from edge_buffet.core.errors import InputError, suggest

#: ``train`` options that go with --sweep on the command line (the rest are the file's)
COMMAND_LINE = (
    "out",
    "sweep",
    "engine",
    "address",
    "dry_run",
    "quiet",
    "debug",
    "handler",
    "command",
)


class _Checking(Parser):
    """``train``'s parser, raising an InputError instead of exiting."""

    def error(self, message: str) -> Any:
        raise InputError(one_line(message))


def train_parser() -> argparse.ArgumentParser:
    p = _Checking(prog="edge-buffet train", add_help=False)
    options = opts.COMMANDS[("train",)].options
    assert options is not None
    options(p)
    return p


def train_command(args: argparse.Namespace) -> int:
    """``train``: a sweep, or one run into ``--out`` with its result and a warning where
    the policy loses to a single detector on validation."""
    if args.sweep is not None:
        return train_sweep(args)
    for name in ("table", "profile"):
        if getattr(args, name) is None:
            raise InputError(f"train: --{name} is required (or --sweep SWEEP.yaml)")
    if args.engine != "local" or args.address is not None or args.dry_run:
        raise InputError("train: --engine, --address and --dry-run are for --sweep")
    from edge_buffet.rl.training import TABLE_LEARNERS, PolicyTraining, train_policy

    record, singles = train_policy(
        from_args(PolicyTraining, args),
        progress=progress(not args.quiet),
        report=None if args.quiet else _stderr,
    )
    if args.learner not in TABLE_LEARNERS:
        if record.get("new_steps") == 0:
            print(
                f"{args.out}: already trained to step {record['step']} (--steps {args.steps}); nothing to do"
            )
        print(
            f"step {record.get('step')}: validation mean per-frame AP {record.get('eval_ap', float('nan')):.4f} "
            f"(best {record.get('best', float('nan')):.4f}), usage {record.get('usage')}; run in {args.out}"
        )
    best_single = max(singles, key=lambda n: singles[n])
    ap = record.get("best", float("nan"))
    print(
        f"validation mean per-frame AP {ap:.4f} of the best checkpoint, usage {record.get('usage')}; "
        f"the best single detector there, {best_single}, scores {singles[best_single]:.4f}; run in {args.out}"
    )
    if ap < singles[best_single]:
        _stderr(
            f"warning: the policy loses to {best_single} alone on its validation sequences; "
            f"deploy --policy single:{best_single} (or --policy best:...) instead"
        )
    return 0


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


def _comparable(source: Any, trainings: list[Any]) -> None:
    """The trials of one IoU setting compete for its best policy by validation AP: they
    must be validated alike (table, sequences, buffet, accounting, extrapolation)."""
    seen: dict[str, tuple[Any, ...]] = {}
    for t in trainings:
        how = (
            str(t.table),
            tuple(t.val_sequences or ()),
            tuple(t.detectors or ()),
            t.accounting,
            t.extrapolate,
        )
        if seen.setdefault(str(t.iou), how) != how:
            raise InputError(
                f"{source}: the trials at IoU {t.iou} are validated differently (table, "
                "validation sequences, detectors, accounting or extrapolation differ), so their "
                "validation APs do not compare: give each variant its own sweep"
            )


def train_sweep(args: argparse.Namespace) -> int:
    from edge_buffet.rl.sweep import argv, load_sweep, run_sweep
    from edge_buffet.rl.training import PolicyTraining, check_training

    parser = train_parser()
    defaults = vars(parser.parse_args(["--out", "x"]))
    given = sorted(
        k for k, v in vars(args).items() if k not in COMMAND_LINE and defaults.get(k, v) != v
    )
    if given:
        raise InputError(
            f"train --sweep: --{given[0].replace('_', '-')} goes in {args.sweep} (each trial's "
            "options come from the sweep file)"
        )
    sweep = load_sweep(args.sweep)
    known = {a.dest for a in parser._actions} - set(COMMAND_LINE)
    trainings: list[PolicyTraining] = []
    tables: dict[str, Any] = {}
    for trial in sweep.trials:
        for k in trial.options:
            if k not in known:
                raise InputError(
                    f"{args.sweep}: '{k}' is not a train option{suggest(k, sorted(known))}"
                )
        try:
            ns = parser.parse_args(argv(trial, sweep.source, args.out.resolve())[1:])
        except InputError as exc:
            raise InputError(f"{args.sweep}: trial {trial.name}: {exc}") from None
        for name in ("table", "profile"):
            if getattr(ns, name) is None:
                raise InputError(f"{args.sweep}: trial {trial.name} has no {name}")
        t = from_args(PolicyTraining, ns)
        try:
            check_training(t, tables)
        except InputError as exc:
            raise InputError(f"{args.sweep}: trial {trial.name}: {exc}") from None
        trainings.append(t)
    _comparable(args.sweep, trainings)
    if args.dry_run:
        from edge_buffet.rl.sweep import trial_state

        print(f"sweep {args.sweep}: {len(sweep.trials)} trials, checked")
        for trial, t in zip(sweep.trials, trainings, strict=True):
            line = shlex.join(["edge-buffet", *argv(trial, sweep.source, args.out.resolve())])
            print(f"{trial.name} ({trial_state(t)}): {line}")
        return 0
    report = (lambda m: None) if args.quiet else _stderr
    manifest = run_sweep(
        sweep,
        trainings,
        args.out,
        engine=args.engine,
        address=args.address,
        report=report,
        progress=None if args.quiet or args.engine == "ray" else progress(True),
    )
    done = sum(1 for r in manifest["trials"] if r["done"])
    print(f"sweep {args.sweep}: {done}/{len(manifest['trials'])} trials finished in {args.out}")
    for s, b in manifest["best"].items():
        what = f"always {b['single']}" if b.get("single") else b["trial"]
        print(f"  {s}: {args.out / b['policy']} ({what}, validation AP {b['val_ap']:.4f})")
    return 0
