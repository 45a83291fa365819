"""`edge-buffet run` on real network streams: FFmpeg on loopback as the peer (an MPEG-TS TCP
server, an RTSP pusher, an MJPEG HTTP server), paused, killed and restarted. Every run is
a subprocess with a time limit; the peer is killed at the end of each test.

FFmpeg comes from Debian's package (`make test` installs it where it can); without it these
tests are skipped, unless EDGE_BUFFET_REQUIRE_PEERS=1 (set by `.ci/run`) makes that a
failure.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "edge_buffet" / "assets" / "demo"
FPS = 10

if shutil.which("ffmpeg") is None:
    if os.environ.get("EDGE_BUFFET_REQUIRE_PEERS") == "1":
        raise RuntimeError("ffmpeg is needed for the live peer tests (apt-get install ffmpeg)")
    pytest.skip("ffmpeg is not installed", allow_module_level=True)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _ffmpeg(
    *output: str, codec: tuple[str, ...] = ("-c:v", "mpeg2video", "-q:v", "5")
) -> list[str]:
    return [
        "ffmpeg", "-hide_banner", "-loglevel", "error", "-nostdin", "-re",
        "-f", "lavfi", "-i", f"testsrc2=size=480x288:rate={FPS}", *codec, *output,
    ]  # fmt: skip


class Peer:
    """An FFmpeg process serving or pushing a test pattern at 10 fps; killed at the end."""

    def __init__(self, cmd: list[str], delay: float = 0.0) -> None:
        self.cmd, self.proc = cmd, None
        self.start(delay)

    def start(self, delay: float = 0.0) -> None:
        line = " ".join(f"'{c}'" for c in self.cmd)
        self.proc = subprocess.Popen(
            ["bash", "-c", f"sleep {delay}; exec {line}"] if delay else self.cmd,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def peers():
    started: list[Peer] = []

    def make(cmd: list[str], delay: float = 0.0) -> Peer:
        started.append(Peer(cmd, delay))
        return started[-1]

    yield make
    for p in started:
        p.kill()


@pytest.fixture
def buffet(tmp_path: Path) -> Path:
    """The demo's small RGB model alone (the test streams have no lidar)."""
    path = tmp_path / "rgb.yaml"
    path.write_text(
        "schema: edge-buffet-portfolio/1\nclasses: [car, pedestrian, cyclist]\ndetectors:\n"
        f"  - {{name: fbnet-rgb, modality: rgb, kind: onnx, model: {DEMO / 'fbnet-rgb.onnx'}}}\n"
    )
    return path


class Run:
    """`edge-buffet run` on ``source`` in the background, its stderr in a file."""

    def __init__(self, tmp: Path, source: str, buffet: Path, *args: str, env=None) -> None:
        self.out, self.log = tmp / "out", tmp / "run.log"
        cmd = [
            sys.executable, "-m", "edge_buffet", "run", "--source", source, "--portfolio",
            str(buffet), "--policy", "single:fbnet-rgb", "--clock", "wall", "--out",
            str(self.out), "--no-compare", "--quiet", "--json", *args,
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=self.log.open("w"),
            text=True,
            env={**os.environ, **(env or {})},
        )

    def frames_written(self) -> int:
        path = self.out / "frames.jsonl"
        return path.read_text().count('"type":"frame"') if path.is_file() else 0

    def wait_until(self, what, limit: float = 30.0) -> None:
        end = time.monotonic() + limit
        while not what():
            assert self.proc.poll() is None, self.stderr()
            assert time.monotonic() < end, f"timed out waiting; stderr:\n{self.stderr()}"
            time.sleep(0.05)

    def stderr(self) -> str:
        return self.log.read_text()

    def finish(self, limit: float = 60.0) -> tuple[int, dict]:
        out, _ = self.proc.communicate(timeout=limit)
        summary = json.loads((self.out / "summary.json").read_text())
        assert json.loads(out)["outputs"] == summary["outputs"]
        return self.proc.returncode, summary

    def frames(self) -> list[dict]:
        lines = (self.out / "frames.jsonl").read_text().splitlines()
        return [d for d in map(json.loads, lines) if d["type"] == "frame"]


