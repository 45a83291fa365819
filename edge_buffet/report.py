"""Plain-text rendering of results for the terminal."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def format_rows(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A left/right aligned text table: strings left, numbers right (3 decimals)."""
    cells = [[_cell(v) for v in row] for row in rows]
    widths = [
        max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(header)
    ]
    numeric = [all(isinstance(row[i], (int, float)) for row in rows) for i in range(len(header))]

    def line(values: Sequence[str]) -> str:
        return "  ".join(
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(values, widths, numeric, strict=True)
        ).rstrip()

    out = [line(list(header)), line(["-" * w for w in widths])]
    out += [line(r) for r in cells]
    return "\n".join(out)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if value != value else f"{value:.3f}"
    return str(value)


def format_table_summary(summary: dict[str, Any], title: str = "") -> str:
    """What ``edge-buffet table show`` prints (a per-frame version of paper Table I)."""
    seqs = summary["sequences"]
    fps = sorted({s["fps"] for s in seqs})
    n = summary["frames"]
    lines = [
        f"prediction table {title}".rstrip(),
        f"  source:     {summary['source'] or '-'}  (built {summary['built'] or '-'})",
        f"  sequences:  {len(seqs)} ({', '.join(s['name'] for s in seqs[:12])}{', ...' if len(seqs) > 12 else ''})",
        f"  frames:     {n} at {', '.join(f'{f:g}' for f in fps)} fps; "
        f"{summary['frames_without_ground_truth']} without ground truth; "
        f"{summary['frames_with_observation']} with an 84x84 RGB observation",
        f"  classes:    {', '.join(summary['classes'])}",
        f"  AP cache:   predictions up to {summary['max_age']} frames old",
        "",
        "Mean per-frame AP (paper metric: AP of each frame, averaged over frames)",
    ]
    settings = summary["settings"]
    rows = []
    for d in summary["detectors"]:
        rows.append(
            [
                d["name"],
                d["modality"],
                *(d["mean_frame_ap"][s] for s in settings),
                d["mean_boxes_per_frame"],
            ]
        )
    lines.append(format_rows(["detector", "modality", *settings, "boxes/frame"], rows))
    if summary["detectors"] and "dataset_ap" in summary["detectors"][0]:
        lines += ["", "Dataset-level COCO AP (as pycocotools over all frames; paper Table I)"]
        rows = [
            [d["name"], d["modality"], *(d["dataset_ap"][s] for s in settings)]
            for d in summary["detectors"]
        ]
        lines.append(format_rows(["detector", "modality", *settings], rows))
    return "\n".join(lines)
