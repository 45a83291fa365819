"""Reference AP from pycocotools' COCOeval, for parity tests and the AP bench."""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth


def _xywh(box: np.ndarray) -> list[float]:
    x1, y1, x2, y2 = (float(v) for v in box)
    return [x1, y1, x2 - x1, y2 - y1]


def build_coco(
    gts: Sequence[GroundTruth], preds: Sequence[Detections], num_classes: int
) -> tuple[COCO, COCO | None]:
    """COCO ground truth + results; ANY_CLASS ignore regions become crowd boxes of every class."""
    images, anns, results = [], [], []
    for i, (g, p) in enumerate(zip(gts, preds, strict=True), start=1):
        images.append({"id": i, "width": 2000, "height": 2000})
        for box, label, ign in zip(g.xyxy, g.labels, g.ignore, strict=True):
            bbox = _xywh(box)
            cats = range(num_classes) if label == ANY_CLASS else [int(label)]
            for c in cats:
                anns.append(
                    {
                        "id": len(anns) + 1,
                        "image_id": i,
                        "category_id": c + 1,
                        "bbox": bbox,
                        "area": bbox[2] * bbox[3],
                        "iscrowd": int(ign),
                    }
                )
        for box, score, label in zip(p.xyxy, p.scores, p.labels, strict=True):
            results.append(
                {
                    "image_id": i,
                    "category_id": int(label) + 1,
                    "bbox": _xywh(box),
                    "score": float(score),
                }
            )
    gt = COCO()
    gt.dataset = {
        "images": images,
        "annotations": anns,
        "categories": [{"id": c + 1, "name": str(c)} for c in range(num_classes)],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt = gt.loadRes(results) if results else None
    return gt, dt


def _evaluate(gt: COCO, dt: COCO | None, img_ids: list[int], thresholds: np.ndarray) -> COCOeval:
    """COCOeval (areaRng all, maxDets 100) over ``img_ids``, evaluated and accumulated."""
    if dt is None:
        dt = COCO()
        dt.dataset = {
            "images": gt.dataset["images"],
            "annotations": [],
            "categories": gt.dataset["categories"],
        }
        with contextlib.redirect_stdout(io.StringIO()):
            dt.createIndex()
    ev = COCOeval(gt, dt, "bbox")
    ev.params.imgIds = img_ids
    ev.params.iouThrs = np.asarray(thresholds, dtype=np.float64)
    ev.params.maxDets = [100]
    ev.params.areaRng = [[0**2, 1e5**2]]
    ev.params.areaRngLbl = ["all"]
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    return ev


def _mean_ap(ev: COCOeval) -> float:
    s = ev.eval["precision"][:, :, :, 0, 0]
    return float(np.mean(s[s > -1])) if (s > -1).any() else -1.0


def coco_eval(gt: COCO, dt: COCO | None, img_ids: list[int], thresholds: np.ndarray) -> float:
    """COCOeval's AP (areaRng all, maxDets 100) averaged over ``thresholds``; -1 when undefined."""
    return _mean_ap(_evaluate(gt, dt, img_ids, thresholds))


def empty_frame_score(ev: COCOeval) -> float:
    """The empty-frame rule from pycocotools' own matching of one image without non-ignored
    ground truth: per threshold 1 when every detection of every category (top maxDets,
    areaRng all) has ``dtIgnore`` set, else 0; the mean over the thresholds."""
    clear = np.ones(len(ev.params.iouThrs), bool)
    for e in ev.evalImgs:
        if e is None or e["aRng"] != ev.params.areaRng[0] or e["maxDet"] != ev.params.maxDets[-1]:
            continue
        dt_ignore = np.asarray(e["dtIgnore"], bool).reshape(clear.size, -1)  # (T, D)
        clear &= dt_ignore.all(axis=1)
    return float(np.mean(clear.astype(np.float64)))


def coco_frame_ap(gt: COCO, dt: COCO | None, img_id: int, thresholds: np.ndarray) -> float:
    """The paper's per-frame AP of image ``img_id``: COCOeval's AP restricted to it, or the
    empty-frame rule (:func:`empty_frame_score`) when it has no non-ignored ground truth."""
    ev = _evaluate(gt, dt, [img_id], thresholds)
    ap = _mean_ap(ev)
    return empty_frame_score(ev) if ap == -1.0 else ap


def reference_frame_ap(
    gt: GroundTruth, pred: Detections, num_classes: int, thresholds: np.ndarray
) -> float:
    """The paper's per-frame AP from pycocotools (with the empty-frame rule from dtIgnore)."""
    cg, cd = build_coco([gt], [pred], num_classes)
    return coco_frame_ap(cg, cd, 1, thresholds)
