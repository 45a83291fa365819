"""Conversions between dataset layouts."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from edge_buffet.core.errors import InputError


def export_kitti_as_coco(
    root: str | Path,
    out: str | Path,
    sequences: Iterable[str] | None = None,
    detectors: Iterable[str] | None = None,
) -> list[Path]:
    """Write a KITTI tracking root as ``OUT/gt.json`` and ``OUT/NAME.results.json`` per detector.

    The ground truth keeps KITTI's evaluation classes (DontCare as crowd boxes of every
    class); the results files are COCO results lists, so other tools (pycocotools) can
    score the recorded detectors exactly as ``edge-buffet`` does.
    """
    from edge_buffet.data.coco import write_coco_dataset, write_coco_results
    from edge_buffet.data.kitti import kitti_detectors, read_kitti_detections, read_kitti_tracking

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    dataset = read_kitti_tracking(root, sequences)
    names = list(detectors) if detectors is not None else kitti_detectors(root)
    preds = [read_kitti_detections(root, n, dataset) for n in names]  # all read before writing
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "gt.json"]
    write_coco_dataset(dataset, written[0])  # image paths relative to OUT, or absolute
    for p in preds:
        path = out / f"{p.detector}.results.json"
        write_coco_results(dataset, p, path)
        written.append(path)
    return written
