"""Carrying the latest prediction forward to the frames no detector answers.

Two extrapolators, chosen by name everywhere (env, evaluate, runtime):

* ``hold`` (the paper): the latest prediction, unchanged.
* ``constant-velocity``: each box of the latest prediction moves on with the velocity
  estimated from the two latest predictions. Boxes are matched greedily by IoU (highest
  first, same class, IoU >= ``min_iou``); a matched box's four coordinates each move at
  their own rate per frame, so a box that grows as an object comes closer keeps growing.
  A box without a match, or either prediction being empty, is held as it is. Moved boxes
  are clipped to the image when its size is known, and moved boxes that leave it (or
  shrink to nothing) are dropped.

Both are pure functions of (older prediction, its frame, latest prediction, its frame,
target frame); frames are indices, so velocities are in pixels per frame.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import Detections, box_iou
from edge_buffet.core.errors import InputError, suggest

EXTRAPOLATIONS = ("hold", "constant-velocity")
#: boxes of two predictions are the same object when their IoU reaches this
MIN_IOU = 0.3
#: a velocity is not trusted over more than this many frames ahead (boxes stop there)
MAX_HORIZON = 10


def check_extrapolation(name: str) -> str:
    if name not in EXTRAPOLATIONS:
        raise InputError(
            f"unknown extrapolation {name!r}{suggest(name, EXTRAPOLATIONS)}; "
            f"use {', '.join(EXTRAPOLATIONS)}"
        )
    return name


def match_boxes(
    older: Detections, newer: Detections, min_iou: float = MIN_IOU
) -> npt.NDArray[np.int64]:
    """For each box of ``newer``, the index of its match in ``older`` or -1 (greedy by IoU,
    same label only; ties broken by the lower index, so the result is deterministic)."""
    out = np.full(len(newer), -1, np.int64)
    if len(newer) == 0 or len(older) == 0:
        return out
    iou = box_iou(newer.xyxy, older.xyxy)
    iou[newer.labels[:, None] != older.labels[None, :]] = -1.0
    flat = np.argsort(-iou, axis=None, kind="stable")
    used_n = np.zeros(len(newer), bool)
    used_o = np.zeros(len(older), bool)
    for f in flat:
        i, j = divmod(int(f), len(older))
        if iou[i, j] < min_iou:
            break
        if used_n[i] or used_o[j]:
            continue
        out[i], used_n[i], used_o[j] = j, True, True
    return out


def constant_velocity(
    older: Detections | None,
    older_frame: int,
    newer: Detections,
    newer_frame: int,
    target_frame: int,
    image_size: tuple[float, float] | None = None,
    min_iou: float = MIN_IOU,
) -> Detections:
    """``newer`` moved to ``target_frame`` at the velocity seen since ``older``."""
    ahead = min(target_frame - newer_frame, MAX_HORIZON)
    span = newer_frame - older_frame
    if ahead <= 0 or older is None or span <= 0 or len(newer) == 0:
        return newer
    match = match_boxes(older, newer, min_iou)
    moved = newer.xyxy.astype(np.float64)
    has = match >= 0
    if not has.any():
        return newer
    velocity = (moved[has] - older.xyxy[match[has]].astype(np.float64)) / span
    moved[has] += velocity * ahead
    # a moved box is clipped to the image; one that shrank through zero size or left the
    # image is gone. Held boxes stay exactly as they were.
    if image_size is not None:
        w, h = image_size
        rows = moved[has]
        np.clip(rows[:, 0::2], 0.0, w, out=rows[:, 0::2])
        np.clip(rows[:, 1::2], 0.0, h, out=rows[:, 1::2])
        moved[has] = rows
    keep = ~has | ((moved[:, 2] > moved[:, 0]) & (moved[:, 3] > moved[:, 1]))
    return Detections(moved[keep].astype(np.float32), newer.scores[keep], newer.labels[keep])


def extrapolate(
    method: str,
    older: Detections | None,
    older_frame: int,
    newer: Detections,
    newer_frame: int,
    target_frame: int,
    image_size: tuple[float, float] | None = None,
) -> Detections:
    """The prediction for ``target_frame`` by ``method`` (one of :data:`EXTRAPOLATIONS`)."""
    if method == "hold":
        return newer
    if method == "constant-velocity":
        return constant_velocity(older, older_frame, newer, newer_frame, target_frame, image_size)
    check_extrapolation(method)
    raise AssertionError("unreachable")
