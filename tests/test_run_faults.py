"""Faults that cost more than a frame (issue 16): a hung detector is not called again
while its abandoned call has not returned (no thread per retry, no stall per retry on the
device clock, whose default timeout comes from the profile), a KITTI seqmap or COCO JSON
that claims a huge number of frames or ids does not allocate per claimed item, and
OpenCV's and FFmpeg's own logs never show a stream URL's secrets."""

import json
import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.latency import parse_profile
from edge_buffet.stream.dispatch import TIMEOUT_FACTOR, TIMEOUT_FLOOR_MS, default_timeout_ms
from edge_buffet.stream.runner import Runtime, RuntimeSettings, Sink, make_policy
from edge_buffet.stream.sources import (
    Capture,
    RedactedOutput,
    Source,
    SourceInfo,
    redact,
    url_secrets,
)

ROOT = Path(__file__).resolve().parent.parent
SECRET = "s3cret"
needs_ffmpeg = pytest.mark.skipif(
    not re.search(r"FFMPEG:\s+YES", cv2.getBuildInformation()),
    reason="this OpenCV has no FFmpeg (stream URLs)",
)


# ------------------------------------------------------------------------------- helpers


class Box:
    """One box in the top-left quarter of whatever it sees."""

    classes = ClassList(("car",))
    modality = "rgb"

    def __init__(self, name="box"):
        self.name = name
        self.calls = 0

    def detect(self, img):
        self.calls += 1
        h, w = img.shape[:2]
        return Detections(np.array([[1, 1, w / 2, h / 2]], np.float32), [0.9], [0])


class Hangs(Box):
    """A detector whose calls in ``hang`` (call numbers; None: every call) hang until
    ``release`` is set (30 s at most, so a failed test does not leave it forever)."""

    def __init__(self, name="hangs", hang=None):
        super().__init__(name)
        self.hang = hang
        self.release = threading.Event()
        self.returned = 0

    def detect(self, img):
        call = self.calls + 1
        if self.hang is None or call in self.hang:
            self.calls += 1
            self.release.wait(30)
            self.returned += 1
            h, w = img.shape[:2]
            return Detections(np.array([[1, 1, w / 2, h / 2]], np.float32), [0.9], [0])
        out = super().detect(img)
        self.returned += 1
        return out


class Frames(Source):
    """``n`` grey frames at ``fps`` (not live, not paced)."""

    def __init__(self, n, fps=10.0):
        super().__init__()
        self.n = n
        self.info = SourceInfo("frames", fps, False, ("rgb",), ClassList(("car",)), n, (64, 48))

    def __iter__(self):
        img = np.full((48, 64, 3), 80, np.uint8)
        for i in range(self.n):
            yield Capture(i, i / self.info.fps, {"rgb": img}, width=64.0, height=48.0)


def _profile(ms):
    """A profile with one fixed timing per detector: {name: ms}."""
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {n: {"samples_ms": [float(v)]} for n, v in ms.items()},
        }
    )


def _workers():
    return sum(t.name == "edge-buffet-worker" for t in threading.enumerate())


class Threads(Sink):
    """A sink that counts threads at every frame (the most seen), and can, at frame
    ``release_at``, let ``hangs`` return and wait until the runtime sees it returned."""

    def __init__(self, hangs=None, release_at=None):
        self.hangs, self.release_at = hangs, release_at
        self.base_workers = _workers()
        self.base_threads = threading.active_count()
        self.max_workers = self.max_threads = 0

    def start(self, rt):
        self.rt = rt

    def write(self, out):
        rt = self.rt
        self.max_workers = max(self.max_workers, _workers() - self.base_workers)
        self.max_threads = max(self.max_threads, threading.active_count() - self.base_threads)
        if out.frame == self.release_at:
            self.hangs.release.set()
            deadline = time.monotonic() + 10
            while rt.hung and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not rt.hung, "the released call did not return"


def _runtime(detectors, clock, sinks=(), **kw):
    names = [d.name for d in detectors]
    return Runtime(
        detectors,
        make_policy(f"single:{names[0]}", names).policy,
        _profile(dict.fromkeys(names, 5.0)),
        kw.pop("fps", 10.0),
        RuntimeSettings(clock=clock, **kw),
        observation="none",
        sinks=list(sinks),
        keep_outputs=True,
    )


