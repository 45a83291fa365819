"""`edge-buffet run --serve`: the live view, opened in headless Chromium (Debian's package;
`make test` installs it where it can). Without Chromium the browser test is skipped, unless
EDGE_BUFFET_REQUIRE_PEERS=1 (set by `.ci/run`) makes that a failure. The screenshot is
kept in $EDGE_BUFFET_ARTIFACTS (default build/test-artifacts/)."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from edge_buffet.core.errors import InputError
from edge_buffet.stream.view import parse_serve

ROOT = Path(__file__).resolve().parent.parent
BROWSER = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(os.environ.get("EDGE_BUFFET_ARTIFACTS", ROOT / "build" / "test-artifacts"))


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_values():
    assert parse_serve("8080") == ("127.0.0.1", 8080)
    assert parse_serve("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_serve("[::1]:9000") == ("::1", 9000)
    for bad in ("http", "1:2:x", "70000"):
        with pytest.raises(InputError, match="--serve"):
            parse_serve(bad)


def _start(tmp_path: Path, port: int, frames: int = 90) -> subprocess.Popen[str]:
    cmd = [
        sys.executable, "-m", "edge_buffet", "run", "--frames", str(frames), "--realtime",
        "--policy", "alternating", "--serve", f"127.0.0.1:{port}", "--out",
        str(tmp_path / "o"), "--no-compare", "--quiet",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    line = proc.stderr.readline()  # the view is up before the first frame
    assert line.strip() == f"edge-buffet: live view on http://127.0.0.1:{port}/", line
    return proc


def test_the_view_serves_its_page_events_and_frames(tmp_path):
    """Without a browser: the page, the event stream (a hello, then one record per frame,
    then the end) and the annotated frame (a JPEG with its frame index)."""
    port = _port()
    proc = _start(tmp_path, port, frames=30)
    base = f"http://127.0.0.1:{port}/"
    try:
        page = urllib.request.urlopen(base, timeout=10).read().decode()
        assert "<title>edge-buffet live</title>" in page and 'EventSource("/events")' in page
        records = []
        with urllib.request.urlopen(base + "events", timeout=30) as r:
            for raw in r:
                if raw.startswith(b"data: "):
                    records.append(json.loads(raw[6:]))
                    if len(records) == 6:
                        jpg = urllib.request.urlopen(base + "frame.jpg", timeout=10)
                        body, index = jpg.read(), int(jpg.headers["X-Frame-Index"])
                if records and records[-1]["type"] == "end":
                    break
    finally:
        proc.wait(60)
    assert records[0]["type"] == "hello" and len(records[0]["detectors"]) == 4
    frames = [r for r in records if r["type"] == "frame"]
    assert [f["frame"] for f in frames] == list(range(frames[0]["frame"], 30))
    assert body[:2] == b"\xff\xd8" and 0 <= index < 30  # a JPEG of a frame of the run
    written = [json.loads(x) for x in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    by_frame = {d["frame"]: d for d in written if d["type"] == "frame"}
    for f in frames:
        assert f["decision"] == by_frame[f["frame"]]["decision"]
        assert f["detector"] == by_frame[f["frame"]]["detector"]
        assert f["age"] == by_frame[f["frame"]]["age"]


def _chromium(tmp_path: Path, name: str, url: str, *args: str) -> str:
    assert BROWSER is not None
    cmd = [
        BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
        f"--user-data-dir={tmp_path / name}", "--virtual-time-budget=60000", *args, url,
    ]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


@pytest.mark.skipif(
    BROWSER is None and os.environ.get("EDGE_BUFFET_REQUIRE_PEERS") != "1",
    reason="chromium is not installed",
)
def test_the_live_view_in_a_browser(tmp_path):
    """Headless Chromium opens the page while the demo runs (alternating policy, paced at
    10 fps): the image advances, and the timeline's decisions are frames.jsonl's."""
    assert BROWSER is not None, "chromium is needed for the browser test (apt-get install chromium)"
    port = _port()
    proc = _start(tmp_path, port)
    url = f"http://127.0.0.1:{port}/?until=30"
    try:
        dom = _chromium(tmp_path, "dom", url, "--dump-dom")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        shot = ARTIFACTS / "live-view.png"
        _chromium(tmp_path, "shot", url, f"--screenshot={shot}", "--window-size=1320,720")
    finally:
        proc.wait(60)
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
    assert "paused after 30 frames" in dom, dom[:2000]
    shown = int(re.search(r'id="shown">(\d+)<', dom).group(1))
    assert shown >= 2  # the image advanced: distinct frames were drawn
    decisions = json.loads(re.search(r'<pre id="decisions"[^>]*>(.*?)</pre>', dom).group(1))
    written = [json.loads(x) for x in (tmp_path / "o" / "frames.jsonl").read_text().splitlines()]
    truth = {str(d["frame"]): d["decision"] for d in written if d["type"] == "frame"}
    assert decisions and all(truth[k] == v for k, v in decisions.items())
    assert len(set(decisions.values())) >= 2  # the alternating policy's detectors
    assert shot.is_file() and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert shot.stat().st_size > 20_000  # a real picture, not a blank page


def test_a_port_in_use_is_a_one_line_error():
    from edge_buffet.stream.view import LiveView

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(InputError, match=rf"^--serve 127.0.0.1:{port}: cannot listen there"):
            LiveView("127.0.0.1", port, ["a"])


def test_ctrl_c_to_the_process_group_stops_the_run_and_its_view_cleanly(tmp_path):
    """Ctrl-C in a terminal reaches the view's process too: it leaves the stop to the run
    (no traceback from it), and the run ends as any stopped run does."""
    import signal

    port = _port()
    cmd = [
        sys.executable, "-m", "edge_buffet", "run", "--frames", "300", "--realtime",
        "--serve", f"127.0.0.1:{port}", "--out", str(tmp_path / "o"), "--no-compare", "--quiet",
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    assert proc.stderr is not None
    assert proc.stderr.readline().startswith("edge-buffet: live view on")
    frames = tmp_path / "o" / "frames.jsonl"
    deadline = time.monotonic() + 60
    while not (frames.is_file() and frames.read_text().count("\n") >= 5):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    err = proc.stderr.read()
    assert proc.wait(30) == 0 and "Traceback" not in err, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["stopped_by"] == "SIGINT" and summary["complete"] is False
