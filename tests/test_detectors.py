from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto
from onnx_models import fake_detector

from edge_buffet import ClassList, Detections
from edge_buffet.core.errors import InputError
from edge_buffet.data.kitti import KITTI_CLASSES, read_kitti_tracking
from edge_buffet.detectors import KINDS, build_detector, build_portfolio
from edge_buffet.detectors.base import Detector
from edge_buffet.detectors.hog import OpenCvHogDetector
from edge_buffet.detectors.onnx import OnnxDetector
from edge_buffet.detectors.portfolio import parse_portfolio
from edge_buffet.detectors.recorded import RecordedDetector
from edge_buffet.lab.build import build_from_kitti

KITTI = Path(__file__).parent / "data" / "kitti-tracking"


@pytest.fixture(scope="module")
def kitti_frames():
    seq = read_kitti_tracking(KITTI, ["0001"]).sequence("0001")
    return [f for f in seq if f.has_image("rgb")]


def test_hog_on_real_kitti_frames(kitti_frames):
    for setting in ("fast", "balanced"):
        det = OpenCvHogDetector("hog", KITTI_CLASSES, setting=setting)
        assert isinstance(det, Detector)
        for f in kitti_frames:
            d = det.detect(f)
            assert isinstance(d, Detections)
            assert (d.labels == KITTI_CLASSES.label("pedestrian")).all()
            assert (d.xyxy[:, 2] <= 1242 + 1).all() and (d.xyxy[:, 3] <= 375 + 1).all()
    with pytest.raises(InputError, match="unknown HOG setting 'quick'"):
        OpenCvHogDetector(setting="quick")
    with pytest.raises(InputError, match="none of the model's classes"):
        OpenCvHogDetector(classes=ClassList(("car",)))


def test_onnx_detector_uses_the_models_own_preprocessing(tmp_path):
    path = fake_detector(tmp_path / "fake.onnx", size=(64, 96), mean=0.5, std=0.25)
    det = OnnxDetector(path, classes=KITTI_CLASSES, score_threshold=-10.0)
    assert det.provider == "CPUExecutionProvider" and det.modality == "rgb"
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (128, 192, 3), dtype=np.uint8)  # twice the model's input size
    out = det.detect(frame)
    # boxes come back in frame pixels (x2), labels shifted by the offset and mapped by name
    np.testing.assert_allclose(out.xyxy, [[40, 40, 60, 120], [20, 20, 100, 80]])  # sorted by score
    assert out.labels.tolist() == [1, 0]
    import cv2

    small = cv2.resize(frame, (96, 64), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    expected = ((small / 255 - 0.5) / 0.25).mean()
    assert out.scores[1] == pytest.approx(expected, abs=1e-4)
    # score threshold and max detections
    assert len(OnnxDetector(path, score_threshold=0.5).detect(frame)) == 1  # only the 0.9 box
    assert len(OnnxDetector(path, max_detections=1, score_threshold=-10).detect(frame)) == 1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"meta": False}, "no edge_buffet metadata"),
        ({"channels": 1}, "does not take 3-channel nchw images"),
        ({"input_type": TensorProto.UINT8}, r"is tensor\(uint8\), metadata says float32"),
    ],
)
def test_onnx_detector_load_errors(tmp_path, kwargs, message):
    path = fake_detector(tmp_path / "bad.onnx", **kwargs)
    with pytest.raises(InputError, match=message):
        OnnxDetector(path)


