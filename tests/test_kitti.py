from pathlib import Path

import numpy as np
import pytest

from edge_buffet import ANY_CLASS
from edge_buffet.core.errors import InputError
from edge_buffet.data.kitti import (
    KITTI_CLASSES,
    kitti_detectors,
    read_kitti_detections,
    read_kitti_tracking,
    read_seqmap,
)

KITTI = Path(__file__).parent / "data" / "kitti-tracking"


@pytest.fixture(scope="module")
def dataset():
    return read_kitti_tracking(KITTI)


def test_frame_counts_equal_seqmap(dataset):
    seqmap = read_seqmap(KITTI)
    assert seqmap == {"0001": 447, "0003": 144}
    assert {s.name: len(s) for s in dataset} == seqmap
    assert dataset.num_frames == 591
    seq = dataset.sequence("0001")
    assert [f.index for f in seq] == list(range(447))
    assert seq.fps == 10.0 and seq[15].timestamp == pytest.approx(1.5)


def test_class_mapping_follows_kitti_evaluation(dataset):
    # count label lines by type in the raw file and compare with what the reader made
    lines = [line.split() for line in (KITTI / "label_02" / "0001.txt").read_text().splitlines()]
    by_type = {}
    for f in lines:
        by_type[f[2]] = by_type.get(f[2], 0) + 1
    boxes = [f.gt for f in dataset.sequence("0001")]
    labels = np.concatenate([g.labels for g in boxes])
    ignore = np.concatenate([g.ignore for g in boxes])
    car, ped = KITTI_CLASSES.label("car"), KITTI_CLASSES.label("pedestrian")
    assert int(((labels == car) & ~ignore).sum()) == by_type["Car"]
    assert int(((labels == car) & ignore).sum()) == by_type.get("Van", 0)
    assert int(((labels == ped) & ~ignore).sum()) == by_type.get("Pedestrian", 0)
    assert int((labels == ANY_CLASS).sum()) == by_type["DontCare"]
    assert (ignore[labels == ANY_CLASS]).all()
    dropped = sum(by_type.get(t, 0) for t in ("Truck", "Cyclist", "Tram", "Misc", "Person"))
    assert len(labels) == len(lines) - dropped


def test_frames_without_labels_exist_with_empty_gt(dataset):
    seq = dataset.sequence("0003")
    labelled = {
        int(line.split()[0]) for line in (KITTI / "label_02" / "0003.txt").read_text().splitlines()
    }
    empty = [f.index for f in seq if len(f.gt) == 0]
    assert set(empty) == set(range(len(seq))) - labelled


def test_first_label_values(dataset):
    first = (KITTI / "label_02" / "0001.txt").read_text().splitlines()[0].split()
    g = dataset.sequence("0001")[int(first[0])].gt
    np.testing.assert_allclose(g.xyxy[0], [float(v) for v in first[6:10]], rtol=1e-6)


def test_images_are_found_where_they_exist(dataset):
    seq = dataset.sequence("0001")
    with_images = [f.index for f in seq if f.has_image("rgb")]
    assert with_images == [10, 15, 20]
    img = seq[10].image("rgb")
    assert img.shape == (375, 1242, 3) and img.dtype == np.uint8
    assert (seq.width, seq.height) == (1242, 375)
    with pytest.raises(InputError, match="has no 'rgb' image"):
        seq[11].image("rgb")


def test_recorded_detections(dataset):
    assert kitti_detectors(KITTI) == ["pointrcnn", "rrc"]
    rrc = read_kitti_detections(KITTI, "rrc", dataset)
    lidar = read_kitti_detections(KITTI, "pointrcnn", dataset)
    assert (rrc.modality, lidar.modality) == ("rgb", "lidar")
    for name, preds in (("rrc", rrc), ("pointrcnn", lidar)):
        for seq in dataset:
            n_lines = sum(
                len((KITTI / "detections" / name / c / f"{seq.name}.txt").read_text().split())
                for c in ("Car", "Pedestrian")
            )
            assert sum(len(d) for d in preds.for_sequence(seq)) == n_lines
    first = (KITTI / "detections/rrc/Car/0001.txt").read_text().splitlines()[0].split(",")
    d0 = rrc.for_sequence(dataset.sequence("0001"))[int(first[0])]
    assert KITTI_CLASSES.label("car") in d0.labels.tolist()
    np.testing.assert_allclose(d0.xyxy[0], [float(v) for v in first[1:5]], rtol=1e-6)


def _root(
    tmp_path: Path, label_lines: str, seqmap: str | None = "0000 empty 000000 000005\n"
) -> Path:
    (tmp_path / "label_02").mkdir()
    (tmp_path / "label_02" / "0000.txt").write_text(label_lines)
    if seqmap is not None:
        (tmp_path / "seqmap.txt").write_text(seqmap)
    return tmp_path


GOOD = "0 1 Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n3 -1 DontCare -1 -1 -10 0 0 5 5 -1 -1 -1 -10 -1 -1 -1\n"


def test_seqmap_is_optional(tmp_path):
    ds = read_kitti_tracking(_root(tmp_path, GOOD, seqmap=None))
    assert len(ds.sequence("0000")) == 4  # up to the last labelled frame


def test_sequence_selection_accepts_numbers(tmp_path):
    ds = read_kitti_tracking(_root(tmp_path, GOOD), sequences=["0"])
    assert [s.name for s in ds] == ["0000"]