def _wait_gone(rt, seconds=10.0):
    deadline = time.monotonic() + seconds
    while rt.hung and time.monotonic() < deadline:
        time.sleep(0.01)
    return not rt.hung


# ------------------------------------------------------------- 1. a hung detector stays hung


@pytest.mark.parametrize("clock", ["device", "wall"])
def test_a_detector_that_hangs_is_not_called_again_and_leaks_no_threads(clock):
    """200 frames, a 300 ms timeout and a 3-frame cool-down: before, every cool-down
    retried the hung detector and left one more thread behind (50 in this run, and on the
    device clock a stall of the timeout each time); now it is called once and the run
    holds at most one abandoned worker (plus the current one)."""
    hangs, box = Hangs(), Box()
    threads = Threads()
    fps = 10.0 if clock == "device" else 100.0  # the wall clock waits for each frame's time
    rt = _runtime([hangs, box], clock, [threads], timeout_ms=300, cooldown=3, fps=fps)
    try:
        rt.run(Frames(200, fps))
        assert [o.frame for o in rt.outputs] == list(range(200))
        assert hangs.calls == 1 and rt.stats.faults == {"timeout": 1}
        assert rt.hung == ["hangs"]  # still under way: still masked
        assert threads.max_workers <= 2, threads.max_workers  # current + one abandoned
        assert threads.max_threads <= len(rt.detectors) + 1, threads.max_threads
        used = [d.action for d in rt.decisions if d.result is not None]
        assert used and set(used) == {1}  # the policy's next choice answered the frames
        event = rt.stats.events[0]
        assert event["fault"] == "timeout" and "masked until the call returns" in event["detail"]
        assert "within 300 ms" in event["detail"]
    finally:
        hangs.release.set()
    assert _wait_gone(rt), "the abandoned worker did not end after its call returned"
    assert hangs.returned == 1


@pytest.mark.parametrize("clock", ["device", "wall"])
def test_a_hung_detector_comes_back_after_its_call_returns_and_the_cooldown(clock):
    hangs, box = Hangs(hang={1}), Box()
    threads = Threads(hangs, release_at=60)
    fps = 10.0 if clock == "device" else 50.0
    rt = _runtime([hangs, box], clock, [threads], timeout_ms=300, cooldown=5, fps=fps)
    try:
        rt.run(Frames(120, fps))
    finally:
        hangs.release.set()
    assert len(rt.outputs) == 120 and rt.stats.faults == {"timeout": 1}
    assert rt.stats.events[0]["frame"] < 60
    mine = [d.frame for d in rt.decisions if d.action == 0]
    # once at frame 0, then not until its call returned (frame 60), past the cool-down
    assert mine[0] == 0 and all(f > 60 for f in mine[1:]) and len(mine) > 1
    assert mine[1] <= 90  # back soon after (the cool-down of 5 frames was over)
    assert hangs.calls == len(mine) and threads.max_workers <= 2


def test_a_detector_hung_in_an_earlier_run_is_masked_in_the_next_one():
    """A comparison runs the same detector objects again: the earlier run's abandoned
    call still masks the detector, and no second thread is left behind for it."""
    hangs, box = Hangs(), Box()
    first = _runtime([hangs, box], "device", timeout_ms=300, cooldown=2)
    try:
        first.run(Frames(10))
        threads = Threads()
        second = _runtime([hangs, box], "device", [threads], timeout_ms=300, cooldown=2)
        assert second.hung == ["hangs"]
        second.run(Frames(30))
        assert hangs.calls == 1 and second.stats.faults == {} and threads.max_workers <= 1
        assert len(second.outputs) == 30 and box.calls > 0
    finally:
        hangs.release.set()
    assert _wait_gone(first) and _wait_gone(second)


# ------------------------------------------------------- 2. timeouts from the latency profile


