"""The real-time runtime: equivalence with BuffetEnv, outputs, sources, faults, signals."""

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from cli_helpers import run as cli

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import parse_profile, profile_to_doc
from edge_buffet.data.table import PredictionTable, image_size
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.detectors.recorded import RecordedDetector
from edge_buffet.lab.env import BuffetEnv, play
from edge_buffet.stream.extrapolate import extrapolate
from edge_buffet.stream.runner import Runtime, RuntimeSettings, Scorer, Sink, make_policy, summarize
from edge_buffet.stream.sources import TableSource, redact

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
NAMES = ("fast", "mid", "slow")


def _profile(sampled: bool = False):
    def timing(ms):
        return (
            {"samples_ms": list(np.linspace(ms * 0.6, ms * 1.6, 9))}
            if sampled
            else {"samples_ms": [ms]}
        )

    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {"fast": timing(60.0), "mid": timing(180.0), "slow": timing(330.0)},
        }
    )


@pytest.fixture(scope="module")
def table():
    """3 sequences of moving boxes; three detectors of different quality and speed."""
    rng = np.random.default_rng(4)
    seqs, sets = [], {n: {} for n in NAMES}
    for s in range(3):
        frames, preds = [], {n: [] for n in NAMES}
        n = 23 + 5 * s
        start = rng.uniform(0, 200, (3, 2))
        vel = rng.uniform(-6, 6, (3, 2))
        for i in range(n):
            xy = start + vel * i
            boxes = np.concatenate([xy, xy + 40], axis=1).astype(np.float32)
            frames.append(Frame(f"s{s}", i, i / 10, GroundTruth(boxes, [0, 1, 0])))
            for j, name in enumerate(NAMES):
                noise = rng.normal(0, 1 + 4 * (2 - j), boxes.shape).astype(np.float32)
                keep = rng.random(3) > 0.15 * (2 - j)
                b = np.clip(boxes + noise, 0, None)
                b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
                preds[name].append(
                    Detections(b[keep], rng.uniform(0.3, 1, keep.sum()), np.array([0, 1, 0])[keep])
                )
        seqs.append(Sequence(f"s{s}", 10.0, tuple(frames), 320, 240))
        for name in NAMES:
            sets[name][f"s{s}"] = tuple(preds[name])
    ds = Dataset(ClassList(("car", "pedestrian")), tuple(seqs))
    psets = [PredictionSet(n, "rgb", sets[n]) for n in NAMES]
    return PredictionTable.build(ds, psets, max_age=4, images=False)


def _runtime(table, profile, policy_spec, mode, extrapolation, seed=0, sinks=()):
    detectors = [RecordedDetector(table, n) for n in table.detector_names]
    choice = make_policy(policy_spec, table.detector_names, seed)
    return Runtime(
        detectors,
        choice.policy,
        profile,
        10.0,
        RuntimeSettings(clock="device", latency_mode=mode, seed=seed, extrapolation=extrapolation),
        observation=choice.observation,
        classes=len(table.classes),
        rank=choice.rank,
        sinks=sinks,
        keep_outputs=True,
    )


def _carried(table, credit, extrapolation: str, size) -> Detections:
    """The boxes the env credits a frame with, built from the table alone: the credited
    prediction carried forward by the extrapolation from the one before it."""
    if credit.detector < 0:
        return Detections.empty()
    newer = table.prediction(credit.detector, credit.pred_row)
    d0, g0 = credit.before
    older = table.prediction(d0, g0) if d0 >= 0 else None
    if older is None:
        return newer
    return extrapolate(extrapolation, older, g0, newer, credit.pred_row, credit.row, size)


def _play_keeping_credits(env, act):
    """``play(env, act)`` (a recording env) and each sequence's frame credits, in order."""
    per_seq, reset = [], env.reset

    def keep_and_reset(*a, **kw):
        if env.credits:
            per_seq.append(list(env.credits))
        return reset(*a, **kw)

    env.reset = keep_and_reset
    ap, _, schedules = play(env, act)
    per_seq.append(list(env.credits))
    return ap, schedules, [sorted(c, key=lambda c: c.row) for c in per_seq]


def _assert_emitted_is_carried(table, seq, credits, outputs, extrapolation) -> int:
    """The runtime emitted, frame by frame, the boxes the env credits (streaming); returns
    how many frames' boxes the extrapolation moved away from the prediction it carried."""
    size, moved = image_size(table, seq), 0
    for c, o in zip(credits, outputs, strict=True):
        assert c.row - seq.start == o.frame
        want = _carried(table, c, extrapolation, size)
        assert np.array_equal(o.dets.xyxy, want.xyxy), (seq.name, o.frame)
        assert np.array_equal(o.dets.scores, want.scores)
        assert np.array_equal(o.dets.labels, want.labels)
        if c.detector >= 0:
            held = table.prediction(c.detector, c.pred_row).xyxy
            moved += want.xyxy.shape != held.shape or not np.array_equal(want.xyxy, held)
    return moved