#: every object type of the KITTI tracking training labels -> what the devkit makes of it
ALL_TYPES = {
    "Car": "car",
    "Van": "car ignore",
    "Truck": "dropped",
    "Pedestrian": "pedestrian",
    "Person_sitting": "pedestrian ignore",
    "Person": "dropped",
    "Cyclist": "dropped",
    "Tram": "dropped",
    "Misc": "dropped",
    "DontCare": "ignore for every class",
}


def test_every_tracking_label_type_is_read_as_the_devkit_does(tmp_path):
    # one box per type, all in frame 1, told apart by x1 (= 10 * position) and track id
    lines = [
        f"1 {i} {kind} 0 0 -1 {10 * i} 5 {10 * i + 8} 30 1 1 1 1 1 1 1\n"
        for i, kind in enumerate(ALL_TYPES)
    ]
    root = _root(tmp_path, "".join(lines), seqmap="0000 empty 000000 000003\n")
    seq = read_kitti_tracking(root).sequence("0000")
    assert len(seq) == 3 and len(seq[0].gt) == 0 and len(seq[2].gt) == 0
    gt = seq[1].gt
    names = {KITTI_CLASSES.label("car"): "car", KITTI_CLASSES.label("pedestrian"): "pedestrian"}
    got = {}
    for x1, label, ignore, track in zip(
        gt.xyxy[:, 0].tolist(),
        gt.labels.tolist(),
        gt.ignore.tolist(),
        gt.track_ids.tolist(),
        strict=True,
    ):
        kind = list(ALL_TYPES)[track]
        assert x1 == 10 * track
        if label == ANY_CLASS:
            assert ignore
            got[kind] = "ignore for every class"
        else:
            got[kind] = names[label] + (" ignore" if ignore else "")
    expected = {k: v for k, v in ALL_TYPES.items() if v != "dropped"}
    assert got == expected
    assert len(gt) == 5  # Car, Van, Pedestrian, Person_sitting, DontCare


@pytest.mark.parametrize(
    ("labels", "seqmap", "message"),
    [
        ("0 1 Car 0 0 -1 10 10 50\n", None, r"0000.txt:1: expected 17 fields"),
        (
            "0 1 Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n0 2 Person 0 0 -1 10 10 50\n",
            None,
            r"0000.txt:2: expected 17 fields",
        ),
        (
            "0 1 Persn 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n",
            None,
            r"0000.txt:1: unknown object type 'Persn' \(did you mean 'Person'\?\)",
        ),
        (
            "0 1 Carr 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n",
            None,
            r"unknown object type 'Carr' \(did you mean 'Car'\?\)",
        ),
        (
            "x 1 Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n",
            None,
            r"0000.txt:1: frame, track id or box is not a number",
        ),
        ("0 1 Car 0 0 -1 60 10 50 40 1 1 1 1 1 1 1\n", None, r"invalid box"),
        (
            "9 1 Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n",
            "0000 empty 000000 000005\n",
            r"frame 9 is beyond the 5 frames",
        ),
        (GOOD, "0000 empty 000000\n", r"seqmap.txt:1: expected 'SEQ empty START NFRAMES'"),
        (
            GOOD,
            "0001 empty 000000 000005\n",
            r"lists sequence 0001 but label_02/0001.txt is missing",
        ),
    ],
)
def test_label_errors_name_file_and_line(tmp_path, labels, seqmap, message):
    root = _root(tmp_path, labels, seqmap)
    with pytest.raises(InputError, match=message):
        read_kitti_tracking(root)


def test_detection_errors(tmp_path, dataset):
    root = _root(tmp_path, GOOD)
    ds = read_kitti_tracking(root)
    with pytest.raises(InputError, match="no recorded detector 'rrc'"):
        read_kitti_detections(root, "rrc", ds)
    (root / "detections" / "rrc" / "Car").mkdir(parents=True)
    with pytest.raises(InputError, match="no file for sequence 0000"):
        read_kitti_detections(root, "rrc", ds)
    path = root / "detections" / "rrc" / "Car" / "0000.txt"
    for text, message in [
        ("0,1,2,3\n", "0000.txt:1: 4 fields"),
        ("7,1,1,5,5,0.5\n", "frame 7 outside"),
        ("0,1,1,5,5,nan\n", "invalid box"),
        ("0,1,1,5,5,0.5\n0,2,1,1,5,5,0.5,1,1,1,1,1,1,1,1\n", "0000.txt:2: line format changes"),
        ("0,1,1,5,5,abc\n", "not a number"),
        # a PointRCNN line of another class's type, in the Car folder: said as such
        (
            "0,1,1,1,5,5,0.5,1,1,1,1,1,1,1,1\n",
            r"0000.txt:1: type 1 \(pedestrian\) in the folder for class car",
        ),
    ]:
        path.write_text(text)
        with pytest.raises(InputError, match=message):
            read_kitti_detections(root, "rrc", ds)
    path.write_text("0,1,1,5,5,0.5\n2,1,1,6,6,0.25\n")
    preds = read_kitti_detections(root, "rrc", ds).for_sequence(ds.sequence("0000"))
    assert [len(p) for p in preds] == [1, 0, 1, 0, 0]  # seqmap gives 5 frames
    np.testing.assert_allclose(preds[2].scores, [0.25])
