import numpy as np
import pytest

from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.stream.extrapolate import (
    MAX_HORIZON,
    check_extrapolation,
    constant_velocity,
    extrapolate,
    match_boxes,
)


def _det(boxes, labels=None, scores=None):
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    return Detections(
        boxes,
        np.full(n, 0.9, np.float32) if scores is None else scores,
        np.zeros(n, np.int64) if labels is None else labels,
    )


def test_boxes_move_and_grow_at_their_own_rate():
    older = _det([[10, 20, 30, 40], [100, 100, 120, 130]])
    newer = _det([[104, 98, 126, 134], [16, 20, 36, 40]])  # listed in another order
    out = constant_velocity(older, 2, newer, 4, 7)
    # per frame: box B moves (2, -1, 3, 2), box A moves (3, 0, 3, 0); 3 frames ahead
    np.testing.assert_allclose(out.xyxy, [[110, 95, 135, 140], [25, 20, 45, 40]])
    np.testing.assert_array_equal(out.scores, newer.scores)


def test_unmatched_boxes_and_other_classes_are_held():
    older = _det([[10, 10, 30, 30]], labels=np.array([1]))
    newer = _det([[14, 10, 34, 30], [200, 0, 220, 20]], labels=np.array([0, 0]))
    out = constant_velocity(older, 0, newer, 1, 3)
    np.testing.assert_array_equal(out.xyxy, newer.xyxy)  # the only candidate is another class
    assert match_boxes(older, newer).tolist() == [-1, -1]


def test_low_overlap_is_no_match_and_greedy_takes_the_best():
    older = _det([[0, 0, 10, 10], [50, 0, 60, 10]])
    newer = _det([[1, 0, 11, 10], [90, 0, 100, 10]])
    assert match_boxes(older, newer).tolist() == [0, -1]


def test_hold_cases_return_the_latest_prediction():
    newer = _det([[5, 5, 15, 15]])
    assert constant_velocity(None, 0, newer, 3, 5) is newer
    assert constant_velocity(_det([[0, 5, 10, 15]]), 3, newer, 3, 5) is newer  # no time passed
    assert constant_velocity(_det([[0, 5, 10, 15]]), 1, newer, 3, 3) is newer  # not ahead
    assert extrapolate("hold", _det([[0, 5, 10, 15]]), 1, newer, 3, 9) is newer
    assert len(constant_velocity(_det([[0, 5, 10, 15]]), 1, Detections.empty(), 3, 5)) == 0


def test_clipping_dropping_and_horizon():
    older = _det([[0, 0, 20, 20], [50, 50, 60, 60]])
    newer = _det([[10, 0, 30, 20], [52, 52, 58, 58]])  # moves right; shrinks 2 px a side
    out = constant_velocity(older, 0, newer, 1, 3, image_size=(40, 30))
    np.testing.assert_allclose(out.xyxy, [[30, 0, 40, 20]])  # clipped; the other shrank away
    far = constant_velocity(older[:1], 0, newer[:1], 1, 1 + 100)
    np.testing.assert_allclose(far.xyxy, [[10 + 10 * MAX_HORIZON, 0, 30 + 10 * MAX_HORIZON, 20]])
    gone = constant_velocity(older[:1], 0, newer[:1], 1, 5, image_size=(40, 30))
    assert len(gone) == 0  # left the image


def test_unknown_extrapolation_is_a_clear_error():
    with pytest.raises(InputError, match=r"unknown extrapolation 'constant'.*constant-velocity"):
        check_extrapolation("constant")
    with pytest.raises(InputError, match="hold, constant-velocity"):
        extrapolate("linear", None, 0, _det([[0, 0, 1, 1]]), 1, 2)


def test_held_boxes_are_left_as_they_are():
    older = _det([[0, 0, 20, 20]])
    newer = _det([[10, 0, 30, 20], [35, 0, 60, 20]])  # the second has no match: held
    out = constant_velocity(older, 0, newer, 1, 2, image_size=(40, 30))
    np.testing.assert_allclose(out.xyxy, [[20, 0, 40, 20], [35, 0, 60, 20]])
