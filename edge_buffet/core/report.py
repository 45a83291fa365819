"""Plain-text rendering of results for the terminal."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def format_rows(header: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> str:
    """A left/right aligned text table: strings left, numbers right (``digits`` decimals)."""
    cells = [[_cell(v, digits) for v in row] for row in rows]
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


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured markdown table of already formatted cells."""
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---|" * (len(header) - 1)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _cell(value: Any, digits: int = 3) -> str:
    if isinstance(value, float):
        return "nan" if value != value else f"{value:.{digits}f}"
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


def format_profile(profile: Any, rows: Sequence[dict[str, Any]], mode: str, quantile: float) -> str:
    """What ``edge-buffet profile show`` prints."""
    dev = profile.device
    prov = dev.provenance
    lines = [f"profile {dev.name} ({dev.kind or '-'}): {dev.description or '-'}"]
    if prov.type == "recorded":
        lines.append(f"  recorded from: {prov.source or '-'}")
    else:
        lines.append(
            f"  measured {prov.date or '-'} by {prov.source or '-'}"
            + ("  [INCOMPLETE]" if prov.incomplete else "")
        )
        fp = prov.fingerprint
        if fp:
            lines.append(
                f"  on: {fp.get('cpu', '?')}, {fp.get('logical_cores', '?')} cores, "
                f"{fp.get('ram_gib', '?')} GiB, onnxruntime {fp.get('onnxruntime', '?')}"
            )
    for a in prov.assumed:
        lines.append(f"  assumed: {a}")
    if profile.path is not None:
        lines.append(f"  file: {profile.path}")
    how = f"q={quantile:g} quantile" if mode == "quantile" else "mean"
    pol = profile.policy
    if pol is not None:
        lines.append(
            f"  policy forward time: mean {pol.summary.mean:.2f} ms, p99 {pol.summary.p99:.2f} ms (added to every dispatch)"
        )
    lines += ["", f"Latency [ms] and blocked frames k = ceil(L / T) - 1, L = {how} (+ policy)"]
    fps_keys = list(rows[0]["blocked_frames"]) if rows else []
    e2e = any(r["e2e_p99_ms"] is not None for r in rows)
    header = ["detector", "mean", "std", "p50", "p99", "max", "n"]
    header += ["e2e p50", "e2e p99"] if e2e else []
    header += [f"k@{f}fps" for f in fps_keys] + ["basis", "assumed"]
    table = []
    for r in rows:
        row = [
            r["detector"],
            r["mean_ms"],
            r["std_ms"],
            r["p50_ms"],
            r["p99_ms"],
            r["max_ms"],
            r["n"],
        ]
        row += [_or_dash(r["e2e_p50_ms"]), _or_dash(r["e2e_p99_ms"])] if e2e else []
        row += [r["blocked_frames"][f] for f in fps_keys] + [
            r["basis"],
            ",".join(r["assumed"]) or "-",
        ]
        table.append(row)
    lines.append(format_rows(header, table, digits=2))
    return "\n".join(lines)


def _or_dash(value: float | None) -> float | str:
    return "-" if value is None else value
