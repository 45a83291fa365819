"""PNG figures of an ``edge-buffet evaluate`` result (needs matplotlib: ``edge-buffet[plot]``).

* ``ap.png``: mean per-frame AP of every policy at each IoU setting (paper Table III);
* ``usage.png``: detector usage of each learned policy (paper Table IV), when there is one;
* ``timeline.png``: per sequence, the detector each schedule (learned, lighting heuristic,
  oracle) chose over the frames, each decision drawn across the frames it covers, above
  the frames' mean brightness when the table has images.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.errors import InputError
from edge_buffet.data.table import PredictionTable

#: sequences drawn in the timeline at most (the first ones)
TIMELINE_SEQUENCES = 6


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("plots need matplotlib: pip install 'edge-buffet[plot]'") from None
    return plt


def write_plots(res: dict[str, Any], table: PredictionTable, out: str | Path) -> list[Path]:
    """Write the figures of ``res`` (from :func:`edge_buffet.lab.evaluate.evaluate`) into ``out``."""
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [_ap_bars(plt, res, out / "ap.png")]
    if res.get("learned"):
        paths.append(_usage(plt, res, out / "usage.png"))
    if res.get("schedules"):
        paths.append(_timeline(plt, res, table, out / "timeline.png"))
    return paths


def _save(plt: Any, fig: Any, path: Path) -> Path:
    from edge_buffet.core.fileio import atomic_write

    fig.tight_layout()
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    plt.close(fig)
    return path


def _ap_bars(plt: Any, res: dict[str, Any], path: Path) -> Path:
    settings, rows = res["settings"], res["rows"]
    names = list(rows)
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(names) * len(settings) / 2 + 2))
    height = 0.8 / len(settings)
    y = np.arange(len(names))
    for i, s in enumerate(settings):
        vals = [rows[n].get(s, np.nan) for n in names]
        ax.barh(y + i * height, vals, height, label=s)
    ax.set_yticks(y + height * (len(settings) - 1) / 2, names)
    ax.invert_yaxis()
    ax.set_xlabel("mean per-frame AP")
    ax.set_title(
        f"{res['accounting']} accounting, {res.get('extrapolation', 'hold')} extrapolation"
    )
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(axis="x", alpha=0.3)
    return _save(plt, fig, path)


def _usage(plt: Any, res: dict[str, Any], path: Path) -> Path:
    learned, detectors = res["learned"], res["detectors"]
    labels = list(learned)
    fig, ax = plt.subplots(figsize=(8, 0.5 * len(labels) + 1.5))
    left = np.zeros(len(labels))
    for d in detectors:
        share = np.array([100 * learned[lab]["usage"].get(d, 0.0) for lab in labels])
        ax.barh(labels, share, left=left, label=d)
        left += share
    ax.set_xlim(0, 100)
    ax.set_xlabel("decisions (%)")
    ax.set_title("detector usage of the learned policies")
    # beside the bars, so it covers neither them nor the title however many policies there are
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8)
    return _save(plt, fig, path)


def _timeline(plt: Any, res: dict[str, Any], table: PredictionTable, path: Path) -> Path:
    schedules: dict[str, dict[str, list[list[int]]]] = res["schedules"]
    detectors = res["detectors"]
    labels = list(schedules)
    seqs = list(next(iter(schedules.values())))[:TIMELINE_SEQUENCES]
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(seqs), 1, figsize=(10, 0.45 * len(labels) * len(seqs) + 1.5))
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, seqs, strict=True):
        seq = table.sequence(name)
        for j, lab in enumerate(labels):
            for frame, action, covers in schedules[lab].get(name, []):
                ax.broken_barh([(frame, covers)], (j - 0.4, 0.8), color=colours(action % 10))
        ax.set_yticks(range(len(labels)), labels, fontsize=7)
        ax.set_ylim(len(labels) - 0.5, -0.5)
        ax.set_xlim(0, seq.length)
        ax.set_title(name, fontsize=9, loc="left")
        light = table.mean_pixel[seq.start : seq.start + seq.length]
        if np.isfinite(light).all():
            twin = ax.twinx()
            twin.plot(np.arange(seq.length) + 0.5, light, color="black", lw=1)
            twin.set_ylim(0, 255)
            twin.set_ylabel("brightness", fontsize=7)
    axes[-1].set_xlabel("frame")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours(i % 10)) for i in range(len(detectors))]
    fig.legend(handles, detectors, loc="upper center", ncol=len(detectors), fontsize=8)
    fig.subplots_adjust(top=0.9)
    return _save(plt, fig, path)
