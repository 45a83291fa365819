"""A run owns its output folder: refusing an earlier run's outputs, --overwrite, the
RUNNING marker, complete true/false, SIGKILL, colliding paths, video formats, letterboxing,
file modes."""

import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import yaml
from cli_helpers import run as cli

import edge_buffet.stream.runner
from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import TEMP_TAG, atomic_write, create_temp_beside, temps_of
from edge_buffet.core.latency import parse_profile, profile_to_doc
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.stream.runner import RuntimeSettings, Sink, make_policy, run
from edge_buffet.stream.sinks import VideoSink, letterbox
from edge_buffet.stream.sources import Capture, Source, SourceInfo

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
FRAMES_DIR = KITTI / "image_02" / "0001"  # 3 real frames


# ------------------------------------------------------------------------------- helpers


class BoxDetector:
    """One box in the top-left quarter of whatever it sees."""

    modality = "rgb"
    classes = ClassList(("car",))

    def __init__(self, name: str = "box") -> None:
        self.name = name

    def detect(self, img):
        h, w = img.shape[:2]
        return Detections(np.array([[1, 1, w / 2, h / 2]], np.float32), [0.9], [0])


class Frames(Source):
    """Flat grey frames of the given (width, height) sizes; raises at ``fail_at``."""

    def __init__(self, sizes, fail_at=None):
        super().__init__()
        self.sizes, self.fail_at = list(sizes), fail_at
        self.info = SourceInfo("test-frames", 10.0, False, ("rgb",), ClassList(("car",)), None)
        self.closed = False

    def __iter__(self):
        for i, (w, h) in enumerate(self.sizes):
            if i == self.fail_at:
                raise RuntimeError("camera unplugged")
            img = np.full((h, w, 3), 200, np.uint8)
            yield Capture(i, i / 10, {"rgb": img}, width=float(w), height=float(h))

    def close(self):
        self.closed = True


def _profile(names=("box",)):
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {n: {"samples_ms": [50.0]} for n in names},
        }
    )


def _run(out, source=None, **kw):
    kw.setdefault("console", False)
    fields = set(RuntimeSettings.__dataclass_fields__)
    settings = RuntimeSettings(**{k: kw.pop(k) for k in list(kw) if k in fields})
    return run(
        source or Frames([(64, 48)] * 6),
        [BoxDetector()],
        make_policy("single:box", ["box"]),
        _profile(),
        out,
        settings,
        **kw,
    )


def _hog(tmp_path):
    """A HOG buffet (no model files) and a profile for it."""
    doc = {
        "schema": "edge-buffet-portfolio/1",
        "classes": ["car", "pedestrian", "cyclist"],
        "detectors": [
            {
                "name": "hog-fast",
                "modality": "rgb",
                "kind": "opencv-hog",
                "options": {"setting": "fast"},
            }
        ],
    }
    (tmp_path / "buffet.yaml").write_text(yaml.safe_dump(doc))
    prof = {
        "device": {"name": "cpu-test", "provenance": {"type": "recorded", "source": "test"}},
        "detectors": {"hog-fast": {"samples_ms": [60.0]}},
    }
    (tmp_path / "prof.yaml").write_text(yaml.safe_dump(prof))
    return f"--portfolio {tmp_path}/buffet.yaml --profile {tmp_path}/prof.yaml --policy single:hog-fast"


def _table(tmp_path):
    """A saved 12-frame table of two recorded detectors, and a profile for them."""
    rng = np.random.default_rng(1)
    frames, preds = [], {"a": [], "b": []}
    for i in range(12):
        boxes = np.array([[10 + 2 * i, 10, 50 + 2 * i, 50]], np.float32)
        frames.append(Frame("s0", i, i / 10, GroundTruth(boxes, [0])))
        for k in preds:
            preds[k].append(
                Detections(boxes + rng.normal(0, 2, (1, 4)).astype(np.float32), [0.9], [0])
            )
    ds = Dataset(ClassList(("car",)), (Sequence("s0", 10.0, tuple(frames), 200, 100),))
    sets = [PredictionSet(k, "rgb", {"s0": tuple(v)}) for k, v in preds.items()]
    PredictionTable.build(ds, sets, max_age=0, images=False).save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile(("a", "b")))))
    return f"--table {tmp_path}/t.npz --profile {tmp_path}/p.yaml --policy alternating --quiet"


