"""Which detector wins, by a numeric per-frame tag of the world?

For a table's sequences and the data set it was built from, splits the frames (in one
weather, lighting and motion if asked) into bins of a numeric tag that the data set's
frames carry and the table does not (``wet_glass``: the share of the image the drops on
the windshield cover; ``exposure``, ``ambient``, ``ego_speed``, ``lidar_lag``), and prints
each detector's mean per-frame AP of fresh predictions (lag 0, no blocking) per bin and
IoU setting, and the best of them: whether a state of the world that changes from frame
to frame moves which detector wins, which a policy could then learn.

    python examples/synthetic/ap_by_tag.py build/wet40/table.npz build/wet40/data \\
        --tag wet_glass --edges 0,0.1,0.2,0.3 --weather rain --lighting night   # ~10 s
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np


def tag_values(table: Any, data: str, tag: str) -> np.ndarray:
    """The value of ``tag`` for each row of ``table`` (a PredictionTable), from the data
    set's frames (NaN where a frame lacks it); the table's sequences must all be in the
    data set."""
    from edge_buffet.core.errors import InputError
    from edge_buffet.data.coco import read_coco_dataset

    path = Path(data)
    dataset = read_coco_dataset(path / "annotations.json" if path.is_dir() else path)
    values = np.full(table.num_frames, np.nan)
    for q in table.sequences:
        seq = dataset.sequence(q.name)
        by_index = {f.index: f.tags.get(tag) for f in seq.frames}
        for r in range(q.start, q.start + q.length):
            v = by_index.get(int(table.frame_index[r]))
            if v is None:
                continue
            if not isinstance(v, int | float) or isinstance(v, bool):
                raise InputError(f"{data}: tag {tag!r} of {q.name} is not a number: {v!r}")
            values[r] = float(v)
    return values


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("table")
    ap.add_argument("data", help="the data set the table was built from (folder or annotations)")
    ap.add_argument("--tag", required=True, help="a numeric tag of the data set's frames")
    ap.add_argument("--edges", required=True, help="the bins' lower edges, rising: e.g. 0,0.1,0.2")
    ap.add_argument("--sequences", default="", help="name prefix of the sequences (default all)")
    ap.add_argument("--weather", default="", help="only frames in this weather (default any)")
    ap.add_argument("--lighting", default="", help="only frames in this lighting (default any)")
    ap.add_argument(
        "--motion", choices=["moving", "stopped"], help="only frames with the ego moving / stopped"
    )
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = ap.parse_args(argv)

    from edge_buffet.core.errors import InputError
    from edge_buffet.core.report import format_rows
    from edge_buffet.data.table import PredictionTable

    try:
        edges = [float(x) for x in args.edges.split(",")]
    except ValueError:
        raise InputError(
            f"--edges must be numbers separated by commas, got {args.edges!r}"
        ) from None
    if not edges or np.any(np.diff(edges) <= 0):
        raise InputError(f"--edges must rise, got {args.edges!r}")
    table = PredictionTable.load(args.table)
    values = tag_values(table, args.data, args.tag)
    cond = table.conditions or {}
    seqs = [q for q in table.sequences if q.name.startswith(args.sequences)]
    if not seqs:
        raise InputError(f"{args.table}: no sequence starts with {args.sequences!r}")
    rows = np.concatenate([np.arange(q.start, q.start + q.length) for q in seqs])
    for key, want in (
        ("weather", args.weather),
        ("lighting", args.lighting),
        ("motion", args.motion),
    ):
        if not want:
            continue
        if key not in cond:
            raise InputError(f"{args.table}: no {key} tag per frame")
        rows = rows[np.asarray(cond[key])[rows] == want]
    rows = rows[np.isfinite(values[rows])]
    if not len(rows):
        raise InputError(f"{args.table}: no frame chosen has the tag {args.tag!r}")
    names = list(table.detector_names)
    which = np.searchsorted(np.asarray(edges), values[rows], side="right") - 1
    labels = [f"{a:g}-{b:g}" for a, b in itertools.pairwise(edges)] + [f">={edges[-1]:g}"]
    out: dict[str, dict[str, object]] = {}
    text = []
    for j, setting in enumerate(table.settings):
        body = []
        out[setting] = {}
        for b, label in enumerate(labels):
            sel = rows[which == b]
            if not len(sel):
                continue
            ap_ = {d: float(table.ap_cache[j, k, sel, 0].mean()) for k, d in enumerate(names)}
            best = max(ap_, key=lambda d: ap_[d])
            out[setting][label] = {"frames": len(sel), "frame_ap": ap_, "best": best}
            body.append([label, len(sel), *ap_.values(), best])
        text.append(
            f"frame {setting}, fresh\n"
            + format_rows([args.tag, "frames", *names, "best"], body, digits=3)
        )
    below = int((values[rows] < edges[0]).sum())
    if args.json:
        doc = {"table": args.table, "data": args.data, "tag": args.tag, "edges": edges}
        doc |= {"weather": args.weather, "lighting": args.lighting, "motion": args.motion}
        doc |= {"below_first_edge": below, "settings": out}
        print(json.dumps(doc, indent=2))
        return 0
    chosen = ", ".join(
        f"{k} {v}" for k, v in (("weather", args.weather), ("lighting", args.lighting)) if v
    )
    print(
        f"{args.table}: mean fresh frame AP by {args.tag} ({len(rows)} frames"
        f"{', ' + chosen if chosen else ''}{', ' + args.motion if args.motion else ''}"
        f"{f'; {below} below the first edge left out' if below else ''})"
    )
    print("\n\n".join(text))
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "ap_by_tag.py"))
