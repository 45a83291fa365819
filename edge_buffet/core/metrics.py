"""Exact COCO average precision, per frame (the paper's metric) and per dataset.

The paper scores a policy by the **mean over frames of each frame's AP** (Dorka et al.,
§IV-E, "Evaluation Metric"). Per frame this module computes what pycocotools'
``COCOeval`` computes for ``iouType="bbox"`` restricted to that one image
(``imgIds=[image]``), ``areaRng="all"``, ``maxDets=[100]``, 101-point interpolated
precision, with the same greedy matching, the same tie-breaking and the same
floating-point formulas, so results agree with pycocotools to rounding (tests: max
absolute difference <= 1e-9).

Rules, as ``COCOeval`` applies them:

* Detections of one class are ranked by descending score (stable: equal scores keep
  their input order) and cut to the top ``max_dets`` (100) per class.
* Each detection, in rank order, takes the not-yet-matched non-ignored ground-truth box
  with the highest IoU >= threshold (the last of equal best ones); only if there is none
  may it match an ignore region, which can absorb any number of detections. A detection
  matched to an ignore region is neither true nor false positive.
* Ignore regions behave like COCO crowd regions: their "IoU" is intersection over the
  detection's own area. A KITTI DontCare box (label :data:`~edge_buffet.core.detections.ANY_CLASS`)
  is an ignore region for every class.
* **Class averaging**: a frame's AP is the mean, over the classes that have at least
  one non-ignored ground-truth box *in that frame*, of the class AP averaged over the IoU
  thresholds of the setting. Detections of classes without ground truth in the frame do
  not lower it (``COCOeval`` marks those classes -1 and leaves them out of the mean).
* **Empty frames**: a frame with no non-ignored ground truth at all scores, per IoU
  threshold t, 1.0 when no detection survives COCO's ignore matching at t and 0.0
  otherwise, averaged over the setting's thresholds like the AP. A detection survives
  unless it is among the top ``max_dets`` of its class and matched at t to an ignore
  region of its class (or an all-class one), crowd IoU >= t: pycocotools' ``dtIgnore``
  must be true for every detection of every class. Without ignore regions this is the
  paper's rule (§IV-E): 1.0 for the empty prediction, 0.0 for any other, whatever the
  classes of the predicted boxes.

IoU settings: ``"coco"`` is 0.50:0.95 in steps of 0.05 (``COCOeval``'s own thresholds),
a float is one threshold used as given, a sequence of floats is averaged over.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError

IouSetting = str | float | Sequence[float] | npt.NDArray[np.float64]

#: COCOeval's IoU thresholds, built exactly as pycocotools builds them
COCO_IOU_THRESHOLDS = np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1, endpoint=True)
#: COCOeval's 101 recall thresholds
RECALL_THRESHOLDS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True)
#: COCOeval's maxDets for AP
MAX_DETS = 100
#: COCOeval's "all" area range
_AREA_ALL = (0.0**2, 1e5**2)
#: the three settings of the paper's tables, by name
PAPER_SETTINGS: dict[str, IouSetting] = {"AP@0.7": 0.7, "AP@0.5": 0.5, "AP@0.5:0.95": "coco"}
#: frames per chunk in batched evaluation (bounds memory at ~tens of MB)
_CHUNK = 512

F64 = npt.NDArray[np.float64]


def iou_thresholds(iou: IouSetting) -> F64:
    """The IoU thresholds of a setting as a float64 array."""
    if isinstance(iou, str):
        key = iou.strip().lower()
        if key in ("coco", "0.5:0.95", "0.50:0.95", ".5:.95"):
            return COCO_IOU_THRESHOLDS.copy()
        try:
            return iou_thresholds(float(key))
        except ValueError:
            raise InputError(
                f"unknown IoU setting {iou!r}: use 'coco' (0.5:0.95), a number such as 0.5, "
                "or a list of numbers"
            ) from None
    values = np.atleast_1d(np.asarray(iou, dtype=np.float64))
    if values.ndim != 1 or values.size == 0:
        raise InputError(f"IoU setting {iou!r} must be 'coco', a number or a list of numbers")
    if not np.all(np.isfinite(values)) or (values < 0).any() or (values > 1).any():
        raise InputError(f"IoU thresholds must lie in [0, 1], got {values.tolist()}")
    return values


def setting_name(iou: IouSetting) -> str:
    """Short display name: ``AP@0.5``, ``AP@0.5:0.95``, ..."""
    thr = iou_thresholds(iou)
    if thr.size == COCO_IOU_THRESHOLDS.size and np.array_equal(thr, COCO_IOU_THRESHOLDS):
        return "AP@0.5:0.95"
    return "AP@" + ",".join(f"{t:g}" for t in thr)


# ----------------------------------------------------------------------------- matching


@dataclass
class _Matches:
    """Greedy matching of one class over a batch of (gt, prediction) pairs."""

    dtm: npt.NDArray[np.bool_]  # (B, T, D) detection matched (to a regular or ignore gt)
    dt_ignore: npt.NDArray[np.bool_]  # (B, T, D) detection ignored
    dt_valid: npt.NDArray[np.bool_]  # (B, D) position holds a detection
    scores: F64  # (B, D) scores in rank order
    npig: npt.NDArray[np.int64]  # (B,) number of non-ignored gt


def _pack(
    lengths: npt.NDArray[np.int64], keys: list[np.ndarray], limit: int | None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64], int]:
    """Order rows (grouped by pair) and give each its position within its pair.

    ``keys`` are sort keys, least significant first, applied within each pair; returns
    (selected row indices, their pair index, their position, padded width).
    """
    n = int(lengths.sum())
    pair = np.repeat(np.arange(lengths.size), lengths)
    order = np.lexsort((*keys, pair)) if n else np.zeros(0, np.int64)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    pos = np.arange(n) - starts[pair[order]] if n else np.zeros(0, np.int64)
    if limit is not None:
        keep = pos < limit
        order, pos = order[keep], pos[keep]
    width = int(pos.max()) + 1 if pos.size else 0
    return order, pair[order], pos, width


def _match_class(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    cls: int,
    thresholds: F64,
    max_dets: int,
) -> _Matches:
    """COCOeval.evaluateImg for one class over a batch of pairs, vectorised over pairs
    and thresholds (the loop runs over detection ranks)."""
    g = _padded_gt(gts, cls)
    d = _padded_dt(preds, cls, max_dets)
    npig = (g.valid & ~g.ignore).sum(axis=1).astype(np.int64)
    ious = _coco_bbox_iou(d.xywh, g.xywh, g.crowd)  # (B, D, G)
    dtm, dtig = _greedy_match(ious, thresholds, g, d.valid)
    # unmatched detections outside the area range are ignored
    d_area = d.xywh[..., 2] * d.xywh[..., 3]
    out = (d_area < _AREA_ALL[0]) | (d_area > _AREA_ALL[1])
    dtig |= ~dtm & out[:, None, :]
    return _Matches(dtm, dtig, d.valid, d.scores, npig)


@dataclass
class _PaddedGt:
    """One class's ground truth of a batch, padded to (B, G) in COCO's order."""

    xywh: F64  # (B, G, 4) COCO xywh
    valid: npt.NDArray[np.bool_]  # (B, G) position holds a box
    ignore: npt.NDArray[np.bool_]  # (B, G) ignore region (crowd or outside the area range)
    crowd: npt.NDArray[np.bool_]  # (B, G) crowd region (IoU over the detection's area)


@dataclass
class _PaddedDt:
    """One class's detections of a batch, padded to (B, D) in rank order."""

    xywh: F64  # (B, D, 4) COCO xywh
    valid: npt.NDArray[np.bool_]  # (B, D) position holds a detection
    scores: F64  # (B, D)