def _input_video(path, frames=120, size=(320, 240)):
    """Blurred noise with a moving white box: hard to compress, so each frame of the
    annotated video is large (about 40 KB as JPEG) and the 32 KiB an AVI loses to a kill
    is a frame or two."""
    w, h = size
    bg = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (h, w, 3), np.uint8), (5, 5), 0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 20.0, (w, h))
    for i in range(frames):
        img = bg.copy()
        cv2.rectangle(img, (10 + (3 * i) % 80, 20), (50 + (3 * i) % 80, 80), (255, 255, 255), -1)
        writer.write(img)
    writer.release()


def _read_video(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            return out
        out.append(img)


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-buffet: error: ") and "\n" not in err, err
    return err


def _mode(path):
    return stat.S_IMODE(path.stat().st_mode)


# ----------------------------------------------------------- 1. a run owns its folder


def test_a_used_folder_is_refused_and_overwrite_removes_only_our_files(tmp_path, capsys):
    hog = _hog(tmp_path)
    out = tmp_path / "o"
    out.mkdir()  # an empty folder is fine
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet") == 0
    assert sorted(p.name for p in out.iterdir()) == ["frames.jsonl", "summary.json"]
    # someone else's files, and a stale temporary file of a summary write
    (out / "notes.txt").write_text("mine")
    (out / "sub").mkdir()
    (out / "sub" / "frames.jsonl").write_text("not in the run's folder itself")
    (out / ".other.tmp").write_text("not ours")
    stale = out / f".summary.json.0123abcd{TEMP_TAG}"
    stale.write_text("half a summary")
    (out / "summary.json").write_text('"old"')
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    capsys.readouterr()

    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet") == 2
    err = _one_line_error(capsys)
    assert f"output folder {out} already holds a run's outputs" in err
    for name in ("frames.jsonl", "summary.json", stale.name, "--overwrite"):
        assert name in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before

    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet --overwrite") == 0
    assert sorted(p.name for p in out.iterdir()) == [
        ".other.tmp",
        "frames.jsonl",
        "notes.txt",
        "sub",
        "summary.json",
    ]
    assert (out / "notes.txt").read_text() == "mine" and (out / ".other.tmp").exists()
    assert (out / "sub" / "frames.jsonl").read_text() == "not in the run's folder itself"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["outputs"] == 3


def test_existing_extra_outputs_need_overwrite_too(tmp_path, capsys):
    hog = _hog(tmp_path)
    coco = tmp_path / "c.json"
    coco.write_text("[]\n")
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {tmp_path}/o --coco {coco} --quiet") == 2
    err = _one_line_error(capsys)
    assert f"--coco {coco} already exists" in err and "--overwrite" in err
    assert not (tmp_path / "o").exists() and coco.read_text() == "[]\n"
    # a killed run's stale temporary file beside the target counts as well
    coco.unlink()
    stale = tmp_path / f".c.json.feedbeef{TEMP_TAG}"
    stale.write_text("[{")
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {tmp_path}/o --coco {coco} --quiet") == 2
    assert stale.name in _one_line_error(capsys)
    code = cli(
        f"run --source {FRAMES_DIR} {hog} --out {tmp_path}/o --coco {coco} --quiet --overwrite"
    )
    assert code == 0 and not stale.exists() and isinstance(json.loads(coco.read_text()), list)
    assert temps_of(coco) == []


def test_a_folder_in_use_by_a_live_run_is_refused_even_with_overwrite(tmp_path, capsys):
    hog = _hog(tmp_path)
    out = tmp_path / "o"
    out.mkdir()
    live = {"pid": os.getppid(), "host": socket.gethostname(), "started": "2025-01-01T00:00:00"}
    (out / "RUNNING").write_text(json.dumps(live))
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet --overwrite") == 2
    err = _one_line_error(capsys)
    assert f"output folder {out} is in use by a run still going (pid {os.getppid()}" in err
    assert sorted(p.name for p in out.iterdir()) == ["RUNNING"]
    # a dead process's marker: an unfinished run, refused without --overwrite, replaced with it
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / "RUNNING").write_text(json.dumps({**live, "pid": dead.pid}))
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet") == 2
    assert "the outputs of a run that did not finish (RUNNING)" in _one_line_error(capsys)
    assert cli(f"run --source {FRAMES_DIR} {hog} --out {out} --quiet --overwrite") == 0
    assert sorted(p.name for p in out.iterdir()) == ["frames.jsonl", "summary.json"]


