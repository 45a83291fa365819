"""Stopping a run, and runs that would be silently wrong (issue 16): every wait wakes on a
stop, a second signal still writes the summary (exit 130), timestamp jumps are not slept
through, a policy or buffet that cannot act on the source is refused before the first
frame (or, with --allow-fallback, runs the fallback and says so), and a lost live source
is reported (summary source_lost, exit 3)."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from cli_helpers import run as cli

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import parse_profile
from edge_buffet.stream.runner import (
    EXIT_SOURCE_LOST,
    RuntimeSettings,
    Sink,
    make_policy,
    open_source,
    run,
)
from edge_buffet.stream.sources import (
    Capture,
    Counter,
    ImageFolderSource,
    LiveSource,
    MergedSource,
    Source,
    SourceInfo,
    max_gap,
    paced,
)

ROOT = Path(__file__).resolve().parent.parent
#: a stop must end a run within this (the waits poll every 0.05 s: generous for a loaded
#: machine, far below the 30 s OpenCV read timeout or a day-long pacing sleep)
STOP_BOUND_S = 2.0
#: the TCP tests read an AVI over tcp:// through OpenCV's FFmpeg backend
needs_ffmpeg = pytest.mark.skipif(
    not re.search(r"FFMPEG:\s+YES", cv2.getBuildInformation()),
    reason="this OpenCV has no FFmpeg (tcp:// streams)",
)


# ------------------------------------------------------------------------------- helpers


class BoxDetector:
    """One box in the top-left quarter of whatever it sees."""

    classes = ClassList(("car",))

    def __init__(self, name="box", modality="rgb"):
        self.name, self.modality = name, modality

    def detect(self, img):
        h, w = img.shape[:2]
        return Detections(np.array([[1, 1, w / 2, h / 2]], np.float32), [0.9], [0])


def _profile(names=("box",)):
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {n: {"samples_ms": [50.0]} for n in names},
        }
    )


class FakeLive(LiveSource):
    """A live source: ``frames`` grey frames, then ``then``: ``stall`` (a read that never
    returns until the test ends), ``end`` (the stream ends) or ``raise`` (a reader error).
    Records whether the capture was released while a read was under way."""

    def __init__(self, frames=3, then="stall", size=(64, 48)):
        super().__init__()
        self.info = SourceInfo("fake-live", 10.0, True, ("rgb",), ClassList(("car",)), None, size)
        self.n, self.then, self.size = frames, then, size
        self.sent = 0
        self.stalled = threading.Event()
        self.unblock = threading.Event()
        self.reading = False
        self.released: list[bool] = []  # per release: was a read under way

    def read_frame(self):
        self.reading = True
        try:
            if self.sent < self.n:
                self.sent += 1
                time.sleep(0.01)
                w, h = self.size
                return np.full((h, w, 3), 100, np.uint8)
            if self.then == "raise":
                raise RuntimeError("connection reset by peer\nsecond line")
            if self.then == "stall":
                self.stalled.set()
                self.unblock.wait(60)
            return None
        finally:
            self.reading = False

    def release(self):
        self.released.append(self.reading)


class Grab(Sink):
    """A sink that hands the test the runtime (to stop it) once the run starts."""

    def __init__(self):
        self.rt = None
        self.started = threading.Event()

    def start(self, rt):
        self.rt = rt
        self.started.set()


def _in_thread(fn, timeout=30.0):
    """fn() in a daemon thread, so a regression that hangs fails the test instead of
    hanging it: returns (thread, box) where box gets "result" or "error"."""
    box: dict = {}

    def target():
        try:
            box["result"] = fn()
        except BaseException as exc:  # handed to the test
            box["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, box


def _run(source, out, detectors=None, policy="single:box", **kw):
    detectors = detectors or [BoxDetector()]
    names = [d.name for d in detectors]
    kw.setdefault("console", False)
    settings = _settings(kw)
    return run(source, detectors, make_policy(policy, names), _profile(names), out, settings, **kw)


def _settings(kw):
    """The runtime's settings among ``kw`` (taken out of it)."""
    fields = set(RuntimeSettings.__dataclass_fields__)
    return RuntimeSettings(**{k: kw.pop(k) for k in list(kw) if k in fields})


