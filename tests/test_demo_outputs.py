"""The real demo buffet end to end on a short synthetic stream with every output: the
boxes are real (not empty arrays), the COCO results read back and score what the summary
says, and each detector alone scores above a floor taken from the model card; and every
shipped KITTI policy replays a KITTI table with the AP `evaluate` gives it."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_helpers import run

from edge_buffet.core.detections import Detections
from edge_buffet.core.metrics import frame_ap_batch
from edge_buffet.data.coco import read_coco_dataset

CARD = Path(__file__).parents[1] / "edge_buffet" / "assets" / "demo" / "MODEL_CARD.md"


def _card_frame_ap() -> dict[str, float]:
    """Each model's test-split fresh per-frame AP@0.5:0.95, from the model card's table."""
    text = CARD.read_text(encoding="utf-8")
    part = text[text.index("## Accuracy on the test split") :]
    out = {}
    for name in ("resnet50-fpn-rgb", "resnet50-fpn-lidar", "fbnet-rgb", "fbnet-lidar"):
        row = re.search(rf"^{re.escape(name)}\s+\w+((?:\s+[0-9.]+){{6}})\s*$", part, re.M)
        assert row, f"no row for {name} in {CARD}"
        out[name] = float(row.group(1).split()[-1])
    return out


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo-outputs")
    data = tmp / "data"
    args = f"dataset synth --sequences 1 --frames 40 --seed 5 --lidar-beams 16 --out {data} --quiet"
    assert run(args) == 0
    out = tmp / "out"
    cmd = (
        f"run --source {data} --out {out} --mot {tmp / 'run.mot'} --coco {tmp / 'run.json'} "
        f"--video {tmp / 'run.avi'} --compare --quiet"
    )
    assert run(cmd) == 0
    return data, out, tmp


def test_demo_buffet_emits_real_boxes_and_every_output(demo_run):
    _, out, tmp = demo_run
    frames = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    frames = [f for f in frames if f["type"] == "frame"]
    assert len(frames) == 40
    with_boxes = [f for f in frames if f["boxes"]]
    assert len(with_boxes) >= 30  # a driving scene: boxes on nearly every frame
    mot = (tmp / "run.mot").read_text().splitlines()
    assert len(mot) == sum(len(f["boxes"]) for f in frames) > 40
    cap = cv2.VideoCapture(str(tmp / "run.avi"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 40
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["video"]["frames"] == 40


def test_coco_results_read_back_and_score_the_summary(demo_run):
    data, out, tmp = demo_run
    ds = read_coco_dataset(data / "annotations.json")
    seq = ds.sequences[0]
    results = json.loads((tmp / "run.json").read_text())
    per: dict[int, list] = {}
    for r in results:  # image_id = frame index, category_id = class index + 1
        per.setdefault(int(r["image_id"]), []).append(r)
    preds = []
    for frame in seq.frames:
        rs = per.get(frame.index, [])
        xywh = np.array([r["bbox"] for r in rs], np.float32).reshape(-1, 4)
        xyxy = np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], axis=1)
        preds.append(
            Detections(
                xyxy,
                np.array([r["score"] for r in rs], np.float32),
                np.array([r["category_id"] - 1 for r in rs], np.int64),
            )
        )
    summary = json.loads((out / "summary.json").read_text())
    # the streaming accounting credits each frame with what the run emitted for it
    for setting, iou in (("AP@0.5:0.95", "coco"), ("AP@0.5", 0.5)):
        mine = float(frame_ap_batch([f.gt for f in seq.frames], preds, iou).mean())
        assert mine > 0.05
        assert abs(mine - summary["frame_ap"]["streaming"][setting]) < 0.005


def test_each_demo_detector_alone_scores_above_a_floor_from_the_model_card(demo_run):
    _, out, _ = demo_run
    singles = json.loads((out / "summary.json").read_text())["singles"]
    card = _card_frame_ap()
    for name, fresh in card.items():
        # with blocking (a big model's result is held 3 frames) and on 40 frames of one
        # drive, a quarter of its fresh test-split AP is a floor a working model clears
        assert singles[name]["paper"]["AP@0.5:0.95"] > 0.25 * fresh, name


KITTI = Path(__file__).parent / "data" / "kitti-tracking"
KITTI_POLICIES = sorted((Path(__file__).parents[1] / "examples" / "kitti").glob("policy-*.onnx"))


@pytest.fixture(scope="module")
def kitti_table(tmp_path_factory):
    path = tmp_path_factory.mktemp("kitti") / "k.npz"
    assert run(f"table build --from kitti --root {KITTI} --out {path} --quiet") == 0
    return path


def test_every_shipped_kitti_policy_is_a_real_policy():
    assert [p.name for p in KITTI_POLICIES] == [
        "policy-0.5.onnx",
        "policy-0.7.onnx",
        "policy-coco.onnx",
    ]


@pytest.mark.parametrize("policy", KITTI_POLICIES, ids=lambda p: p.name)
def test_a_shipped_kitti_policy_replays_a_table_as_evaluate_scores_it(
    kitti_table, tmp_path, capsys, policy
):
    """`run --table` with a shipped KITTI policy (its decision state and all) gives, in
    both accountings and every IoU setting, the AP that `evaluate` gives the same policy on
    the same sequence, and its `--compare` singles are evaluate's single rows."""
    out = tmp_path / "out"
    args = f"--table {kitti_table} --sequence 0001 --profile kitti-buffet"
    assert run(f"run {args} --policy {policy} --out {out} --quiet") == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["frames"] > 400
    assert summary["decisions"] > 100 and set(summary["usage"]) == {"pointrcnn", "rrc"}
    for acc in ("paper", "streaming"):
        capsys.readouterr()
        ev = f"evaluate --table {kitti_table} --sequences 0001 --profile kitti-buffet"
        assert run(f"{ev} --policy {policy} --accounting {acc} --json --no-probe") == 0
        result = json.loads(capsys.readouterr().out)
        (learned,) = result["learned"].values()
        setting = learned["setting"]
        assert summary["frame_ap"][acc][setting] == pytest.approx(learned["ap"], abs=2e-6)
        for name in ("pointrcnn", "rrc"):
            for s in result["settings"]:
                want = result["rows"][name][s]
                assert summary["singles"][name][acc][s] == pytest.approx(want, abs=2e-6)