# ------------------------------------------------- 2. the marker, complete true/false


class Probe(Sink):
    """A sink that looks at the folder during the run, and stops it at ``stop_at``."""

    def __init__(self, out, stop_at=None):
        self.out, self.stop_at, self.seen = out, stop_at, []

    def start(self, rt):
        self.rt = rt

    def write(self, out):
        marker = self.out / "RUNNING"
        self.seen.append(
            (
                json.loads(marker.read_text()) if marker.exists() else None,
                (self.out / "summary.json").exists(),
            )
        )
        if out.frame == self.stop_at:
            self.rt.stop()  # what the SIGINT/SIGTERM handler does


def test_the_marker_is_there_during_the_run_and_gone_after(tmp_path):
    out = tmp_path / "o"
    probe = Probe(out)
    t0 = time.time()
    doc = _run(out, sinks=[probe])
    assert len(probe.seen) == 6
    for marker, summary_there in probe.seen:
        assert marker is not None and not summary_there
        assert marker["pid"] == os.getpid() and marker["host"] == socket.gethostname()
        assert abs(marker["started_unix"] - t0) < 60 and marker["started"].startswith("20")
    assert not (out / "RUNNING").exists()
    saved = json.loads((out / "summary.json").read_text())
    assert saved == doc and doc["complete"] is True and doc["stopped_early"] is False
    assert doc["outputs"] == 6


def test_a_handled_stop_writes_the_summary_with_complete_false(tmp_path):
    out = tmp_path / "o"
    doc = _run(out, source=Frames([(64, 48)] * 50), sinks=[Probe(out, stop_at=3)])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["complete"] is False and saved["stopped_early"] is True
    assert saved["outputs"] == 4 == doc["outputs"]
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines if x["type"] == "frame"] == [0, 1, 2, 3]
    assert not (out / "RUNNING").exists()


def test_a_run_that_fails_midway_still_says_how_far_it_got(tmp_path):
    out = tmp_path / "o"
    source = Frames([(64, 48)] * 10, fail_at=4)
    with pytest.raises(RuntimeError, match="camera unplugged"):
        _run(out, source=source, coco=out / "c.json", mot=out / "m.txt")
    saved = json.loads((out / "summary.json").read_text())
    assert saved["complete"] is False and saved["outputs"] == 4
    assert saved["error"] == "RuntimeError: camera unplugged"
    assert source.closed and not (out / "RUNNING").exists()
    assert len(json.loads((out / "c.json").read_text())) == 4  # one box a frame, closed JSON
    assert len((out / "m.txt").read_text().splitlines()) == 4
    assert [p.name for p in out.iterdir() if TEMP_TAG in p.name] == []


def test_a_failure_before_the_first_frame_leaves_the_folder_as_it_was(tmp_path, monkeypatch):
    out = tmp_path / "o"
    with pytest.raises(InputError, match="has no timing for detector"):
        run(
            Frames([(64, 48)] * 3),
            [BoxDetector("other")],
            make_policy("single:other", ["other"]),
            _profile(),
            out,
            console=False,
        )
    assert not out.exists()
    # a sink that cannot be made: what was already made (frames.jsonl, the MOT temporary
    # file, the marker) is removed again
    import edge_buffet.stream.sinks as outputs

    def broken(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs.CocoSink, "__init__", broken)
    with pytest.raises(OSError, match="No space left"):
        _run(out, mot=out / "m.txt", coco=out / "c.json")
    assert out.is_dir() and list(out.iterdir()) == []