def test_the_default_timeout_comes_from_the_profile_on_both_clocks():
    profile = _profile({"fast": 40.0, "slow": 400.0})
    for clock in ("device", "wall"):
        rt = Runtime(
            [Box("fast"), Box("slow")],
            make_policy("single:fast", ["fast", "slow"]).policy,
            profile,
            10.0,
            RuntimeSettings(clock=clock),
            observation="none",
        )
        # max(1 s floor, 5 x p99): 40 ms -> the floor; 400 ms -> 2 s (no 30 s default)
        assert rt.timeouts_s == pytest.approx([1.0, 2.0])
        assert rt.timeouts_s[1] == pytest.approx(default_timeout_ms(profile, "slow") / 1e3)
    assert (TIMEOUT_FACTOR, TIMEOUT_FLOOR_MS) == (5.0, 1000.0)
    rt = Runtime(
        [Box("fast"), Box("slow")],
        make_policy("single:fast", ["fast", "slow"]).policy,
        profile,
        10.0,
        RuntimeSettings(timeout_ms=250),
        observation="none",
    )
    assert rt.timeouts_s == pytest.approx([0.25, 0.25])  # --timeout-ms: every detector


def test_a_hang_on_the_device_clock_stalls_the_run_once_not_30_s_per_retry():
    """The default timeout (5 ms profile: the 1 s floor), 200 frames, a 5-frame cool-down:
    before, 30 s per retry (40 retries); now one stall of 1 s."""
    hangs, box = Hangs(), Box()
    rt = _runtime([hangs, box], "device", cooldown=5)
    assert rt.timeouts_s == pytest.approx([1.0, 1.0])
    t0 = time.monotonic()
    try:
        rt.run(Frames(200))
        took = time.monotonic() - t0
        assert len(rt.outputs) == 200 and hangs.calls == 1 and rt.stats.faults == {"timeout": 1}
        assert took < 20.0, took  # one 1 s timeout and 200 quick frames (30 s before)
        assert "no result within 1000 ms (the default" in rt.stats.events[0]["detail"]
    finally:
        hangs.release.set()
    assert _wait_gone(rt)


# ------------------------------------------------------- 3. bounded memory whatever is claimed

#: run in a child with its address space capped, so that a regression fails with a
#: MemoryError instead of eating the machine; it prints what it measured as JSON
_MEASURE = textwrap.dedent(
    """
    import json, resource, sys, time, tracemalloc
    limit = 3 << 30
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from edge_buffet.core.errors import InputError
    kind, path = sys.argv[1], sys.argv[2]
    if kind == "kitti":
        from edge_buffet.data.kitti import read_kitti_tracking as read
    else:
        from edge_buffet.data.coco import read_coco_dataset as read
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        ds = read(path)
        error = None
        frames = sum(len(s) for s in ds.sequences)
    except InputError as exc:
        error, frames = str(exc), None
    except MemoryError:
        error, frames = "MemoryError", None
    peak = tracemalloc.get_traced_memory()[1]
    print(json.dumps({"error": error, "frames": frames, "peak_mb": peak / 2**20,
                      "seconds": time.perf_counter() - t0}))
    """
)


def _measure(kind, path):
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", _MEASURE, kind, str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


LABEL = "0 1 Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n"


def _kitti(tmp_path, seqmap=None, labels=None, images=()):
    """A tiny KITTI layout: label_02/ (one line per sequence unless ``labels``), an
    optional seqmap.txt, and empty image files image_02/0000/NAME.png."""
    root = tmp_path / "kitti"
    (root / "label_02").mkdir(parents=True)
    for name, text in (labels or {"0000": LABEL}).items():
        (root / "label_02" / f"{name}.txt").write_text(text)
    if seqmap is not None:
        (root / "seqmap.txt").write_text(seqmap)
    if images:
        (root / "image_02" / "0000").mkdir(parents=True)
        for name in images:
            (root / "image_02" / "0000" / name).write_bytes(b"")
    return root


