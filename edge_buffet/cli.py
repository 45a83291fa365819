"""The ``edge-buffet`` command line. Parsing only: each subcommand calls a library function.

Bad input ends in one line ``edge-buffet: error: <what, which file/value>`` and exit
status 2; ``--debug`` shows the traceback instead. The options of each command are declared
in :mod:`edge_buffet.cli_options`; the value types, the parser class and the shared options
in :mod:`edge_buffet.cli_types`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from typing import Any

from edge_buffet import __version__
from edge_buffet import cli_options as opts
from edge_buffet.cli_types import Parser, error_message, from_args, one_line, progress
from edge_buffet.core.errors import InputError

Handler = Callable[[argparse.Namespace], int]


#: the function of each command, by its path in the parser
_HANDLERS: dict[tuple[str, ...], Handler] = {}


def _handles(*path: str) -> Callable[[Handler], Handler]:
    def register(handler: Handler) -> Handler:
        _HANDLERS[path] = handler
        return handler

    return register


def _stderr(message: str) -> None:
    print(message, file=sys.stderr)


# ----------------------------------------------------------------------------- handlers


@_handles("table", "build")
def _table_build(args: argparse.Namespace) -> int:
    from edge_buffet.core.fileio import check_writable
    from edge_buffet.lab.build import build_table

    check_writable(args.out)  # before minutes of work, not after
    tab = build_table(
        args.out,
        source=args.source,
        portfolio=args.portfolio,
        data=args.data,
        splits=args.splits,
        root=args.root,
        sequences=args.sequences,
        detectors=args.detectors,
        gt=args.gt,
        pred=args.pred,
        image_root=args.image_root,
        max_age=args.max_age,
        progress=progress(not args.quiet),
        engine=args.engine,
        address=args.address,
        workers=args.workers,
    )
    tab.save(args.out)
    if not args.quiet:
        print(
            f"wrote {args.out}: {len(tab.sequences)} sequences, {tab.num_frames} frames, "
            f"detectors {', '.join(tab.detector_names)}"
        )
    return 0


@_handles("table", "merge")
def _table_merge(args: argparse.Namespace) -> int:
    from edge_buffet.core.fileio import check_writable
    from edge_buffet.data.merge import merge
    from edge_buffet.data.table import PredictionTable

    check_writable(args.out)
    if args.prefix and len(args.prefix) != len(args.tables):
        raise InputError(
            f"--prefix given {len(args.prefix)} times for {len(args.tables)} tables: "
            "give one per table, in order ('' for none)"
        )
    tables = [PredictionTable.load(path) for path in args.tables]
    tab = merge(tables, args.prefix or None, [str(path) for path in args.tables])
    tab.save(args.out)
    if not args.quiet:
        print(
            f"wrote {args.out}: {len(tab.sequences)} sequences, {tab.num_frames} frames "
            f"from {len(tables)} tables, detectors {', '.join(tab.detector_names)}"
        )
    return 0


@_handles("table", "show")
def _table_show(args: argparse.Namespace) -> int:
    from edge_buffet.core.report import format_table_summary
    from edge_buffet.data.table import PredictionTable

    summary = PredictionTable.load(args.table).summary(dataset_level=not args.no_dataset_ap)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table_summary(summary, title=str(args.table)))
    return 0


@_handles("dataset", "synth")
def _dataset_synth(args: argparse.Namespace) -> int:
    import time

    from edge_buffet.core.fileio import check_writable
    from edge_buffet.data import synth

    config = synth.configure(
        args.preset,
        args.seed,
        cruise=args.cruise,
        stop_probability=args.stop_probability,
        stop_wait=args.stop_wait,
        **{k: getattr(args, k) for k in ("sequences", "frames", "width", "height")},
        **{
            k: getattr(args, k)
            for k in (
                "rgb_format",
                "lidar_beams",
                "lidar_lag",
                "traffic",
                "max_exposure",
                "lamp_glare",
                "wet_glass",
                "lamp_layout",
            )
        },
    )
    if args.preview is not None:
        check_writable(args.preview)
    start = time.perf_counter()
    dataset = synth.write_dataset(config, args.out, progress=progress(not args.quiet))
    elapsed = time.perf_counter() - start
    if args.preview is not None:
        synth.contact_sheet(dataset, args.preview)
    n = dataset.num_frames
    print(
        f"wrote {args.out}: {len(dataset)} sequences, {n} frames of {config.width}x{config.height} "
        f"(rgb + lidar), {n / elapsed:.1f} frames/s"
        + (f"; preview {args.preview}" if args.preview else "")
    )
    return 0


@_handles("dataset", "check")
def _dataset_check(args: argparse.Namespace) -> int:
    from edge_buffet.data.coco import read_coco_dataset
    from edge_buffet.data.difficulty import baseline_report, format_baseline_report
    from edge_buffet.lab.evaluate import table_regime

    path = args.data / "annotations.json" if args.data.is_dir() else args.data
    report = baseline_report(read_coco_dataset(path), max_frames=args.max_frames)
    regime = None
    if args.table is not None:
        regime = table_regime(args.table, args.profile, args.lighting, args.sequences)
        report["regime"] = {k: regime[k] for k in ("regime", "rows", "best_single")}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(format_baseline_report(report, str(path)))
    if regime is not None:
        from edge_buffet.lab.regime import format_regime

        print(
            f"\nThe buffet's regime on {args.table} ({args.profile} profile, paper accounting, "
            "hold): per condition, the best single detector and the best fixed pattern with "
            "blocking counted, and the policies that look at the frame"
        )
        for s, by in regime["regime"].items():
            print("\n" + format_regime(by, s))
        for note in regime.get("notes", []):
            print(f"note: {note}")
    return 0


@_handles("dataset", "export")
def _dataset_export(args: argparse.Namespace) -> int:
    from edge_buffet.data.export import export_kitti_as_coco

    for path in export_kitti_as_coco(args.root, args.out, args.sequences, args.detectors):
        print(f"wrote {path}")
    return 0


@_handles("profile", "show")
def _profile_show(args: argparse.Namespace) -> int:
    from edge_buffet.core.latency import load_profile, profile_rows, profile_to_doc
    from edge_buffet.core.report import format_profile

    profile = load_profile(args.profile)
    rows = profile_rows(profile, args.fps, args.mode, args.quantile)
    if args.json:
        doc = {"profile": profile_to_doc(profile), "mode": args.mode, "quantile": args.quantile}
        print(json.dumps({**doc, "rows": rows}, indent=2))
    else:
        print(format_profile(profile, rows, args.mode, args.quantile))
    return 0


@_handles("profile", "list")
def _profile_list(args: argparse.Namespace) -> int:
    from edge_buffet.core.latency import available_profiles, load_profile

    for name, path in available_profiles().items():
        p = load_profile(path)
        print(f"{name:<24} {p.device.provenance.type:<9} {len(p.detectors)} detectors  {path}")
    return 0


@_handles("calibrate")
def _calibrate(args: argparse.Namespace) -> int:
    from edge_buffet.core.fileio import check_writable
    from edge_buffet.core.latency import profile_rows, save_profile
    from edge_buffet.core.report import format_profile
    from edge_buffet.lab.calibrate import (
        calibrate,
        format_policies,
        models_to_time,
        plot_latencies,
    )

    models = models_to_time(args.model, args.portfolio, report=_stderr)
    check_writable(args.out)
    if args.plot is not None:
        check_writable(args.plot)
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise InputError("--plot needs matplotlib: pip install 'edge-buffet[plot]'") from None
    result = calibrate(
        models,
        device_name=args.device_name or args.out.stem,
        runs=args.runs,
        warmup=args.warmup,
        inputs=args.inputs,
        providers=args.providers,
        policy=args.policy,
        progress=progress(not args.quiet),
        report=_stderr,
    )
    if result.profile is None:
        raise InputError(
            "no model could be calibrated: "
            + "; ".join(f"{k}: {v}" for k, v in result.failures.items())
        )
    save_profile(result.profile, args.out)
    if args.plot is not None:
        plot_latencies(result.profile, args.plot)
    print(format_profile(result.profile, profile_rows(result.profile, args.fps), "quantile", 0.99))
    if result.policies:
        print("\n" + format_policies(result.policies))
    print(f"wrote {args.out}" + (" (INCOMPLETE: interrupted)" if result.incomplete else ""))
    if result.incomplete:
        return 130
    if result.failures:
        names = ", ".join(result.failures)
        _stderr(
            one_line(
                f"edge-buffet: error: {len(result.failures)} model(s) failed: {names} "
                f"(the others are in {args.out})"
            )
        )
        return 2
    return 0


def _need_torch() -> None:
    try:
        import torch  # noqa: F401
    except ImportError:
        raise InputError(
            "this command needs the training extra: pip install 'edge-buffet[train]'"
        ) from None


@_handles("detector", "train")
def _detector_train(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.zoo.train import TrainArgs, train

    given = dict(data=str(args.data), out=str(args.out), warmup_iters=args.warmup)
    record = train(
        from_args(TrainArgs, args, **given),
        resume=args.resume,
        progress=progress(not args.quiet),
    )
    val = record.get("val", {})
    print(
        f"epoch {record.get('epoch')}, iteration {record.get('iteration')}, loss {record.get('loss_last')}"
        + (f", validation {json.dumps(val)}" if val else "")
        + f"; checkpoint {args.out / 'checkpoint.pt'}"
    )
    return 0


@_handles("detector", "export")
def _detector_export(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.core.fileio import check_writable
    from edge_buffet.zoo.export import export_checkpoint

    check_writable(args.out)
    if (args.height is None) != (args.width is None):
        raise InputError("--height and --width go together: give both (the input size) or neither")
    size = (args.height, args.width) if args.height else None
    report = export_checkpoint(args.checkpoint, args.out, size, args.dynamic, args.frames)
    print(f"wrote {args.out}")
    print(report.summary())
    return 0


@_handles("evaluate")
def _evaluate(args: argparse.Namespace) -> int:
    from edge_buffet.core.latency import load_profile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab import evaluate as ev
    from edge_buffet.lab.learn import expand_sequences

    table = PredictionTable.load(args.table)
    profile = load_profile(args.profile)
    lighting = ev.lighting_pair(args.lighting, args.detectors or table.detector_names)
    rest = expand_sequences(table, args.probe_train) if args.probe_train else "rest"
    probe = None if args.no_probe else rest
    manifest = ev.read_sweep(args.sweep) if args.sweep is not None else None
    policies = [*args.policy, *(ev.sweep_policies(args.sweep, manifest) if manifest else [])]
    res = ev.evaluate(
        table,
        profile,
        args.detectors,
        args.accounting,
        args.without,
        lighting,
        policies=policies,
        sequences=expand_sequences(table, args.sequences) if args.sequences else None,
        extrapolation=args.extrapolate,
        probe_train=probe,
        probe_squares=args.probe_squares,
        lighting_train=rest,
        bootstrap=args.bootstrap,
    )
    if manifest is not None:
        res["sweep"] = ev.sweep_rows(manifest, res)
    if args.out is not None:
        ev.write_results(res, args.out)
        if not args.no_plots:
            from edge_buffet.lab.plots import write_plots

            try:
                write_plots(res, table, args.out)
            except InputError as exc:  # matplotlib missing: the tables are still written
                _stderr(f"note: no plots ({exc})")
    print(json.dumps(res, indent=2) if args.json else ev.format_results(res))
    return 0


@_handles("train")
def _train_agent(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.cli_train import train_command

    return train_command(args)


@_handles("export", "policy")
def _export_policy(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.core.fileio import check_writable
    from edge_buffet.rl.export import export_policy
    from edge_buffet.rl.margin import parse_margin
    from edge_buffet.rl.quantize import Reduction

    red = Reduction(
        args.quantize,
        args.precision,
        args.calibration_size,
        args.seed,
        args.min_agreement,
        args.max_ap_change,
        args.table,
        args.profile,
    )  # --quantize with --precision fp16 is refused here, before any work
    check_writable(args.out)
    ckpt = args.run / f"{args.which}.pt" if args.run.is_dir() else args.run
    margin = parse_margin(args.margin) if args.margin else "off"
    res = export_policy(ckpt, args.out, safe=args.safe, reduction=red, margin=margin)
    line = _margin_line(res.get("fallback_margin"))
    if red.active and res["learner"] != "single":
        print(_reduced_line(args.out, res) + line)
        return 0
    if res["learner"] == "single":
        print(
            f"wrote {args.out}: the policy lost to {res['single']} on its validation sequences "
            f"({res['stands_in_for']['val_ap']:.4f} <= {res['val_ap']:.4f}{line and ', with the best margin'}), "
            f"so this file always chooses {res['single']} (--safe); {res['setting']}, "
            f"observation {res['observation']}"
        )
        return 0
    print(
        f"wrote {args.out}: actions {res['actions']}, observation {res['observation']}, {res['setting']}, "
        f"{res['accounting']} accounting; max |Q torch - Q onnx| {res['max_q_diff']:.2e} "
        f"({res['relative_diff']:.1e} of max |Q| {res['max_q']:.1f}), argmax equal{line}"
    )
    if res["lost_to"]:
        _stderr(
            f"warning: {args.out} lost to {res['lost_to']} alone on its validation sequences; "
            "export with --safe to ship that detector instead"
        )
    return 0


def _margin_line(rec: dict[str, Any] | None) -> str:
    """What ``export policy`` adds to its line of a fallback margin (empty: none)."""
    if not rec:
        return ""
    return (
        f"; behind {rec['action']} with margin {rec['delta']:.4g} ({rec['chosen'].split(':')[0]}): "
        f"validation AP {rec['val_ap']:.4f} (without the margin {rec['val_ap_without']:.4f}, "
        f"{rec['action']} alone {rec['val_ap_fallback']:.4f}; margin chosen leaving each "
        f"validation sequence out in turn: {rec['val_ap_leave_one_out']:.4f})"
    )


def _reduced_line(out: object, res: dict[str, Any]) -> str:
    """What ``export policy --quantize/--precision`` prints of the policy it wrote."""
    red = res["reduction"]
    cal = red["calibration"]
    how = (
        f"int8, calibrated on {cal['observations']} observations of {', '.join(cal['sequences'])}"
        if res["quantization"] == "int8"
        else "fp16, for a GPU provider"
    )
    return (
        f"wrote {out}: {how}; argmax agrees with float on {red['argmax_agreement']:.2%} of "
        f"{red['validation_observations']} validation observations, validation AP "
        f"{red['val_ap']:.4f} (float {red['val_ap_float']:.4f}); {res['setting']}, "
        f"observation {res['observation']}"
    )


@_handles("run")
def _run(args: argparse.Namespace) -> int:
    from edge_buffet.stream.config import RunConfig, run_config
    from edge_buffet.stream.runner import EXIT_SOURCE_LOST, format_comparison, format_summary

    doc = run_config(from_args(RunConfig, args, console=not args.quiet), report=_stderr)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(format_summary(doc))
        if doc.get("singles"):
            print(format_comparison(doc, doc["singles"]))
        print(f"policy {doc['policy']}; outputs in {args.out}/ (frames.jsonl, summary.json)")
    return EXIT_SOURCE_LOST if doc.get("source_lost") else 0


# ------------------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (declared in :mod:`edge_buffet.cli_options`), each leaf
    command's ``handler`` set to its function here."""
    parser = Parser(
        prog="edge-buffet",
        description="Pick, per frame, which detector of a modality buffet to run, in real time.",
    )
    parser.add_argument("--version", action="version", version=f"edge-buffet {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    subs: dict[tuple[str, ...], Any] = {
        (): parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    }
    for path, cmd in opts.COMMANDS.items():
        p = subs[path[:-1]].add_parser(path[-1], help=cmd.help, description=cmd.description)
        if cmd.options is None:
            dest = f"{path[-1]}_command"
            subs[path] = p.add_subparsers(dest=dest, metavar=cmd.metavar, required=True)
        else:
            cmd.options(p)
            p.set_defaults(handler=_HANDLERS[path])
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    raw = list(sys.argv[1:] if argv is None else argv)
    for value in raw:  # no path or name can hold one; the OS calls would raise ValueError
        if "\x00" in value:
            parser.error(f"argument {value.replace(chr(0), '<NUL>')[:80]!r} holds a NUL byte")
    args = parser.parse_args(raw)
    try:
        return int(args.handler(args))
    except (InputError, OSError) as exc:
        if args.debug:
            raise
        # one line: a value in the message may hold any of str.splitlines()'s breaks
        _stderr(f"edge-buffet: error: {error_message(exc)}")
        return 2
    except KeyboardInterrupt:
        _stderr("edge-buffet: interrupted")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