def _padded_gt(gts: Sequence[GroundTruth], cls: int) -> _PaddedGt:
    """Ground truth of class ``cls`` plus all-class ignore regions, ignore last (stable, as
    COCOeval sorts), in COCO's xywh with x + w recomputed as bbIou does."""
    B = len(gts)
    g_sel = [(g.labels == cls) | ((g.labels == ANY_CLASS) & g.ignore) for g in gts]
    g_len = np.array([int(s.sum()) for s in g_sel], np.int64)
    g_box = np.concatenate([g.xyxy[s] for g, s in zip(gts, g_sel, strict=True)]).astype(np.float64)
    g_crowd = np.concatenate([g.ignore[s] for g, s in zip(gts, g_sel, strict=True)])
    g_box = g_box.reshape(-1, 4)
    g_w, g_h = g_box[:, 2] - g_box[:, 0], g_box[:, 3] - g_box[:, 1]
    g_area = g_w * g_h
    g_ig = g_crowd | (g_area < _AREA_ALL[0]) | (g_area > _AREA_ALL[1])
    g_order, g_pair, g_pos, G = _pack(g_len, [np.arange(g_len.sum()), g_ig], None)
    gx = np.zeros((B, G, 4))
    gvalid = np.zeros((B, G), bool)
    gig = np.zeros((B, G), bool)
    gcrowd = np.zeros((B, G), bool)
    gx[g_pair, g_pos] = _xywh(g_box[g_order])
    gvalid[g_pair, g_pos] = True
    gig[g_pair, g_pos] = g_ig[g_order]
    gcrowd[g_pair, g_pos] = g_crowd[g_order]
    return _PaddedGt(gx, gvalid, gig, gcrowd)


