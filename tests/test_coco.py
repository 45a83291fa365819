"""COCO video JSON / results JSON: round trips, pycocotools parity and validation errors."""

from __future__ import annotations

import contextlib
import copy
import io
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from coco_ref import coco_eval
from pycocotools.coco import COCO

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.metrics import COCO_IOU_THRESHOLDS, frame_ap
from edge_buffet.data.coco import (
    IMAGE_ID_TAG,
    coco_image_ids,
    read_coco_dataset,
    read_coco_results,
    write_coco_dataset,
    write_coco_results,
)
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

CLASSES = ClassList(("car", "pedestrian", "cyclist"), (3, 7, 12))


def _boxes(rng: np.random.Generator, n: int, size: float = 400.0) -> np.ndarray:
    """Random float32 xyxy boxes with awkward fractional coordinates."""
    xy = rng.uniform(0, size, (n, 2))
    wh = rng.uniform(1, size / 4, (n, 2))
    return np.concatenate([xy, xy + wh], axis=1).astype(np.float32)


def _gt(rng: np.random.Generator, n: int, n_ignore: int = 0, any_class: int = 0) -> GroundTruth:
    total = n + n_ignore + any_class
    labels = np.concatenate(
        [rng.integers(0, 3, n + n_ignore), np.full(any_class, ANY_CLASS)]
    ).astype(np.int64)
    ignore = np.arange(total) >= n
    tracks = np.where(ignore, -1, rng.integers(0, 1000, total))
    return GroundTruth(_boxes(rng, total), labels, ignore, tracks)


def _dataset(root: Path) -> Dataset:
    rng = np.random.default_rng(0)
    img = root / "images"
    seq1 = Sequence(
        "0001",
        10.0,
        (
            Frame(
                "0001",
                0,
                0.0,
                _gt(rng, 200, 2),  # many boxes: float32 exactness
                {"rgb": img / "0001/000000.png", "lidar": img / "lidar/0001/000000.png"},
                {"condition": "night", "n": 3},
            ),
            Frame(
                "0001",
                1,
                0.1031,  # not frame_index / fps
                _gt(rng, 3, 1, any_class=1),
                {"rgb": img / "0001/000001.png", "lidar": img / "lidar/0001/000001.png"},
            ),
            Frame("0001", 5, 0.5, GroundTruth.empty(), {"rgb": img / "0001/000005.png"}),
        ),
        width=1242,
        height=375,
    )
    seq2 = Sequence(
        "0002",
        30.0,
        (
            Frame("0002", 2, 2 / 30, _gt(rng, 4), {"rgb": img / "0002/a.png"}, {"day": True}),
            Frame("0002", 3, 3 / 30, _gt(rng, 1, any_class=2), {"rgb": img / "0002/b.png"}),
        ),
    )
    return Dataset(CLASSES, (seq1, seq2), source="test")


def _expand_any_class(gt: GroundTruth, num_classes: int) -> GroundTruth:
    """What an ANY_CLASS region reads back as: one ignore box per class, in place."""
    rows: list[tuple[np.ndarray, int, bool, int]] = []
    for box, label, ign, track in zip(gt.xyxy, gt.labels, gt.ignore, gt.track_ids, strict=True):
        for c in range(num_classes) if label == ANY_CLASS else [int(label)]:
            rows.append((box, c, bool(ign), int(track)))
    if not rows:
        return GroundTruth.empty()
    return GroundTruth(
        np.stack([r[0] for r in rows]),
        np.array([r[1] for r in rows]),
        np.array([r[2] for r in rows]),
        np.array([r[3] for r in rows]),
    )


