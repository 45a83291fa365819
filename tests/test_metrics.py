"""Per-frame and dataset AP: hand-computed cases and parity with pycocotools."""

from pathlib import Path

import numpy as np
import pytest
from coco_ref import build_coco, coco_eval, reference_frame_ap
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_buffet import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.metrics import (
    COCO_IOU_THRESHOLDS,
    dataset_ap,
    dataset_ap_settings,
    frame_ap,
    frame_ap_batch,
    frame_ap_settings,
    iou_thresholds,
)
from edge_buffet.data.kitti import read_kitti_detections, read_kitti_tracking

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
A = [0, 0, 100, 100]
B = [200, 0, 300, 100]


def dets(boxes, scores, labels=None):
    labels = [0] * len(boxes) if labels is None else labels
    return Detections(np.array(boxes, np.float32).reshape(-1, 4), scores, labels)


def gt(boxes, labels=None, ignore=None):
    labels = [0] * len(boxes) if labels is None else labels
    ignore = [False] * len(boxes) if ignore is None else ignore
    return GroundTruth(np.array(boxes, np.float32).reshape(-1, 4), labels, ignore)


def test_perfect_prediction_scores_one():
    assert frame_ap(gt([A]), dets([A], [0.9])) == pytest.approx(1.0, abs=1e-12)


def test_hand_computed_precision_envelope():
    # TP (recall .5, precision 1), FP, TP (recall 1, precision 2/3): recall thresholds
    # 0..0.50 (51 of them) give 1, 0.51..1.00 (50) give 2/3.
    pred = dets([A, [500, 500, 510, 510], B], [0.9, 0.8, 0.7])
    expected = (51 * 1.0 + 50 * (2 / 3)) / 101
    assert frame_ap(gt([A, B]), pred, 0.5) == pytest.approx(expected, abs=1e-12)


def test_frames_without_ground_truth():
    assert frame_ap(GroundTruth.empty(), Detections.empty()) == 1.0
    assert frame_ap(GroundTruth.empty(), dets([A], [0.1])) == 0.0
    only_ignored = gt([A], [ANY_CLASS], [True])
    assert frame_ap(only_ignored, Detections.empty()) == 1.0
    # a detection outside the region survives the ignore matching: paper rule, 0
    assert frame_ap(only_ignored, dets([B], [0.9])) == 0.0
    assert frame_ap(only_ignored, dets([A, B], [0.9, 0.1], [0, 1])) == 0.0


def test_empty_frame_excuses_detections_in_ignore_regions():
    dont_care = gt([A], [ANY_CLASS], [True])
    assert frame_ap(dont_care, dets([A, [10, 10, 50, 50]], [0.9, 0.5], [0, 1])) == 1.0
    # a class's own ignore region (KITTI Van for car) excuses only that class
    van = gt([A], [0], [True])
    assert frame_ap(van, dets([[10, 10, 50, 50]], [0.9], [0])) == 1.0
    assert frame_ap(van, dets([[10, 10, 50, 50]], [0.9], [1])) == 0.0
    # half inside (crowd IoU 0.5): excused at 0.5 only, averaged over thresholds
    half = dets([[0, 0, 100, 200]], [0.9])
    many = frame_ap_settings([dont_care], [half], [0.7, 0.5, "coco", [0.5, 0.7]])
    np.testing.assert_allclose(many[:, 0], [0.0, 1.0, 0.1, 0.5], atol=1e-12, rtol=0)
    # detections cut by max_dets do not count
    inside = [[i % 90, 0, i % 90 + 10, 10] for i in range(100)]
    pred = dets([*inside, B], [0.9] * 100 + [0.1])
    assert frame_ap(dont_care, pred, 0.5) == 1.0
    assert frame_ap(dont_care, pred, 0.5, max_dets=101) == 0.0


def test_ignore_region_absorbs_detections():
    truth = gt([A, B], [0, ANY_CLASS], [False, True])
    # the higher-scored detection lies in the DontCare region: neither TP nor FP
    pred = dets([[210, 10, 250, 50], A], [0.95, 0.9])
    assert frame_ap(truth, pred, 0.5) == pytest.approx(1.0, abs=1e-12)
    # without the region it is a false positive ranked first: precision 1/2 at recall 1
    assert frame_ap(gt([A]), pred, 0.5) == pytest.approx(0.5, abs=1e-12)


def test_class_averaging_skips_classes_without_ground_truth():
    truth = gt([A, B], [0, 1])
    pred = dets(
        [A, [600, 600, 700, 700]], [0.9, 0.8], [0, 2]
    )  # car found, pedestrian missed, class 2 FP
    assert frame_ap(truth, pred, 0.5) == pytest.approx(0.5, abs=1e-12)


def test_score_ties_keep_input_order():
    far = [500, 500, 600, 600]
    assert frame_ap(gt([A]), dets([far, A], [0.5, 0.5]), 0.5) == pytest.approx(0.5, abs=1e-12)
    assert frame_ap(gt([A]), dets([A, far], [0.5, 0.5]), 0.5) == pytest.approx(1.0, abs=1e-12)