def test_onnx_detector_missing_and_garbage(tmp_path):
    with pytest.raises(InputError, match="ONNX model not found"):
        OnnxDetector(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01 not onnx")
    with pytest.raises(InputError, match="cannot load ONNX model"):
        OnnxDetector(junk)


def test_recorded_detector_replays_the_table():
    table = build_from_kitti(KITTI, ["0003"], max_age=0)
    det = RecordedDetector(table, "rrc")
    seq = read_kitti_tracking(KITTI, ["0003"]).sequence("0003")
    assert det.detect(seq[7]) == table.prediction("rrc", 7)
    assert det.modality == "rgb" and det.classes == table.classes
    with pytest.raises(InputError, match="needs a dataset frame"):
        det.detect(np.zeros((10, 10, 3), np.uint8))


def test_portfolio_builds_every_kind(tmp_path):
    model = fake_detector(tmp_path / "fake.onnx")
    doc = {
        "classes": ["car", "pedestrian"],
        "detectors": [
            {
                "name": "fake",
                "modality": "rgb",
                "kind": "onnx",
                "model": "fake.onnx",
                "options": {"score_threshold": 0.0},
            },
            {"name": "rrc", "modality": "rgb", "kind": "recorded"},
            {
                "name": "hog",
                "modality": "rgb",
                "kind": "opencv-hog",
                "options": {"setting": "fast"},
            },
        ],
    }
    portfolio = parse_portfolio(doc, tmp_path / "buffet.yaml")
    assert portfolio.detector("fake").model == model
    table = build_from_kitti(KITTI, ["0003"], max_age=0)
    dets = build_portfolio(portfolio, table=table)
    assert [d.name for d in dets] == ["fake", "rrc", "hog"]
    assert set(KINDS) == {"onnx", "recorded", "opencv-hog"}
    bad = parse_portfolio(
        {
            "detectors": [
                {"name": "h", "modality": "rgb", "kind": "opencv-hog", "options": {"stride": 4}}
            ]
        },
        tmp_path / "p.yaml",
    )
    with pytest.raises(InputError, match="detector 'h': unknown option"):
        build_portfolio(bad)
    lidar = parse_portfolio(
        {"detectors": [{"name": "f", "modality": "lidar", "kind": "onnx", "model": "fake.onnx"}]},
        tmp_path / "p.yaml",
    )
    with pytest.raises(InputError, match="the portfolio says modality 'lidar', the model 'rgb'"):
        build_detector(lidar.detectors[0])
    with pytest.raises(InputError, match="needs a prediction table"):
        build_portfolio(portfolio)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"detectors": []}, "non-empty list"),
        (
            {"detectors": [{"name": "a", "modality": "rgb", "kind": "onxx"}]},
            r"unknown kind 'onxx' \(did you mean 'onnx'\?\)",
        ),
        (
            {"detectors": [{"name": "a", "modality": "rgb", "kind": "onnx"}]},
            "needs 'model: FILE.onnx'",
        ),
        (
            {"detectors": [{"name": "a", "modality": "rgb", "kind": "recorded", "modle": "x"}]},
            r"unknown key 'modle'",
        ),
        ({"detectors": [{"name": "a", "kind": "recorded"}]}, "needs 'modality'"),
        (
            {"detectors": [{"name": "a", "modality": "rgb", "kind": "recorded"}] * 2},
            "duplicate detector name 'a'",
        ),
        ({"detector": []}, r"unknown key 'detector' \(did you mean 'detectors'\?\)"),
    ],
)
def test_portfolio_validation(tmp_path, doc, message):
    with pytest.raises(InputError, match=message):
        parse_portfolio(doc, tmp_path / "p.yaml")


def _tiny_buffet(tmp_path: Path, detectors: str) -> Path:
    """The tiny synthetic preset in tmp_path/data, a fake ONNX model (fake.onnx) and
    tmp_path/buffet.yaml with these detector lines; returns the data folder."""
    from edge_buffet.data.synth import preset, write_dataset

    data = tmp_path / "data"
    write_dataset(preset("tiny", seed=2), data)
    fake_detector(tmp_path / "fake.onnx", size=(72, 120))
    (tmp_path / "buffet.yaml").write_text(
        "classes: [car, pedestrian, cyclist]\ndetectors:\n" + detectors
    )
    return data