def _padded_dt(preds: Sequence[Detections], cls: int, max_dets: int) -> _PaddedDt:
    """Detections of class ``cls``: descending score, stable in input order, the top
    ``max_dets`` per pair, in COCO's xywh."""
    B = len(preds)
    d_sel = [p.labels == cls for p in preds]
    d_len = np.array([int(s.sum()) for s in d_sel], np.int64)
    d_box = np.concatenate([p.xyxy[s] for p, s in zip(preds, d_sel, strict=True)])
    d_box = d_box.astype(np.float64).reshape(-1, 4)
    d_score = np.concatenate([p.scores[s] for p, s in zip(preds, d_sel, strict=True)])
    d_score = d_score.astype(np.float64)
    d_order, d_pair, d_pos, D = _pack(d_len, [np.arange(d_len.sum()), -d_score], max_dets)
    dx = np.zeros((B, D, 4))
    dvalid = np.zeros((B, D), bool)
    dscore = np.zeros((B, D))
    dx[d_pair, d_pos] = _xywh(d_box[d_order])
    dvalid[d_pair, d_pos] = True
    dscore[d_pair, d_pos] = d_score[d_order]
    return _PaddedDt(dx, dvalid, dscore)


def _greedy_match(
    ious: F64, thresholds: F64, g: _PaddedGt, dvalid: npt.NDArray[np.bool_]
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """COCOeval's greedy matching at every threshold at once, in rank order: (B, T, D)
    detection matched, detection matched to an ignore region."""
    B, D, G = ious.shape
    T = thresholds.size
    thr = np.minimum(thresholds, 1 - 1e-10)[None, :, None]
    gtm = np.zeros((B, T, G), bool)
    dtm = np.zeros((B, T, D), bool)
    dtig = np.zeros((B, T, D), bool)
    regular = (g.valid & ~g.ignore)[:, None, :]
    ignored = (g.valid & g.ignore)[:, None, :]
    crowd = g.crowd[:, None, :]
    # ranks with no IoU >= the lowest threshold to any gt stay unmatched at every threshold
    live: Iterable[int] = (
        np.flatnonzero(((ious >= thr.min()).any(axis=2) & dvalid).any(axis=0)) if G else []
    )
    for d in live:
        iou_d = ious[:, d, None, :]  # (B, 1, G)
        cand = (iou_d >= thr) & (~gtm | crowd) & dvalid[:, d, None, None]
        c_reg, c_ign = cand & regular, cand & ignored
        f_reg, f_ign = c_reg.any(axis=-1), c_ign.any(axis=-1) & ~c_reg.any(axis=-1)
        matched = f_reg | f_ign
        if not matched.any():
            continue
        m = np.where(
            f_reg,
            _last_argmax(np.where(c_reg, iou_d, -1.0)),
            _last_argmax(np.where(c_ign, iou_d, -1.0)),
        )
        dtm[:, :, d] = matched
        dtig[:, :, d] = f_ign
        bi, ti = np.nonzero(matched)
        gtm[bi, ti, m[bi, ti]] = True
    return dtm, dtig


def _xywh(xyxy: F64) -> F64:
    out = xyxy.copy()
    out[:, 2] = xyxy[:, 2] - xyxy[:, 0]
    out[:, 3] = xyxy[:, 3] - xyxy[:, 1]
    return out


def _coco_bbox_iou(d: F64, g: F64, crowd: npt.NDArray[np.bool_]) -> F64:
    """maskUtils.iou for boxes (pycocotools' bbIou), batched: (B, D, 4) x (B, G, 4)."""
    D0, D1, D2, D3 = (d[:, :, None, i] for i in range(4))
    G0, G1, G2, G3 = (g[:, None, :, i] for i in range(4))
    w = np.minimum(D2 + D0, G2 + G0) - np.maximum(D0, G0)
    h = np.minimum(D3 + D1, G3 + G1) - np.maximum(D1, G1)
    inter = w * h
    da = D2 * D3
    union = np.where(crowd[:, None, :], da, da + G2 * G3 - inter)
    ok = (w > 0) & (h > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(ok, inter / np.where(ok, union, 1.0), 0.0)


def _last_argmax(values: F64) -> npt.NDArray[np.int64]:
    """Index of the last maximum along the last axis (COCOeval keeps the last of equal best)."""
    return values.shape[-1] - 1 - np.argmax(values[..., ::-1], axis=-1)


# ---------------------------------------------------------------------------- precision


def _interpolated_precision(
    tps: npt.NDArray[np.bool_], fps: npt.NDArray[np.bool_], npig: npt.NDArray[np.int64]
) -> F64:
    """COCOeval.accumulate's 101-point precision, (..., T, D) -> (..., T, R).

    ``npig`` has the leading shape of ``tps`` without (T, D) and must be > 0.
    Padded positions must be False in both ``tps`` and ``fps`` (they repeat the last
    value, which leaves the result unchanged).
    """
    tp = np.cumsum(tps, axis=-1, dtype=np.float64)
    fp = np.cumsum(fps, axis=-1, dtype=np.float64)
    nd = tps.shape[-1]
    if nd == 0:
        return np.zeros((*tps.shape[:-1], RECALL_THRESHOLDS.size))
    pr = tp / (fp + tp + np.spacing(1))
    pr_env = np.maximum.accumulate(pr[..., ::-1], axis=-1)[..., ::-1]
    # np.searchsorted(rc, recThrs, 'left') with rc = tp / npig is the first rank whose
    # true-positive count k satisfies k / npig >= r. k*(npig, r) is computed with the same
    # float division (once per distinct npig), then the first rank reaching k* is found by
    # one searchsorted over all rows (tp rows are non-decreasing; offsets keep rows apart).
    kstar = _min_count_for_recall(npig)  # (..., R)
    kmax = int(npig.max())
    rows = int(np.prod(tp.shape[:-1]))
    offsets = (np.arange(rows, dtype=np.float64) * (nd + 1)).reshape(*tp.shape[:-1], 1)
    ks = np.arange(kmax + 1, dtype=np.float64)
    found = np.searchsorted((tp + offsets).ravel(), (ks + offsets).ravel(), side="left")
    idx = found.reshape(*tp.shape[:-1], kmax + 1) - (np.arange(rows) * nd).reshape(offsets.shape)
    reached = idx < _valid_count(tps, fps)[..., None]
    env_k = np.where(reached, np.take_along_axis(pr_env, np.minimum(idx, nd - 1), axis=-1), 0.0)
    kstar_t = np.broadcast_to(kstar[..., None, :], (*tp.shape[:-1], kstar.shape[-1]))
    return np.take_along_axis(env_k, kstar_t, axis=-1)


def _min_count_for_recall(npig: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """For each npig, the least k with ``k / npig >= r`` per recall threshold r: (..., R)."""
    values, inverse = np.unique(npig, return_inverse=True)
    table = np.empty((values.size, RECALL_THRESHOLDS.size), np.int64)
    for i, n in enumerate(values.tolist()):
        rc = np.arange(n + 1, dtype=np.float64) / np.float64(n)
        table[i] = np.searchsorted(rc, RECALL_THRESHOLDS, side="left")
    return table[inverse.reshape(npig.shape)]


def _valid_count(tps: np.ndarray, fps: np.ndarray) -> npt.NDArray[np.int64]:
    # the number of ranks up to the last counted detection; positions after it repeat the
    # last value of pr, so treating them as present changes nothing
    counted = tps | fps
    any_counted = counted.any(axis=-1)
    last = counted.shape[-1] - 1 - np.argmax(counted[..., ::-1], axis=-1)
    return np.where(any_counted, last + 1, 0).astype(np.int64)


def _check_pairs(gts: Sequence[GroundTruth], preds: Sequence[Detections], max_dets: int) -> None:
    if len(gts) != len(preds):
        raise ValueError(f"{len(gts)} ground truths but {len(preds)} predictions")
    if max_dets < 1:
        raise InputError(f"max_dets must be >= 1, got {max_dets}")


def _threshold_union(settings: Sequence[IouSetting]) -> tuple[F64, list[npt.NDArray[np.intp]]]:
    """All thresholds of the settings, sorted and unique, and each setting's columns in it.

    One matching pass over the union serves every setting.
    """
    thr_sets = [iou_thresholds(s) for s in settings]
    union, inverse = np.unique(np.concatenate(thr_sets), return_inverse=True)
    bounds = np.cumsum([0, *(t.size for t in thr_sets)])
    return union, [inverse[a:b] for a, b in itertools.pairwise(bounds.tolist())]


def _mean_last(x: F64) -> F64:
    """Mean over the last axis, summed strictly in order.

    ``ndarray.mean`` may sum in a different order depending on the array's shape (SIMD
    over rows), so a frame's AP could differ in the last bit between a batched and a single
    call. A sequential sum makes every frame's value independent of its batch.
    """
    return np.add.accumulate(x, axis=-1)[..., -1] / x.shape[-1]


# ------------------------------------------------------------------------------ per frame


def frame_ap(
    gt: GroundTruth, pred: Detections, iou: IouSetting = "coco", max_dets: int = MAX_DETS
) -> float:
    """Per-frame COCO AP of ``pred`` against ``gt`` (see the module docstring for rules)."""
    return float(frame_ap_batch([gt], [pred], iou, max_dets)[0])


def frame_ap_batch(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    iou: IouSetting = "coco",
    max_dets: int = MAX_DETS,
) -> F64:
    """Per-frame AP of many (gt, prediction) pairs at once, float64 (B,)."""
    return frame_ap_settings(gts, preds, [iou], max_dets)[0]


def frame_ap_settings(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    settings: Sequence[IouSetting],
    max_dets: int = MAX_DETS,
) -> F64:
    """Per-frame AP of many pairs for several IoU settings with one matching pass: (S, B)."""
    _check_pairs(gts, preds, max_dets)
    union, cols = _threshold_union(settings)
    out = np.empty((len(settings), len(gts)))
    for lo in range(0, len(gts), _CHUNK):
        hi = min(lo + _CHUNK, len(gts))
        out[:, lo:hi] = _frame_ap_chunk(gts[lo:hi], preds[lo:hi], union, cols, max_dets)
    return out


def _frame_ap_chunk(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    thresholds: F64,
    cols: list[np.ndarray],
    max_dets: int,
) -> F64:
    B = len(gts)
    sums = np.zeros((len(cols), B))
    n_cls = np.zeros(B, np.int64)
    evaluated = [np.unique(g.labels[~g.ignore]) for g in gts]
    classes = np.unique(np.concatenate(evaluated)) if B else np.zeros(0, np.int64)
    for cls in classes.tolist():
        rows = [b for b in range(B) if np.any(evaluated[b] == cls)]
        sub_g = [gts[b] for b in rows]
        sub_p = [preds[b] for b in rows]
        m = _match_class(sub_g, sub_p, int(cls), thresholds, max_dets)
        valid = m.dt_valid[:, None, :]
        tps = m.dtm & ~m.dt_ignore & valid
        fps = ~m.dtm & ~m.dt_ignore & valid
        prec = _interpolated_precision(tps, fps, m.npig)  # (b, T, R)
        ap_t = _mean_last(prec)  # (b, T)
        idx = np.asarray(rows)
        for s, c in enumerate(cols):
            sums[s, idx] += _mean_last(ap_t[:, c])
        n_cls[idx] += 1
    with np.errstate(divide="ignore", invalid="ignore"):
        ap = sums / np.maximum(n_cls, 1)
    no_gt = np.flatnonzero(n_cls == 0).tolist()
    if no_gt:
        ap[:, no_gt] = _empty_frame_scores(
            [gts[b] for b in no_gt], [preds[b] for b in no_gt], thresholds, cols, max_dets
        )
    return ap


def _empty_frame_scores(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    thresholds: F64,
    cols: list[np.ndarray],
    max_dets: int,
) -> F64:
    """Scores of frames without non-ignored ground truth, (S, B).

    Per threshold 1.0 when every detection (top ``max_dets`` per class) is ignored by
    COCO's matching, i.e. lies in an ignore region of its class, else 0.0; each setting
    averages over its columns of ``thresholds``.
    """
    B = len(gts)
    clear = np.ones((B, thresholds.size), bool)  # no surviving detection at threshold t
    labels = [np.unique(p.labels) for p in preds]
    classes = np.unique(np.concatenate(labels)) if B else np.zeros(0, np.int64)
    for cls in classes.tolist():
        rows = [b for b in range(B) if np.any(labels[b] == cls)]
        m = _match_class(
            [gts[b] for b in rows], [preds[b] for b in rows], int(cls), thresholds, max_dets
        )
        clear[rows] &= (m.dt_ignore | ~m.dt_valid[:, None, :]).all(axis=-1)
    score = clear.astype(np.float64)
    return np.stack([_mean_last(score[:, c]) for c in cols]) if cols else np.zeros((0, B))


# ---------------------------------------------------------------------------- per dataset


def dataset_ap(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    iou: IouSetting = "coco",
    max_dets: int = MAX_DETS,
) -> float:
    """COCO AP over a whole set of frames (paper Table I), as ``COCOeval`` with all images.

    Frames are taken in the given order (pycocotools' sorted image ids): it breaks score
    ties between frames. Classes with no non-ignored ground truth in the whole set are left
    out of the mean; returns NaN when no class has any (COCOeval prints -1).
    """
    return float(dataset_ap_settings(gts, preds, [iou], max_dets)[0])


def dataset_ap_settings(
    gts: Sequence[GroundTruth],
    preds: Sequence[Detections],
    settings: Sequence[IouSetting],
    max_dets: int = MAX_DETS,
) -> F64:
    """Dataset-level AP for several IoU settings: (S,)."""
    _check_pairs(gts, preds, max_dets)
    union, cols = _threshold_union(settings)
    labels = [g.labels[~g.ignore] for g in gts]
    classes = np.unique(np.concatenate(labels)) if gts else np.zeros(0, np.int64)
    per_class = []
    for cls in classes.tolist():
        tp_parts, fp_parts, score_parts, npig = [], [], [], 0
        for lo in range(0, len(gts), _CHUNK):
            hi = min(lo + _CHUNK, len(gts))
            m = _match_class(gts[lo:hi], preds[lo:hi], int(cls), union, max_dets)
            npig += int(m.npig.sum())
            v = m.dt_valid  # (B, D), row-major = frame order, then rank within frame
            tp_parts.append((m.dtm & ~m.dt_ignore).transpose(1, 0, 2)[:, v])
            fp_parts.append((~m.dtm & ~m.dt_ignore).transpose(1, 0, 2)[:, v])
            score_parts.append(m.scores[v])
        if npig == 0:
            continue
        scores = np.concatenate(score_parts)
        order = np.argsort(-scores, kind="mergesort")
        tps = np.concatenate(tp_parts, axis=1)[:, order]
        fps = np.concatenate(fp_parts, axis=1)[:, order]
        prec = _interpolated_precision(tps[None], fps[None], np.array([npig]))[0]
        per_class.append(_mean_last(prec))  # (T,)
    out = np.full(len(settings), np.nan)
    if per_class:
        ap_t = np.stack(per_class)  # (K, T)
        for s, c in enumerate(cols):
            out[s] = _mean_last(_mean_last(ap_t[:, c]))
    return out