def _tcp(port: int) -> list[str]:
    return _ffmpeg("-f", "mpegts", f"tcp://127.0.0.1:{port}?listen=1")


def _every_frame_once(run: Run, n: int, summary: dict) -> None:
    """``n`` frames answered, each once, in order: the frames the source delivered, less
    those a newer frame replaced before the runtime took them (counted as dropped)."""
    frames = run.frames()
    index = [f["frame"] for f in frames]
    assert len(index) == n and index == sorted(set(index)), index
    assert index[-1] + 1 - n <= summary["dropped"]
    times = [f["capture_time"] for f in frames]
    assert times == sorted(times)


def test_a_tcp_stream_starts_fresh_with_no_drops(tmp_path, peers, buffet):
    """What the peer sent while the source opened and the models loaded is flushed, not
    dropped: frame 0 is the first live frame, at capture time 0, and the next ones follow at
    the peer's 10 fps."""
    port = _port()
    peers(_tcp(port))
    time.sleep(0.5)
    run = Run(tmp_path, f"tcp://127.0.0.1:{port}", buffet, "--frames", "20")
    rc, s = run.finish()
    assert rc == 0 and s["complete"] and s["outputs"] == 20, run.stderr()
    assert s["dropped"] == 0 and s["flushed"] > 0 and s["reconnects"] == []
    frames = run.frames()
    _every_frame_once(run, 20, s)
    assert [f["frame"] for f in frames] == list(range(20))
    assert frames[0]["capture_time"] == 0.0
    gaps = sorted(b["capture_time"] - a["capture_time"] for a, b in itertools.pairwise(frames))
    assert 0.05 < gaps[len(gaps) // 2] < 0.2  # live: the peer's frame period, not a burst


def test_a_killed_and_restarted_peer_is_reconnected(tmp_path, peers, buffet):
    port = _port()
    peer = peers(_tcp(port))
    run = Run(tmp_path, f"tcp://127.0.0.1:{port}", buffet, "--frames", "40", "--reconnect", "5")
    run.wait_until(lambda: run.frames_written() >= 10)
    peer.kill()
    time.sleep(0.5)
    peer.start()
    rc, s = run.finish()
    log = run.stderr()
    assert rc == 0 and s["complete"] and s["outputs"] == 40, log
    assert len(s["reconnects"]) == 1 and "source_lost" not in s
    r = s["reconnects"][0]
    assert r["frame"] >= 10 and r["lost_s"] > 0.4 and r["missed"] >= 4 and 1 <= r["tries"] <= 5
    assert s["missed"] == r["missed"] and "reconnected after" in log
    _every_frame_once(run, 40, s)


def test_a_peer_that_never_comes_back_is_a_lost_source(tmp_path, peers, buffet):
    port = _port()
    peer = peers(_tcp(port))
    run = Run(tmp_path, f"tcp://127.0.0.1:{port}", buffet, "--frames", "400", "--reconnect", "2")
    run.wait_until(lambda: run.frames_written() >= 5)
    peer.kill()
    rc, s = run.finish()
    log = run.stderr()
    assert rc == 3 and not s["complete"] and s["reconnects"] == [], log
    assert s["source_lost"]["frames"] >= 5
    assert "try 1 of 2" in log and "try 2 of 2" in log and "SOURCE LOST" not in log


def test_a_stalled_peer_is_detected_and_a_new_one_reconnected(tmp_path, peers, buffet):
    """SIGSTOP: the TCP connection stays open and nothing comes; after --stall-timeout the
    read gives up, the stall is said, and the replacement peer is reconnected."""
    port = _port()
    peer = peers(_tcp(port))
    run = Run(
        tmp_path, f"tcp://127.0.0.1:{port}", buffet,
        "--frames", "30", "--stall-timeout", "1", "--reconnect", "6",
    )  # fmt: skip
    run.wait_until(lambda: run.frames_written() >= 10)
    peer.signal(signal.SIGSTOP)
    run.wait_until(lambda: "stalled: no frame for 1 s" in run.stderr(), limit=20)
    peer.kill()  # SIGKILL ends a stopped process too
    peer.start()
    rc, s = run.finish()
    assert rc == 0 and s["complete"] and s["outputs"] == 30, run.stderr()
    assert [r["error"] for r in s["reconnects"]] == ["stalled: no frame for 1 s"]
    assert s["reconnects"][0]["lost_s"] >= 1.0
    _every_frame_once(run, 30, s)


def test_a_short_pause_is_no_loss(tmp_path, peers, buffet):
    """A pause shorter than --stall-timeout is waited out: no reconnect; the peer's burst
    to catch up is answered with its newest frames (the others counted as dropped)."""
    port = _port()
    peer = peers(_tcp(port))
    run = Run(tmp_path, f"tcp://127.0.0.1:{port}", buffet, "--frames", "30", "--stall-timeout", "4")
    run.wait_until(lambda: run.frames_written() >= 8)
    peer.signal(signal.SIGSTOP)
    time.sleep(0.8)
    peer.signal(signal.SIGCONT)
    rc, s = run.finish()
    assert rc == 0 and s["complete"] and s["reconnects"] == [] and s["outputs"] == 30
    _every_frame_once(run, 30, s)


def test_rtsp_over_tcp(tmp_path, peers, buffet):
    """An RTSP session over TCP (FFmpeg pushes to edge-buffet, which listens: FFmpeg's
    options for the capture come from OPENCV_FFMPEG_CAPTURE_OPTIONS, kept beside
    --rtsp-transport). TCP loses no frame on the way; a frame that a newer one replaced
    before the runtime took it (a machine busy with other jobs) is counted as dropped, and
    every frame the source delivered is answered once or counted so."""
    url = f"rtsp://127.0.0.1:{_port()}/live"
    peers(_ffmpeg("-rtsp_transport", "tcp", "-f", "rtsp", url, codec=("-c:v", "mpeg4")), 2.0)
    env = {"OPENCV_FFMPEG_CAPTURE_OPTIONS": "rtsp_flags;listen|listen_timeout;20"}
    run = Run(tmp_path, url, buffet, "--frames", "20", "--rtsp-transport", "tcp", env=env)
    rc, s = run.finish()
    assert rc == 0 and s["complete"] and s["outputs"] == 20, run.stderr()
    assert s["reconnects"] == [], run.stderr()
    _every_frame_once(run, 20, s)


def test_http_mjpeg(tmp_path, peers, buffet):
    url = f"http://127.0.0.1:{_port()}/stream"
    peers(_ffmpeg("-f", "mpjpeg", "-listen", "1", url, codec=("-c:v", "mjpeg", "-q:v", "5")))
    time.sleep(0.5)
    run = Run(tmp_path, url, buffet, "--frames", "20", "--fps", str(FPS))
    rc, s = run.finish()
    assert rc == 0 and s["complete"] and s["outputs"] == 20, run.stderr()
    assert s["source"] == url and s["fps"] == FPS
    _every_frame_once(run, 20, s)


def test_a_gstreamer_pipeline_is_recognised(tmp_path, buffet):
    """A pipeline string is a GStreamer source; with an OpenCV built without GStreamer (PyPI's
    wheels) it is a one-line error that says so, before anything runs."""
    import cv2

    from edge_buffet.stream.sources import is_pipeline

    pipeline = "videotestsrc num-buffers=20 ! videoconvert ! appsink"
    assert is_pipeline(pipeline) and is_pipeline("nvarguscamerasrc ! nvvidconv ! appsink")
    assert not is_pipeline("rtsp://cam/live") and not is_pipeline("/data/run 1/video.mp4")
    run = Run(tmp_path, pipeline, buffet, "--frames", "5")
    run.proc.communicate(timeout=60)
    if "GStreamer:                   YES" in cv2.getBuildInformation():
        assert run.proc.returncode == 0, run.stderr()
    else:
        assert run.proc.returncode == 2
        (line,) = run.stderr().strip().splitlines()
        assert "GStreamer pipeline" in line and "without GStreamer" in line