def _predictions(dataset: Dataset, seed: int = 1) -> PredictionSet:
    rng = np.random.default_rng(seed)
    per: dict[str, tuple[Detections, ...]] = {}
    for seq in dataset.sequences:
        dets = []
        for i, frame in enumerate(seq.frames):
            if i == 2:
                dets.append(Detections.empty())
                continue
            # jittered ground truth (true positives at various IoUs, detections in ignore
            # and all-class regions) plus false positives
            gt = frame.gt
            near = gt.xyxy + rng.normal(0, 4, (len(gt), 4)).astype(np.float32)
            near = np.concatenate(
                [np.minimum(near[:, :2], near[:, 2:]), np.maximum(near[:, :2], near[:, 2:])], 1
            )
            boxes = np.concatenate([near, _boxes(rng, 5)]).astype(np.float32)
            own = np.where(gt.labels == ANY_CLASS, rng.integers(0, 3, len(gt)), gt.labels)
            labels = np.concatenate([own, rng.integers(0, 3, 5)])
            scores = rng.uniform(0.01, 1, len(boxes)).astype(np.float32)
            dets.append(Detections(boxes, scores, labels))
        per[seq.name] = tuple(dets)
    return PredictionSet("det", "rgb", per)


# --------------------------------------------------------------------------- round trips


