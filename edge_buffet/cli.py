"""The ``edge-buffet`` command line. Parsing only: each subcommand calls a library function.

Bad input ends in one line ``edge-buffet: error: <what, which file/value>`` and exit
status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet import __version__
from edge_buffet.errors import InputError, shown, suggest
from edge_buffet.learn import expand_sequences, split_sequences

Handler = Callable[[argparse.Namespace], int]


def _csv(value: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {value!r}")
    return items


def _progress(enabled: bool) -> Callable[[Iterable[Any], int, str], Iterable[Any]] | None:
    if not enabled:
        return None
    from tqdm import tqdm

    def wrap(it: Iterable[Any], total: int, desc: str) -> Iterable[Any]:
        return tqdm(
            it, total=total, desc=desc, unit="it", leave=False, file=sys.stderr, disable=None
        )

    return wrap


# ----------------------------------------------------------------------------- handlers


def _table_build(args: argparse.Namespace) -> int:
    from edge_buffet import table
    from edge_buffet.fileio import check_writable

    check_writable(args.out)  # before minutes of work, not after
    if (args.source is None) == (args.portfolio is None):
        raise InputError("table build needs either --from kitti|coco or --portfolio FILE")
    if args.portfolio is not None:
        if args.data is None:
            raise InputError(
                "table build --portfolio needs --data DIR (a data folder or COCO-style JSON)"
            )
        work = args.out.with_name(args.out.name + ".parts")
        tab = table.build_from_portfolio(
            args.portfolio,
            args.data,
            args.splits,
            work,
            args.max_age,
            progress=_progress(not args.quiet),
        )
    elif args.source == "kitti":
        if args.root is None:
            raise InputError("table build --from kitti needs --root DIR (a KITTI tracking folder)")
        tab = table.build_from_kitti(
            args.root,
            args.sequences,
            args.detectors,
            args.max_age,
            progress=_progress(not args.quiet),
        )
    else:
        if args.gt is None or not args.pred:
            raise InputError(
                "table build --from coco needs --gt FILE.json and at least one --pred NAME=FILE.json"
            )
        tab = table.build_from_coco(
            args.gt, args.pred, args.image_root, args.max_age, progress=_progress(not args.quiet)
        )
    tab.save(args.out)
    if not args.quiet:
        print(
            f"wrote {args.out}: {len(tab.sequences)} sequences, {tab.num_frames} frames, "
            f"detectors {', '.join(tab.detector_names)}"
        )
    return 0


def _table_merge(args: argparse.Namespace) -> int:
    from edge_buffet.fileio import check_writable
    from edge_buffet.table import PredictionTable, merge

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


def _table_show(args: argparse.Namespace) -> int:
    from edge_buffet.report import format_table_summary
    from edge_buffet.table import PredictionTable

    summary = PredictionTable.load(args.table).summary(dataset_level=not args.no_dataset_ap)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table_summary(summary, title=str(args.table)))
    return 0


def _dataset_synth(args: argparse.Namespace) -> int:
    import time

    from edge_buffet.data import synth
    from edge_buffet.fileio import check_writable

    base = (
        synth.preset(args.preset, args.seed) if args.preset else synth.SynthConfig(seed=args.seed)
    )
    driving = synth.with_overrides(
        base.driving,
        cruise=args.cruise,
        stop_probability=args.stop_probability,
        wait=args.stop_wait,
    )
    config = synth.with_overrides(
        base,
        sequences=args.sequences,
        frames=args.frames,
        width=args.width,
        height=args.height,
        rgb_format=args.rgb_format,
        lidar_beams=args.lidar_beams,
        lidar_lag=args.lidar_lag,
        driving=driving,
    )
    if args.preview is not None:
        check_writable(args.preview)
    start = time.perf_counter()
    dataset = synth.write_dataset(config, args.out, progress=_progress(not args.quiet))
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


def _dataset_check(args: argparse.Namespace) -> int:
    from edge_buffet.data.coco import read_coco_dataset
    from edge_buffet.data.difficulty import baseline_report
    from edge_buffet.report import format_rows

    path = args.data / "annotations.json" if args.data.is_dir() else args.data
    report = baseline_report(read_coco_dataset(path), max_frames=args.max_frames)
    regime = _check_regime(args) if args.table is not None else None
    if regime is not None:
        report["regime"] = {k: regime[k] for k in ("regime", "rows", "best_single")}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    d = report["detectability"]
    print(f"{path}: {report['frames']} frames, {d['objects']} objects that count")
    rows = [
        [
            "all",
            report["frames"],
            d["objects"],
            report["lidar_components_ap50"],
            d["rgb_sees"],
            d["lidar_sees"],
        ]
    ]
    for k, v in report["by_lighting"].items():
        rows.append(
            [
                k,
                v["frames"],
                v["objects"],
                v["lidar_components_ap50"],
                v["rgb_sees"],
                v["lidar_sees"],
            ]
        )
    for k, v in report["by_size"].items():
        rows.append([k, "-", v["objects"], "-", v["rgb_sees"], v["lidar_sees"]])
    print(
        format_rows(
            ["subset", "frames", "objects", "lidar-CC AP@0.5", "RGB sees", "lidar sees"], rows
        )
    )
    if regime is not None:
        from edge_buffet.regime import format_regime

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


def _check_regime(args: argparse.Namespace) -> dict[str, Any]:
    from edge_buffet.evaluate import evaluate
    from edge_buffet.learn import expand_sequences
    from edge_buffet.profiles import load_profile
    from edge_buffet.table import PredictionTable

    table = PredictionTable.load(args.table)
    if not table.conditions:
        raise InputError(
            f"{args.table}: its frames carry no conditions (lighting, weather, ego speed); "
            "build it from a data set whose frames are tagged, e.g. `dataset synth`"
        )
    return evaluate(
        table,
        load_profile(args.profile),
        lighting=_lighting_pair(args.lighting, table.detector_names),
        sequences=expand_sequences(table, args.sequences) if args.sequences else None,
        probe_train="rest",
    )


def _dataset_export(args: argparse.Namespace) -> int:
    from edge_buffet.data.export import export_kitti_as_coco

    written = export_kitti_as_coco(args.root, args.out, args.sequences, args.detectors)
    for path in written:
        print(f"wrote {path}")
    return 0


def _lighting_pair(items: Sequence[str] | None, names: Sequence[str]) -> tuple[str, str] | None:
    """``--lighting DARK,BRIGHT``: the detector for dark frames, then the one for bright ones,
    both of the buffet ``names``."""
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


def _range_arg(value: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in _csv(value))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX (two numbers), got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise argparse.ArgumentTypeError(f"expected MIN,MAX (two finite numbers), got {value!r}")
    return lo, hi


def _bounded(kind: type, lo: float, hi: float, what: str) -> Any:
    """An argparse type: a finite ``kind`` (int or float) in [lo, hi], one-line errors."""

    def parse(value: str) -> Any:
        try:
            v = kind(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, got {value!r}") from None
        if not (lo <= v <= hi):  # also refuses nan
            raise argparse.ArgumentTypeError(f"{what} must lie in [{lo:g}, {hi:g}], got {value!r}")
        return v

    return parse


def _output_file(value: str) -> Path:
    """An argparse type for a file to write: an existing device, pipe or socket is refused
    (:func:`~edge_buffet.fileio.refuse_special`)."""
    from edge_buffet.fileio import refuse_special

    try:
        refuse_special(value)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("output ")) from None
    return Path(value)


#: a random seed: what NumPy's and torch's generators take
SEED = _bounded(int, 0, 2**63 - 1, "--seed")
#: torch threads: at least one (torch refuses 0), at most 1024 (the agent's own bound)
THREADS = _bounded(int, 1, 1024, "--threads")


#: the frame rates a command takes (``run --fps``, ``profile show --fps``, ...)
FPS_RANGE = (0.01, 1000.0)


def _fps_list(value: str) -> list[float]:
    try:
        out = [float(v) for v in _csv(value)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame rates must be numbers, got {value!r}") from None
    lo, hi = FPS_RANGE
    if any(not (lo <= f <= hi) for f in out):  # also refuses nan
        raise argparse.ArgumentTypeError(f"frame rates must lie in [{lo:g}, {hi:g}], got {value!r}")
    return out


def _profile_show(args: argparse.Namespace) -> int:
    from edge_buffet.profiles import load_profile, profile_rows
    from edge_buffet.report import format_profile

    profile = load_profile(args.profile)
    rows = profile_rows(profile, args.fps, args.mode, args.quantile)
    if args.json:
        from edge_buffet.profiles import profile_to_doc

        print(
            json.dumps(
                {
                    "profile": profile_to_doc(profile),
                    "mode": args.mode,
                    "quantile": args.quantile,
                    "rows": rows,
                },
                indent=2,
            )
        )
    else:
        print(format_profile(profile, rows, args.mode, args.quantile))
    return 0


def _profile_list(args: argparse.Namespace) -> int:
    from edge_buffet.profiles import available_profiles, load_profile

    for name, path in available_profiles().items():
        p = load_profile(path)
        print(f"{name:<24} {p.device.provenance.type:<9} {len(p.detectors)} detectors  {path}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from edge_buffet.calibrate import calibrate, plot_latencies
    from edge_buffet.fileio import check_writable
    from edge_buffet.profiles import profile_rows, save_profile
    from edge_buffet.report import format_profile

    models: dict[str, str] = {}
    for spec in args.model:
        name, sep, path = spec.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise InputError(f"--model {spec!r} must look like NAME=PATH.onnx")
        if name.strip() in models:
            raise InputError(f"--model name {name.strip()!r} given twice")
        models[name.strip()] = path.strip()
    if args.portfolio is not None:
        from edge_buffet.portfolio import load_portfolio

        portfolio = load_portfolio(args.portfolio)
        for spec in portfolio.detectors:
            if spec.kind == "onnx" and spec.model is not None:
                models.setdefault(spec.name, str(spec.model))
            else:
                print(
                    f"note: {spec.name} ({spec.kind}) is not an ONNX model; not calibrated",
                    file=sys.stderr,
                )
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
        progress=_progress(not args.quiet),
        report=lambda msg: print(msg, file=sys.stderr),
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
    print(f"wrote {args.out}" + (" (INCOMPLETE: interrupted)" if result.incomplete else ""))
    if result.incomplete:
        return 130
    if result.failures:
        names = ", ".join(result.failures)
        print(
            _one_line(
                f"edge-buffet: error: {len(result.failures)} model(s) failed: {names} "
                f"(the others are in {args.out})"
            ),
            file=sys.stderr,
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


def _detector_train(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.train.detector import TrainArgs, train

    targs = TrainArgs(
        arch=args.arch,
        modality=args.modality,
        data=str(args.data),
        out=str(args.out),
        split=args.split,
        folds=args.folds,
        holdout=args.holdout,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        optimizer=args.optimizer,
        warmup_iters=args.warmup,
        schedule=args.schedule,
        roi_samples=args.roi_samples,
        input_scale=args.input_scale,
        max_iters=args.max_iters,
        seed=args.seed,
        threads=args.threads,
    )
    record = train(targs, resume=args.resume, progress=_progress(not args.quiet))
    val = record.get("val", {})
    print(
        f"epoch {record.get('epoch')}, iteration {record.get('iteration')}, loss {record.get('loss_last')}"
        + (f", validation {json.dumps(val)}" if val else "")
        + f"; checkpoint {args.out / 'checkpoint.pt'}"
    )
    return 0


def _detector_export(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.fileio import check_writable
    from edge_buffet.train.export import export_checkpoint

    check_writable(args.out)
    if (args.height is None) != (args.width is None):
        raise InputError("--height and --width go together: give both (the input size) or neither")
    size = (args.height, args.width) if args.height else None
    report = export_checkpoint(args.checkpoint, args.out, size, args.dynamic, args.frames)
    print(f"wrote {args.out}")
    print(report.summary())
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from edge_buffet.evaluate import evaluate, format_results, write_results
    from edge_buffet.profiles import load_profile
    from edge_buffet.table import PredictionTable

    table = PredictionTable.load(args.table)
    profile = load_profile(args.profile)
    lighting = _lighting_pair(args.lighting, args.detectors or table.detector_names)
    res = evaluate(
        table,
        profile,
        args.detectors,
        args.accounting,
        args.without,
        lighting,
        policies=args.policy,
        sequences=expand_sequences(table, args.sequences) if args.sequences else None,
        extrapolation=args.extrapolate,
        probe_train=(
            expand_sequences(table, args.probe_train)
            if args.probe_train
            else (None if args.no_probe else "rest")
        ),
    )
    if args.out is not None:
        write_results(res, args.out)
        if not args.no_plots:
            from edge_buffet.plots import write_plots

            try:
                write_plots(res, table, args.out)
            except InputError as exc:  # matplotlib missing: the tables are still written
                print(f"note: no plots ({exc})", file=sys.stderr)
    print(json.dumps(res, indent=2) if args.json else format_results(res))
    return 0


def _train_agent(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.env import BuffetEnv, play
    from edge_buffet.profiles import load_profile
    from edge_buffet.table import PredictionTable

    table = PredictionTable.load(args.table)
    profile = load_profile(args.profile)
    train_seqs, val_seqs, how = split_sequences(table, args.train_sequences, args.val_sequences)
    if not args.quiet:
        print(
            f"training on {len(train_seqs)} sequences, validating on {', '.join(val_seqs)} ({how})",
            file=sys.stderr,
        )
    kw = dict(
        detectors=args.detectors,
        setting=args.iou,
        accounting=args.accounting,
        observation=args.observation,
        extrapolation=args.extrapolate,
    )
    env = BuffetEnv(table, profile, sequences=train_seqs, shuffle=True, **kw)
    val_env = BuffetEnv(table, profile, sequences=val_seqs, **kw)
    singles = {n: play(val_env, lambda o, i, a=a: a)[0] for a, n in enumerate(val_env.names)}
    meta = {
        "table": str(args.table),
        "profile": profile.name,
        "train_sequences": train_seqs,
        "val_sequences": val_seqs,
        "val_split": how,
        "val_singles": singles,
    }
    if args.learner == "guided":
        record = _train_guided(args, env, val_env, meta)
    else:
        record = _train_rainbow(args, env, val_env, meta)
    best_single = max(singles, key=lambda n: singles[n])
    ap = record.get("best", float("nan"))
    print(
        f"validation mean per-frame AP {ap:.4f} of the best checkpoint, usage {record.get('usage')}; "
        f"the best single detector there, {best_single}, scores {singles[best_single]:.4f}; run in {args.out}"
    )
    if ap < singles[best_single]:
        print(
            f"warning: the policy loses to {best_single} alone on its validation sequences; "
            f"deploy --policy single:{best_single} (or --policy best:...) instead",
            file=sys.stderr,
        )
    return 0


def _train_guided(
    args: argparse.Namespace, env: Any, val_env: Any, meta: dict[str, Any]
) -> dict[str, Any]:
    from edge_buffet.rl.guided import GuidedConfig, train_guided

    if args.resume:
        raise InputError("--resume is for --learner rainbow (a guided run takes minutes: rerun it)")
    cfg = GuidedConfig(
        **{
            k: v
            for k, v in {
                "target": args.target,
                "rounds": args.rounds,
                "epochs": args.epochs,
                "members": args.members,
                "seed": args.seed,
                "threads": args.threads,
            }.items()
            if v is not None
        }
    )
    return train_guided(env, val_env, cfg, args.out, meta=meta, progress=not args.quiet)


def _train_rainbow(
    args: argparse.Namespace, env: Any, val_env: Any, meta: dict[str, Any]
) -> dict[str, Any]:
    from edge_buffet.rl.agent import RainbowConfig, train

    cfg = RainbowConfig.from_file(
        args.config,
        steps=args.steps,
        seed=args.seed,
        threads=args.threads,
        precision=args.precision,
        support=args.support,
        discount=args.discount,
        targets="all" if args.learner == "rainbow-all" else None,
    )
    if args.steps is not None and args.config is None:
        cfg = cfg.scaled(args.steps)
    record = train(
        env,
        val_env,
        cfg,
        args.out,
        resume=args.resume,
        progress=_progress(not args.quiet),
        meta=meta,
    )
    if record.get("new_steps") == 0:
        print(
            f"{args.out}: already trained to step {record['step']} (--steps {args.steps}); nothing to do"
        )
    print(
        f"step {record.get('step')}: validation mean per-frame AP {record.get('eval_ap', float('nan')):.4f} "
        f"(best {record.get('best', float('nan')):.4f}), usage {record.get('usage')}; run in {args.out}"
    )
    return record


def _export_policy(args: argparse.Namespace) -> int:
    _need_torch()
    from edge_buffet.fileio import check_writable
    from edge_buffet.rl.export import export_policy

    check_writable(args.out)
    ckpt = args.run / f"{args.which}.pt" if args.run.is_dir() else args.run
    res = export_policy(ckpt, args.out, safe=args.safe)
    if res["learner"] == "single":
        print(
            f"wrote {args.out}: the policy lost to {res['single']} on its validation sequences "
            f"({res['stands_in_for']['val_ap']:.4f} < {res['val_ap']:.4f}), so this file always "
            f"chooses {res['single']} (--safe); {res['setting']}, observation {res['observation']}"
        )
        return 0
    print(
        f"wrote {args.out}: actions {res['actions']}, observation {res['observation']}, {res['setting']}, "
        f"{res['accounting']} accounting; max |Q torch - Q onnx| {res['max_q_diff']:.2e} "
        f"({res['relative_diff']:.1e} of max |Q| {res['max_q']:.1f}), argmax equal"
    )
    if res["lost_to"]:
        print(
            f"warning: {args.out} lost to {res['lost_to']} alone on its validation sequences; "
            "export with --safe to ship that detector instead",
            file=sys.stderr,
        )
    return 0


# ------------------------------------------------------------------------------ parser


DEMO_DIR = Path(__file__).parent / "assets" / "demo"
POLICY_HELP_CLI = (
    "a policy ONNX file, best:A.onnx[,B.onnx...] (the best of them and the single detectors by "
    "their recorded validation AP), single:NAME, random[:SEED], alternating, "
    "lighting:DARK,BRIGHT[,THRESHOLD] (default: the demo policy, else the lighting heuristic)"
)


def _run(args: argparse.Namespace) -> int:
    from edge_buffet.classes import ClassList
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.detectors.recorded import RecordedDetector
    from edge_buffet.portfolio import load_portfolio
    from edge_buffet.profiles import load_profile
    from edge_buffet.runtime import (
        EXIT_SOURCE_LOST,
        can_feed,
        check_outputs,
        format_summary,
        make_policy,
        open_source,
        run,
    )
    from edge_buffet.runtime.outputs import finish_run
    from edge_buffet.runtime.sources import SynthStreamSource

    # the outputs first: nothing is read (source, table) before they are known to be fine
    outputs = dict(mot=args.mot, coco=args.coco, video=args.video, overwrite=args.overwrite)
    check_outputs(args.out, **outputs)
    clock, _, clock_profile = args.clock.partition(":")
    if clock not in ("wall", "device"):
        raise InputError(f"--clock {args.clock}: use wall or device[:PROFILE]")
    profile = load_profile(clock_profile or args.profile)
    table = None
    if args.table is not None:
        from edge_buffet.table import PredictionTable

        table = PredictionTable.load(args.table)
    demo = args.source is None and table is None

    def open_stream() -> Any:
        if demo:  # the bundled demo: a synthetic day-to-night stream, both modalities
            from edge_buffet.data import synth

            config = synth.with_overrides(
                synth.preset("stream", args.seed), frames=args.frames or 600
            )
            return SynthStreamSource(config)
        source = open_source(args.source, args.fps, args.sequence, table)
        if args.modality_source:
            from edge_buffet.runtime.sources import MergedSource

            extra = {}
            for item in args.modality_source:
                modality, sep, spec = item.partition("=")
                if not sep or not modality or not spec:
                    raise InputError(
                        f"--modality-source {item!r}: use MODALITY=SOURCE, e.g. lidar=DIR"
                    )
                extra[modality] = open_source(spec, args.fps, modality=modality)
            source = MergedSource(source, extra)
        return source

    source = open_stream()
    compare = args.compare if args.compare is not None else (demo or table is not None)
    if compare and source.info.live:
        raise InputError(
            f"--compare replays the stream, and {source.info.name} is live: it cannot be read twice"
        )
    if table is not None and args.portfolio is None:
        detectors: list[Any] = [RecordedDetector(table, n) for n in table.detector_names]
        classes = table.classes
    else:
        portfolio = load_portfolio(args.portfolio or DEMO_DIR / "portfolio.yaml")
        portfolio.check_profile(profile)
        detectors = build_portfolio(portfolio, args.providers, table=table)
        classes = ClassList(portfolio.classes) if portfolio.classes else source.info.classes
    names = [d.name for d in detectors]
    policy = args.policy
    if policy is None:  # a default that fits the source (a named policy is checked by run)
        demo_policy = DEMO_DIR / "policy.onnx"
        fed = [d.name for d in detectors if can_feed(d, source.info)] or names
        policy = (
            str(demo_policy)
            if args.portfolio is None and table is None and demo_policy.is_file()
            else "lighting:fbnet-lidar,resnet50-fpn-rgb"
            if {"fbnet-lidar", "resnet50-fpn-rgb"} <= set(fed)
            else f"single:{fed[0]}"
        )
    choice = make_policy(policy, names, args.seed)
    if choice.note:
        print(choice.note, file=sys.stderr)
    kw: dict[str, Any] = dict(
        clock=clock,
        latency_mode=args.latency_mode,
        seed=args.seed,
        extrapolation=args.extrapolate,
        fps=args.fps,
        realtime=args.realtime,
        timeout_ms=args.timeout_ms,
        cooldown=args.cooldown,
        class_names=classes.names if classes is not None else None,
        limit=None if demo else args.frames,
        allow_fallback=args.allow_fallback,
    )
    # finish=False: the RUNNING marker stays until the summary (with the comparison) is in
    doc = run(
        source,
        detectors,
        choice,
        profile,
        args.out,
        console=not args.quiet,
        finish=False,
        **outputs,
        **kw,
    )
    doc["policy"] = policy
    try:
        if compare and doc.get("frame_ap") and not doc["stopped_early"]:
            from edge_buffet.runtime import compare_singles

            doc["singles"] = compare_singles(open_stream, detectors, profile, **kw)
    finally:
        finish_run(args.out, doc)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        from edge_buffet.runtime import format_comparison

        print(format_summary(doc))
        if doc.get("singles"):
            print(format_comparison(doc, doc["singles"]))
        print(f"policy {policy}; outputs in {args.out}/ (frames.jsonl, summary.json)")
    return EXIT_SOURCE_LOST if doc.get("source_lost") else 0


#: every character str.splitlines() breaks a line at, and how an error line shows it
_LINE_BREAKS = {
    ord(c): c.encode("unicode_escape").decode() for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"
}


def _one_line(text: str) -> str:
    """``text`` with its line breaks (``\\n``, but also ``\\x85``, ``\\u2028``, ...) escaped."""
    return text.translate(_LINE_BREAKS)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: a value holding a line break is shown escaped."""

    def error(self, message: str) -> Any:  # argparse's NoReturn
        super().error(_one_line(message))


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="edge-buffet",
        description="Pick, per frame, which detector of a modality buffet to run, in real time.",
    )
    parser.add_argument("--version", action="version", version=f"edge-buffet {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    # table
    p_table = sub.add_parser(
        "table",
        help="build and inspect prediction tables",
        description=(
            "Prediction tables hold every detector's prediction on every frame with cached per-frame AP."
        ),
    )
    tsub = p_table.add_subparsers(dest="table_command", metavar="ACTION", required=True)
    p = tsub.add_parser(
        "build",
        help="build a prediction table from recorded detections",
        description="Build a prediction table from recorded detections (KITTI layout or COCO files).",
    )
    p.add_argument(
        "--from",
        dest="source",
        choices=["kitti", "coco"],
        help="recorded detections in this layout",
    )
    p.add_argument(
        "--portfolio", type=Path, help="run this portfolio's detectors instead (with --data)"
    )
    p.add_argument("--data", type=Path, help="data folder or COCO-style JSON for --portfolio")
    p.add_argument(
        "--splits", type=_csv, help="with --portfolio: only sequences with these split tags"
    )
    p.add_argument(
        "--root", type=Path, help="KITTI tracking root (label_02/, seqmap.txt, detections/)"
    )
    p.add_argument("--sequences", type=_csv, help="comma-separated sequence names (default: all)")
    p.add_argument(
        "--detectors", type=_csv, help="comma-separated detector names (default: all recorded)"
    )
    p.add_argument(
        "--gt", type=Path, help="COCO-style video JSON with the ground truth (--from coco)"
    )
    p.add_argument(
        "--pred",
        action="append",
        default=[],
        metavar="NAME=FILE[:MODALITY]",
        help="COCO results JSON of one detector (--from coco; repeat per detector)",
    )
    p.add_argument(
        "--image-root", type=Path, help="image folder for --gt (default: the JSON's folder)"
    )
    p.add_argument(
        "--max-age",
        type=_bounded(int, 0, 1000, "--max-age"),
        default=15,
        help="cache the AP of predictions up to this many frames old (default 15, at most 1000)",
    )
    p.add_argument("--out", type=_output_file, required=True, help="table file to write (.npz)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    p.set_defaults(handler=_table_build)

    p = tsub.add_parser(
        "merge",
        help="join prediction tables of the same buffet into one",
        description=(
            "Join tables built with the same detectors, classes, IoU settings and max age "
            "(e.g. two recording sessions) into one table holding all their sequences."
        ),
    )
    p.add_argument("tables", type=Path, nargs="+", help="prediction tables (.npz), in order")
    p.add_argument(
        "--prefix",
        action="append",
        metavar="TEXT",
        help="put TEXT before the sequence names of a table (repeat once per table, in order; "
        "'' for none): needed when tables share sequence names",
    )
    p.add_argument("--out", type=_output_file, required=True, help="table file to write (.npz)")
    p.add_argument("--quiet", action="store_true", help="no summary line")
    p.set_defaults(handler=_table_merge)

    p = tsub.add_parser(
        "show",
        help="print a table's sequences, detectors and per-frame AP",
        description="Print sequences, frames, detectors and each detector's mean per-frame AP.",
    )
    p.add_argument("table", type=Path, help="prediction table (.npz)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument(
        "--no-dataset-ap", action="store_true", help="skip the dataset-level COCO AP column"
    )
    p.set_defaults(handler=_table_show)

    # profile
    p_prof = sub.add_parser(
        "profile",
        help="inspect latency profiles",
        description=(
            "Latency profiles turn detector inference time into blocked frames at a frame rate."
        ),
    )
    psub = p_prof.add_subparsers(dest="profile_command", metavar="ACTION", required=True)
    p = psub.add_parser(
        "show",
        help="latency summary and blocked frames of each detector",
        description="Print each detector's latency summary and the frames it blocks.",
    )
    p.add_argument("profile", help="profile name (see 'profile list') or YAML file")
    p.add_argument(
        "--fps",
        type=_fps_list,
        default=[10.0, 15.0, 30.0],
        help="frame rate(s), comma-separated (default 10,15,30)",
    )
    p.add_argument(
        "--mode",
        choices=["quantile", "mean"],
        default="quantile",
        help="which latency sets the blocked frames (default quantile)",
    )
    p.add_argument(
        "--quantile", type=float, default=0.99, help="quantile for --mode quantile (default 0.99)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(handler=_profile_show)
    p = psub.add_parser(
        "list",
        help="profiles on the search path",
        description="List the profiles found on $EDGE_BUFFET_PROFILE_PATH, ./profiles and the bundled folder.",
    )
    p.set_defaults(handler=_profile_list)

    # calibrate
    p = sub.add_parser(
        "calibrate",
        help="measure a latency profile on this device",
        description="Time ONNX models on this device and write a measured latency profile.",
    )
    p.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="NAME=PATH.onnx",
        help="a model to time (repeat per model)",
    )
    p.add_argument("--portfolio", type=Path, help="time every ONNX detector of a portfolio YAML")
    p.add_argument("--policy", type=Path, help="the policy network (ONNX) to time as well")
    p.add_argument(
        "--out",
        type=_output_file,
        required=True,
        help="profile to write (e.g. profiles/my-device.yaml)",
    )
    p.add_argument(
        "--device-name", help="device name in the profile (default: the --out file name)"
    )
    p.add_argument(
        "--runs",
        type=_bounded(int, 1, 100_000, "--runs"),
        default=50,
        help="timed runs per model (default 50, at most 100000)",
    )
    p.add_argument(
        "--warmup",
        type=_bounded(int, 0, 10_000, "--warmup"),
        default=5,
        help="untimed warm-up runs (default 5, at most 10000)",
    )
    p.add_argument(
        "--inputs",
        type=Path,
        help="real frames: image, image folder, video, COCO JSON or KITTI root",
    )
    p.add_argument(
        "--providers",
        type=_csv,
        default=["cpu"],
        help="execution providers in precedence order, e.g. tensorrt,cuda,cpu (default cpu)",
    )
    p.add_argument(
        "--fps", type=_fps_list, default=[10.0], help="frame rate(s) for the blocked-frames table"
    )
    p.add_argument(
        "--plot",
        type=_output_file,
        help="write a latency histogram per model (PNG; needs matplotlib)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=_calibrate)

    # detector
    p_det = sub.add_parser(
        "detector",
        help="train and export detectors (needs the train extra)",
        description="Train detectors of the buffet and export them to ONNX.",
    )
    dsub_ = p_det.add_subparsers(dest="detector_command", metavar="ACTION", required=True)
    p = dsub_.add_parser(
        "train",
        help="train one detector",
        description="Train one detector (torchvision Faster R-CNN).",
    )
    p.add_argument(
        "--arch", required=True, help="fbnet-fpn-lite, resnet18-fpn-lite, fbnet-fpn or resnet50-fpn"
    )
    p.add_argument("--modality", required=True, help="rgb or lidar")
    p.add_argument(
        "--data", type=Path, required=True, help="data folder (annotations.json) or COCO-style JSON"
    )
    p.add_argument(
        "--out", type=Path, required=True, help="output folder (checkpoint.pt, log.jsonl)"
    )
    p.add_argument(
        "--split", help="train only on sequences with this split tag, e.g. detector-train"
    )
    p.add_argument(
        "--folds",
        type=_bounded(int, 0, 1000, "--folds"),
        default=0,
        help="K folds by sequence (paper: 5)",
    )
    p.add_argument(
        "--holdout",
        type=_bounded(int, 0, 999, "--holdout"),
        default=0,
        help="the fold to leave out",
    )
    p.add_argument("--epochs", type=_bounded(int, 1, 10**6, "--epochs"), default=10)
    p.add_argument("--batch-size", type=_bounded(int, 1, 65536, "--batch-size"), default=4)
    p.add_argument(
        "--lr",
        type=_bounded(float, 0.0, 10.0, "--lr"),
        default=1e-3,
        help="learning rate (default 0.001, at most 10)",
    )
    p.add_argument("--optimizer", choices=["adamw", "sgd"], default="adamw")
    p.add_argument(
        "--warmup",
        type=_bounded(int, 0, 10**9, "--warmup"),
        default=100,
        help="linear warm-up iterations",
    )
    p.add_argument(
        "--schedule",
        choices=["constant", "cosine"],
        default="constant",
        help="learning rate after warm-up (cosine: decays to 0 at the last iteration)",
    )
    p.add_argument(
        "--roi-samples",
        type=int,
        default=512,
        help="proposals per image in the box head's loss (default 512; fewer is faster on CPU)",
    )
    p.add_argument(
        "--input-scale",
        type=float,
        default=1.0,
        help="resize each frame by this factor inside the model (default 1; 0.5: a "
        "half-resolution detector, boxes still in frame pixels)",
    )
    p.add_argument(
        "--max-iters",
        type=_bounded(int, 0, 10**12, "--max-iters"),
        default=0,
        help="stop after N iterations (0: no limit)",
    )
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument(
        "--threads", type=THREADS, default=2, help="torch threads (default 2, at most 1024)"
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=_detector_train)
    p = dsub_.add_parser(
        "export",
        help="export a checkpoint to ONNX and check parity",
        description="Export to ONNX with metadata; fail unless ONNX Runtime matches PyTorch.",
    )
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=_output_file, required=True, help="ONNX file to write")
    p.add_argument(
        "--height",
        type=_bounded(int, 16, 8192, "--height"),
        help="input height, with --width (default: the training size; 16-8192)",
    )
    p.add_argument(
        "--width",
        type=_bounded(int, 16, 8192, "--width"),
        help="input width, with --height (default: the training size; 16-8192)",
    )
    p.add_argument("--dynamic", action="store_true", help="any input size")
    p.add_argument(
        "--frames",
        type=Path,
        help="real frames for the parity check (image folder, video, COCO JSON)",
    )
    p.set_defaults(handler=_detector_export)

    # train (the agent)
    p = sub.add_parser(
        "train",
        help="train a detector-choosing policy on a prediction table (needs the train extra)",
        description="Train the detector-choosing policy in BuffetEnv: the paper's Rainbow agent "
        "(default) or the guided learner on the table's exact action values. Validation is "
        "always on sequences that training does not use.",
    )
    p.add_argument("--table", type=Path, required=True)
    p.add_argument("--profile", required=True, help="profile name or YAML file")
    p.add_argument("--iou", default="coco", help="reward IoU setting: 0.5, 0.7 or coco (default)")
    p.add_argument("--out", type=Path, required=True, help="run folder (last.pt, best.pt, log.csv)")
    p.add_argument("--config", type=Path, help="YAML of agent settings (see RainbowConfig)")
    p.add_argument(
        "--steps",
        type=_bounded(int, 1, 10**8, "--steps"),
        help="environment steps (default 300000, the paper's; at most 10^8)",
    )
    p.add_argument("--seed", type=SEED)
    p.add_argument("--threads", type=THREADS, help="torch threads (default 2, at most 1024)")
    p.add_argument(
        "--precision",
        choices=["float32", "bf16"],
        help="network passes of the updates (default float32; bf16 is faster with AMX)",
    )
    p.add_argument(
        "--discount",
        choices=["decision", "frame"],
        help="per frame a decision spans (default; semi-MDP: a detector that blocks k frames "
        "is discounted gamma ** (k + 1), so every frame's AP counts alike, the paper's goal) or "
        "once per decision (the literal Rainbow, biased toward slow detectors)",
    )
    p.add_argument(
        "--support",
        choices=["reward", "frames"],
        help="C51 value support's upper end: (1 + k_max) / (1 - gamma) (reward, default), "
        "or that capped at the longest training sequence's frame count (frames)",
    )
    p.add_argument(
        "--learner",
        choices=["rainbow", "rainbow-all", "guided"],
        default="rainbow",
        help="rainbow: the paper's agent (default); rainbow-all: Rainbow whose every sampled "
        "state also learns every action's target from the table; guided: a policy network "
        "fitted to the table's exact action values (policy iteration from the best single, or "
        "the oracle's)",
    )
    p.add_argument(
        "--target",
        choices=["rollout", "oracle"],
        help="guided: fit the hindsight oracle's values (oracle, default) or those of the "
        "previous round's policy, starting from the best single (rollout)",
    )
    p.add_argument(
        "--rounds",
        type=_bounded(int, 1, 1000, "--rounds"),
        help="guided: policy-iteration rounds (default 3, at most 1000)",
    )
    p.add_argument(
        "--epochs",
        type=_bounded(int, 1, 10_000, "--epochs"),
        help="guided: passes over the states per round (default 12, at most 10000)",
    )
    p.add_argument(
        "--members",
        type=_bounded(int, 1, 100, "--members"),
        help="guided: networks averaged in an ensemble (default 5, at most 100)",
    )
    p.add_argument("--detectors", type=_csv, help="the buffet: a subset of the table's detectors")
    p.add_argument(
        "--observation",
        default="rgb84",
        help="what the policy sees: rgb84 (the paper's), raster84, both or none, each optionally "
        "with decision-state features: +prev +age +boxes +bright +motion, +state (all five), "
        "+state-noimage (prev, age, boxes), e.g. raster84+state-noimage (default rgb84)",
    )
    p.add_argument("--accounting", choices=["paper", "streaming"], default="paper")
    p.add_argument(
        "--extrapolate",
        choices=["hold", "constant-velocity"],
        default="hold",
        help="how the latest prediction is carried to the frames in between (default hold)",
    )
    p.add_argument(
        "--train-sequences",
        type=_csv,
        help="names or prefixes ending in * (default: all but validation)",
    )
    p.add_argument(
        "--val-sequences",
        type=_csv,
        help="validation sequences, never trained on (default: every 5th training sequence)",
    )
    p.add_argument("--resume", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(handler=_train_agent)

    # export policy
    p_exp = sub.add_parser(
        "export",
        help="export a trained policy to ONNX",
        description="Export trained models to ONNX.",
    )
    esub = p_exp.add_subparsers(dest="export_command", metavar="WHAT", required=True)
    p = esub.add_parser(
        "policy",
        help="the Q-network of a run",
        description="Export a run's Q-network with metadata.",
    )
    p.add_argument("--run", type=Path, required=True, help="run folder (or a checkpoint file)")
    p.add_argument("--which", choices=["best", "last"], default="best")
    p.add_argument(
        "--safe",
        action="store_true",
        help="if the policy lost to a single detector on its validation sequences, write that "
        "detector as the policy instead (metadata says so)",
    )
    p.add_argument("--out", type=_output_file, required=True)
    p.set_defaults(handler=_export_policy)

    # run
    p = sub.add_parser(
        "run",
        help="run the buffet on a video stream (no arguments: the bundled demo)",
        description="Schedule a detector buffet over a stream in real time: one decision whenever "
        "the device is free, one output per frame (the latest prediction carried forward). "
        "With no arguments: the bundled demo (a synthetic day-to-night stream with RGB and lidar, "
        "the demo portfolio and policy, the Jetson AGX Xavier profile on a simulated device clock). "
        "A policy or buffet that cannot act on the source (a named detector whose modality it "
        "lacks, no detector it can feed, a --modality-source of another frame size) is refused "
        "before the first frame unless --allow-fallback. SIGINT/SIGTERM stop the run within half "
        "a second and write the summary (complete: false); a second signal ends it at once, "
        "still writing the summary. Exit status: 0 the run ended (the source's end, --frames, "
        "or a SIGINT/SIGTERM), 2 bad input (one line, before the first frame), 3 a live source "
        "was lost mid-run (summary: source_lost), 130 a second signal.",
    )
    p.add_argument(
        "--source",
        help="video file, camera (0, /dev/video0), RTSP/HTTP URL, image folder, or a data set "
        "(folder with annotations.json, COCO-style JSON, KITTI tracking root)",
    )
    p.add_argument(
        "--modality-source",
        action="append",
        default=[],
        metavar="MODALITY=SOURCE",
        help="a second source for one modality, paired frame by frame (e.g. lidar=DIR); repeat",
    )
    p.add_argument("--sequence", help="data set or table sequence (default: the first)")
    p.add_argument("--table", type=Path, help="prediction table: replay its detectors' outputs")
    p.add_argument("--portfolio", type=Path, help="portfolio YAML (default: the demo buffet)")
    p.add_argument("--policy", help=POLICY_HELP_CLI)
    p.add_argument(
        "--profile", default="jetson-agx-xavier", help="latency profile (default jetson-agx-xavier)"
    )
    p.add_argument(
        "--clock",
        default="device",
        help="device[:PROFILE] (simulated device: profile latencies, seeded; default) or wall "
        "(real inference times on this machine)",
    )
    p.add_argument("--latency-mode", choices=["quantile", "mean", "sampled"], default="quantile")
    p.add_argument(
        "--extrapolate",
        choices=["hold", "constant-velocity"],
        default="hold",
        help="how the latest prediction is carried to the frames in between (default hold)",
    )
    p.add_argument(
        "--fps",
        type=_bounded(float, *FPS_RANGE, "--fps"),
        help="frame rate (default: the source's)",
    )
    p.add_argument(
        "--frames",
        type=_bounded(int, 1, 10**12, "--frames"),
        help="stop after N frames (demo default 600)",
    )
    p.add_argument("--realtime", action="store_true", help="device clock: pace at the frame rate")
    p.add_argument(
        "--timeout-ms",
        type=_bounded(float, 1.0, 3.6e6, "--timeout-ms"),
        help="detector timeout, one for all (default per detector: max(1 s, 5x its profile p99), "
        "on both clocks)",
    )
    p.add_argument(
        "--cooldown",
        type=_bounded(int, 0, 10**9, "--cooldown"),
        default=50,
        help="frames a faulty detector stays masked (50)",
    )
    p.add_argument("--providers", type=_csv, default=["cpu"], help="ONNX Runtime providers")
    p.add_argument(
        "--out",
        type=Path,
        default=Path("edge-buffet-out"),
        help="output folder (default ./edge-buffet-out): frames.jsonl as it goes, summary.json "
        "at the end; a RUNNING file while the run goes (it stays, with no summary.json, if the "
        "run is killed)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier run's outputs in --out (frames.jsonl, summary.json, RUNNING, "
        "stale temporary files) and the --mot/--coco/--video files; nothing else is removed "
        "(default: refuse them)",
    )
    p.add_argument(
        "--mot", type=_output_file, help="also write MOT-challenge txt here (at the end)"
    )
    p.add_argument(
        "--coco", type=_output_file, help="also write COCO results JSON here (at the end)"
    )
    p.add_argument(
        "--video",
        type=_output_file,
        help="also write an annotated video here: .avi (MJPEG; if the run is killed it plays up "
        "to its last 32 KiB), .mkv (smaller; a kill loses the last 256 KiB) or .mp4 (renamed "
        "into place at the end)",
    )
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="then replay the same stream with each detector alone and print their AP beside "
        "the run's (default: on for the bundled demo and for --table sources; a file or "
        "folder source is read again, a live one cannot be)",
    )
    p.add_argument(
        "--allow-fallback",
        action="store_true",
        help="run a policy or buffet that cannot act on the source anyway, with the fallback "
        "(said on stderr and in the summary's fallback): a detector the source cannot feed is "
        "masked (the first one it can feed runs instead); with none it can feed, every frame is "
        "answered with no boxes; --modality-source frames of another size are scaled to the "
        "main source's (default: refuse before the first frame)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no live console line")
    p.set_defaults(handler=_run)

    # evaluate
    p = sub.add_parser(
        "evaluate",
        help="mean per-frame AP of every policy (paper Table III)",
        description="Evaluate single detectors, random, alternating, the lighting heuristic and the "
        "hindsight oracle on a prediction table under a latency profile.",
    )
    p.add_argument("--table", type=Path, required=True)
    p.add_argument("--profile", required=True, help="profile name or YAML file")
    p.add_argument(
        "--detectors", type=_csv, help="the buffet: a subset of the table's detectors (default all)"
    )
    p.add_argument("--accounting", choices=["paper", "streaming"], default="paper")
    p.add_argument(
        "--extrapolate",
        choices=["hold", "constant-velocity"],
        default="hold",
        help="how the latest prediction is carried to the frames in between (default hold)",
    )
    p.add_argument("--without", help="also evaluate random and alternating without this detector")
    p.add_argument(
        "--lighting", type=_csv, metavar="DARK,BRIGHT", help="lighting heuristic detectors"
    )
    p.add_argument(
        "--policy",
        action="append",
        default=[],
        help="a learned policy (ONNX), or best:A.onnx,B.onnx (the best of them and the singles by "
        "recorded validation); repeat",
    )
    p.add_argument(
        "--sequences",
        type=_csv,
        help="evaluate on these sequences only: names or prefixes ending in * (default all)",
    )
    p.add_argument(
        "--out",
        type=Path,
        help="write results.json, .csv and .md here, and the plots ap.png, usage.png and "
        "timeline.png (with matplotlib)",
    )
    p.add_argument("--no-plots", action="store_true", help="with --out: tables only")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--probe-train",
        type=_csv,
        help="sequences to fit the learnability probe on (default: the table's sequences "
        "that are not evaluated; a probe needs at least 2)",
    )
    p.add_argument("--no-probe", action="store_true", help="leave out the probe row")
    p.set_defaults(handler=_evaluate)

    # dataset
    p_data = sub.add_parser(
        "dataset", help="convert datasets", description="Convert datasets between layouts."
    )
    dsub = p_data.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    p = dsub.add_parser(
        "export",
        help="write a KITTI tracking root as COCO-style JSON",
        description="Write ground truth (gt.json) and each recorded detector (NAME.results.json) "
        "of a KITTI tracking root as COCO-style files.",
    )
    p.add_argument("--from", dest="source", choices=["kitti"], default="kitti", help="input layout")
    p.add_argument("--root", type=Path, required=True, help="KITTI tracking root")
    p.add_argument("--sequences", type=_csv, help="comma-separated sequence names (default: all)")
    p.add_argument(
        "--detectors", type=_csv, help="comma-separated detector names (default: all recorded)"
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.set_defaults(handler=_dataset_export)
    p = dsub.add_parser(
        "synth",
        help="generate the synthetic RGB + lidar driving world",
        description="Generate 10 Hz synthetic driving sequences (RGB camera and projected lidar, "
        "ground truth, condition tags) in the COCO-style layout.",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="output folder (must not hold a data set yet)"
    )
    p.add_argument(
        "--preset",
        choices=["tiny", "demo", "stream"],
        help="a named configuration (flags override it)",
    )
    p.add_argument(
        "--sequences",
        type=_bounded(int, 1, 10_000, "--sequences"),
        help="number of sequences (default 4, or the preset's; at most 10000)",
    )
    p.add_argument(
        "--frames",
        type=_bounded(int, 1, 100_000, "--frames"),
        help="frames per sequence (default 100, or the preset's; at most 100000)",
    )
    p.add_argument(
        "--seed", type=SEED, default=0, help="random seed (default 0): same seed, same bytes"
    )
    p.add_argument("--width", type=int, help="image width (default 480)")
    p.add_argument("--height", type=int, help="image height (default 288)")
    p.add_argument(
        "--rgb-format",
        choices=["png", "jpg"],
        help="RGB file format (default png; jpg is ~10x smaller)",
    )
    p.add_argument(
        "--lidar-beams",
        type=int,
        choices=[8, 16, 32],
        help="lidar beams (default 32, or the preset's: the demo and stream presets use 16)",
    )
    p.add_argument(
        "--lidar-lag",
        type=float,
        metavar="S",
        help="the lidar scan paired with an image is up to S seconds older (default 0.1: "
        "one sweep of an untriggered 10 Hz lidar; 0: synchronous)",
    )
    p.add_argument(
        "--cruise",
        type=_range_arg,
        metavar="MIN,MAX",
        help="the ego's cruising speed range in m/s (default 6,11: urban)",
    )
    p.add_argument(
        "--stop-probability",
        type=float,
        metavar="P",
        help="chance of a stop at each intersection (default 0.6; 0: never stops)",
    )
    p.add_argument(
        "--stop-wait",
        type=_range_arg,
        metavar="MIN,MAX",
        help="how long a stop lasts in s (default 4,25)",
    )
    p.add_argument(
        "--preview", type=_output_file, help="write a contact sheet PNG of the first sequence"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_dataset_synth)
    p = dsub.add_parser(
        "check",
        help="how hard a data set is: simple lidar baseline and per-sensor detectability",
        description="Score a lidar connected-components baseline and count the objects the RGB "
        "camera and the lidar can see, overall, per lighting condition and per size.",
    )
    p.add_argument("data", type=Path, help="data folder (with annotations.json) or COCO-style JSON")
    p.add_argument(
        "--max-frames",
        type=_bounded(int, 1, 10**9, "--max-frames"),
        default=400,
        help="frames to sample at most (default 400)",
    )
    p.add_argument(
        "--table",
        type=Path,
        help="a prediction table of a buffet on this data: also show the regime per condition "
        "(best single and best fixed pattern with blocking counted, lighting heuristic, "
        "probe fitted on the table's other sequences, oracle)",
    )
    p.add_argument(
        "--profile",
        default="jetson-agx-xavier",
        help="latency profile for --table (default jetson-agx-xavier)",
    )
    p.add_argument(
        "--sequences",
        type=_csv,
        help="with --table: the sequences to report (names or globs; default all, no probe)",
    )
    p.add_argument(
        "--lighting",
        type=_csv,
        metavar="DARK,BRIGHT",
        help="with --table: add the lighting heuristic with these two detectors",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(handler=_dataset_check)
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
    except (
        InputError,
        FileNotFoundError,
        PermissionError,
        IsADirectoryError,
        NotADirectoryError,
    ) as exc:
        if args.debug:
            raise
        # one line: a value in the message may hold any of str.splitlines()'s breaks
        message = _one_line(str(exc)) if str(exc) else type(exc).__name__
        print(f"edge-buffet: error: {message}", file=sys.stderr)
        return 2
    except OSError as exc:  # any other failing file-system call (a name too long, ...)
        if args.debug:
            raise
        name = f": {_one_line(str(exc.filename)[:120])}" if exc.filename else ""
        print(f"edge-buffet: error: {exc.strerror or type(exc).__name__}{name}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edge-buffet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
