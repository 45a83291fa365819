"""The policy's observations, built the same way in training (env) and at run time.

* ``rgb84``: the RGB frame downsampled to 84x84 (area interpolation), uint8, channels first;
* ``raster84``: the latest available prediction drawn on 84x84 cells, one channel per
  class holding the box score (x255, at least 1; the highest score wins overlaps), plus a
  channel of its age in frames (255: no prediction yet);
* ``both``: the two, concatenated.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge_buffet.detections import Detections
from edge_buffet.table import OBS_SIZE, observation

OBSERVATIONS = ("rgb84", "raster84", "both")
U8 = npt.NDArray[np.uint8]


def raster_cells(
    xyxy: npt.NDArray[np.float32], wh: npt.NDArray[np.float32], scores: npt.NDArray[np.float32]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Boxes in 84x84 cells: x1, y1, x2, y2 (exclusive, at least one cell) and values."""
    b = np.clip(xyxy / np.maximum(wh, 1) * OBS_SIZE, 0, OBS_SIZE)
    x1, y1 = np.floor(b[:, 0]).astype(int), np.floor(b[:, 1]).astype(int)
    x2 = np.maximum(np.ceil(b[:, 2]).astype(int), x1 + 1)
    y2 = np.maximum(np.ceil(b[:, 3]).astype(int), y1 + 1)
    vals = np.clip(np.round(scores * 255), 1, 255).astype(int)
    return x1, y1, x2, y2, vals


def raster84(
    dets: Detections | None, image_size: tuple[float, float], classes: int, age: int
) -> U8:
    """The ``raster84`` observation of one prediction (None: no prediction yet)."""
    out = np.zeros((classes + 1, OBS_SIZE, OBS_SIZE), np.uint8)
    if dets is None:
        out[-1] = 255
        return out
    w, h = image_size
    wh = np.tile(np.array([w, h], np.float32), (len(dets), 2))
    x1, y1, x2, y2, vals = raster_cells(dets.xyxy, wh, dets.scores)
    for k in np.argsort(dets.scores, kind="stable"):
        c = int(dets.labels[k])
        if 0 <= c < classes:
            out[c, y1[k] : y2[k], x1[k] : x2[k]] = vals[k]
    out[-1] = min(255, age)
    return out


def build_observation(
    kind: str,
    rgb: U8 | None,
    latest: Detections | None,
    image_size: tuple[float, float],
    classes: int,
    age: int,
    rgb84: U8 | None = None,
) -> U8:
    """The observation of ``kind`` for a live frame (``rgb``: H x W x 3, or None;
    ``rgb84``: its 84x84 observation when already made, e.g. by a prediction table)."""
    parts = []
    if kind in ("rgb84", "both") and rgb84 is not None:
        parts.append(rgb84)
    elif kind in ("rgb84", "both"):
        if rgb is None:
            from edge_buffet.errors import InputError

            raise InputError(f"observation {kind} needs the frame's RGB image")
        parts.append(observation(rgb))
    if kind in ("raster84", "both"):
        parts.append(raster84(latest, image_size, classes, age))
    return np.concatenate(parts) if len(parts) > 1 else parts[0]
