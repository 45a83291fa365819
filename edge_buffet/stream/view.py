"""``edge-buffet run --serve [HOST:]PORT``: a live view of the run in the browser.

One page (``/``) shows the annotated frame (fetched from ``/frame.jpg`` after each frame
event), the detector chosen per frame as a scrolling timeline, the prediction's age and
the frame's latency (capture to answer) as plots, the counts and the faults, updated by
server-sent events (``/events``: one JSON object per frame, ``{"type": "frame", ...}``,
and per fault). ``/stream.mjpg`` is the annotated stream as MJPEG, for players and
``<img>`` tags; ``/?until=K`` stops the page after K frames (a still view, for screenshots
and tests).

Standard library only. The server runs in a process of its own (:class:`LiveView` starts
it): the scheduler's thread only queues each frame's small record, and the frame's image
at most :data:`MAX_VIEW_FPS` times a second, without waiting; drawing, JPEG encoding and
every request are handled in the view's process (``bench/bench_runtime.py`` measures the
scheduler with a client attached).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from multiprocessing.queues import Queue
from typing import TypeAlias

import numpy as np
import numpy.typing as npt

from edge_buffet.core.errors import InputError
from edge_buffet.stream.dispatch import FaultEvent, FrameOutput, Sink
from edge_buffet.stream.sinks import COLOURS, annotate

#: records kept per client that reads slower than the run (the oldest go first)
CLIENT_QUEUE = 2_000
#: seconds between keep-alive comments on an idle event stream
KEEPALIVE_S = 1.0
#: the most annotated frames a second the view draws and encodes (every client shares
#: them): the view keeps up with a camera, and a fast replay is not slowed by it
MAX_VIEW_FPS = 15.0
DEFAULT_HOST = "127.0.0.1"

Record = dict[str, object]
#: what the run's sink sends the view's process: a record and what to draw, or None (end)
Message: TypeAlias = "tuple[Record, _Frame | None] | None"


def parse_serve(value: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); the host defaults to 127.0.0.1 (this machine only)."""
    host, sep, port = value.rpartition(":")
    host = host.strip("[]") if sep else DEFAULT_HOST
    try:
        number = int(port)
    except ValueError:
        raise InputError(f"--serve {value!r}: use [HOST:]PORT, e.g. 8080 or 0.0.0.0:8080") from None
    if not 0 <= number <= 65535:
        raise InputError(f"--serve {value!r}: the port must be in 0..65535")
    return host or DEFAULT_HOST, number


class _ViewServer:
    """The live view's server and what it shows (in the view's own process): the newest
    output, each client's queue of records; ``port`` 0 takes a free port."""

    def __init__(self, host: str, port: int, names: Sequence[str]) -> None:
        self.names = list(names)
        self._latest: FrameOutput | None = None
        self._cond = threading.Condition()
        self._clients: list[deque[Record]] = []
        self._ended = False
        self._jpeg: tuple[int, bytes] | None = None  # the newest encoded frame
        self._encoded_at = 0.0
        self._encode = threading.Lock()
        try:
            self.server = ThreadingHTTPServer((host, port), _handler(self))
        except OSError as exc:
            raise InputError(
                f"--serve {host}:{port}: cannot listen there ({exc.strerror})"
            ) from None
        self.server.daemon_threads = True
        self.address = f"http://{host}:{self.server.server_address[1]}/"
        self._thread = threading.Thread(
            target=self.server.serve_forever, daemon=True, name="edge-buffet-view"
        )

    def start(self) -> None:
        self._thread.start()

    def record(self, record: Record, out: FrameOutput | None) -> None:
        """A frame's record for every client, and its output (with its image) when given."""
        with self._cond:
            if out is not None:
                self._latest = out
            for q in self._clients:
                q.append(record)
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._ended = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self.server.shutdown()
        self.server.server_close()

    # ------------------------------------------------------------ for the server's threads

    def hello(self) -> Record:
        colours = ["#" + bytes(COLOURS[i % len(COLOURS)]).hex() for i in range(len(self.names))]
        return {"type": "hello", "detectors": self.names, "colours": colours}

    def subscribe(self) -> deque[Record]:
        q: deque[Record] = deque(maxlen=CLIENT_QUEUE)
        with self._cond:
            self._clients.append(q)
        return q

    def unsubscribe(self, q: deque[Record]) -> None:
        with self._cond:
            if q in self._clients:
                self._clients.remove(q)

    def next_records(self, q: deque[Record]) -> list[Record] | None:
        """What ``q`` holds (waiting up to :data:`KEEPALIVE_S`); None once the run ended
        and everything was sent."""
        with self._cond:
            if not q and not self._ended:
                self._cond.wait(KEEPALIVE_S)
            if not q and self._ended:
                return None
            items = list(q)
            q.clear()
            return items

    def jpeg(self) -> tuple[int, bytes] | None:
        """The newest frame, annotated, as JPEG (its frame index); None before the first.
        Encoded at most :data:`MAX_VIEW_FPS` times a second, shared by every client."""
        import cv2

        with self._encode:  # one encoder: the others get its result
            with self._cond:
                out = self._latest
            now = time.monotonic()
            fresh = self._jpeg is not None and (
                out is None
                or self._jpeg[0] == out.frame
                or now - self._encoded_at < 1 / MAX_VIEW_FPS
            )
            if out is None or fresh:
                return self._jpeg
            canvas = annotate(out)
            if canvas is None:
                return self._jpeg
            ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, 80])
            if ok:
                self._jpeg, self._encoded_at = (out.frame, buf.tobytes()), now
            return self._jpeg

    @property
    def ended(self) -> bool:
        return self._ended


