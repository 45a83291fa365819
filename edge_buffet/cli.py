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

from edge_buffet import __version__
from edge_buffet.errors import InputError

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
    if args.source == "kitti":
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


def _table_show(args: argparse.Namespace) -> int:
    from edge_buffet.report import format_table_summary
    from edge_buffet.table import PredictionTable

    summary = PredictionTable.load(args.table).summary(dataset_level=not args.no_dataset_ap)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table_summary(summary, title=str(args.table)))
    return 0


def _dataset_export(args: argparse.Namespace) -> int:
    from edge_buffet.data.export import export_kitti_as_coco

    written = export_kitti_as_coco(args.root, args.out, args.sequences, args.detectors)
    for path in written:
        print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------------------ parser


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
        "--from", dest="source", choices=["kitti", "coco"], required=True, help="input layout"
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
        type=int,
        default=15,
        help="cache the AP of predictions up to this many frames old (default 15)",
    )
    p.add_argument("--out", type=Path, required=True, help="table file to write (.npz)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    p.set_defaults(handler=_table_build)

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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"edge-buffet: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edge-buffet: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