def test_table_from_running_a_portfolio(tmp_path, monkeypatch, capsys):
    from edge_buffet.cli import main
    from edge_buffet.data.synth import preset, write_dataset
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.build import build_from_portfolio

    data = _tiny_buffet(
        tmp_path,
        "  - {name: fake, modality: rgb, kind: onnx, model: fake.onnx, options: {score_threshold: -10}}\n"
        "  - {name: hog, modality: lidar, kind: opencv-hog, options: {setting: fast}}\n",
    )
    work = tmp_path / "parts"
    table = build_from_portfolio(tmp_path / "buffet.yaml", data, ["test"], work, max_age=2)
    assert [s.name for s in table.sequences] == ["test-001"] and table.num_frames == 12
    assert table.detector_names == ("fake", "hog") and [d.modality for d in table.detectors] == [
        "rgb",
        "lidar",
    ]
    assert len(table.prediction("fake", 0)) == 2  # the fake model's two boxes, on every frame
    np.testing.assert_allclose(
        table.prediction("fake", 0).xyxy[0], [40, 40, 60, 120]
    )  # 240x144: x2
    assert (work / "test-001.npz").is_file()

    # a second build reuses the finished sequence instead of running the detectors again
    from edge_buffet.data.types import Frame

    calls = []
    real = OnnxDetector.detect

    def counting(self, frame):
        if isinstance(frame, Frame):
            calls.append(frame.index)
        return real(self, frame)

    monkeypatch.setattr(OnnxDetector, "detect", counting)
    again = build_from_portfolio(tmp_path / "buffet.yaml", data, ["test"], work, max_age=2)
    np.testing.assert_array_equal(again.ap_cache, table.ap_cache)
    assert calls == []
    # but not when the frames under those names changed (a regenerated data set), nor
    # when a model file did: stale predictions would be scored against new ground truth
    import shutil

    shutil.rmtree(data)
    write_dataset(preset("tiny", seed=3), data)
    build_from_portfolio(tmp_path / "buffet.yaml", data, ["test"], work, max_age=2)
    assert len(calls) == 12
    fake_detector(tmp_path / "fake.onnx", size=(96, 160))
    build_from_portfolio(tmp_path / "buffet.yaml", data, ["test"], work, max_age=2)
    assert len(calls) == 24
    build_from_portfolio(tmp_path / "buffet.yaml", data, ["test"], work, max_age=2)
    assert len(calls) == 24  # same inputs again: reused
    monkeypatch.undo()
    out = tmp_path / "t.npz"
    assert (
        main(
            [
                "table",
                "build",
                "--portfolio",
                str(tmp_path / "buffet.yaml"),
                "--data",
                str(data),
                "--splits",
                "train",
                "--out",
                str(out),
                "--max-age",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    assert PredictionTable.load(out).sequences[0].name == "train-000"
    assert main(["table", "build", "--out", str(out)]) == 2
    assert "either --from kitti|coco or --portfolio" in capsys.readouterr().err
    # --sequences picks sequences of the data set by name or prefix (it was ignored with
    # --portfolio); a name it lacks, or --detectors (for recorded outputs), is one line
    both = build_from_portfolio(tmp_path / "buffet.yaml", data, None, work, max_age=1)
    assert [s.name for s in both.sequences] == ["train-000", "test-001"]
    some = build_from_portfolio(
        tmp_path / "buffet.yaml", data, None, work, max_age=1, sequences=["test-*"]
    )
    assert [s.name for s in some.sequences] == ["test-001"] and some.num_frames == 12
    np.testing.assert_array_equal(some.ap_cache, both.ap_cache[:, :, 12:])
    base = ["table", "build", "--portfolio", str(tmp_path / "buffet.yaml"), "--data", str(data)]
    assert main([*base, "--sequences", "train-000,val-9", "--out", str(out), "--quiet"]) == 2
    assert "no sequence 'val-9'" in capsys.readouterr().err
    assert main([*base, "--splits", "test", "--sequences", "train-000", "--out", str(out)]) == 2
    assert "no sequence 'train-000' with split test" in capsys.readouterr().err
    assert main([*base, "--detectors", "fake", "--out", str(out)]) == 2
    assert "--detectors is for recorded outputs" in capsys.readouterr().err


@pytest.mark.parametrize("setting", ["fast", "balanced", "accurate"])
def test_hog_on_images_smaller_than_its_window(setting):
    # OpenCV's detectMultiScale segfaults below 64 x 128; the detector pads such frames
    det = OpenCvHogDetector("hog", setting=setting)
    img = np.random.default_rng(0).integers(0, 256, (96, 160, 3)).astype(np.uint8)
    assert len(det.detect(img)) == 0 and len(det.detect(img[:40, :30])) == 0


def test_an_engine_build_keeps_each_pass_before_the_next(tmp_path):
    """With an engine (Ray), the sequences are given to it a pass at a time and each pass's
    are kept before the next starts: a build that dies in its second pass resumes with the
    first pass's sequences done."""
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.detectors.portfolio import load_portfolio
    from edge_buffet.lab.build import _run_sequence, build_from_portfolio

    data = _tiny_buffet(tmp_path, "  - {name: fake, modality: rgb, kind: onnx, model: fake.onnx}\n")
    local = build_portfolio(load_portfolio(tmp_path / "buffet.yaml"))

    class DiesInItsSecondPass:
        sequences_per_pass = 1

        def __init__(self) -> None:
            self.passes: list[list[str]] = []

        def predict(self, spec, providers, seqs, progress):
            self.passes.append([s.name for s in seqs])
            if len(self.passes) == 2:
                raise RuntimeError("the cluster went away")
            return [_run_sequence(local, s, None) for s in seqs]

    work = tmp_path / "parts"
    engine = DiesInItsSecondPass()
    with pytest.raises(RuntimeError, match="went away"):
        build_from_portfolio(tmp_path / "buffet.yaml", data, None, work, engine=engine)
    assert engine.passes == [["train-000"], ["test-001"]]
    assert sorted(p.name for p in work.iterdir()) == ["train-000.npz"]
    table = build_from_portfolio(tmp_path / "buffet.yaml", data, None, work)  # resumes here
    fresh = build_from_portfolio(tmp_path / "buffet.yaml", data, None, tmp_path / "fresh")
    np.testing.assert_array_equal(table.ap_cache, fresh.ap_cache)
