"""Is a data set hard enough, and hard in the right places?

* ``lidar_components``: a deliberately simple detector: pixels of the projected lidar
  image between 0.3 and 2.5 m above the ground (height channel), joined across beam rows,
  one box per connected component. If it scored near 1 AP the world would be trivial.
* **Detectability** of every ground-truth object that counts, per sensor: *RGB* sees it
  when the box's mean colour differs from a ring around it by more than 3 times the
  image noise (estimated from the ring's pixel-to-pixel differences); *lidar* sees it when
  at least 3 returns stand 0.3 m or more above the ground inside the box. Night should
  take objects from the RGB camera and not from the lidar; distance should take them
  from the lidar.

``edge-buffet dataset check DIR`` prints both, overall and per lighting condition.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import Detections
from edge_buffet.core.metrics import frame_ap_settings
from edge_buffet.data.types import Dataset, Frame, read_image

#: the synthetic lidar's height channel: value = (z + 0.5) / 4.5 * 254 + 1
_HEIGHT_03M = int((0.3 + 0.5) / 4.5 * 254 + 1)
_HEIGHT_25M = int((2.5 + 0.5) / 4.5 * 254 + 1)


def _components(mask: npt.NDArray[np.bool_], kernel: tuple[int, int], min_area: int) -> Detections:
    import cv2

    grown = cv2.dilate(mask.astype(np.uint8), np.ones(kernel, np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
    boxes, scores, labels = [], [], []
    for x, y, w, h, area in stats[1:n]:
        if area < min_area:
            continue
        boxes.append([x, y, x + w, y + h])
        scores.append(float(area) / (w * h))
        labels.append(1 if h > 1.6 * w else 0)  # tall and narrow: pedestrian, else car
    if not boxes:
        return Detections.empty()
    return Detections(
        np.array(boxes, np.float32), np.array(scores, np.float32), np.array(labels, np.int64)
    )


def lidar_components(lidar: npt.NDArray[np.uint8]) -> Detections:
    h = lidar[..., 1]
    mask = (h > _HEIGHT_03M) & (h < _HEIGHT_25M)
    return _components(mask, (7, 3), 12)


def _rgb_sees(rgb: npt.NDArray[np.float32], box: np.ndarray) -> bool:
    H, W = rgb.shape[:2]
    x1, y1, x2, y2 = (round(float(v)) for v in box)
    x1, y1, x2, y2 = max(0, x1), max(0, y1), min(W, x2), min(H, y2)
    if x2 - x1 < 2 or y2 - y1 < 2:
        return False
    m = max(2, (x2 - x1) // 2)
    rx1, ry1, rx2, ry2 = max(0, x1 - m), max(0, y1 - m), min(W, x2 + m), min(H, y2 + m)
    outer = rgb[ry1:ry2, rx1:rx2]
    inner = rgb[y1:y2, x1:x2]
    ring_sum = outer.sum(axis=(0, 1)) - inner.sum(axis=(0, 1))
    ring_n = outer.shape[0] * outer.shape[1] - inner.shape[0] * inner.shape[1]
    if ring_n <= 0:
        return False
    contrast = np.abs(inner.mean(axis=(0, 1)) - ring_sum / ring_n).max()
    noise = (
        np.median(np.abs(np.diff(outer, axis=1))) / 0.954 + 1.0
    )  # robust pixel noise, >= 1 level
    return bool(contrast > 3 * noise)


def _lidar_sees(lidar: npt.NDArray[np.uint8], box: np.ndarray) -> bool:
    x1, y1, x2, y2 = (round(float(v)) for v in box)
    patch = lidar[max(0, y1) : max(0, y2), max(0, x1) : max(0, x2), 1]
    return int((patch > _HEIGHT_03M).sum()) >= 3 * 2  # each return is 2 pixels wide


def baseline_report(dataset: Dataset, max_frames: int = 400) -> dict[str, Any]:
    """Lidar baseline AP@0.5 and per-sensor detectability, overall and per lighting."""
    frames: list[Frame] = [
        f for f in dataset.frames() if f.has_image("rgb") and f.has_image("lidar")
    ]
    if len(frames) > max_frames:
        idx = np.linspace(0, len(frames) - 1, max_frames).round().astype(int)
        frames = [frames[i] for i in idx]
    lidar_preds = []
    seen: list[tuple[str, float, bool, bool]] = []  # lighting, box height, rgb, lidar
    for f in frames:
        lidar = read_image(f.image_paths["lidar"])
        rgb = read_image(f.image_paths["rgb"]).astype(np.float32)
        lidar_preds.append(lidar_components(lidar))
        for box in f.gt.xyxy[~f.gt.ignore]:
            seen.append(
                (
                    str(f.tags.get("lighting", "all")),
                    float(box[3] - box[1]),
                    _rgb_sees(rgb, box),
                    _lidar_sees(lidar, box),
                )
            )
    ap = frame_ap_settings([f.gt for f in frames], lidar_preds, [0.5])[0]
    groups: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(frames):
        groups[str(f.tags.get("lighting", "all"))].append(i)

    def sees(rows: list[tuple[str, float, bool, bool]]) -> dict[str, Any]:
        n = len(rows)
        return {
            "objects": n,
            "rgb_sees": sum(r[2] for r in rows) / n if n else float("nan"),
            "lidar_sees": sum(r[3] for r in rows) / n if n else float("nan"),
        }

    return {
        "frames": len(frames),
        "lidar_components_ap50": float(ap.mean()) if len(ap) else float("nan"),
        "detectability": sees(seen),
        "by_lighting": {
            k: {
                "frames": len(v),
                "lidar_components_ap50": float(ap[v].mean()),
                **sees([r for r in seen if r[0] == k]),
            }
            for k, v in sorted(groups.items())
        },
        "by_size": {
            "small (< 20 px high)": sees([r for r in seen if r[1] < 20]),
            "large (>= 20 px high)": sees([r for r in seen if r[1] >= 20]),
        },
    }


def format_baseline_report(report: dict[str, Any], title: str) -> str:
    """:func:`baseline_report` as text: a line about ``title``, then a row for all frames,
    each lighting condition and each size."""
    from edge_buffet.core.report import format_rows

    d = report["detectability"]
    keys = ("frames", "objects", "lidar_components_ap50", "rgb_sees", "lidar_sees")
    whole = {**d, **{k: report[k] for k in ("frames", "lidar_components_ap50")}}
    rows: list[list[Any]] = [["all", *(whole[c] for c in keys)]]
    rows += [[k, *(v[c] for c in keys)] for k, v in report["by_lighting"].items()]
    rows += [
        [k, "-", v["objects"], "-", v["rgb_sees"], v["lidar_sees"]]
        for k, v in report["by_size"].items()
    ]
    header = ["subset", "frames", "objects", "lidar-CC AP@0.5", "RGB sees", "lidar sees"]
    return f"{title}: {report['frames']} frames, {d['objects']} objects that count\n" + format_rows(
        header, rows
    )