@pytest.mark.parametrize(
    ("layout", "message"),
    [
        (
            {"seqmap": "0000 empty 000000 999999999\n"},
            r"seqmap.txt:1: sequence 0000 claims 999,999,999 frames, more than the 100,000",
        ),
        (  # every line fits, together they do not
            {
                "seqmap": "0000 empty 000000 60000\n0001 empty 000000 60000\n",
                "labels": {"0000": LABEL, "0001": LABEL},
            },
            r"seqmap.txt:2: sequence 0001 claims 60,000 frames \(120,000 with the sequences "
            r"before it\), more than",
        ),
        (  # no seqmap: a label's frame number is a claim too
            {"labels": {"0000": LABEL + "999999999 1 Car 0 0 -1 1 1 5 5 1 1 1 1 1 1 1\n"}},
            r"0000.txt:2: frame index 999,999,999, more than the 100,000",
        ),
        (  # and so is an image's number
            {"images": ("000000.png", "999999999.png")},
            r"999999999.png: image number 999,999,999, more than the 100,000",
        ),
    ],
    ids=["seqmap", "seqmap-total", "label-frame", "image-number"],
)
def test_a_kitti_layout_claiming_huge_frame_counts_is_refused_without_allocating(
    tmp_path, layout, message
):
    got = _measure("kitti", _kitti(tmp_path, **layout))
    assert got["error"] is not None and got["error"] != "MemoryError", got
    assert re.search(message, got["error"]), got["error"]
    assert "\n" not in got["error"]
    assert got["peak_mb"] < 50 and got["seconds"] < 30, got


def test_a_kitti_layout_within_the_bound_still_reads(tmp_path):
    # frames beyond the last label (empty ones) are fine, as in KITTI itself
    got = _measure("kitti", _kitti(tmp_path, seqmap="0000 empty 000000 000005\n"))
    assert got["error"] is None and got["frames"] == 5 and got["peak_mb"] < 50, got


def test_coco_ids_far_apart_do_not_make_a_list_of_the_span(tmp_path):
    """An error about an unknown image id lists the known ones; ids 1..10 and 10**9 must
    not build the billion ids in between (the frames themselves are made per image
    listed, whatever its frame_index claims)."""
    ids = [*range(1, 11), 10**9]
    doc = {
        "categories": [{"id": 1, "name": "car"}],
        "videos": [{"id": 1, "name": "v", "fps": 10.0}],
        "images": [
            {"id": i, "video_id": 1, "frame_index": i, "file_name": ""}  # index 10**9 too
            for i in ids
        ],
        "annotations": [{"id": 1, "image_id": 99, "category_id": 1, "bbox": [0, 0, 1, 1]}],
    }
    path = tmp_path / "data.json"
    path.write_text(json.dumps(doc))
    got = _measure("coco", path)
    assert got["error"] is not None and "11 ids from 1 to 1000000000" in got["error"], got
    assert got["peak_mb"] < 50, got
    doc["annotations"] = []
    path.write_text(json.dumps(doc))
    got = _measure("coco", path)
    assert got["error"] is None and got["frames"] == 11 and got["peak_mb"] < 50, got


# ------------------------------------------------------ 4. OpenCV / FFmpeg never show secrets


def test_url_secrets_are_what_redact_hides():
    assert url_secrets(f"rtsp://user:{SECRET}@h/x") == [SECRET]
    assert set(url_secrets("http://h/x?token=a%21b&fps=10;sig=zz")) == {"a%21b", "a!b", "zz"}
    assert set(url_secrets("rtsp://:onlypass@h/")) == {":onlypass", "onlypass"}
    assert url_secrets("/data/video.mp4") == [] and url_secrets("http://cam/mjpeg") == []
    out = RedactedOutput.__new__(RedactedOutput)  # the filter alone, no descriptors moved
    out.secrets = {SECRET.encode()}
    line = f"[hls @ 0x1] Error when loading 'http://h:1/seg.ts?token={SECRET}' ({SECRET})"
    assert (
        out.clean(line.encode())
        == b"[hls @ 0x1] Error when loading 'http://h:1/seg.ts?token=***' (***)"
    )
    assert redact(f"rtsp://user:{SECRET}@h/x") == "rtsp://user:***@h/x"