class _Handler(BaseHTTPRequestHandler):
    """The live view's requests (``view`` is set on the subclass :func:`_handler` makes)."""

    view: _ViewServer

    def log_message(self, format: str, *args: object) -> None:
        pass  # no access log on the run's stderr

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        try:
            if path == "/":
                self._send(200, "text/html; charset=utf-8", PAGE.encode())
            elif path == "/frame.jpg":
                self._frame()
            elif path == "/events":
                self._events()
            elif path == "/stream.mjpg":
                self._mjpeg()
            else:
                self._send(404, "text/plain", b"not found\n")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the browser went away

    def _send(self, code: int, kind: str, body: bytes, frame: int | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        if frame is not None:
            self.send_header("X-Frame-Index", str(frame))
        self.end_headers()
        self.wfile.write(body)

    def _frame(self) -> None:
        got = self.view.jpeg()
        if got is None:
            self._send(204, "image/jpeg", b"")
        else:
            self._send(200, "image/jpeg", got[1], frame=got[0])

    def _events(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        q = self.view.subscribe()
        try:
            self._event(self.view.hello())
            while (items := self.view.next_records(q)) is not None:
                for item in items:
                    self._event(item)
                if not items:
                    self.wfile.write(b": keep-alive\n\n")
                self.wfile.flush()
            self._event({"type": "end"})
        finally:
            self.view.unsubscribe(q)

    def _event(self, record: Record) -> None:
        self.wfile.write(b"data: " + json.dumps(record).encode() + b"\n\n")

    def _mjpeg(self) -> None:
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        last = -1
        while not self.view.ended:
            got = self.view.jpeg()
            if got is None or got[0] == last:
                time.sleep(0.02)
                continue
            last = got[0]
            self.wfile.write(
                b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                + str(len(got[1])).encode()
                + b"\r\n\r\n"
                + got[1]
                + b"\r\n"
            )
            self.wfile.flush()


def _serve(
    host: str, port: int, names: list[str], inbox: Queue[Message], ready: Queue[str]
) -> None:
    """The view's process: serve until the run's sink sends None (or goes away). Ctrl-C and
    SIGTERM reach the whole process group: the run handles them and ends the view."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        server = _ViewServer(host, port, names)
    except InputError as exc:
        ready.put(f"error {exc}")
        return
    server.start()
    ready.put(f"ok {server.address}")
    parent = mp.parent_process()
    while True:
        try:
            msg = inbox.get(timeout=KEEPALIVE_S)
        except queue.Empty:
            if parent is None or not parent.is_alive():  # the run went away without a word
                break
            continue
        if msg is None:
            break
        record, frame = msg
        server.record(record, None if frame is None else frame.output())
    server.close()


@dataclass(frozen=True)
class _Frame:
    """What the view draws of one output, sent to its process (the image and the boxes)."""

    index: int
    image: npt.NDArray[np.uint8]
    xyxy: npt.NDArray[np.float32]
    action: int | None
    detector: str | None
    age: int | None

    def output(self) -> FrameOutput:
        from edge_buffet.core.detections import Detections
        from edge_buffet.stream.dispatch import Prediction
        from edge_buffet.stream.sources import Capture

        dets = Detections(
            self.xyxy, np.ones(len(self.xyxy), np.float32), np.zeros(len(self.xyxy), np.int64)
        )
        src = None
        if self.action is not None:
            src = Prediction(self.action, self.index - (self.age or 0), dets)
        cap = Capture(self.index, 0.0, {"rgb": self.image})
        return FrameOutput(
            self.index, 0.0, 0.0, dets, src, None, None, False, capture=cap, detector=self.detector
        )


class LiveView(Sink):
    """The ``--serve`` sink: its server runs in a process of its own (started here, so
    :attr:`address` is known before the run), so that serving pages and encoding frames
    never competes with the scheduler's thread for the interpreter. The scheduler's thread
    hands each frame's record over (and its image, at most :data:`MAX_VIEW_FPS` times a
    second); ``port`` 0 takes a free port."""

    def __init__(self, host: str, port: int, names: Sequence[str]) -> None:
        ctx = mp.get_context("spawn")
        self.inbox: Queue[Message] = ctx.Queue(maxsize=CLIENT_QUEUE)
        ready: Queue[str] = ctx.Queue()
        self.proc = ctx.Process(
            target=_serve, args=(host, port, list(names), self.inbox, ready), daemon=True
        )
        self.proc.start()
        try:
            state, _, value = ready.get(timeout=60).partition(" ")
        except queue.Empty:
            self.proc.kill()
            raise InputError(f"--serve {host}:{port}: the live view did not start") from None
        if state != "ok":
            self.proc.join(5)
            raise InputError(value)
        self.address = value
        self._sent_at = 0.0
        self._closed = False

    def _put(self, msg: Message) -> None:
        try:
            self.inbox.put_nowait(msg)
        except queue.Full:
            pass  # the view fell behind: it misses this one, the run does not wait

    def write(self, out: FrameOutput) -> None:
        record: Record = {
            "type": "frame",
            "frame": out.frame,
            "detector": out.detector,
            "decision": out.decision_name,
            "age": out.age,
            "late": out.late,
            "boxes": len(out.dets),
            "latency_ms": round((out.emit_time - out.capture_time) * 1e3, 2),
        }
        frame = None
        now = time.monotonic()
        images = {} if out.capture is None else out.capture.images
        img = images.get("rgb", next(iter(images.values()), None))
        if img is not None and now - self._sent_at >= 1 / MAX_VIEW_FPS:
            self._sent_at = now
            src = out.source
            frame = _Frame(
                out.frame, img, out.dets.xyxy, None if src is None else src.action,
                out.detector, out.age,
            )  # fmt: skip
        self._put((record, frame))

    def event(self, event: FaultEvent) -> None:
        self._put(({"type": "fault", **event}, None))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.inbox.put(None, timeout=5)
        except queue.Full:
            pass
        self.proc.join(10)
        if self.proc.is_alive():
            self.proc.kill()


def _handler(view: _ViewServer) -> type[BaseHTTPRequestHandler]:
    """A handler class bound to ``view`` (http.server makes one handler per request)."""
    return type("Handler", (_Handler,), {"view": view})


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>edge-buffet live</title>
<style>
 body { font: 14px system-ui, sans-serif; margin: 16px; background: #111; color: #ddd; }
 h1 { font-size: 18px; margin: 0 0 8px; } .row { display: flex; gap: 16px; flex-wrap: wrap; }
 canvas, img { background: #222; border: 1px solid #333; } #counts span { margin-right: 14px; }
 #faults { color: #f88; max-height: 120px; overflow: auto; font-family: monospace; }
 #legend span { margin-right: 12px; } .muted { color: #888; }
</style></head><body>
<h1>edge-buffet live <span id="state" class="muted">connecting</span></h1>
<div id="counts"><span>frame <b id="frame">-</b></span><span>shown <b id="shown">0</b></span>
<span>faults <b id="nfaults">0</b></span><span>late <b id="nlate">0</b></span></div>
<div class="row">
 <div><img id="view" width="640" height="384" alt=""></div>
 <div>
  <div id="legend"></div>
  <div class="muted">detector per frame (newest right)</div>
  <canvas id="timeline" width="600" height="40"></canvas>
  <div class="muted">prediction age (frames)</div><canvas id="age" width="600" height="80"></canvas>
  <div class="muted">latency, capture to answer (ms)</div>
  <canvas id="latency" width="600" height="80"></canvas>
  <div id="faults"></div>
 </div>
</div>
<pre id="decisions" hidden></pre>
<script>
const N = 600, frames = [], decisions = {};
// ?until=K: stop listening after K frames (a still view: for screenshots and tests)
const until = +new URLSearchParams(location.search).get("until") || 0;
let colours = {}, shown = 0, nfaults = 0, nlate = 0;
const $ = (id) => document.getElementById(id);
function plot(id, key, scale) {
  const c = $(id), g = c.getContext("2d"), w = c.width / N;
  g.clearRect(0, 0, c.width, c.height);
  const top = Math.max(scale, ...frames.map((f) => f[key] || 0));
  g.fillStyle = "#8cf";
  frames.forEach((f, i) => {
    const h = ((f[key] || 0) / top) * (c.height - 2);
    g.fillRect(i * w, c.height - h, Math.max(w, 1), h);
  });
}
function draw() {
  const c = $("timeline"), g = c.getContext("2d"), w = c.width / N;
  g.clearRect(0, 0, c.width, c.height);
  frames.forEach((f, i) => {
    g.fillStyle = colours[f.detector] || "#444";
    g.fillRect(i * w, f.decision ? 0 : 12, Math.max(w, 1), f.decision ? c.height : c.height - 24);
  });
  plot("age", "age", 3);
  plot("latency", "latency_ms", 50);
}
const es = new EventSource("/events");
es.onmessage = (m) => {
  const r = JSON.parse(m.data);
  if (r.type === "hello") {
    r.detectors.forEach((d, i) => (colours[d] = r.colours[i]));
    $("legend").innerHTML = r.detectors
      .map((d) => `<span style="color:${colours[d]}">&#9632; ${d}</span>`).join("");
    $("state").textContent = "live";
  } else if (r.type === "frame") {
    frames.push(r);
    if (frames.length > N) frames.shift();
    if (r.decision) decisions[r.frame] = r.decision;
    if (r.late) nlate++;
    $("frame").textContent = r.frame;
    $("nlate").textContent = nlate;
    $("decisions").textContent = JSON.stringify(decisions);
    draw();
    show();
    if (until && Object.keys(frames).length >= until) {
      es.close();
      $("state").textContent = `paused after ${until} frames`;
    }
  } else if (r.type === "fault") {
    nfaults++;
    $("nfaults").textContent = nfaults;
    $("faults").insertAdjacentText("afterbegin", `frame ${r.frame}: ${r.detector} ${r.fault} (${r.detail})\\n`);
  } else if (r.type === "end") {
    $("state").textContent = "the run ended";
    es.close();
  }
};
es.onerror = () => { $("state").textContent = "disconnected"; };
let lastShown = -1, fetching = false;
async function show() {  // the newest annotated frame, one request at a time
  if (fetching) return;
  fetching = true;
  try {
    const r = await fetch("/frame.jpg", { cache: "no-store" });
    const i = r.headers.get("X-Frame-Index");
    if (r.status === 200 && i !== null && +i !== lastShown) {
      const url = URL.createObjectURL(await r.blob());
      const old = $("view").src;
      $("view").src = url;
      if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      lastShown = +i;
      shown++;
      $("shown").textContent = shown;
      $("view").dataset.frame = i;
    }
  } catch (e) { /* the run ended */ }
  fetching = false;
}
</script></body></html>
"""