def test_dataset_round_trip(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    out = tmp_path / "gt.json"
    write_coco_dataset(ds, out)
    back = read_coco_dataset(out)

    assert back.classes == CLASSES
    assert back.source == f"coco:{out}"
    assert [s.name for s in back] == ["0001", "0002"]
    image_id = 0
    for seq, got in zip(ds.sequences, back.sequences, strict=True):
        assert (got.fps, got.width, got.height) == (seq.fps, seq.width, seq.height)
        assert [f.index for f in got] == [f.index for f in seq]
        for frame, new in zip(seq.frames, got.frames, strict=True):
            image_id += 1
            assert new.sequence == seq.name
            assert new.timestamp == frame.timestamp
            assert dict(new.image_paths) == dict(frame.image_paths)
            assert dict(new.tags) == {**frame.tags, IMAGE_ID_TAG: image_id}
            assert new.gt == _expand_any_class(frame.gt, len(CLASSES))
            assert new.gt.xyxy.dtype == np.float32
    # the ANY_CLASS region of 0001/1 came back as one ignore box per class
    gt = back.sequences[0].frames[1].gt
    assert gt.labels[-3:].tolist() == [0, 1, 2] and gt.ignore[-3:].all()
    assert (gt.labels != ANY_CLASS).all()

    # the written file is plain COCO: ignore boxes are crowd, ids are the class ids
    doc = json.loads(out.read_text())
    assert [c["id"] for c in doc["categories"]] == [3, 7, 12]
    assert [im["id"] for im in doc["images"]] == [1, 2, 3, 4, 5]
    assert doc["images"][0]["file_name"] == "images/0001/000000.png"
    assert doc["images"][0]["modalities"] == {"lidar": "images/lidar/0001/000000.png"}
    assert {a["iscrowd"] for a in doc["annotations"]} == {0, 1}
    assert all(a["area"] == a["bbox"][2] * a["bbox"][3] for a in doc["annotations"])

    # a second trip is the identity, image ids included
    write_coco_dataset(back, tmp_path / "gt2.json")
    again = read_coco_dataset(tmp_path / "gt2.json")
    assert again.sequences == back.sequences
    first, second = json.loads(out.read_text()), json.loads((tmp_path / "gt2.json").read_text())
    assert {k: v for k, v in first.items() if k != "info"} == {
        k: v for k, v in second.items() if k != "info"
    }


def test_read_foreign_file_ids_order_defaults(tmp_path: Path) -> None:
    """Arbitrary ids, out-of-order frames, missing optional keys; ids survive a rewrite."""
    doc = {
        "categories": [{"id": 7, "name": "person"}, {"id": 3, "name": "car"}],
        "videos": [{"id": 40, "name": "b", "fps": 4}, {"id": 9, "name": "a", "fps": 2.0}],
        "images": [
            {
                "id": 501,
                "video_id": 9,
                "frame_index": 8,
                "file_name": "a/8.jpg",
                "width": 64,
                "height": 48,
            },
            {
                "id": 77,
                "video_id": 9,
                "frame_index": 2,
                "file_name": "a/2.jpg",
                "width": 64,
                "height": 48,
            },
            {"id": 5, "video_id": 40, "frame_index": 0, "file_name": "b/0.jpg", "timestamp": 7.25},
        ],
        "annotations": [
            {"id": 10, "image_id": 501, "category_id": 3, "bbox": [1.5, 2, 10, 20], "track_id": 4},
            {"id": 11, "image_id": 501, "category_id": 7, "bbox": [0, 0, 5, 5], "ignore": 1},
            {
                "id": 12,
                "image_id": 77,
                "category_id": 7,
                "bbox": [3, 3, 0, 0],
                "iscrowd": 1,
                "area": 0,
            },
        ],
    }
    src = tmp_path / "src.json"
    src.write_text(json.dumps(doc))
    ds = read_coco_dataset(src, image_root=tmp_path / "frames")
    assert ds.classes.names == ("person", "car") and ds.classes.ids == (7, 3)
    a, b = ds.sequence("a"), ds.sequence("b")
    assert [s.name for s in ds] == ["b", "a"]
    assert [f.index for f in a] == [2, 8]
    assert [f.timestamp for f in a] == [1.0, 4.0]  # frame_index / fps
    assert b.frames[0].timestamp == 7.25
    assert (a.width, a.height, b.width, b.height) == (64, 48, None, None)
    assert a.frames[0].image_paths == {"rgb": tmp_path / "frames" / "a/2.jpg"}
    f8 = a.frames[1]
    assert f8.gt.xyxy.tolist() == [[1.5, 2, 11.5, 22], [0, 0, 5, 5]]
    assert f8.gt.labels.tolist() == [1, 0]
    assert f8.gt.ignore.tolist() == [False, True]
    assert f8.gt.track_ids.tolist() == [4, -1]
    assert a.frames[0].gt.ignore.tolist() == [True]
    assert len(b.frames[0].gt) == 0
    assert coco_image_ids(ds) == {("b", 0): 5, ("a", 2): 77, ("a", 8): 501}

    out = tmp_path / "out.json"
    write_coco_dataset(ds, out, image_root=tmp_path / "frames")
    written = json.loads(out.read_text())
    assert [im["id"] for im in written["images"]] == [5, 77, 501]
    assert [im["file_name"] for im in written["images"]] == ["b/0.jpg", "a/2.jpg", "a/8.jpg"]
    assert read_coco_dataset(out, image_root=tmp_path / "frames").sequences == ds.sequences


def test_paths_outside_image_root_are_absolute(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    write_coco_dataset(ds, out_dir / "gt.json", image_root=tmp_path / "images" / "0001")
    doc = json.loads((out_dir / "gt.json").read_text())
    assert doc["images"][0]["file_name"] == "000000.png"
    assert doc["images"][3]["file_name"] == (tmp_path / "images/0002/a.png").as_posix()
    back = read_coco_dataset(out_dir / "gt.json", image_root=tmp_path / "images" / "0001")
    assert [dict(f.image_paths) for f in back.frames()] == [
        dict(f.image_paths) for f in ds.frames()
    ]


def test_results_round_trip(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    preds = _predictions(ds)
    write_coco_results(ds, preds, tmp_path / "res.json")
    got = read_coco_results(tmp_path / "res.json", ds, "det2", modality="lidar")
    assert (got.detector, got.modality) == ("det2", "lidar")
    for seq in ds.sequences:
        assert len(got.for_sequence(seq)) == len(seq)
        for a, b in zip(preds.for_sequence(seq), got.for_sequence(seq), strict=True):
            assert a == b
    assert len(got.per_sequence["0001"][2]) == 0
    items = json.loads((tmp_path / "res.json").read_text())
    assert {r["category_id"] for r in items} <= {3, 7, 12}

    # against a dataset read from COCO, the image ids are the file's ids
    write_coco_dataset(ds, tmp_path / "gt.json")
    doc = json.loads((tmp_path / "gt.json").read_text())
    for im in doc["images"]:
        im["id"] += 1000
    for ann in doc["annotations"]:
        ann["image_id"] += 1000
    (tmp_path / "gt.json").write_text(json.dumps(doc))
    back = read_coco_dataset(tmp_path / "gt.json")
    write_coco_results(back, preds, tmp_path / "res2.json")
    items2 = json.loads((tmp_path / "res2.json").read_text())
    assert [r["image_id"] for r in items2] == [r["image_id"] + 1000 for r in items]
    got2 = read_coco_results(tmp_path / "res2.json", back, "det")
    assert all(
        a == b
        for s in ds.sequences
        for a, b in zip(preds.for_sequence(s), got2.for_sequence(s), strict=True)
    )


def test_pycocotools_reads_files_and_agrees_on_ap(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    preds = _predictions(ds)
    write_coco_dataset(ds, tmp_path / "gt.json")
    write_coco_results(ds, preds, tmp_path / "res.json")
    back = read_coco_dataset(tmp_path / "gt.json")
    with contextlib.redirect_stdout(io.StringIO()):
        cg = COCO(str(tmp_path / "gt.json"))
        cd = cg.loadRes(str(tmp_path / "res.json"))
    assert sorted(cg.getImgIds()) == [1, 2, 3, 4, 5]
    assert sorted(cg.getCatIds()) == [3, 7, 12]

    ids = coco_image_ids(ds)
    checked = 0
    for seq, seq_back in zip(ds.sequences, back.sequences, strict=True):
        for frame, frame_back, pred in zip(
            seq.frames, seq_back.frames, preds.for_sequence(seq), strict=True
        ):
            if frame.gt.num_evaluated == 0:
                continue
            ref = coco_eval(cg, cd, [ids[(seq.name, frame.index)]], COCO_IOU_THRESHOLDS)
            # the original ground truth (ANY_CLASS regions) and the one read back
            # (per-class crowd boxes) both score what COCOeval scores
            assert frame_ap(frame.gt, pred) == pytest.approx(ref, abs=1e-9)
            assert frame_ap(frame_back.gt, pred) == pytest.approx(ref, abs=1e-9)
            checked += 1
    assert checked == 4


# --------------------------------------------------------------------------- write errors


def test_write_errors_leave_no_file(tmp_path: Path) -> None:
    ds = _dataset(tmp_path)
    out = tmp_path / "gt.json"
    out.write_text("old")
    f0 = ds.sequences[1].frames[0]
    bad_frame = Frame(f0.sequence, f0.index, f0.timestamp, f0.gt, f0.image_paths, {"x": object()})
    bad = Dataset(
        CLASSES,
        (ds.sequences[0], Sequence("0002", 30.0, (bad_frame, *ds.sequences[1].frames[1:]))),
    )
    with pytest.raises(InputError, match=r"gt\.json: frame 0002/2: tags: not JSON-serializable"):
        write_coco_dataset(bad, out)
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gt.json"]

    few = Dataset(ClassList(("car",)), ds.sequences)
    with pytest.raises(InputError, match=r"gt\.json: frame 0001/0: ground-truth label \d"):
        write_coco_dataset(few, out)
    twice = Dataset(CLASSES, (ds.sequences[0], ds.sequences[0]))
    with pytest.raises(InputError, match="two sequences are named '0001'"):
        write_coco_dataset(twice, out)
    with pytest.raises(InputError, match="output directory does not exist"):
        write_coco_dataset(ds, tmp_path / "nope" / "gt.json")
    short = PredictionSet("det", "rgb", {"0001": (Detections.empty(),), "0002": ()})
    with pytest.raises(InputError, match="predictions for the 3 frames"):
        write_coco_results(ds, short, tmp_path / "res.json")
    assert out.read_text() == "old"


def test_numpy_tags_are_written_as_plain_json(tmp_path: Path) -> None:
    f = Frame("s", 0, 0.0, GroundTruth.empty(), {}, {"n": np.int64(3), "v": np.float32(0.5)})
    ds = Dataset(CLASSES, (Sequence("s", 5.0, (f,)),))
    write_coco_dataset(ds, tmp_path / "gt.json")
    back = read_coco_dataset(tmp_path / "gt.json")
    frame = back.sequences[0].frames[0]
    assert dict(frame.tags) == {"n": 3, "v": 0.5, IMAGE_ID_TAG: 1}
    assert frame.image_paths == {}


# --------------------------------------------------------------------------- read errors


def _base_doc() -> dict[str, Any]:
    return {
        "info": {"description": "tiny"},
        "categories": [{"id": 3, "name": "car"}, {"id": 7, "name": "pedestrian"}],
        "videos": [{"id": 1, "name": "seq", "fps": 10}],
        "images": [
            {"id": 1, "video_id": 1, "frame_index": 0, "file_name": "a.png"},
            {"id": 2, "video_id": 1, "frame_index": 1, "file_name": "b.png"},
        ],
        "annotations": [
            {
                "id": 1,
                "image_id": 1,
                "category_id": 3,
                "bbox": [1, 2, 3, 4],
                "area": 12,
                "iscrowd": 0,
            }
        ],
    }


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """A mutation setting ``doc[a][0][b] = value`` for ``path`` ``"a.0.b"``."""

    def mutate(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = doc
        for p in parents:
            node = node[int(p)] if p.isdigit() else node[p]
        node[int(last) if last.isdigit() else last] = value

    return mutate


def _delete(path: str) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = doc
        for p in parents:
            node = node[int(p)] if p.isdigit() else node[p]
        del node[last]

    return mutate


def _rename_key(old: str, new: str) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        doc[new] = doc.pop(old)

    return mutate


def _rename_key_in(table: str, old: str, new: str) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        item = doc[table][0]
        item[new] = item.pop(old)

    return mutate


def _dup(table: str, **change: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(doc: dict[str, Any]) -> None:
        doc[table].append({**copy.deepcopy(doc[table][0]), **change})

    return mutate


NAN = float("nan")
INF = float("inf")

DATASET_ERRORS: list[tuple[str, Callable[[dict[str, Any]], None], str]] = [
    ("no categories", _delete("categories"), "top level: missing key 'categories'"),
    ("key typo", _rename_key("annotations", "annotation"), "did you mean 'annotation'"),
    ("info not a dict", _set("info", [1]), "info: must be a JSON object"),
    ("no classes", _set("categories", []), "categories: is empty"),
    ("category not a dict", _set("categories.0", 3), "categories[0]: must be a JSON object"),
    ("dup category id", _dup("categories", name="bus"), "categories[2]: duplicate category id 3"),
    ("dup category name", _dup("categories", id=9), "categories[2]: duplicate category name 'car'"),
    ("category name", _set("categories.0.name", 5), "categories[0]: name must be a string"),
    ("category id", _set("categories.0.id", "3"), "categories[0]: id must be an integer"),
    ("videos not a list", _set("videos", {}), "videos: must be a JSON list"),
    ("no fps", _delete("videos.0.fps"), "videos[0]: missing key 'fps'"),
    ("zero fps", _set("videos.0.fps", 0), "videos[0]: fps must be positive"),
    ("nan fps", _set("videos.0.fps", NAN), "videos[0]: fps must be finite"),
    ("fps string", _set("videos.0.fps", "10"), "videos[0]: fps must be a number"),
    ("dup video id", _dup("videos", name="other"), "videos[1]: duplicate video id 1"),
    ("dup video name", _dup("videos", id=2), "videos[1]: duplicate video name 'seq'"),
    ("video width", _set("videos.0.width", -5), "videos[0]: width must be positive"),
    (
        "unknown video",
        _set("images.0.video_id", 9),
        "images[0]: video_id 9 is not the id of any video (ids: 1)",
    ),
    ("video by name", _set("images.0.video_id", "seq"), "the video named 'seq' has id 1"),
    ("video typo", _set("images.0.video_id", "sqe"), "did you mean video 'seq', id 1"),
    (
        "dup image id",
        _dup("images", frame_index=5),
        "images[2]: duplicate image id 1 (also images[0])",
    ),
    ("dup frame", _dup("images", id=3), "images[2]: video 'seq' already has frame_index 0"),
    (
        "frame index float",
        _set("images.1.frame_index", 1.5),
        "images[1]: frame_index must be an integer",
    ),
    (
        "frame index typo",
        _rename_key_in("images", "frame_index", "frame_idx"),
        "did you mean 'frame_idx'",
    ),
    ("no file name", _delete("images.0.file_name"), "images[0]: missing key 'file_name'"),
    ("timestamp inf", _set("images.0.timestamp", INF), "images[0]: timestamp must be finite"),
    ("tags", _set("images.0.tags", "night"), "images[0].tags: must be a JSON object"),
    (
        "modalities",
        _set("images.0.modalities", ["x"]),
        "images[0].modalities: must be a JSON object",
    ),
    ("modality rgb", _set("images.0.modalities", {"rgb": "x.png"}), "must not name 'rgb'"),
    (
        "modality path",
        _set("images.0.modalities", {"lidar": 3}),
        "modalities['lidar'] must be a string",
    ),
    (
        "unknown image",
        _set("annotations.0.image_id", 99),
        "annotations[0]: image_id 99 is not the id of any image (ids: 1, 2)",
    ),
    (
        "unknown category",
        _set("annotations.0.category_id", 5),
        "category_id 5 is not the id of any category (ids: 3, 7)",
    ),
    (
        "category typo",
        _set("annotations.0.category_id", "cra"),
        "did you mean category 'car', id 3",
    ),
    (
        "negative width",
        _set("annotations.0.bbox", [1, 2, -3, 4]),
        "annotations[0]: bbox has negative width",
    ),
    (
        "negative height",
        _set("annotations.0.bbox", [1, 2, 3, -4]),
        "annotations[0]: bbox has negative height",
    ),
    (
        "nan bbox",
        _set("annotations.0.bbox", [NAN, 2, 3, 4]),
        "annotations[0]: bbox[0] must be finite",
    ),
    (
        "inf bbox",
        _set("annotations.0.bbox", [1, 2, INF, 4]),
        "annotations[0]: bbox[2] must be finite",
    ),
    ("huge bbox", _set("annotations.0.bbox", [1, 2, 1e300, 4]), "out of the float32 range"),
    (
        "short bbox",
        _set("annotations.0.bbox", [1, 2, 3]),
        "bbox must be a list [x, y, width, height]",
    ),
    ("string bbox", _set("annotations.0.bbox", ["1", 2, 3, 4]), "bbox[0] must be a number"),
    ("no bbox", _delete("annotations.0.bbox"), "annotations[0]: missing key 'bbox'"),
    ("dup annotation", _dup("annotations"), "annotations[1]: duplicate annotation id 1"),
    ("iscrowd", _set("annotations.0.iscrowd", 2), "annotations[0]: iscrowd must be 0 or 1"),
    ("area nan", _set("annotations.0.area", NAN), "annotations[0]: area must be finite"),
    (
        "track id",
        _set("annotations.0.track_id", 1.5),
        "annotations[0]: track_id must be an integer",
    ),
]


def _check_error(err: pytest.ExceptionInfo[InputError], path: Path, expected: str) -> None:
    message = str(err.value)
    assert message.startswith(f"{path}:")
    assert expected in message
    assert "\n" not in message


def test_base_doc_is_valid(tmp_path: Path) -> None:
    (tmp_path / "data.json").write_text(json.dumps(_base_doc()))
    ds = read_coco_dataset(tmp_path / "data.json")
    assert ds.num_frames == 2 and len(ds.sequences[0].frames[0].gt) == 1


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [pytest.param(m, e, id=i) for i, m, e in DATASET_ERRORS],
)
def test_dataset_errors(
    tmp_path: Path, mutate: Callable[[dict[str, Any]], None], expected: str
) -> None:
    doc = _base_doc()
    mutate(doc)
    path = tmp_path / "data.json"
    path.write_text(json.dumps(doc))  # allow_nan: NaN/Infinity tokens, as some tools write
    with pytest.raises(InputError) as err:
        read_coco_dataset(path)
    _check_error(err, path, expected)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"categories": [', "data.json:1: not valid JSON"),
        ("[]", "must hold a JSON object"),
        ("", "not valid JSON"),
    ],
)
def test_dataset_file_errors(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "data.json"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        read_coco_dataset(path)
    _check_error(err, path, expected)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"data\.json: file not found"):
        read_coco_dataset(tmp_path / "data.json")


def _result(**change: Any) -> list[dict[str, Any]]:
    return [{"image_id": 1, "category_id": 3, "bbox": [1, 2, 3, 4], "score": 0.9, **change}]


RESULT_ERRORS: list[tuple[str, Any, str]] = [
    ("score string", _result(score="0.9"), "results[0]: score must be a number"),
    ("score nan", _result(score=NAN), "results[0]: score must be finite"),
    ("score bool", _result(score=True), "results[0]: score must be a number"),
    ("no score", [{"image_id": 1, "category_id": 3, "bbox": [1, 2, 3, 4]}], "missing key 'score'"),
    ("unknown image", _result(image_id=5), "image_id 5 is not the id of any image of the dataset"),
    ("unknown category", _result(category_id=4), "category_id 4 is not the id of any category"),
    ("category name", _result(category_id="car"), "the category named 'car' has id 3"),
    ("negative width", _result(bbox=[1, 2, -1, 4]), "results[0]: bbox has negative width"),
    ("item not a dict", [3], "results[0]: must be a JSON object"),
    ("not a list", _base_doc(), "must hold a JSON list of results"),
]


@pytest.mark.parametrize(
    ("results", "expected"), [pytest.param(r, e, id=i) for i, r, e in RESULT_ERRORS]
)
def test_results_errors(tmp_path: Path, results: Any, expected: str) -> None:
    (tmp_path / "data.json").write_text(json.dumps(_base_doc()))
    ds = read_coco_dataset(tmp_path / "data.json")
    path = tmp_path / "results.json"
    path.write_text(json.dumps(results))
    with pytest.raises(InputError) as err:
        read_coco_results(path, ds, "det")
    _check_error(err, path, expected)


def test_results_malformed_json(tmp_path: Path) -> None:
    (tmp_path / "data.json").write_text(json.dumps(_base_doc()))
    ds = read_coco_dataset(tmp_path / "data.json")
    path = tmp_path / "results.json"
    path.write_text('[{"image_id": 1,\n "score": }]')
    with pytest.raises(InputError, match=r"results\.json:2: not valid JSON"):
        read_coco_results(path, ds, "det")


def test_float32_boxes_survive_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 500
    x1 = (10.0 ** rng.uniform(-6, 6, (n, 2)) * rng.uniform(0, 1, (n, 2))).astype(np.float32)
    x2 = (x1 + 10.0 ** rng.uniform(-6, 7, (n, 2))).astype(np.float32)
    boxes = np.concatenate([x1, np.maximum(x1, x2)], axis=1)
    boxes[0] = [0.0, 0.0, 0.0, 0.0]
    boxes[1] = [1e-30, 3.0, 1e30, 3.0]
    gt = GroundTruth(boxes, rng.integers(0, 3, n))
    dets = Detections(boxes, rng.uniform(0, 1, n).astype(np.float32), rng.integers(0, 3, n))
    ds = Dataset(CLASSES, (Sequence("s", 1.0, (Frame("s", 0, 0.0, gt),)),))
    write_coco_dataset(ds, tmp_path / "gt.json")
    write_coco_results(ds, PredictionSet("d", "rgb", {"s": (dets,)}), tmp_path / "res.json")
    back = read_coco_dataset(tmp_path / "gt.json")
    assert np.array_equal(back.sequences[0].frames[0].gt.xyxy, boxes)
    got = read_coco_results(tmp_path / "res.json", back, "d")
    assert got.per_sequence["s"][0] == dets
