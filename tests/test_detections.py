import numpy as np
import pytest

from edge_buffet import ANY_CLASS, ClassList, Detections, GroundTruth
from edge_buffet.core.detections import box_iou
from edge_buffet.core.errors import InputError


def test_detections_types_and_len():
    d = Detections([[0, 0, 10, 10], [5, 5, 6, 8]], [0.9, 0.1], [0, 2])
    assert len(d) == 2
    assert d.xyxy.dtype == np.float32 and d.xyxy.shape == (2, 4)
    assert d.scores.dtype == np.float32 and d.labels.dtype == np.int64
    np.testing.assert_allclose(d.area, [100.0, 3.0])


def test_detections_empty_and_mask():
    e = Detections.empty()
    assert len(e) == 0 and e.xyxy.shape == (0, 4)
    d = Detections([[0, 0, 10, 10], [5, 5, 6, 8], [1, 1, 2, 2]], [0.9, 0.1, 0.5], [0, 2, 1])
    kept = d[d.scores > 0.3]
    assert len(kept) == 2
    assert kept.labels.tolist() == [0, 1]
    assert d[1].scores.tolist() == pytest.approx([0.1])
    assert d[np.zeros(3, bool)] == Detections.empty()


@pytest.mark.parametrize(
    ("boxes", "scores", "labels", "message"),
    [
        ([[0, 0, 1]], [0.5], [0], "shape"),
        ([[0, 0, 1, 1]], [0.5, 0.2], [0], "scores must have shape"),
        ([[0, 0, 1, 1]], [0.5], [0, 1], "labels must have shape"),
        ([[0, 0, np.nan, 1]], [0.5], [0], "not finite"),
        ([[0, 0, np.inf, 1]], [0.5], [0], "not finite"),
        ([[5, 0, 1, 1]], [0.5], [0], "x2<x1"),
        ([[0, 5, 1, 1]], [0.5], [0], "y2<y1"),
        ([[0, 0, 1, 1]], [np.nan], [0], "scores must be finite"),
        ([[0, 0, 1, 1]], [0.5], [-1], "labels must be >= 0"),
        ([[0, 0, 1, 1]], [0.5], [0.5], "integers"),
    ],
)
def test_detections_validation(boxes, scores, labels, message):
    with pytest.raises(ValueError, match=message):
        Detections(boxes, scores, labels)


def test_ground_truth_defaults_and_any_class():
    g = GroundTruth([[0, 0, 2, 2], [1, 1, 3, 3]], [0, ANY_CLASS], [False, True])
    assert g.track_ids.tolist() == [-1, -1]
    assert g.num_evaluated == 1
    assert GroundTruth([[0, 0, 1, 1]], [1]).ignore.tolist() == [False]
    with pytest.raises(ValueError, match="must be marked ignore"):
        GroundTruth([[0, 0, 1, 1]], [ANY_CLASS], [False])
    with pytest.raises(ValueError, match="ignore must have shape"):
        GroundTruth([[0, 0, 1, 1]], [0], [True, False])


def test_box_iou_hand_computed():
    a = [[0, 0, 10, 10]]
    b = [[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10], [0, 0, 10, 5]]
    np.testing.assert_allclose(box_iou(a, b), [[50 / 150, 0.0, 1.0, 0.5]])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 4)


def test_class_list():
    c = ClassList(("car", "pedestrian"), (3, 7))
    assert c.label("pedestrian") == 1 and c.name(0) == "car"
    assert c.label_of_id(7) == 1
    assert ClassList.from_json(c.to_json()) == c
    assert ClassList.of(["a", "b"]).ids == (1, 2)
    with pytest.raises(InputError, match="did you mean 'pedestrian'"):
        c.label("pedestrain")
    with pytest.raises(InputError, match="duplicate"):
        ClassList(("a", "a"))
    with pytest.raises(InputError, match="category id 5"):
        c.label_of_id(5)