@pytest.mark.parametrize("extrapolation", ["hold", "constant-velocity"])
@pytest.mark.parametrize("mode", ["quantile", "sampled"])
@pytest.mark.parametrize("policy", ["random:3", "alternating", "single:mid"])
def test_device_clock_equals_the_env_frame_by_frame(table, policy, mode, extrapolation):
    profile = _profile(sampled=mode == "sampled")
    env = {
        acc: BuffetEnv(
            table,
            profile,
            setting="AP@0.5:0.95",
            accounting=acc,
            observation="raster84",
            extrapolation=extrapolation,
            latency_mode=mode,
            record=True,
        )
        for acc in ("paper", "streaming")
    }
    # one runtime over every sequence in turn, as the env plays them: the policy and the
    # latency draws carry over from one sequence to the next in both
    rt = _runtime(table, profile, policy, mode, extrapolation)
    per_seq, scored = [], []
    for seq in table.sequences:
        scorer = Scorer(extrapolation, record=True)
        rt.outputs, rt.sinks = [], [scorer]
        rt.decisions.clear()
        rt.run(TableSource(table, seq.name))
        cr = {a: sorted(r, key=lambda x: x[0]) for a, r in scorer.records.items()}
        per_seq.append((cr, list(rt.decisions), list(rt.outputs)))
        scored.append(scorer.result())
    for acc, e in env.items():
        policy_again = make_policy(policy, table.detector_names, 0).policy
        ap, schedules, got_credits = _play_keeping_credits(e, policy_again.act)
        total, moved = 0.0, 0
        for seq, (cr, decisions, outputs), env_frames, actions in zip(
            table.sequences, per_seq, got_credits, schedules, strict=True
        ):
            assert [d.action for d in decisions] == actions  # same choices
            assert [c.row - seq.start for c in env_frames] == [o.frame for o in outputs]
            for c, (_, latest, _) in zip(env_frames, cr[acc], strict=True):
                want = (c.detector, c.pred_row - seq.start) if c.detector >= 0 else (-1, -1)
                have = (latest.action, latest.frame) if latest else (-1, -1)
                assert have == want, (acc, seq.name, c)
            total += sum(c.ap for c in env_frames)
            if acc == "streaming":  # the boxes it emitted are the env's carried prediction
                moved += _assert_emitted_is_carried(table, seq, env_frames, outputs, extrapolation)
        assert ap == pytest.approx(total / table.num_frames, abs=1e-12)
        # and the same AP from the runtime's own scorer (its metric on the boxes it
        # emitted / was credited with; rounded to 1e-6 per sequence)
        mine = sum(
            r[acc]["AP@0.5:0.95"] * seq.length
            for r, seq in zip(scored, table.sequences, strict=True)
        )
        assert mine / table.num_frames == pytest.approx(ap, abs=1e-5), acc
        if acc == "streaming":  # constant velocity really moved boxes; hold never does
            assert (moved > 0) == (extrapolation == "constant-velocity"), moved
    # the streaming credits are exactly what the runtime emitted, frame by frame
    for cr, _, outputs in per_seq:
        assert [p[1] for p in cr["streaming"]] == [o.source for o in outputs]


def test_summary_scores_both_accountings_like_the_env(table):
    profile = _profile()
    scorer = Scorer("hold")
    rt = _runtime(table, profile, "alternating", "quantile", "hold", sinks=[scorer])
    src = TableSource(table, "s1")
    rt.run(src)
    doc = summarize(rt, src, scorer)
    for acc in ("paper", "streaming"):
        env = BuffetEnv(table, profile, accounting=acc, observation="raster84", sequences=["s1"])
        ap, _, _ = play(env, make_policy("alternating", NAMES).policy.act)
        assert doc["frame_ap"][acc]["AP@0.5:0.95"] == pytest.approx(ap, abs=1e-6)
    assert doc["outputs"] == doc["frames"] == 28
    assert sum(doc["usage"].values()) == pytest.approx(1.0, abs=1e-3)


class Flaky:
    """A detector that misbehaves on chosen calls: raise, NaN, wrong type, hang (until
    ``release`` is set, 10 s at most)."""

    def __init__(self, inner, faults):
        self.inner, self.faults, self.calls = inner, faults, 0
        self.name, self.modality, self.classes = inner.name, inner.modality, inner.classes
        self.replays = True
        self.release = threading.Event()

    def detect(self, frame):
        self.calls += 1
        fault = self.faults.get(self.calls)
        if fault == "raise":
            raise RuntimeError("boom")
        if fault == "nan":
            return Detections(np.full((1, 4), np.nan), [0.5], [0])  # raises ValueError
        if fault == "type":
            return [[0, 0, 1, 1]]
        if fault == "hang":
            self.release.wait(10)
        return self.inner.detect(frame)


class Release(Sink):
    """A sink that, at frame ``at``, lets ``flaky``'s hung call return and waits until the
    runtime sees it returned (so the test does not depend on thread timing)."""

    def __init__(self, flaky, at):
        self.flaky, self.at = flaky, at

    def start(self, rt):
        self.rt = rt

    def write(self, out):
        rt = self.rt
        if out.frame == self.at:
            self.flaky.release.set()
            deadline = time.monotonic() + 10
            while rt.hung and time.monotonic() < deadline:
                time.sleep(0.01)


def test_faults_mask_the_detector_and_every_frame_still_gets_its_output(table):
    profile = _profile()
    inner = [RecordedDetector(table, n) for n in NAMES]
    flaky = Flaky(inner[0], {2: "raise", 4: "nan", 6: "type", 8: "hang"})
    rt = Runtime(
        [flaky, inner[1], inner[2]],
        make_policy("single:fast", NAMES).policy,
        profile,
        10.0,
        RuntimeSettings(timeout_ms=300, cooldown=2),
        observation="none",
        keep_outputs=True,
        sinks=[Release(flaky, 24)],
    )
    rt.run(TableSource(table, "s2"))
    assert len(rt.outputs) == 33 and [o.frame for o in rt.outputs] == list(range(33))
    assert rt.stats.faults == {"raised": 1, "malformed": 2, "timeout": 1}
    # while 'fast' is masked the policy's next choice runs instead, then 'fast' recovers
    failed = {e["frame"] for e in rt.stats.events}
    for f in failed:
        after = [d for d in rt.decisions if f < d.frame <= f + 2]
        assert after and all(d.action != 0 for d in after)
    # the hung call keeps 'fast' masked past its cool-down, until it returned (frame 24)
    hang = next(e["frame"] for e in rt.stats.events if e["fault"] == "timeout")
    assert hang < 22 and not [d for d in rt.decisions if hang < d.frame <= 24 and d.action == 0]
    assert rt.decisions[-1].action == 0 and flaky.calls > 8 and rt.hung == []


def _write_video(path, frames=30, size=(160, 96)):
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10.0, size)
    for i in range(frames):
        img = np.full((size[1], size[0], 3), 40 + (6 * i) % 200, np.uint8)
        cv2.rectangle(img, (10 + (3 * i) % 100, 20), (50 + (3 * i) % 100, 80), (255, 255, 255), -1)
        writer.write(img)
    writer.release()