class _Playlist(BaseHTTPRequestHandler):
    """An HLS playlist whose segments (with a token in their URL) all 404: FFmpeg's own
    log says ``Error when loading first segment '<segment URL with the token>'``."""

    def log_message(self, *args):
        pass

    def do_GET(self):
        if self.path.startswith("/live.m3u8"):
            body = (
                "#EXTM3U\n#EXT-X-TARGETDURATION:1\n#EXT-X-MEDIA-SEQUENCE:0\n"
                f"#EXTINF:1.0,\n/404/seg0.ts?token={SECRET}\n"
                f"#EXTINF:1.0,\n/404/seg1.ts?token={SECRET}\n#EXT-X-ENDLIST\n"
            ).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/vnd.apple.mpegurl")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        else:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()


@pytest.fixture
def playlist_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Playlist)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()


def _run_cli(url, out, **env):
    """``edge-buffet run --source URL`` in a child: (code, stdout, stderr, seconds)."""
    # not inherited: an earlier in-process run of this test session may have set
    # OPENCV_FFMPEG_LOGLEVEL (quiet_video_logs does), which would silence FFmpeg here
    logs = ("EDGE_BUFFET_CV_LOG", "OPENCV_FFMPEG_LOGLEVEL", "OPENCV_LOG_LEVEL")
    full = {k: v for k, v in os.environ.items() if k not in logs}
    full.update(OMP_NUM_THREADS="1", **env)
    cmd = [sys.executable, "-m", "edge_buffet", "run", "--source", url, "--clock", "wall"]
    t0 = time.monotonic()
    proc = subprocess.run(
        [*cmd, "--frames", "1", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=90,
        cwd=ROOT,
        env=full,
    )
    return proc.returncode, proc.stdout, proc.stderr, time.monotonic() - t0


def _written(out):
    """Everything the run wrote under ``out`` (nothing if it made no folder)."""
    files = [p for p in Path(out).rglob("*") if p.is_file()] if Path(out).exists() else []
    return "".join(p.read_text(errors="replace") for p in files)


@needs_ffmpeg
@pytest.mark.parametrize(
    "form",
    ["rtsp-password", "http-token-hls"],
)
def test_a_url_source_that_fails_shows_no_secret_anywhere(tmp_path, playlist_server, form):
    """OPENCV_LOG_LEVEL=INFO (a user's setting, or an OpenCV version that says more) can
    make OpenCV name the URL (``CAP_IMAGES: File does not exist: <url>``, on stdout); the HLS
    playlist makes FFmpeg name a segment URL with its token (on stderr). Neither shows:
    the run ends at once with one redacted line."""
    url = (
        f"rtsp://user:{SECRET}@127.0.0.1:9/x"
        if form == "rtsp-password"
        else f"http://127.0.0.1:{playlist_server}/live.m3u8?token={SECRET}"
    )
    out = tmp_path / "o"
    code, stdout, stderr, _ = _run_cli(url, out, OPENCV_LOG_LEVEL="INFO")
    assert code == 2, stderr
    assert SECRET not in stdout + stderr + _written(out)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"edge-buffet: error: cannot open video source {redact(url)}")
    assert "EDGE_BUFFET_CV_LOG=1" in lines[0]


@needs_ffmpeg
def test_the_debug_switch_shows_opencv_and_ffmpeg_logs_with_the_secrets_replaced(
    tmp_path, playlist_server
):
    url = f"http://user:{SECRET}@127.0.0.1:{playlist_server}/live.m3u8?token={SECRET}"
    out = tmp_path / "o"
    code, stdout, stderr, _ = _run_cli(url, out, OPENCV_LOG_LEVEL="INFO", EDGE_BUFFET_CV_LOG="1")
    assert code == 2, stderr
    assert SECRET not in stdout + stderr + _written(out)
    # FFmpeg's own line, with the segment URL's token replaced
    assert "Error when loading first segment" in stderr and "token=***" in stderr, stderr
    # OpenCV's own log is shown too (INFO: on stdout); a URL opens through FFmpeg alone, so
    # no OpenCV line names it any more (with other backends one did: CAP_IMAGES)
    assert "VIDEOIO" in stdout, stdout
    assert (
        stderr.strip()
        .splitlines()[-1]
        .startswith(f"edge-buffet: error: cannot open video source {redact(url)}")
    )
