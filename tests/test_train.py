"""Training, checkpoints, zoo and ONNX export (needs the train extra: torch, torchvision, timm)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from edge_buffet.core.errors import InputError  # noqa: E402
from edge_buffet.data.synth import preset, write_dataset  # noqa: E402
from edge_buffet.detectors.onnx import OnnxDetector  # noqa: E402
from edge_buffet.zoo.export import export_detector, parity  # noqa: E402
from edge_buffet.zoo.models import ARCHS, build_detector, count_parameters  # noqa: E402
from edge_buffet.zoo.train import (  # noqa: E402
    TrainArgs,
    learning_rate,
    load_checkpoint,
    load_training_data,
    train,
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    write_dataset(preset("tiny", seed=1), out)
    return out


def test_zoo_builds_every_arch():
    sizes = {a: count_parameters(build_detector(a, 3, (96, 160))) for a in ARCHS}
    assert sizes["resnet50-fpn"] > sizes["resnet18-fpn-lite"] > sizes["fbnet-fpn-lite"]
    assert sizes["fbnet-fpn"] > sizes["fbnet-fpn-lite"]
    # the demo buffet's big and small models: the same ResNet-18 at 3/8 and 1/4 width
    assert sizes["resnet18-fpn-narrow"] > 1.8 * sizes["resnet18-fpn-slim"] > 1.8e6
    with pytest.raises(InputError, match="unknown detector architecture 'fbnet'"):
        build_detector("fbnet", 3)


def test_training_reduces_the_loss_and_resumes(tiny, tmp_path):
    args = TrainArgs(
        "fbnet-fpn-lite",
        "rgb",
        str(tiny),
        str(tmp_path / "run"),
        epochs=1,
        batch_size=2,
        warmup_iters=4,
        lr=1e-3,
        threads=1,
    )
    first = train(args)
    losses = first["losses"]
    assert len(losses) == 12
    assert np.mean(losses[-4:]) < 0.7 * np.mean(losses[:4])
    args.epochs = 2
    second = train(args, resume=True)
    assert second["epoch"] == 2 and second["iteration"] == 24
    lines = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [1, 2]
    _, state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["classes"] == ["car", "pedestrian", "cyclist"] and state["image_size"] == [
        144,
        240,
    ]
    with pytest.raises(InputError, match="no checkpoint"):
        train(TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path / "empty")), resume=True)
    # the exported model says how it was trained: the recipe, the iterations of both
    # sessions and the seconds their epochs took, read from the run's log
    from edge_buffet.zoo.export import export_checkpoint

    export_checkpoint(tmp_path / "run" / "checkpoint.pt", tmp_path / "det.onnx")
    rec = OnnxDetector(tmp_path / "det.onnx").meta.extra["training"]
    model, _ = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert rec["iterations"] == 24 and rec["parameters"] == count_parameters(model)
    assert (rec["lr"], rec["batch_size"], rec["threads"], rec["warmup_iters"]) == (1e-3, 2, 1, 4)
    assert rec["seconds"] == pytest.approx(sum(r["seconds"] for r in lines), abs=0.1)
    assert rec["seconds"] > 0 and "seed" in rec and "schedule" in rec
    # each full epoch's seconds and the machine they ran on (both legs here: named once)
    from edge_buffet.lab.calibrate import machine_name

    assert rec["epoch_seconds"] == [pytest.approx(r["seconds"], abs=0.01) for r in lines]
    assert rec["machine"] == machine_name() and all(r["machine"] == rec["machine"] for r in lines)


def test_learning_rate_warms_up_then_follows_the_schedule():
    args = TrainArgs("fbnet-fpn-lite", "rgb", "d", "o", lr=2e-3, warmup_iters=100)
    assert learning_rate(args, 0, 1100) == pytest.approx(2e-5)
    assert learning_rate(args, 49, 1100) == pytest.approx(1e-3)
    assert learning_rate(args, 700, 1100) == 2e-3  # constant after warm-up
    args.schedule = "cosine"
    assert learning_rate(args, 49, 1100) == pytest.approx(1e-3)  # same warm-up
    assert learning_rate(args, 100, 1100) == pytest.approx(2e-3)
    assert learning_rate(args, 600, 1100) == pytest.approx(1e-3)  # half way: cos(pi/2)
    assert learning_rate(args, 850, 1100) == pytest.approx(1e-3 * (1 - 0.5**0.5))
    assert learning_rate(args, 1100, 1100) == pytest.approx(0.0)


def test_training_options_are_checked_and_applied(tiny, tmp_path):
    base = dict(epochs=1, batch_size=2, threads=1, max_iters=2)
    with pytest.raises(InputError, match="schedule must be constant or cosine"):
        train(TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path / "a"), schedule="step"))
    with pytest.raises(InputError, match="roi_samples must be >= 1"):
        train(TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path / "b"), roi_samples=0))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    args = TrainArgs(
        "fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path / "c"), roi_samples=32, **base
    )
    assert train(args)["iteration"] == 2
    _, state = load_checkpoint(tmp_path / "c" / "checkpoint.pt")
    assert state["args"]["roi_samples"] == 32 and state["args"]["schedule"] == "constant"


def test_folds_split_by_sequence(tiny, tmp_path):
    args = TrainArgs("fbnet-fpn-lite", "lidar", str(tiny), str(tmp_path), folds=2, holdout=1)
    _, tr, val = load_training_data(args)
    assert {f.sequence for f in tr}.isdisjoint({f.sequence for f in val})
    assert len(tr) == len(val) == 12
    with pytest.raises(InputError, match=r"--holdout must be in 0\.\.1"):
        load_training_data(
            TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path), folds=2, holdout=2)
        )
    with pytest.raises(InputError, match="cannot make 3 folds"):
        load_training_data(TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path), folds=3))


@pytest.mark.parametrize("arch", ["fbnet-fpn-lite", "resnet18-fpn-lite"])
def test_export_parity_and_runtime(tmp_path, arch):
    torch.manual_seed(0)
    model = build_detector(arch, 3, (96, 160), score_threshold=0.0)
    path = tmp_path / f"{arch}.onnx"
    export_detector(model, path, ["car", "pedestrian", "cyclist"], "lidar", (96, 160))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (96, 160, 3), dtype=np.uint8) for _ in range(2)]
    report = parity(model, path, frames)
    assert report.ok, report.summary()
    assert report.boxes > 0  # score threshold 0: there is something to compare
    det = OnnxDetector(path, score_threshold=0.0)
    assert det.modality == "lidar" and det.classes.names == ("car", "pedestrian", "cyclist")
    big = np.repeat(np.repeat(frames[0], 2, axis=0), 2, axis=1)  # frame twice the model size
    out = det.detect(big)
    assert len(out) > 0 and out.xyxy[:, 2].max() <= 320 and out.labels.max() <= 2


def test_half_resolution_detector_resizes_inside_and_answers_in_frame_pixels(tmp_path):
    torch.manual_seed(0)
    with pytest.raises(InputError, match="input scale must lie in"):
        build_detector("resnet18-fpn-slim", 3, (96, 160), input_scale=0.0)
    half = build_detector("resnet18-fpn-slim", 3, (96, 160), score_threshold=0.0, input_scale=0.5)
    assert (half.transform.min_size, half.transform.max_size) == ((48,), 80)
    path = tmp_path / "half.onnx"
    export_detector(half, path, ["car", "pedestrian", "cyclist"], "rgb", (96, 160))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (96, 160, 3), dtype=np.uint8) for _ in range(2)]
    report = parity(half, path, frames)
    assert report.ok and report.boxes > 0, report.summary()
    out = OnnxDetector(path, score_threshold=0.0).detect(frames[0])
    # the boxes span the full 160x96 frame, not the 80x48 the backbone saw
    assert out.xyxy[:, 2].max() > 80 and out.xyxy[:, 3].max() > 48


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["resnet50-fpn", "fbnet-fpn"])
def test_paper_detectors_export_with_parity(tmp_path, arch):
    """The paper's full-size detectors (random init: no weights download here) export and
    match PyTorch eager, on a small input to keep CI time in check."""
    torch.manual_seed(0)
    model = build_detector(arch, 3, (128, 224), score_threshold=0.0)
    path = tmp_path / f"{arch}.onnx"
    export_detector(model, path, ["car", "pedestrian", "cyclist"], "rgb", (128, 224))
    frame = np.random.default_rng(1).integers(0, 256, (128, 224, 3), dtype=np.uint8)
    report = parity(model, path, [frame])
    assert report.ok, report.summary()
    assert report.boxes > 0
    det = OnnxDetector(path, score_threshold=0.0)
    out = det.detect(np.repeat(np.repeat(frame, 2, axis=0), 2, axis=1))
    assert det.modality == "rgb" and len(out) > 0
    assert out.xyxy[:, 2].max() <= 448 and out.xyxy[:, 3].max() <= 256


def test_load_checkpoint_rejects_other_files(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"nope")
    with pytest.raises(InputError, match="not a loadable detector checkpoint"):
        load_checkpoint(bad)
    torch.save({"weights": torch.zeros(2)}, tmp_path / "y.pt")
    with pytest.raises(InputError, match="not an edge-buffet detector checkpoint"):
        load_checkpoint(tmp_path / "y.pt")


def test_exported_model_on_real_kitti_frames(tmp_path):
    from pathlib import Path

    from edge_buffet.data.kitti import KITTI_CLASSES, read_kitti_tracking

    torch.manual_seed(1)
    model = build_detector("fbnet-fpn-lite", 2, (96, 320), score_threshold=0.0)
    path = tmp_path / "kitti.onnx"
    export_detector(model, path, ["car", "pedestrian"], "rgb", (96, 320))
    det = OnnxDetector(path, classes=KITTI_CLASSES, score_threshold=0.0)
    seq = read_kitti_tracking(Path(__file__).parent / "data" / "kitti-tracking", ["0001"]).sequence(
        "0001"
    )
    frames = [f for f in seq if f.has_image("rgb")]
    assert len(frames) == 3
    for f in frames:
        out = det.detect(f)  # 1242 x 375 frames, resized to the model's 320 x 96 and back
        assert len(out) > 0
        assert out.xyxy[:, 2].max() <= 1242 and out.xyxy[:, 3].max() <= 375
        assert out.xyxy[:, 2].max() > 320  # boxes are in the frame's pixels, not the model's


def test_an_export_that_fails_its_parity_check_leaves_the_target_as_it_was(tmp_path, monkeypatch):
    """`detector export`: the model is written to a temporary file, checked against torch
    there, and renamed onto --out only if it matches; a failed check is one line and the
    earlier model stays, with no temporary file beside it."""
    import edge_buffet.zoo.export as export_module
    import edge_buffet.zoo.train as detector_module
    from edge_buffet.core.fileio import temps_of

    torch.manual_seed(0)
    model = build_detector("fbnet-fpn-lite", 3, (96, 160), score_threshold=0.0)
    state = {
        "image_size": [96, 160],
        "classes": ["car", "pedestrian", "cyclist"],
        "args": {"modality": "rgb", "arch": "fbnet-fpn-lite"},
        "epoch": 1,
    }
    monkeypatch.setattr(detector_module, "load_checkpoint", lambda path: (model, state))
    out = tmp_path / "det.onnx"
    report = export_module.export_checkpoint("ckpt.pt", out)
    assert report.ok and OnnxDetector(out).modality == "rgb"
    good = out.read_bytes()
    failing = export_module.ParityReport(frames=4, boxes=3, max_box_diff=9.0, max_score_diff=0.5)
    failing.problems.append("boxes differ by 9 px")
    monkeypatch.setattr(export_module, "parity", lambda *a: failing)
    with pytest.raises(InputError, match=r"failed the parity check.*det\.onnx was not written"):
        export_module.export_checkpoint("ckpt.pt", out)
    assert out.read_bytes() == good and temps_of(out) == [] and sorted(tmp_path.iterdir()) == [out]


def test_a_resumed_training_goes_on_as_the_uninterrupted_one(tiny, tmp_path):
    """Two epochs in one go and one epoch, then --resume for the second, give the same
    losses and the same weights, bit for bit: the checkpoint carries the random streams
    (frame order, flips, jitter, RoI sampling). Until 2026-12-18 a resumed run drew a new
    NumPy stream and kept torch's, and went its own way from there."""

    def run(name: str, epochs: int, resume: bool = False) -> dict:
        args = TrainArgs(
            "fbnet-fpn-lite", "rgb", str(tiny), str(tmp_path / name), epochs=epochs,
            batch_size=2, warmup_iters=4, lr=1e-3, threads=1,
        )  # fmt: skip
        return train(args, resume=resume)

    whole = run("whole", 2)
    run("split", 1)
    # the same epoch-1 checkpoint as one written before the streams were saved
    old = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)
    del old["rng"]
    (tmp_path / "old").mkdir()
    torch.save(old, tmp_path / "old" / "checkpoint.pt")
    resumed = run("split", 2, resume=True)
    assert resumed["iteration"] == whole["iteration"] == 24
    assert resumed["losses"] == whole["losses"]
    a = torch.load(tmp_path / "whole" / "checkpoint.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert torch.equal(a["rng"]["torch"], b["rng"]["torch"])
    # that one still resumes, on a stream of its own, as such runs did
    again = run("old", 2, resume=True)
    assert again["iteration"] == 24 and again["losses"] != whole["losses"]


def test_resume_from_a_damaged_detector_checkpoint_is_one_line(tiny, tmp_path):
    """`detector train --resume` over a checkpoint.pt that is not this training's (another
    dict, or random bytes) ends in one line naming the file, never torch's KeyError."""
    out = tmp_path / "run"
    out.mkdir()
    args = TrainArgs("fbnet-fpn-lite", "rgb", str(tiny), str(out), epochs=1, max_iters=1)
    for content in (b"\x00garbage" * 10, None):
        ckpt = out / "checkpoint.pt"
        if content is None:
            torch.save({"model": {"nope": torch.zeros(1)}}, ckpt)
        else:
            ckpt.write_bytes(content)
        with pytest.raises(InputError) as exc:
            train(args, resume=True)
        msg = str(exc.value)
        assert "checkpoint.pt" in msg and "\n" not in msg, msg