def test_compare_keeps_the_marker_until_the_summary_with_the_comparison(
    tmp_path, capsys, monkeypatch
):
    args = _table(tmp_path)
    out = tmp_path / "o"
    seen = []

    def compare_singles(reopen, detectors, profile, settings, **kw):
        seen.append(((out / "RUNNING").exists(), (out / "summary.json").exists()))
        return {"a": {}, "b": {}}

    monkeypatch.setattr(edge_buffet.stream.runner, "compare_singles", compare_singles)
    assert cli(f"run {args} --out {out} --json") == 0
    assert json.loads(capsys.readouterr().out)["singles"] == {"a": {}, "b": {}}
    assert seen == [(True, False)]
    saved = json.loads((out / "summary.json").read_text())
    assert saved["singles"] == {"a": {}, "b": {}} and saved["complete"] is True
    assert saved["policy"] == "alternating" and not (out / "RUNNING").exists()

    def interrupted(reopen, detectors, profile, settings, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(edge_buffet.stream.runner, "compare_singles", interrupted)
    assert cli(f"run {args} --out {out} --overwrite") == 130
    saved = json.loads((out / "summary.json").read_text())
    assert "singles" not in saved and saved["complete"] is True
    assert not (out / "RUNNING").exists()


# --------------------------------------------------------------------------- SIGKILL


def _start(args, out):
    return subprocess.Popen(
        [sys.executable, "-m", "edge_buffet", "run", *args.split(), "--out", str(out), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_frames(proc, path, n, wait_s=60):
    deadline = time.time() + wait_s
    while time.time() < deadline:
        if path.exists() and path.read_text().count('"type":"frame"') >= n:
            return
        assert proc.poll() is None, proc.communicate()[1]
        time.sleep(0.05)
    raise AssertionError(f"{path}: fewer than {n} frames after {wait_s} s")


@pytest.mark.parametrize("ext", [".avi", ".mp4"])
def test_sigkill_leaves_the_marker_whole_lines_and_a_video_that_plays(tmp_path, ext, capsys):
    src = tmp_path / "in.avi"
    _input_video(src)
    out = tmp_path / "o"
    video, coco, mot = out / f"v{ext}", tmp_path / "c.json", tmp_path / "m.txt"
    args = f"--source {src} {_hog(tmp_path)} --clock device --realtime --fps 20"
    args += f" --video {video} --coco {coco} --mot {mot}"
    proc = _start(args, out)
    _wait_for_frames(proc, out / "frames.jsonl", 15)
    marker = json.loads((out / "RUNNING").read_text())
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    # the marker says whose the folder was; there is no summary: the run did not finish
    assert marker["pid"] == proc.pid and (out / "RUNNING").exists()
    assert not (out / "summary.json").exists()
    text = (out / "frames.jsonl").read_text()
    assert text.endswith("\n")
    frames = [x for x in map(json.loads, text.splitlines()) if x["type"] == "frame"]
    assert len(frames) >= 15 and [x["frame"] for x in frames] == list(range(len(frames)))
    # MOT and COCO are only staged: the targets do not exist, a temporary file of ours does
    assert not coco.exists() and not mot.exists()
    assert len(temps_of(coco)) == len(temps_of(mot)) == 1
    if ext == ".avi":  # written in place, 32 KiB at a time: plays up to a frame or two ago
        got = _read_video(video)
        assert len(frames) - 2 <= len(got) <= len(frames) and got[0].shape == (240, 320, 3)
        assert not temps_of(video)
    else:  # an MP4 without its index does not play: it was staged too
        assert not video.exists() and len(temps_of(video)) == 1
        assert _read_video(temps_of(video)[0]) == []

    # a later run sees an unfinished run, and --overwrite clears it, temporary files included
    capsys.readouterr()
    assert cli(f"run {args} --out {out} --quiet --frames 3") == 2
    err = _one_line_error(capsys)
    assert "the outputs of a run that did not finish (RUNNING, frames.jsonl" in err
    assert cli(f"run {args.replace('--realtime', '')} --out {out} --frames 3 --overwrite") == 0
    assert not temps_of(coco) and not temps_of(mot) and not temps_of(video)
    assert sorted(p.name for p in out.iterdir()) == ["frames.jsonl", "summary.json", video.name]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["video"]["frames"] == 3
    assert len(_read_video(video)) == 3 and isinstance(json.loads(coco.read_text()), list)


_SINK_WRITER = """
import sys, numpy as np
from pathlib import Path
from types import SimpleNamespace
from edge_buffet.core.detections import Detections
from edge_buffet.stream.sinks import VideoSink
sink = VideoSink(Path(sys.argv[1]), 10.0)
rng = np.random.default_rng(0)
for i in range(10_000):
    img = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)  # noise: big encoded frames
    cap = SimpleNamespace(images={"rgb": img})
    sink.append(SimpleNamespace(source=None, dets=Detections.empty(), age=None, capture=cap))
    print(i + 1, flush=True)
"""


def test_a_killed_mkv_plays_up_to_its_last_256_kib(tmp_path):
    path = tmp_path / "v.mkv"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SINK_WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    written = 0
    while written < 200 and not (path.exists() and path.stat().st_size > 1_000_000):
        written = int(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    got = _read_video(path)
    assert 0 < len(got) <= written and got[0].shape == (240, 320, 3)


# ------------------------------------------------------- 3. collisions, video formats


SAME = "the same file as the run's"


@pytest.mark.parametrize(
    "extra, option, shown, reason",
    [
        ("--mot {o}/frames.jsonl", "--mot", "{o}/frames.jsonl", f"{SAME} frames.jsonl"),
        ("--coco {o}/summary.json", "--coco", "{o}/summary.json", f"{SAME} summary.json"),
        ("--video {o}/RUNNING", "--video", "{o}/RUNNING", f"{SAME} RUNNING"),
        ("--coco {t}/link.json", "--coco", "{t}/link.json", f"{SAME} summary.json"),
        ("--mot {t}/x.txt --coco {t}/x.txt", "--coco", "{t}/x.txt", "are the same file"),
        ("--mot {t}/x.json --coco {t}/d/../x.json", "--coco", "{t}/d/../x.json", "are the same"),
        ("--mot {t}/v.avi --video {t}/v.avi", "--video", "{t}/v.avi", "are the same file"),
        ("--video {o}", "--video", "{o}", "the same path as the output folder"),
        ("--video {t}/v.webm", "--video", "{t}/v.webm", "unknown video format '.webm'; use .avi"),
        ("--video {t}/v", "--video", "{t}/v", "no video format (no suffix); use .avi"),
    ],
)
def test_colliding_outputs_and_unknown_video_formats_fail_before_anything(
    tmp_path, capsys, extra, option, shown, reason
):
    o, t = tmp_path / "o", tmp_path
    (t / "link.json").symlink_to(o / "summary.json")  # dangling: o does not exist yet
    (t / "d").mkdir()
    fmt = {"o": o, "t": t}
    # the source does not exist: the outputs are checked before it is opened
    code = cli(f"run --source {t}/missing.mp4 --out {o} " + extra.format(**fmt))
    assert code == 2
    err = _one_line_error(capsys)
    assert f"{option} {shown.format(**fmt)}" in err and reason in err, err
    assert "source not found" not in err
    assert sorted(p.name for p in t.iterdir()) == ["d", "link.json"]  # nothing written


def test_a_video_of_a_source_without_images_is_refused(tmp_path, capsys):
    args = _table(tmp_path)
    assert cli(f"run {args} --out {tmp_path}/o --video {tmp_path}/v.avi --no-compare") == 2
    err = _one_line_error(capsys)
    assert f"--video {tmp_path}/v.avi: the source table:s0 has no images" in err
    assert not (tmp_path / "o").exists() and not (tmp_path / "v.avi").exists()


# --------------------------------------------------------------------- 4. letterbox


def test_frames_of_another_size_are_letterboxed_into_the_video_and_counted(tmp_path):
    out = tmp_path / "o"
    sizes = [(160, 120), (160, 120), (320, 120), (80, 240), (160, 120), (161, 121)]
    doc = _run(out, source=Frames(sizes), video=out / "v.avi")
    assert doc["video"] == {
        "path": str(out / "v.avi"),
        "frames": 6,
        "resized": 3,
        "size": [160, 120],
    }
    assert json.loads((out / "summary.json").read_text())["video"] == doc["video"]
    got = _read_video(out / "v.avi")
    assert len(got) == 6 and all(img.shape == (120, 160, 3) for img in got)
    wide, tall = got[2].mean(axis=2), got[3].mean(axis=2)
    # 320x120 scaled to 160x60, centred: black bands above and below
    assert wide[:20].max() < 40 and wide[100:].max() < 40 and wide[60, 100] > 150
    # 80x240 scaled to 40x120: black bands left and right
    assert tall[:, :50].max() < 40 and tall[:, 110:].max() < 40 and tall[100, 80] > 150
    assert got[0].mean() > 100  # a frame of the first size is drawn as it is


def test_letterbox_keeps_the_aspect_ratio():
    img = np.full((10, 40, 3), 255, np.uint8)
    out = letterbox(img, (20, 20))
    assert out.shape == (20, 20, 3)
    assert out[:7].max() == 0 and out[13:].max() == 0 and out[8:12].min() == 255


# ------------------------------------------------------- 5. temporary files, file modes


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_outputs_get_the_usual_permissions(tmp_path, umask):
    out = tmp_path / "o"
    modes = {}

    class Marker(Sink):
        def write(self, o):
            modes.setdefault("RUNNING", _mode(out / "RUNNING"))

    old = os.umask(umask)
    try:
        _run(
            out,
            mot=out / "m.txt",
            coco=out / "c.json",
            video=out / "v.mp4",
            sinks=[Marker()],
        )
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    for name in ("frames.jsonl", "summary.json", "m.txt", "c.json", "v.mp4"):
        modes[name] = _mode(out / name)
    assert modes == dict.fromkeys(modes, want) and len(modes) == 6
    assert sorted(p.name for p in out.iterdir()) == [
        "c.json",
        "frames.jsonl",
        "m.txt",
        "summary.json",
        "v.mp4",
    ]
    assert len(_read_video(out / "v.mp4")) == 6


def test_temporary_files_are_recognisable_and_atomic_write_uses_them(tmp_path):
    target = tmp_path / "c.json"
    tmp, fd = create_temp_beside(target, ".mp4")
    os.close(fd)
    assert tmp.parent == tmp_path and tmp.name.startswith(".c.json.")
    assert tmp.name.endswith(TEMP_TAG + ".mp4")
    for name in (".c.json.tmp", ".c.json.1234.tmp", "c.json.0123abcd" + TEMP_TAG, ".cc.json.x"):
        (tmp_path / name).write_text("")
    (tmp_path / (".d.json.0123abcd" + TEMP_TAG)).write_text("")
    assert temps_of(target) == [tmp]
    old = os.umask(0o077)
    try:
        with atomic_write(tmp_path / "s.json") as fh:
            fh.write("{}")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "s.json") == 0o600  # the umask's, not always mkstemp's
    with atomic_write(tmp_path / "s.json") as fh:
        fh.write("{}")
    assert _mode(tmp_path / "s.json") == 0o666 & ~old


def test_an_unwritable_video_size_is_an_error_not_silence(tmp_path, monkeypatch):
    import edge_buffet.stream.sinks as outputs

    class Closed:
        def isOpened(self):
            return False

        def release(self):
            pass

    sink = VideoSink(tmp_path / "v.avi", 10.0)  # checks the format with the real writer
    monkeypatch.setattr(outputs, "_writer", lambda *a: Closed())

    cap = SimpleNamespace(images={"rgb": np.zeros((10, 10, 3), np.uint8)})
    out = SimpleNamespace(source=None, dets=Detections.empty(), age=None, capture=cap)
    with pytest.raises(InputError, match=r"--video .*v.avi: OpenCV cannot write 10x10 frames"):
        sink.append(out)