def test_max_dets_cuts_lowest_scores():
    boxes = [[1000 + 3 * i, 0, 1001 + 3 * i, 1] for i in range(100)] + [A]
    scores = [0.9] * 100 + [0.1]
    assert frame_ap(gt([A]), dets(boxes, scores), 0.5) == 0.0
    assert frame_ap(gt([A]), dets(boxes, scores), 0.5, max_dets=101) > 0.0


def test_iou_settings():
    pred = dets([[0, 0, 100, 62]], [0.9])  # IoU 0.62 with A
    assert frame_ap(gt([A]), pred, 0.5) == pytest.approx(1.0, abs=1e-12)
    assert frame_ap(gt([A]), pred, 0.7) == 0.0
    assert frame_ap(gt([A]), pred, "coco") == pytest.approx(0.3, abs=1e-12)  # .5, .55, .6 match
    assert frame_ap(gt([A]), pred, [0.5, 0.7]) == pytest.approx(0.5, abs=1e-12)
    many = frame_ap_settings([gt([A])], [pred], [0.7, 0.5, "coco"])
    np.testing.assert_allclose(many[:, 0], [0.0, 1.0, 0.3], atol=1e-12, rtol=0)
    with pytest.raises(InputError, match="unknown IoU setting"):
        iou_thresholds("cocoa")
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        iou_thresholds(1.5)


# ------------------------------------------------------------------ pycocotools parity

coord = st.integers(0, 60).map(float) | st.floats(0, 60, allow_nan=False, width=32)
size = st.integers(1, 30).map(float) | st.floats(0, 30, allow_nan=False, width=32)
box = st.tuples(coord, coord, size, size).map(lambda b: [b[0], b[1], b[0] + b[2], b[1] + b[3]])
score = st.sampled_from([0.1, 0.5, 0.9]) | st.floats(0, 1, allow_nan=False, width=32)


@st.composite
def frames(draw):
    n_gt = draw(st.integers(0, 6))
    g_boxes = [draw(box) for _ in range(n_gt)]
    g_labels = [draw(st.integers(-1, 2)) for _ in range(n_gt)]
    g_ignore = [
        lab == ANY_CLASS or (draw(st.booleans()) and draw(st.booleans())) for lab in g_labels
    ]
    n_dt = draw(st.integers(0, 10))
    d_boxes = []
    for _ in range(n_dt):
        if g_boxes and draw(st.booleans()):  # near a ground-truth box
            b = draw(st.sampled_from(g_boxes))
            j = draw(st.lists(st.integers(-4, 4), min_size=4, max_size=4))
            x1, y1 = b[0] + j[0], b[1] + j[1]
            d_boxes.append([x1, y1, max(x1, b[2] + j[2]), max(y1, b[3] + j[3])])
        else:
            d_boxes.append(draw(box))
    return (
        gt(g_boxes, g_labels, g_ignore),
        dets(d_boxes, [draw(score) for _ in d_boxes], [draw(st.integers(0, 2)) for _ in d_boxes]),
    )


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames(), thr=st.sampled_from(["coco", 0.5, 0.7, 0.0, 1.0]))
def test_frame_ap_matches_pycocotools(frame, thr):
    truth, pred = frame
    ref = reference_frame_ap(truth, pred, 3, iou_thresholds(thr))
    assert abs(frame_ap(truth, pred, thr) - ref) <= 1e-9


@st.composite
def empty_frames(draw):
    """Frames with ignore regions only (or none) and detections, some inside the regions."""
    n_gt = draw(st.integers(0, 4))
    g_boxes = [draw(box) for _ in range(n_gt)]
    g_labels = [draw(st.integers(-1, 2)) for _ in range(n_gt)]
    d_boxes, d_labels = [], []
    near = draw(st.sampled_from([0.0, 0.5, 1.0])) if g_boxes else 0.0  # share near regions
    jitter = draw(st.sampled_from([0, 1, 3]))
    for _ in range(draw(st.integers(0, 8))):
        if draw(st.floats(0, 1)) < near:  # inside (or around) a region, often of its class
            b, lab = draw(st.sampled_from(list(zip(g_boxes, g_labels, strict=True))))
            w, h = b[2] - b[0], b[3] - b[1]
            f = draw(st.lists(st.floats(0, 1, width=32), min_size=4, max_size=4))
            j = draw(st.lists(st.integers(-jitter, jitter), min_size=4, max_size=4))
            x1, y1 = b[0] + f[0] * w / 2 + j[0], b[1] + f[1] * h / 2 + j[1]
            x2, y2 = b[2] - f[2] * w / 2 + j[2], b[3] - f[3] * h / 2 + j[3]
            d_boxes.append([x1, y1, max(x1, x2), max(y1, y2)])
            own = lab >= 0 and draw(st.integers(0, 3)) > 0
            d_labels.append(lab if own else draw(st.integers(0, 2)))
        else:
            d_boxes.append(draw(box))
            d_labels.append(draw(st.integers(0, 2)))
    return (
        gt(g_boxes, g_labels, [True] * n_gt),
        dets(d_boxes, [draw(score) for _ in d_boxes], d_labels),
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=empty_frames(), thr=st.sampled_from(["coco", 0.5, 0.7, 0.0, 1.0, [0.3, 0.6, 0.9]]))
def test_empty_frame_rule_matches_pycocotools_dt_ignore(frame, thr):
    truth, pred = frame
    ref = reference_frame_ap(truth, pred, 3, iou_thresholds(thr))
    assert abs(frame_ap(truth, pred, thr) - ref) <= 1e-9