def _frame_lines(out):
    path = Path(out) / "frames.jsonl"
    if not path.exists():
        return []
    return [d for d in map(json.loads, path.read_text().splitlines()) if d["type"] == "frame"]


def _sigint_and_wait(proc):
    """SIGINT to ``proc``, then wait for it to exit: its stderr and the seconds it took."""
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return err, time.monotonic() - t0


def _one_line_error(capsys):
    err = capsys.readouterr().err.strip()
    assert err.startswith("edge-buffet: error: ") and "\n" not in err, err
    return err


def _write_images(folder, n, size, start=0):
    folder.mkdir(parents=True, exist_ok=True)
    w, h = size
    for i in range(n):
        img = np.full((h, w, 3), 60 + 20 * i, np.uint8)
        cv2.rectangle(img, (4 + 2 * i, 4), (w // 2, h // 2), (255, 255, 255), -1)
        cv2.imwrite(str(folder / f"{start + i:06d}.png"), img)
    return folder


def _hog(tmp_path, modalities=("rgb",)):
    """A HOG buffet (no model file): one detector per modality, and a profile for it."""
    dets = [
        {
            "name": f"hog-{m}",
            "modality": m,
            "kind": "opencv-hog",
            "options": {"setting": "fast"},
        }
        for m in modalities
    ]
    doc = {"schema": "edge-buffet-portfolio/1", "classes": ["pedestrian"], "detectors": dets}
    (tmp_path / "buffet.yaml").write_text(yaml.safe_dump(doc))
    prof = {
        "device": {"name": "cpu-test", "provenance": {"type": "recorded", "source": "test"}},
        "detectors": {d["name"]: {"samples_ms": [60.0]} for d in dets},
    }
    (tmp_path / "prof.yaml").write_text(yaml.safe_dump(prof))
    return f"--portfolio {tmp_path}/buffet.yaml --profile {tmp_path}/prof.yaml"


def _write_avi(path, frames=40, size=(64, 48)):
    w, h = size
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (w, h)
    )
    for i in range(frames):
        img = np.full((h, w, 3), 5 * i, np.uint8)
        cv2.rectangle(img, (2 + i % 20, 4), (30 + i % 20, 30), (255, 255, 255), -1)
        writer.write(img)
    writer.release()
    return path.read_bytes()


class StreamServer:
    """A local TCP server that sends the first half of an AVI file, then either stalls
    (keeps the connection open, sends nothing) or closes the connection."""

    def __init__(self, data, then):
        self.data, self.then = data, then
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.url = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.done = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            conn.sendall(self.data[: len(self.data) // 2])
            if self.then == "stall":
                self.done.wait(60)

    def close(self):
        self.done.set()
        self.sock.close()


def _spawn(args, code=None):
    """`python -m edge_buffet ARGS` (or `python -c CODE ARGS`) in the repository."""
    cmd = [sys.executable, *(["-c", code] if code else ["-m", "edge_buffet"]), *args]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for_frames(proc, out, n, timeout=90.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if len(_frame_lines(out)) >= n:
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended early (rc {proc.returncode}): {proc.communicate()[1]}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"no {n} frames in {out}/frames.jsonl within {timeout} s")


# ------------------------------------------------------------------- 1. stopping promptly


@pytest.mark.parametrize("clock", ["device", "wall"])
def test_stop_ends_a_run_on_a_stalled_live_source_at_once(tmp_path, clock):
    src, grab = FakeLive(3, "stall"), Grab()
    out = tmp_path / "o"
    thread, box = _in_thread(lambda: _run(src, out, clock=clock, sinks=[grab]))
    try:
        assert src.stalled.wait(20) and grab.started.wait(20)
        deadline = time.monotonic() + 20  # every frame read is answered or dropped
        while grab.rt.stats.frames + src.counter.dropped < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # stalled: no frame comes, the run waits
        assert thread.is_alive()
        t0 = time.monotonic()
        grab.rt.stop()
        thread.join(STOP_BOUND_S)
        took = time.monotonic() - t0
        assert not thread.is_alive(), "the stop did not end the wait on the stalled reader"
        assert took < STOP_BOUND_S
        doc = box["result"]
        assert doc["stopped_early"] and doc["complete"] is False and "source_lost" not in doc
        assert doc["outputs"] + doc["dropped"] == 3 == doc["frames"]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["complete"] is False and not (out / "RUNNING").exists()
        assert len(_frame_lines(out)) == doc["outputs"]
        # the reader is still in its read: the capture is not released under it
        assert src.released == []
    finally:
        src.unblock.set()
    deadline = time.monotonic() + 10
    while not src.released and time.monotonic() < deadline:
        time.sleep(0.01)
    assert src.released == [False]  # released by the reader itself, once its read returned


def test_frames_limit_on_a_stalled_live_source_is_no_loss(tmp_path):
    src = FakeLive(3, "stall")
    thread, box = _in_thread(lambda: _run(src, tmp_path / "o", limit=1))
    thread.join(10)
    src.unblock.set()
    assert not thread.is_alive()
    doc = box["result"]
    assert doc["outputs"] == 1 and doc["complete"] is True and "source_lost" not in doc


@needs_ffmpeg
def test_sigint_stops_a_run_on_a_stalled_tcp_stream_at_once(tmp_path):
    """A real stream: a local server sends half an AVI over TCP, then nothing; OpenCV's
    read would wait 30 s. One SIGINT ends the run at once, exit 0, summary written."""
    server = StreamServer(_write_avi(tmp_path / "in.avi"), "stall")
    out = tmp_path / "o"
    proc = _spawn(["run", "--source", server.url, *_hog(tmp_path).split(), "--out", str(out)])
    try:
        _wait_for_frames(proc, out, 1)
        time.sleep(0.5)  # the sent half is read: the reader now waits in OpenCV's read
        err, took = _sigint_and_wait(proc)
    finally:
        proc.kill()
        server.close()
    assert proc.returncode == 0, err
    assert took < STOP_BOUND_S + 1.0, f"{took:.1f} s from SIGINT to exit"  # + interpreter exit
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["stopped_by"] == "SIGINT"
    assert "source_lost" not in summary and "Traceback" not in err
    assert summary["outputs"] == len(_frame_lines(out)) and not (out / "RUNNING").exists()


STUCK = """
import sys, threading
import numpy as np
import edge_buffet.stream.runner
from edge_buffet.stream.sources import Capture, Source, SourceInfo

class Stuck(Source):
    '''A plugin source whose read hangs in code that does not look at the stop.'''
    def __init__(self):
        super().__init__()
        self.info = SourceInfo("stuck", 10.0, False, ("rgb",), None, None, (64, 48))
    def __iter__(self):
        for i in range(2):
            img = np.full((48, 64, 3), 90, np.uint8)
            yield Capture(i, i / 10, {"rgb": img}, width=64.0, height=48.0)
        threading.Event().wait()

edge_buffet.stream.runner.open_source = lambda *a, **k: Stuck()
from edge_buffet.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_second_sigint_ends_a_stuck_run_with_the_summary_and_exit_130(tmp_path):
    out = tmp_path / "o"
    args = ["run", "--source", "stuck", *_hog(tmp_path).split(), "--out", str(out), "--quiet"]
    proc = _spawn(args, STUCK)
    try:
        _wait_for_frames(proc, out, 2)
        proc.send_signal(signal.SIGINT)
        time.sleep(1.0)
        assert proc.poll() is None  # the source ignores the stop: the first signal waits
        assert not (out / "summary.json").exists()
        err, took = _sigint_and_wait(proc)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert took < STOP_BOUND_S + 1.0
    assert "Traceback" not in err and err.strip().endswith("edge-buffet: interrupted"), err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["interrupted"] == "second signal"
    assert summary["stopped_by"] == "SIGINT" and summary["outputs"] == 2
    assert "error" not in summary and not (out / "RUNNING").exists()


# ----------------------------------------------------------------- pacing and timestamps


def _coco_with_a_jump(tmp_path, times):
    """A COCO-style video of small images whose timestamps are ``times``."""
    _write_images(tmp_path / "img", len(times), (64, 48))
    doc = {
        "categories": [{"id": 1, "name": "car"}],
        "videos": [{"id": 1, "name": "v", "fps": 10.0, "width": 64, "height": 48}],
        "images": [
            {
                "id": i + 1,
                "video_id": 1,
                "frame_index": i,
                "file_name": f"img/{i:06d}.png",
                "timestamp": t,
            }
            for i, t in enumerate(times)
        ],
        "annotations": [],
    }
    path = tmp_path / "coco.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("clock", ["wall", "device-realtime"])
def test_a_timestamp_jump_is_a_discontinuity_not_a_sleep(tmp_path, clock, capsys):
    times = [0.0, 0.1, 0.2, 1e6, 1e6 + 0.1, 1e6 + 0.2]
    source = open_source(str(_coco_with_a_jump(tmp_path, times)))
    kw = {"clock": "wall"} if clock == "wall" else {"clock": "device", "realtime": True}
    out = tmp_path / "o"
    thread, box = _in_thread(lambda: _run(source, out, **kw))
    thread.join(30)
    assert not thread.is_alive(), "the run slept through the timestamp jump"
    doc = box["result"]
    assert doc["discontinuities"] == 1 and doc["complete"] is True
    assert doc["outputs"] + doc["dropped"] == 6 and doc["wall_s"] < 20
    err = capsys.readouterr().err
    assert err.count("a discontinuity, not slept through") == 1 and "before frame 3" in err
    assert json.loads((out / "summary.json").read_text())["discontinuities"] == 1
    if clock == "wall":  # paced on: frame 3 is due one period after frame 2
        stamps = {d["frame"]: d["capture_time"] for d in _frame_lines(out)}
        assert max(stamps.values()) < 5


def _caps(times):
    img = np.zeros((4, 4, 3), np.uint8)
    return iter(Capture(i, t, {"rgb": img}) for i, t in enumerate(times))


def test_paced_does_not_sleep_through_jumps_and_wakes_on_stop():
    assert max_gap(10.0) == 1.0 and max_gap(2.0) == 5.0  # max(1 s, 10 frame periods)
    jumps = []
    t0 = time.monotonic()
    # starts at 5 s (moved to 0, silently), jumps 1e6 s ahead, then 1e6 s back
    thread, box = _in_thread(
        lambda: list(
            paced(
                _caps([5.0, 5.1, 1e6, 1e6 + 0.1, 0.5]),
                10.0,
                Counter(),
                None,
                lambda cap, gap: jumps.append((cap.index, round(gap))),
            )
        )
    )
    thread.join(20)
    assert not thread.is_alive(), "paced slept through the jump"
    caps = box["result"]
    assert time.monotonic() - t0 < 20
    assert [c.index for c in caps] == [0, 1, 2, 3, 4] and jumps == [(2, 999995), (4, -1000000)]
    assert [round(c.capture_time, 6) for c in caps] == [0.0, 0.1, 0.2, 0.3, 0.4]
    # a real wait (0.2 fps: the next frame 5 s later) ends on the stop
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    thread, box = _in_thread(lambda: list(paced(_caps([0.0, 5.0]), 0.2, Counter(), stop)))
    thread.join(20)
    assert [c.index for c in box["result"]] == [0]
    assert 0.25 < time.monotonic() - t0 < STOP_BOUND_S


class Hangs(BoxDetector):
    """A detector whose detection never ends (until the test lets it go)."""

    def __init__(self):
        super().__init__("hangs")
        self.entered = threading.Event()
        self.unblock = threading.Event()

    def detect(self, img):
        self.entered.set()
        self.unblock.wait(60)
        return super().detect(img)


class Frames(Source):
    """``n`` grey frames of a file (not live)."""

    def __init__(self, n=20):
        super().__init__()
        self.n = n
        self.info = SourceInfo("frames", 10.0, False, ("rgb",), ClassList(("car",)), n, (64, 48))

    def __iter__(self):
        for i in range(self.n):
            img = np.full((48, 64, 3), 80, np.uint8)
            yield Capture(i, i / 10, {"rgb": img}, width=64.0, height=48.0)


@pytest.mark.parametrize("clock", ["device", "wall"])
def test_stop_ends_the_wait_on_a_hung_detector(tmp_path, clock):
    """A detection that hangs under a 60 s timeout: the stop does not wait for it (and it
    is no fault: it was abandoned, not timed out)."""
    det, grab = Hangs(), Grab()
    out = tmp_path / "o"
    kw = {"clock": clock, "timeout_ms": 60_000, "sinks": [grab]}
    thread, box = _in_thread(lambda: _run(Frames(), out, [det], "single:hangs", **kw))
    try:
        assert det.entered.wait(20) and grab.started.wait(20)
        time.sleep(0.3)
        t0 = time.monotonic()
        grab.rt.stop()
        thread.join(STOP_BOUND_S)
        assert not thread.is_alive(), "the stop did not end the wait on the detector"
    finally:
        det.unblock.set()
    doc = box["result"]
    assert doc["stopped_early"] and doc["complete"] is False and doc["faults"] == {}
    assert time.monotonic() - t0 < STOP_BOUND_S and doc["outputs"] >= 1
    assert doc["outputs"] == len(_frame_lines(out))


# ---------------------------------------------------------- 2. refusals and --allow-fallback


def test_a_named_single_whose_modality_the_source_lacks_is_refused(tmp_path, capsys):
    frames = _write_images(tmp_path / "rgb", 3, (96, 64))
    hog = _hog(tmp_path, ("rgb", "lidar"))
    out = tmp_path / "o"
    assert cli(f"run --source {frames} {hog} --policy single:hog-lidar --out {out} --quiet") == 2
    err = _one_line_error(capsys)
    assert "--policy single:hog-lidar: hog-lidar takes lidar" in err and "hog-rgb" in err
    assert "--allow-fallback" in err and not out.exists()  # refused before the folder is made
    code = cli(
        f"run --source {frames} {hog} --policy single:hog-lidar --out {out} --quiet --json "
        "--allow-fallback"
    )
    assert code == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    notes = [x for x in captured.err.splitlines() if "fallback" in x]
    assert len(notes) == 1 and "hog-rgb runs where the policy picks hog-lidar" in notes[0]
    assert doc["usage"] == {"hog-rgb": 1.0, "hog-lidar": 0.0} and doc["outputs"] == 3
    assert "hog-rgb runs where the policy picks hog-lidar" in doc["fallback"]
    assert doc["complete"] is True


def test_a_buffet_the_source_cannot_feed_is_refused(tmp_path, capsys):
    frames = _write_images(tmp_path / "rgb", 3, (96, 64))
    hog = _hog(tmp_path, ("lidar",))
    out = tmp_path / "o"
    assert cli(f"run --source {frames} {hog} --out {out} --quiet") == 2
    err = _one_line_error(capsys)
    assert "no detector of the buffet can run on" in err and "hog-lidar lidar" in err
    assert not (out / "frames.jsonl").exists()
    assert cli(f"run --source {frames} {hog} --out {out} --quiet --json --allow-fallback") == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["decisions"] == 0 and doc["outputs"] == 3
    assert "every frame answered with no boxes" in doc["fallback"]
    assert sum("fallback" in x for x in captured.err.splitlines()) == 1
    assert all(f["boxes"] == [] for f in _frame_lines(out))


def test_a_modality_source_of_another_size_is_refused_or_scaled(tmp_path, capsys):
    rgb = _write_images(tmp_path / "rgb", 3, (96, 64))
    lidar = _write_images(tmp_path / "lidar", 3, (48, 32))
    hog = _hog(tmp_path, ("lidar",))
    out = tmp_path / "o"
    base = f"run --source {rgb} --modality-source lidar={lidar} {hog} --out {out} --quiet"
    assert cli(base) == 2
    err = _one_line_error(capsys)
    assert "--modality-source lidar: its frames are 48x32, the main source's 96x64" in err
    assert not (out / "frames.jsonl").exists()
    assert cli(base + " --json --allow-fallback") == 0
    doc = json.loads(capsys.readouterr().out)
    assert "lidar frames scaled to 96x64" in doc["fallback"] and doc["outputs"] == 3
    assert doc["usage"] == {"hog-lidar": 1.0}

    # the boxes are in the main frame's pixels (a detector that boxes its input's quarter)
    def merged():
        return MergedSource(
            ImageFolderSource(rgb), {"lidar": ImageFolderSource(lidar, modality="lidar")}
        )

    det = [BoxDetector("box", "lidar")]
    with pytest.raises(InputError, match="its frames are 48x32"):
        _run(merged(), tmp_path / "o2", det)
    assert not (tmp_path / "o2" / "frames.jsonl").exists()
    _run(merged(), tmp_path / "o2", det, allow_fallback=True)
    boxes = [f["boxes"] for f in _frame_lines(tmp_path / "o2") if f["boxes"]]
    assert boxes and all(b == [[1.0, 1.0, 48.0, 32.0]] for b in boxes)


class Undeclared(Source):
    """Frames of ``size`` whose size is not known before the first frame."""

    def __init__(self, size, modality="rgb"):
        super().__init__()
        self.size, self.modality = size, modality
        self.info = SourceInfo(f"undeclared-{modality}", 10.0, False, (modality,))

    def __iter__(self):
        w, h = self.size
        for i in range(3):
            img = np.full((h, w, 3), 50, np.uint8)
            yield Capture(i, i / 10, {self.modality: img}, width=float(w), height=float(h))


def test_sizes_known_only_at_the_first_frame_are_checked_there(tmp_path):
    src = MergedSource(Undeclared((96, 64)), {"lidar": Undeclared((48, 32), "lidar")})
    det = [BoxDetector("box", "lidar")]
    with pytest.raises(InputError, match="frame 0 is 48x32, the main source's 96x64"):
        _run(src, tmp_path / "o", det)
    assert _frame_lines(tmp_path / "o") == []  # nothing answered
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["complete"] is False and "48x32" in summary["error"]
    src = MergedSource(Undeclared((96, 64)), {"lidar": Undeclared((48, 32), "lidar")})
    doc = _run(src, tmp_path / "o3", det, allow_fallback=True)
    assert "3 frames of another size scaled" in doc["fallback"]


def test_a_modality_source_that_ends_first_is_said(tmp_path, capsys):
    rgb = _write_images(tmp_path / "rgb", 3, (96, 64))
    lidar = _write_images(tmp_path / "lidar", 2, (96, 64))
    hog = _hog(tmp_path, ("lidar",))
    out = tmp_path / "o"
    code = cli(f"run --source {rgb} --modality-source lidar={lidar} {hog} --out {out} --quiet")
    assert code == 0
    err = capsys.readouterr().err
    assert "--modality-source lidar has 2 frames, the main source 3" in err
    assert "ended after 2 frames, before the main source" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outputs"] == 2 and summary["complete"] is False
    assert summary["ended_early"].startswith("--modality-source lidar ended after 2 frames")


# ------------------------------------------------------------------- 3. a lost live source


@pytest.mark.parametrize("then", ["end", "raise"])
def test_a_live_source_that_dies_mid_run_is_source_lost(tmp_path, then, capsys):
    src = FakeLive(4, then)
    thread, box = _in_thread(lambda: _run(src, tmp_path / "o"))
    thread.join(20)
    assert not thread.is_alive()
    doc = box["result"]
    assert doc["source_lost"]["frames"] == 4 and 0 <= doc["source_lost"]["time"] < 20
    assert doc["complete"] is False and doc["stopped_early"] is False
    if then == "raise":
        assert doc["source_lost"]["error"] == "connection reset by peer"
    err = capsys.readouterr().err
    assert "edge-buffet: the live source fake-live was lost after 4 frames" in err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["source_lost"]
    assert src.released == [False]


@needs_ffmpeg
def test_a_lost_tcp_stream_exits_3_and_a_file_that_ends_is_no_loss(tmp_path):
    data = _write_avi(tmp_path / "in.avi")
    server = StreamServer(data, "close")
    out = tmp_path / "o"
    proc = _spawn(["run", "--source", server.url, *_hog(tmp_path).split(), "--out", str(out)])
    try:
        stdout, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
        server.close()
    assert proc.returncode == EXIT_SOURCE_LOST == 3, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source_lost"]["frames"] > 0 and summary["complete"] is False
    assert "was lost after" in err and "SOURCE LOST" in stdout
    # the same video as a file: its end is the normal end
    code = cli(f"run --source {tmp_path}/in.avi {_hog(tmp_path)} --out {tmp_path}/f --quiet")
    assert code == 0
    summary = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert summary["complete"] is True and "source_lost" not in summary


# ------------------------------------------------- wall clock: a consumer that falls behind


class SlowSink(Sink):
    """A sink that takes ``seconds`` per frame (a slow display or disk)."""

    def __init__(self, seconds):
        self.seconds = seconds

    def write(self, out):
        time.sleep(self.seconds)


class SlowPolicy:
    """A policy that takes ``seconds`` per decision (a network too big for the device)."""

    def __init__(self, inner, seconds):
        self.inner, self.seconds = inner, seconds

    def act(self, observation, info=None):
        time.sleep(self.seconds)
        return self.inner.act(observation, info)

    def reset(self):
        getattr(self.inner, "reset", lambda: None)()


def _folder(tmp_path, n=20):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((48, 64, 3), 40 + 5 * i, np.uint8))
    return folder


def test_a_slow_consumer_on_the_wall_clock_drops_frames_and_answers_the_rest_once(tmp_path):
    out = tmp_path / "o"
    # 20 fps (a 50 ms period) and a sink that takes 120 ms a frame: however fast the machine,
    # the run cannot keep up, so the pacing drops the frames it has no time for
    src = ImageFolderSource(_folder(tmp_path), fps=20)
    doc = _run(src, out, clock="wall", sinks=[SlowSink(0.12)])
    lines = _frame_lines(out)
    assert doc["outputs"] == len(lines) and doc["outputs"] + doc["dropped"] == 20
    assert doc["dropped"] >= 5 and doc["complete"] is True
    frames = [x["frame"] for x in lines]
    assert frames == sorted(set(frames))  # each frame answered at most once, in order


def test_a_slow_policy_on_the_wall_clock_makes_late_outputs_that_are_counted(tmp_path):
    out = tmp_path / "o"
    choice = make_policy("single:box", ["box"])
    choice.policy = SlowPolicy(choice.policy, 0.12)  # 2.4 periods per decision at 20 fps
    src = ImageFolderSource(_folder(tmp_path), fps=20)
    doc = run(src, [BoxDetector()], choice, _profile(), out, RuntimeSettings("wall"), console=False)
    lines = _frame_lines(out)
    assert doc["outputs"] + doc["dropped"] == 20 and doc["deadline_misses"] >= 1
    assert sum(x["late"] for x in lines) == doc["deadline_misses"]
    assert all(x["boxes"] for x in lines if x["pred_frame"] is not None)


class SleepyDetector(BoxDetector):
    """The box detector, ``seconds`` per call (a big model on a small device)."""

    def __init__(self, seconds):
        super().__init__()
        self.seconds = seconds

    def detect(self, img):
        time.sleep(self.seconds)
        return super().detect(img)


def test_a_source_that_ends_with_a_detection_in_flight_drains_it(tmp_path):
    """The last decision's detector is still running when the file ends: the run waits for
    it (within its timeout), the paper accounting credits its own frame with it (a `late`
    line), every frame has its output and the summary is complete."""
    out = tmp_path / "o"
    # 3 frames at 20 fps (150 ms) and a 400 ms detector: the first call outlives the file
    src = ImageFolderSource(_folder(tmp_path, n=3), fps=20)
    doc = _run(src, out, detectors=[SleepyDetector(0.4)], clock="wall", timeout_ms=5000)
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    frames = [x for x in lines if x["type"] == "frame"]
    late = [x for x in lines if x["type"] == "late"]
    assert doc["complete"] is True and doc["outputs"] == 3 == len(frames)
    assert doc["decisions"] == 1 and doc["faults"] == {}
    assert [x["pred_frame"] for x in frames] == [None, None, None]  # it came after the end
    assert len(late) == 1 and late[0]["frame"] == 0 and late[0]["boxes"]
    assert doc["detector_ms"]["box"]["p50"] >= 400


class LastCallFails(BoxDetector):
    """The box detector whose calls take 0.4 s and then raise (``raise``) or never return
    until the test lets them (``hang``)."""

    def __init__(self, how):
        super().__init__()
        self.how, self.release = how, threading.Event()

    def detect(self, img):
        if self.how == "hang":
            self.release.wait(60)
            return super().detect(img)
        time.sleep(0.4)
        raise RuntimeError("out of device memory")


@pytest.mark.parametrize("how,fault", [("raise", "raised"), ("hang", "timeout")])
def test_a_detection_in_flight_at_the_end_that_fails_is_a_counted_fault(tmp_path, how, fault):
    out = tmp_path / "o"
    det = LastCallFails(how)
    src = ImageFolderSource(_folder(tmp_path, n=3), fps=20)
    try:
        doc = _run(src, out, detectors=[det], clock="wall", timeout_ms=600)
    finally:
        det.release.set()
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert doc["complete"] is True and doc["outputs"] == 3
    assert doc["faults"] == {fault: 1}
    assert [x["fault"] for x in lines if x["type"] == "fault"] == [fault]
    assert not [x for x in lines if x["type"] == "late"]


def test_a_video_with_no_readable_frame_is_an_error_not_an_empty_run(tmp_path, capsys):
    """A file OpenCV opens but cannot read a frame of (a PNG signature and junk, named
    .mp4) ends in one line (exit 2) and a summary that says so, not an empty run with
    exit 0."""
    rng = np.random.default_rng(0)
    path = tmp_path / "junk.mp4"
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + rng.integers(0, 256, 4000, np.uint8).tobytes())
    out = tmp_path / "o"
    code = cli(f"run --source {path} --out {out} --no-compare --quiet")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith("edge-buffet: error: ") and "junk.mp4" in err[0]
    if "no frame could be read" in err[0]:  # OpenCV opened it
        summary = json.loads((out / "summary.json").read_text())
        assert summary["complete"] is False and summary["frames"] == 0
        assert summary["error"].startswith("no frame could be read from")
    else:
        assert "cannot open" in err[0]