def _hog_buffet(tmp_path, modality="rgb"):
    doc = {
        "schema": "edge-buffet-portfolio/1",
        "classes": ["car", "pedestrian", "cyclist"],
        "detectors": [
            {
                "name": "hog-fast",
                "modality": modality,
                "kind": "opencv-hog",
                "options": {"setting": "fast"},
            },
            {
                "name": "hog-accurate",
                "modality": modality,
                "kind": "opencv-hog",
                "options": {"setting": "accurate"},
            },
        ],
    }
    (tmp_path / "buffet.yaml").write_text(yaml.safe_dump(doc))
    prof = parse_profile(
        {
            "device": {"name": "cpu-test", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {
                "hog-fast": {"samples_ms": [60.0]},
                "hog-accurate": {"samples_ms": [250.0]},
            },
        }
    )
    (tmp_path / "prof.yaml").write_text(yaml.safe_dump(profile_to_doc(prof)))
    return tmp_path / "buffet.yaml", tmp_path / "prof.yaml"


def test_video_file_on_the_wall_clock_with_all_outputs(tmp_path):
    video = tmp_path / "in.avi"
    _write_video(video)
    buffet, prof = _hog_buffet(tmp_path)
    out = tmp_path / "out"
    code = cli(
        f"run --source {video} --portfolio {buffet} --profile {prof} --clock wall --policy "
        f"alternating --out {out} --mot {tmp_path}/m.txt --coco {tmp_path}/c.json "
        f"--video {tmp_path}/v.mp4 --quiet --fps 20"
    )
    assert code == 0
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    frames = [x for x in lines if x["type"] == "frame"]
    summary = json.loads((out / "summary.json").read_text())
    # each frame answered once, or dropped (how many are dropped depends on this machine's
    # speed; tests/test_run_stop.py drops frames on purpose with a consumer too slow anywhere)
    assert len(frames) + summary["dropped"] == 30 and len(frames) > 0
    assert [x["frame"] for x in frames] == sorted({x["frame"] for x in frames})
    assert summary["outputs"] == len(frames) and summary["clock"] == "wall"
    assert summary["decisions"] >= 2 and set(summary["usage"]) == {"hog-fast", "hog-accurate"}
    assert json.loads((tmp_path / "c.json").read_text()) is not None
    assert (tmp_path / "v.mp4").stat().st_size > 1000
    assert summary["video"]["frames"] == len(frames) and summary["complete"] is True
    for x in frames:
        assert x["emit_time"] >= 0 and len(x["boxes"]) == len(x["scores"]) == len(x["labels"])


def test_image_folder_of_real_kitti_frames_with_hog(tmp_path, capsys):
    import shutil

    buffet, prof = _hog_buffet(tmp_path)
    frames = tmp_path / "frames"
    shutil.copytree(KITTI / "image_02" / "0001", frames)
    (frames / "000000_bad.png").write_bytes(b"not a png")  # sorts second: skipped, counted
    out = tmp_path / "out"
    code = cli(
        f"run --source {frames} --portfolio {buffet} --profile {prof} "
        f"--policy single:hog-accurate --out {out} --quiet --json"
    )
    assert code == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["outputs"] == 3 and doc["usage"]["hog-accurate"] == 1.0
    assert doc["unreadable"] == 1 and doc["frames"] == 4
    frames = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    # the bad file is frame 0 (skipped); hog-accurate blocks ceil(250 / 100) - 1 = 2 frames,
    # so frame 3 gets the boxes of frame 1
    got = [(f["frame"], f["pred_frame"]) for f in frames if f["type"] == "frame"]
    assert got == [(1, None), (2, None), (3, 1)]


def test_a_detector_whose_modality_is_missing_is_refused_or_masked(tmp_path, capsys):
    buffet, prof = _hog_buffet(tmp_path)
    doc = yaml.safe_load(buffet.read_text())
    doc["detectors"][1]["modality"] = "lidar"  # an image folder has no lidar
    buffet.write_text(yaml.safe_dump(doc))
    args = (
        f"run --source {KITTI}/image_02/0001 --portfolio {buffet} --profile {prof} "
        f"--policy single:hog-accurate --out {tmp_path}/o --quiet --json"
    )
    # the policy names a detector the source cannot feed: refused before the first frame
    assert cli(args) == 2
    err = capsys.readouterr().err
    assert "hog-accurate takes lidar" in err and not (tmp_path / "o").exists()
    # --allow-fallback: masked, the policy's next choice the source can feed runs, said so
    code = cli(args + " --allow-fallback")
    assert code == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert out["usage"] == {"hog-fast": 1.0, "hog-accurate": 0.0} and out["faults"] == {}
    assert "hog-fast runs where the policy picks hog-accurate" in out["fallback"]
    assert "fallback" in captured.err
    # a second source gives the frames that modality (here: the same images, paired)
    code = cli(
        f"run --source {KITTI}/image_02/0001 --modality-source lidar={KITTI}/image_02/0001 "
        f"--portfolio {buffet} --profile {prof} --policy single:hog-accurate --out {tmp_path}/o "
        "--quiet --json --overwrite"  # the first run's folder: replaced, not refused
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["usage"] == {"hog-fast": 0.0, "hog-accurate": 1.0} and out["outputs"] == 3


def test_startup_errors_are_one_line_before_the_first_frame(tmp_path, capsys):
    buffet, prof = _hog_buffet(tmp_path)
    assert cli(f"run --source {tmp_path}/none.mp4 --out {tmp_path}/o") == 2
    assert "source not found" in capsys.readouterr().err
    code = cli(
        f"run --source {KITTI}/image_02/0001 --portfolio {buffet} --profile jetson-agx-xavier "
        f"--out {tmp_path}/o"
    )
    assert code == 2 and "has no timing in profile" in capsys.readouterr().err
    code = cli(
        f"run --source {KITTI}/image_02/0001 --portfolio {buffet} --profile {prof} "
        f"--policy single:hog --out {tmp_path}/o"
    )
    assert code == 2 and "did you mean" in capsys.readouterr().err
    assert not (tmp_path / "o" / "frames.jsonl").exists()
    assert redact("rtsp://admin:secret@cam.local/1") == "rtsp://admin:***@cam.local/1"


def _env_without_torch():
    env = dict(os.environ)
    blocker = Path(__file__).parent / "data" / "no_torch"
    env["PYTHONPATH"] = os.pathsep.join([str(blocker), env.get("PYTHONPATH", "")])
    return env


def test_bundled_demo_runs_without_torch(tmp_path):
    out = tmp_path / "demo"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "edge_buffet",
            "run",
            "--frames",
            "25",
            "--out",
            str(out),
            "--quiet",
        ],
        env=_env_without_torch(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert "torch blocked" not in res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outputs"] == 25 and summary["profile"] == "jetson-agx-xavier"
    assert set(summary["frame_ap"]) == {"paper", "streaming"}
    # the demo replays the same 25 frames with each detector alone and prints them beside
    assert set(summary["singles"]) == {
        "resnet50-fpn-rgb",
        "resnet50-fpn-lidar",
        "fbnet-rgb",
        "fbnet-lidar",
    }
    assert "over the best single detector" in res.stdout


def _interrupt(args, out, sig, min_bytes, wait_s):
    """Start `edge-buffet run ARGS --out OUT --quiet`, wait until frames.jsonl holds
    ``min_bytes``, send ``sig``; returns the frames.jsonl lines (each parsed, so each
    complete) and the summary, after checking the run exited 0."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge_buffet", "run", *args, "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    path = out / "frames.jsonl"
    deadline = time.time() + wait_s
    while time.time() < deadline and (not path.exists() or path.stat().st_size < min_bytes):
        time.sleep(0.1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    docs = [json.loads(x) for x in path.read_text().splitlines()]
    return docs, json.loads((out / "summary.json").read_text())


def test_sigint_mid_run_keeps_every_line_and_writes_the_summary(tmp_path):
    video = tmp_path / "in.avi"
    _write_video(video, frames=200)
    buffet, prof = _hog_buffet(tmp_path)
    args = ["--source", str(video), "--portfolio", str(buffet), "--profile", str(prof)]
    args += ["--clock", "wall", "--policy", "single:hog-fast"]
    docs, summary = _interrupt(args, tmp_path / "out", signal.SIGINT, 2000, 60)
    assert summary["stopped_early"] and 0 < summary["outputs"] < 200
    assert summary["complete"] is False and not (tmp_path / "out" / "RUNNING").exists()
    assert summary["outputs"] == sum(d["type"] == "frame" for d in docs)


def test_live_raster_observation_equals_the_env_observation(table):
    from edge_buffet.stream.observe import build_observation

    env = BuffetEnv(table, _profile(), observation="raster84")
    rng = np.random.default_rng(0)
    for _ in range(40):
        seq_i = int(rng.integers(len(table.sequences)))
        seq = table.sequences[seq_i]
        prow = seq.start + int(rng.integers(seq.length - 3))
        row = prow + int(rng.integers(0, 3))
        det = int(rng.integers(-1, 3))
        key = (row, det, prow if det >= 0 else -1, seq_i)
        live = build_observation(
            "raster84",
            None,
            table.prediction(det, prow) if det >= 0 else None,
            (float(seq.width), float(seq.height)),
            len(table.classes),
            row - prow,
        )
        np.testing.assert_array_equal(live, env.observe(key))


class Slow:
    def __init__(self, inner, seconds):
        self.inner, self.seconds, self.replays = inner, seconds, True
        self.name, self.modality, self.classes = inner.name, inner.modality, inner.classes

    def detect(self, frame):
        time.sleep(self.seconds)
        return self.inner.detect(frame)


def test_wall_clock_uses_results_from_the_first_deadline_they_beat(table, tmp_path):
    from edge_buffet.stream.sinks import JsonlSink

    scorer = Scorer("hold", record=True)
    inner = [RecordedDetector(table, n) for n in NAMES]
    rt = Runtime(
        [Slow(inner[0], 0.0), inner[1], Slow(inner[2], 0.25)],
        make_policy("single:slow", NAMES).policy,
        _profile(),
        10.0,
        RuntimeSettings(clock="wall"),
        observation="none",
        sinks=[JsonlSink(tmp_path / "f.jsonl", ("car", "pedestrian")), scorer],
        keep_outputs=True,
    )
    rt.run(TableSource(table, "s0"))
    assert [o.frame for o in rt.outputs] == list(range(23))
    done = [d for d in rt.decisions if d.used_from is not None]
    assert len(done) >= 4
    # 0.25 s at 10 fps: ready by the deadline of frame t+2, later on a busy machine, but
    # never later than the slowest call this machine measured allows (+1 frame of slack)
    slowest = max(rt.stats.latency_ms["slow"])
    for d in done:
        assert 2 <= d.blocked <= math.ceil(slowest / 100.0) + 1, (d.blocked, slowest)
        assert d.used_from == d.frame + d.blocked
        assert rt.outputs[d.used_from].source is d.result
    paper = {f: latest for f, latest, _ in scorer.records["paper"]}
    for d in done:
        assert paper[d.frame] is d.result  # the paper credits the decision frame itself
    lines = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    late = [x for x in lines if x["type"] == "late"]
    assert [x["frame"] for x in late][: len(done)] == [d.frame for d in done]
    assert scorer.result() is not None


def test_rgb84_policy_sees_the_frame_and_refuses_a_source_without_rgb(tmp_path, capsys):
    from onnx_models import fake_policy

    from edge_buffet.data.synth import preset, write_dataset

    ds = write_dataset(preset("tiny", seed=1), tmp_path / "data")  # day -> night, dusk fog

    def perfect(s):
        return tuple(
            Detections(
                f.gt.xyxy[~f.gt.ignore],
                np.ones(int((~f.gt.ignore).sum())),
                f.gt.labels[~f.gt.ignore],
            )
            for f in s
        )

    sets = [PredictionSet(n, "rgb", {s.name: perfect(s) for s in ds}) for n in NAMES]
    table = PredictionTable.build(ds, sets, max_age=2)
    seq = table.sequences[0]
    means = [table.observation(r)[0].mean() for r in range(seq.start, seq.start + seq.length)]
    threshold = float(np.median(means))
    policy = fake_policy(tmp_path / "p.onnx", list(NAMES), threshold=threshold)
    choice = make_policy(str(policy), NAMES)
    assert choice.observation == "rgb84"
    rt = Runtime(
        [RecordedDetector(table, n) for n in NAMES],
        choice.policy,
        _profile(),
        10.0,
        observation=choice.observation,
        classes=3,
        rank=choice.rank,
        keep_outputs=True,
    )
    rt.run(TableSource(table, seq.name))
    for d in rt.decisions:  # the table's own 84x84 frame decides: dark -> fast, bright -> slow
        bright = table.observation(seq.start + d.frame)[0].mean() > threshold
        assert d.action == (2 if bright else 0)
    assert {d.action for d in rt.decisions} == {0, 2}  # the drive goes from day to night
    from edge_buffet.lab.build import build_from_kitti

    build_from_kitti(KITTI, max_age=0).save(tmp_path / "k.npz")
    kitti_policy = fake_policy(tmp_path / "k.onnx", ["pointrcnn", "rrc"])
    code = cli(
        f"run --table {tmp_path}/k.npz --profile kitti-buffet --policy {kitti_policy} "
        f"--out {tmp_path}/o --quiet"
    )
    err = capsys.readouterr().err
    assert code == 2 and "the policy looks at the RGB frame (rgb84)" in err
    assert not (tmp_path / "o" / "frames.jsonl").exists()


def test_an_output_folder_that_cannot_be_made_fails_before_the_first_frame(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    code = cli(f"run --frames 5 --out {blocker}/out --quiet")
    assert code == 2
    err = capsys.readouterr().err
    assert "cannot create output folder" in err and str(blocker) in err
    buffet, prof = _hog_buffet(tmp_path)
    code = cli(
        f"run --source {KITTI}/image_02/0001 --portfolio {buffet} --profile {prof} "
        f"--out {tmp_path}/o --mot {blocker}/m.txt --quiet"
    )
    assert code == 2 and "m.txt" in capsys.readouterr().err


def test_sigterm_mid_run_flushes_and_exits_0(tmp_path):
    args = ["--frames", "2000", "--realtime"]
    docs, summary = _interrupt(args, tmp_path / "out", signal.SIGTERM, 3000, 120)
    assert summary["stopped_early"] and summary["outputs"] == sum(
        d["type"] == "frame" for d in docs
    )
    assert summary["complete"] is False and not (tmp_path / "out" / "RUNNING").exists()


def test_soak_short_run_emits_every_frame_in_flat_memory(tmp_path):
    """bench/bench_runtime.py does 10k frames; here 3k: exactly one output line per frame
    and no memory growth after warm-up."""
    import psutil

    from edge_buffet.stream.sinks import JsonlSink

    rng = np.random.default_rng(0)
    n = 3000
    frames, preds = [], {k: [] for k in NAMES}
    for i in range(n):
        boxes = np.array([[10 + i % 50, 10, 60 + i % 50, 60]], np.float32)
        frames.append(Frame("long", i, i / 10, GroundTruth(boxes, [0])))
        for k in NAMES:
            preds[k].append(
                Detections(boxes + rng.normal(0, 2, (1, 4)).astype(np.float32), [0.9], [0])
            )
    ds = Dataset(ClassList(("car",)), (Sequence("long", 10.0, tuple(frames), 200, 100),))
    table = PredictionTable.build(
        ds,
        [PredictionSet(k, "rgb", {"long": tuple(preds[k])}) for k in NAMES],
        max_age=0,
        images=False,
    )
    proc, rss = psutil.Process(), []

    class Probe(Sink):
        def write(self, out):
            if out.frame % 500 == 0:
                rss.append(proc.memory_info().rss)

    rt = Runtime(
        [RecordedDetector(table, k) for k in NAMES],
        make_policy("random", NAMES).policy,
        _profile(),
        10.0,
        observation="none",
        sinks=[JsonlSink(tmp_path / "f.jsonl", ("car",)), Scorer("hold"), Probe()],
    )
    rt.run(TableSource(table, "long"))
    lines = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines if x["type"] == "frame"] == list(range(n))
    assert rt.stats.frames == n and len(rt.outputs) == 0  # nothing kept per frame
    assert max(rss[1:]) - rss[1] < 0.05 * rss[1]


def test_skipped_frame_numbers_do_not_stall_the_device_clock(table):
    """Frame t+k may never come (unreadable, dropped): the result is used from the next
    frame that does, and decisions go on."""
    rt = _runtime(table, _profile(), "single:slow", "quantile", "hold")
    caps = [c for c in TableSource(table, "s0") if c.index not in (3, 4, 11)]
    rt.run(caps)
    frames = [d.frame for d in rt.decisions]
    # slow blocks 3: frame 0's result is due at 3, used at 5 (3 and 4 never came); the
    # next decision is on 6; its result at 9, the next decision on 10 (11 never comes)
    assert frames[:3] == [0, 6, 10] and len(frames) >= 5
    assert rt.decisions[0].used_from == 5 and rt.decisions[1].used_from == 9
    assert all(d.used_from is not None for d in list(rt.decisions)[:-1])


def test_a_failed_decision_frame_keeps_the_latest_prediction_in_both_accountings(table):
    inner = [RecordedDetector(table, n) for n in NAMES]
    flaky = Flaky(inner[0], {2: "raise"})
    scorer = Scorer("hold", record=True)
    rt = Runtime(
        [flaky, inner[1], inner[2]],
        make_policy("single:fast", NAMES).policy,
        _profile(),
        10.0,
        RuntimeSettings(cooldown=0),
        observation="none",
        sinks=[scorer],
        keep_outputs=True,
    )
    rt.run(TableSource(table, "s0"))
    paper = {f: latest for f, latest, _ in scorer.records["paper"]}
    stream = {f: latest for f, latest, _ in scorer.records["streaming"]}
    assert rt.decisions[1].error and rt.decisions[1].frame == 1
    assert paper[1] is rt.decisions[0].result and stream[1] is rt.decisions[0].result
    assert paper[2] is rt.decisions[2].result  # and the next decision counts again
    assert len(scorer.records["paper"]) == len(scorer.records["streaming"]) == 23


def test_merged_source_pairs_by_frame_number(tmp_path):
    import shutil

    from edge_buffet.stream.sources import ImageFolderSource, MergedSource

    rgb, lidar = tmp_path / "rgb", tmp_path / "lidar"
    shutil.copytree(KITTI / "image_02" / "0001", rgb)
    shutil.copytree(KITTI / "image_02" / "0001", lidar)
    (lidar / "000015.png").write_bytes(b"broken")  # the lidar side loses frame 1
    src = MergedSource(
        ImageFolderSource(rgb), {"lidar": ImageFolderSource(lidar, modality="lidar")}
    )
    caps = list(src)
    assert [sorted(c.images) for c in caps] == [["lidar", "rgb"], ["rgb"], ["lidar", "rgb"]]
    assert src.counter.unreadable == 1


class _Recording:
    """A policy on every pixel of its observation (a fixed random linear map), which keeps
    each observation it was shown."""

    name = "recording"

    def __init__(self, channels: int, actions: int, seed: int = 0) -> None:
        self.w = np.random.default_rng(seed).normal(0, 1, (channels * 84 * 84, actions))
        self.seen: list[np.ndarray] = []

    def act(self, obs, info=None):
        self.seen.append(np.array(obs, copy=True))
        return int(np.argmax(obs.reshape(-1).astype(np.float64) @ self.w))

    def reset(self):
        pass


@pytest.fixture(scope="module")
def image_data(tmp_path_factory):
    """The tiny synthetic drive (day to night), written with its images."""
    from edge_buffet.data.synth import preset, write_dataset

    return write_dataset(preset("tiny", seed=2), tmp_path_factory.mktemp("img") / "data")


@pytest.fixture(scope="module")
def image_table(image_data):
    """The tiny synthetic drive with images; three detectors of different noise."""
    ds = image_data
    rng = np.random.default_rng(0)

    def noisy(s, sd):
        out = []
        for f in s:
            keep = ~f.gt.ignore
            b = f.gt.xyxy[keep] + rng.normal(0, sd, (int(keep.sum()), 4)).astype(np.float32)
            b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1)
            out.append(Detections(b, rng.uniform(0.3, 1, len(b)), f.gt.labels[keep]))
        return tuple(out)

    sets = [
        PredictionSet(n, "rgb", {s.name: noisy(s, sd) for s in ds})
        for n, sd in zip(NAMES, (6.0, 3.0, 0.5), strict=True)
    ]
    return PredictionTable.build(ds, sets, max_age=3)


def _env_and_runtime(tab, kind, mode="quantile", source=TableSource):
    """The env and the device-clock runtime on every sequence of ``tab`` with one
    recording policy each: the env's schedules, the runtime's actions, what each policy
    saw, and both age scales. ``source(table, name)``: the runtime's source."""
    profile = _profile(sampled=mode == "sampled")
    env = BuffetEnv(tab, profile, observation=kind, latency_mode=mode, record=True)
    pol_env = _Recording(env.obs_shape[0], len(NAMES))
    _, _, schedules = play(env, pol_env.act)
    pol_rt = _Recording(env.obs_shape[0], len(NAMES))
    rt = Runtime(
        [RecordedDetector(tab, n) for n in tab.detector_names],
        pol_rt,
        profile,
        10.0,
        RuntimeSettings(latency_mode=mode),
        observation=kind,
        classes=len(tab.classes),
        keep_outputs=True,
    )
    actions = []
    for seq in tab.sequences:
        rt.decisions.clear()
        rt.run(source(tab, seq.name))
        actions.append([d.action for d in rt.decisions])
    for a in pol_env.seen:
        assert a.shape == env.obs_shape and a.dtype == np.uint8
    return schedules, actions, pol_env.seen, pol_rt.seen, (env.age_scale, rt.age_scale)


@pytest.mark.parametrize(
    "kind,images,mode",
    [
        ("raster84+prev+age+boxes", False, "quantile"),
        ("raster84+state-noimage", False, "sampled"),
        ("none+prev+age+boxes", False, "quantile"),
        ("rgb84+state", True, "quantile"),
        ("both+prev+motion", True, "sampled"),
        ("none+bright+motion+age", True, "quantile"),
        ("none+flow+prev", True, "sampled"),
        ("rgb84+sharp+prev", True, "quantile"),
    ],
)
def test_decision_state_observations_equal_the_env_at_every_decision(
    table, image_table, kind, images, mode
):
    """The env and the device-clock runtime build the same observation, byte for byte, at
    every decision, for every decision-state variant, and so take the same actions."""
    tab = image_table if images else table
    schedules, actions, seen_env, seen_rt, scales = _env_and_runtime(tab, kind, mode)
    # slow: 330 ms at 10 Hz blocks 3 frames; sampled, its p99 (up to 528 ms) blocks 5
    assert scales == ((6, 6) if mode == "sampled" else (4, 4))
    assert actions == schedules
    assert len(seen_rt) == len(seen_env) >= 4 * len(tab.sequences)  # several a sequence
    for a, b in zip(seen_env, seen_rt, strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
    assert len({d for s in schedules for d in s}) >= 2  # the random map does switch detectors


class _LiveFrames(TableSource):
    """A table's sequence as a camera would give it: each frame's RGB image read from the
    data set, and nothing the table computed (no 84x84 observation, no sharpness)."""

    def __init__(self, table, name, dataset):
        super().__init__(table, name)
        self.frames = {f.index: f for f in dataset.sequence(name).frames}

    def __iter__(self):
        import dataclasses

        for cap in super().__iter__():
            rgb = self.frames[cap.frame.index].image("rgb")
            yield dataclasses.replace(cap, images={"rgb": rgb}, rgb84=None, sharpness=math.nan)


def test_sharp_feature_measured_on_the_live_frame_equals_the_tables(image_table, image_data):
    """Where the source gives only the RGB frame, the runtime measures its sharpness itself,
    and its observations are the env's byte for byte; the plane is 16 log2(1 + v) of the
    table's own value; the tiny drive's night (noisier, darker) changes it."""
    from edge_buffet.data.types import sharpness
    from edge_buffet.stream.observe import SHARP_SCALE

    tab = image_table
    schedules, actions, seen_env, seen_rt, _ = _env_and_runtime(
        tab, "none+sharp+prev", source=lambda t, name: _LiveFrames(t, name, image_data)
    )
    assert actions == schedules and len(seen_rt) == len(seen_env) > 0
    for a, b in zip(seen_env, seen_rt, strict=True):
        assert np.array_equal(a, b)
    first = image_data.sequences[0].frames[0]
    v = sharpness(first.image("rgb"))
    assert v == pytest.approx(float(tab.sharpness[0]), rel=1e-6) and v > 0
    # the planes: prev's three one-hot, then sharp
    assert seen_env[0][3, 0, 0] == min(255, round(SHARP_SCALE * math.log2(1 + v)))
    assert len({int(o[3, 0, 0]) for o in seen_env}) >= 3  # it varies along the drive


def test_sharp_on_a_table_without_sharpness_is_refused_before_the_first_frame(
    image_table, tmp_path
):
    """A table written before the sharpness was kept: the env and a run refuse a policy
    that reads ``sharp`` up front, in one line that says to rebuild, and write nothing."""
    import dataclasses

    from edge_buffet.stream.runner import PolicyChoice, run

    old = dataclasses.replace(
        image_table, sharpness=np.full(image_table.num_frames, np.nan, np.float32), _extra={}
    )
    with pytest.raises(InputError, match=r"reads 'sharp'.*rebuild it with table build"):
        BuffetEnv(old, _profile(), observation="none+sharp+prev")
    BuffetEnv(old, _profile(), observation="none+state")  # the other features still work
    choice = PolicyChoice(_Recording(4, len(NAMES)), "none+sharp+prev")
    detectors = [RecordedDetector(old, n) for n in old.detector_names]
    with pytest.raises(InputError, match=r"policy reads 'sharp'.*table:train-000.*rebuild"):
        run(TableSource(old, "train-000"), detectors, choice, _profile(), tmp_path / "out")
    assert not (tmp_path / "out" / "frames.jsonl").exists()


def test_decision_state_planes_hand_computed_and_bad_variants():
    from edge_buffet.core.errors import InputError
    from edge_buffet.stream.observe import (
        DecisionState,
        parse_observation,
        state_planes,
        state_values,
    )

    spec = parse_observation("raster84+boxes+state-noimage")
    assert spec.name == "raster84+prev+age+boxes"  # canonical order, no repeats
    assert spec.channels(classes=2, actions=3) == 3 + 3 + 1 + 1
    rgb = np.full((3, 84, 84), 100, np.uint8)
    prev = rgb.copy()
    prev[0] = 40  # the red channel moved by 60: mean |diff| over colours 20
    last = rgb.copy()
    last[2, :42] = 109  # the top half's blue moved by 9: grey 3 there (x16: 48), 0 below
    st = DecisionState(
        3,
        4.0,
        prev_action=1,
        age=3,
        boxes=5,
        mean_pixel=99.6,
        rgb84=rgb,
        prev_rgb84=prev,
        last_rgb84=last,
    )
    full = parse_observation("none+state")
    assert full.name == "none+prev+age+boxes+bright+motion+flow"  # the six, not sharp
    sharp = parse_observation("none+sharp+state")
    assert sharp.name == "none+prev+age+boxes+bright+motion+flow+sharp"
    # 16 log2(1 + 1023) = 160; clipped at 255; a variance of 0 (a flat frame) is 0
    for v, plane in [(1023.0, 160), (1e9, 255), (0.0, 0)]:
        got = state_values(parse_observation("none+sharp"), DecisionState(3, 4.0, sharpness=v))
        assert got.tolist() == [plane]
    # 255*3/4, 8*5; flow's plane mean is half of 48
    assert state_values(full, st).tolist() == [0, 255, 0, 191, 40, 100, 20, 24]
    planes = state_planes(full, st)
    assert planes.shape == (8, 84, 84) and (planes[:7] == planes[:7, :1, :1]).all()
    assert (planes[7, :42] == 48).all() and (planes[7, 42:] == 0).all()
    noisy = rgb.copy()
    noisy[:, ::2, ::2] += 8  # pixel noise, |diff| 4 on average (x16: 64), mostly gone ...
    noisy[:, 1::2, 1::2] -= 8  # ... in the 7x7 blocks: half keep 8 x 7/49 grey (18), half 0
    noisy_state = DecisionState(3, 4.0, rgb84=noisy, last_rgb84=rgb)
    assert state_values(parse_observation("none+flow"), noisy_state).tolist() == [9]
    first = DecisionState(3, 4.0, mean_pixel=10.0, rgb84=rgb, last_rgb84=last)  # no prediction
    assert state_values(full, first).tolist() == [0, 0, 0, 255, 0, 10, 0, 24]  # flow still
    assert state_values(
        full, DecisionState(3, 4.0, 0, age=9, boxes=99, mean_pixel=1, rgb84=rgb)
    ).tolist()[3:5] == [255, 255]
    for bad, msg in [
        ("raster42", "unknown observation 'raster42'"),
        ("raster84+speed", "unknown decision-state feature 'speed'"),
        ("none", "nothing to observe"),
    ]:
        with pytest.raises(InputError, match=msg):
            parse_observation(bad)
    with pytest.raises(InputError, match="'bright' needs the frame's image"):
        state_planes(parse_observation("none+bright"), DecisionState(3, 4.0))
    with pytest.raises(InputError, match="'flow' needs the frame's image"):
        state_planes(parse_observation("none+flow"), DecisionState(3, 4.0, last_rgb84=last))
    with pytest.raises(InputError, match=r"'sharp' needs the frame's image .*rebuild it"):
        state_planes(parse_observation("none+sharp"), DecisionState(3, 4.0, mean_pixel=9.0))
    # a stream's first frame: no frame before it, flow 0
    assert state_values(parse_observation("none+flow"), DecisionState(3, 4.0, rgb84=rgb)) == [0]


def test_a_policy_of_another_state_variant_is_refused_in_one_line(tmp_path, table):
    from onnx_models import fake_policy

    from edge_buffet.core.errors import InputError

    path = fake_policy(tmp_path / "p.onnx", list(NAMES), observation="raster84+prev", channels=4)
    choice = make_policy(str(path), NAMES)
    with pytest.raises(
        InputError,
        match=r"observes 4 channels of raster84\+prev, which for 2 classes and 3 detectors has 6",
    ):
        Runtime(
            [RecordedDetector(table, n) for n in NAMES],
            choice.policy,
            _profile(),
            10.0,
            observation=choice.observation,
            classes=2,
        )
    bad = fake_policy(tmp_path / "q.onnx", list(NAMES), observation="raster84+speed")
    with pytest.raises(InputError, match=r"q.onnx: unknown decision-state feature 'speed'"):
        make_policy(str(bad), NAMES)


def test_run_compares_the_policy_with_each_detector_alone(table, tmp_path, capsys):
    import yaml

    from edge_buffet.cli import main
    from edge_buffet.lab.oracle import run_policy
    from edge_buffet.stream.policies import SinglePolicy

    table.save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile())))
    base = ["run", "--table", str(tmp_path / "t.npz"), "--profile", str(tmp_path / "p.yaml")]
    base += ["--sequence", "s1", "--policy", "alternating", "--quiet"]
    assert main([*base, "--out", str(tmp_path / "a"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["singles"]) == set(NAMES)
    saved = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert saved["singles"] == doc["singles"]
    # each detector alone through the runtime scores what the env gives it on that sequence
    for acc in ("paper", "streaming"):
        env = BuffetEnv(table, _profile(), accounting=acc, observation="raster84", sequences=["s1"])
        for i, name in enumerate(NAMES):
            want = run_policy(env, SinglePolicy(i, name))[0]
            assert doc["singles"][name][acc]["AP@0.5:0.95"] == pytest.approx(want, abs=1e-6)
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    text = capsys.readouterr().out
    assert "The same 28 frames with each detector alone" in text and "over the best single" in text
    assert main([*base, "--out", str(tmp_path / "c"), "--no-compare", "--json"]) == 0
    assert "singles" not in json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("extrapolation", ["hold", "constant-velocity"])
@pytest.mark.parametrize("mode", ["quantile", "sampled"])
@pytest.mark.parametrize("kind", ["rgb84", "raster84", "lighting"])
def test_onnx_and_lighting_policies_run_the_same_in_the_env_and_the_runtime(
    table, image_table, tmp_path, kind, mode, extrapolation
):
    """An exported (ONNX) policy, and the lighting heuristic, make the same decisions in
    the env and in the device-clock runtime, in every latency mode and extrapolation; the
    runtime emits exactly the env's carried predictions' boxes and its own scorer gives the
    env's AP in both accountings."""
    from onnx_models import fake_policy

    from edge_buffet.stream.policies import OnnxPolicy

    tab = table if kind == "raster84" else image_table
    if kind == "lighting":  # on the mean pixel value of each decision frame
        spec = f"lighting:{NAMES[0]},{NAMES[-1]},100"
        observation = "raster84"

        def env_policy():
            return make_policy(spec, list(tab.detector_names)).policy
    else:
        channels = 3 if kind == "rgb84" else len(tab.classes) + 1
        # rgb84: frames darker than halfway between the drive's darkest and brightest pick
        # the first detector, brighter ones the last (so it switches whatever the scene);
        # raster84: how much of the frame the latest prediction's first-class boxes cover
        obs = [tab.observation(r) for r in range(tab.num_frames)] if kind == "rgb84" else []
        means = [float(o[0].mean()) for o in obs if o is not None] or [0.0]
        spec = str(
            fake_policy(
                tmp_path / "p.onnx",
                list(NAMES),
                kind,
                channels,
                threshold=((min(means) + max(means)) / 2 if kind == "rgb84" else 10.0),
            )
        )
        observation = kind

        def env_policy():
            return OnnxPolicy(spec, list(tab.detector_names))

    profile = _profile(sampled=mode == "sampled")
    rt = _runtime(tab, profile, spec, mode, extrapolation)
    actions, scored, emitted = [], [], []
    for seq in tab.sequences:
        scorer = Scorer(extrapolation)
        rt.outputs, rt.sinks = [], [scorer]
        rt.decisions.clear()
        rt.run(TableSource(tab, seq.name))
        actions.append([d.action for d in rt.decisions])
        scored.append(scorer.result())
        emitted.append(list(rt.outputs))
    for acc in ("paper", "streaming"):
        env = BuffetEnv(
            tab,
            profile,
            accounting=acc,
            observation=observation,
            extrapolation=extrapolation,
            latency_mode=mode,
            record=True,
        )
        ap, schedules, credits = _play_keeping_credits(env, env_policy().act)
        assert schedules == actions, acc
        if acc == "streaming":  # per frame, the emitted boxes are the env's carried ones
            for seq, cs, outs in zip(tab.sequences, credits, emitted, strict=True):
                _assert_emitted_is_carried(tab, seq, cs, outs, extrapolation)
        mine = sum(
            r[acc]["AP@0.5:0.95"] * s.length for r, s in zip(scored, tab.sequences, strict=True)
        )
        assert mine / tab.num_frames == pytest.approx(ap, abs=1e-5), acc
    assert sum(len(a) for a in actions) > 10
    assert len({a for s in actions for a in s}) >= 2  # the policy does switch detectors


@pytest.mark.parametrize(
    "spec,message",
    [
        ("lighting:fast,slow,x", "the threshold must be a mean pixel value in 0..255"),
        ("lighting:fast,slow,nan", "the threshold must be a mean pixel value in 0..255"),
        ("lighting:fast,slow,300", "the threshold must be a mean pixel value in 0..255"),
        ("lighting:fast,slow,1,2", "use lighting:DARK,BRIGHT[,THRESHOLD]"),
        ("lighting:fast,nope", "no detector 'nope'"),
    ],
)
def test_a_bad_lighting_policy_is_one_line(spec, message):
    with pytest.raises(InputError, match=re.escape(message)) as exc:
        make_policy(spec, list(NAMES))
    assert "\n" not in str(exc.value)
    assert make_policy("lighting:fast,slow,40", list(NAMES)).policy.threshold == 40.0


@pytest.mark.parametrize(
    "spec", ["random:-3", "random:abc", "random:1e3", "random:²", "random:" + "9" * 30]
)
def test_a_bad_random_seed_is_one_line(spec):
    with pytest.raises(InputError, match=r"random:SEED takes a seed in \[0, 2\*\*63 - 1\]"):
        make_policy(spec, list(NAMES))
    assert make_policy("random:7", list(NAMES)).policy is not None