@settings(max_examples=40, deadline=None)
@given(batch=st.lists(empty_frames() | frames(), min_size=1, max_size=12))
def test_empty_frame_rule_in_batches_and_settings(batch):
    gts, preds = [b[0] for b in batch], [b[1] for b in batch]
    many = frame_ap_settings(gts, preds, [0.7, 0.5, "coco"])
    for s, thr in enumerate([0.7, 0.5, "coco"]):
        singles = [frame_ap(g, p, thr) for g, p in zip(gts, preds, strict=True)]
        np.testing.assert_array_equal(many[s], singles)


@settings(max_examples=40, deadline=None)
@given(batch=st.lists(frames(), min_size=1, max_size=12))
def test_dataset_ap_and_batch_match_pycocotools(batch):
    gts, preds = [b[0] for b in batch], [b[1] for b in batch]
    cg, cd = build_coco(gts, preds, 3)
    ref = coco_eval(cg, cd, list(range(1, len(gts) + 1)), COCO_IOU_THRESHOLDS)
    mine = dataset_ap(gts, preds)
    if ref == -1.0:
        assert np.isnan(mine)
    else:
        assert abs(mine - ref) <= 1e-9
    per_frame = frame_ap_batch(gts, preds, "coco")
    singles = [frame_ap(g, p) for g, p in zip(gts, preds, strict=True)]
    np.testing.assert_array_equal(per_frame, singles)


@pytest.fixture(scope="module")
def kitti_pairs():
    ds = read_kitti_tracking(KITTI)
    gts = [f.gt for f in ds.frames()]
    out = {}
    for name in ("rrc", "pointrcnn"):
        p = read_kitti_detections(KITTI, name, ds)
        out[name] = (gts, [d for s in ds for d in p.for_sequence(s)])
    return out


@pytest.mark.parametrize("name", ["rrc", "pointrcnn"])
def test_kitti_per_frame_ap_matches_pycocotools(kitti_pairs, name):
    gts, preds = kitti_pairs[name]
    rows = range(0, len(gts), 3)  # every third frame keeps the reference loop short
    mine = frame_ap_settings([gts[i] for i in rows], [preds[i] for i in rows], [0.7, 0.5, "coco"])
    worst = 0.0
    for s, thr in enumerate([0.7, 0.5, "coco"]):
        for j, i in enumerate(rows):
            ref = reference_frame_ap(gts[i], preds[i], 2, iou_thresholds(thr))
            worst = max(worst, abs(mine[s, j] - ref))
    assert worst <= 1e-9
    assert 0.3 < mine.mean() < 1.0  # real detectors: far from trivial either way


@pytest.mark.parametrize("name", ["rrc", "pointrcnn"])
def test_kitti_empty_frames_match_pycocotools(kitti_pairs, name):
    gts, preds = kitti_pairs[name]
    rows = [i for i, g in enumerate(gts) if g.num_evaluated == 0]
    assert len(rows) >= 10 and all(len(preds[i]) > 0 for i in rows)
    mine = frame_ap_settings([gts[i] for i in rows], [preds[i] for i in rows], [0.7, 0.5, "coco"])
    for s, thr in enumerate([0.7, 0.5, "coco"]):
        ref = [reference_frame_ap(gts[i], preds[i], 2, iou_thresholds(thr)) for i in rows]
        np.testing.assert_allclose(mine[s], ref, atol=1e-9, rtol=0)
    if name == "rrc":  # its boxes in DontCare regions are excused, mostly at every threshold
        assert (mine[1] == 1.0).sum() > len(rows) // 2


@pytest.mark.parametrize("name", ["rrc", "pointrcnn"])
def test_kitti_dataset_ap_matches_pycocotools(kitti_pairs, name):
    gts, preds = kitti_pairs[name]
    cg, cd = build_coco(gts, preds, 2)
    ids = list(range(1, len(gts) + 1))
    mine = dataset_ap_settings(gts, preds, [0.7, 0.5, "coco"])
    for s, thr in enumerate([0.7, 0.5, "coco"]):
        assert abs(mine[s] - coco_eval(cg, cd, ids, iou_thresholds(thr))) <= 1e-9
