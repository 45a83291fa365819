"""What a run writes: per-frame JSONL, MOT txt, COCO results, an annotated video, live
console stats, and the summary (printed and as JSON).

``frames.jsonl`` has one ``{"type": "frame", ...}`` line per frame, written (line-buffered,
flushed) when the frame is answered, so a crash or Ctrl-C loses nothing already emitted;
``{"type": "late", ...}`` lines hold a decision frame's own prediction when it came after
that frame's deadline (the paper's accounting credits the frame with it), and
``{"type": "fault", ...}`` lines the detector faults.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import IO, Any

import numpy as np

from edge_buffet.detections import Detections
from edge_buffet.fileio import check_writable


def _boxes(dets: Detections, names: tuple[str, ...] | None) -> dict[str, Any]:
    labels = dets.labels.tolist()
    return {
        "boxes": np.round(dets.xyxy.astype(np.float64), 2).tolist(),
        "scores": np.round(dets.scores.astype(np.float64), 4).tolist(),
        "labels": [names[i] if names and 0 <= i < len(names) else i for i in labels],
    }


class JsonlSink:
    def __init__(self, path: Path, class_names: tuple[str, ...] | None) -> None:
        self.path = check_writable(path)
        self.names = class_names
        self.fh: IO[str] = self.path.open("w", encoding="utf-8", buffering=1)

    def _write(self, doc: dict[str, Any]) -> None:
        self.fh.write(json.dumps(doc, separators=(",", ":")) + "\n")

    def frame(self, rt: Any, out: Any, cap: Any) -> None:
        src = out.source
        doc = {
            "type": "frame",
            "frame": out.frame,
            "capture_time": round(out.capture_time, 6),
            "emit_time": round(out.emit_time, 6),
            "detector": None if src is None else rt.names[src.action],
            "pred_frame": None if src is None else src.frame,
            "age": out.age,
            "extrapolated": bool(out.age),
            "decision": None if out.decision is None else rt.names[out.decision],
            "blocked": out.blocked,
            "late": out.late,
            **_boxes(out.dets, self.names),
        }
        self._write(doc)
        d = rt.decisions[-1] if rt.decisions else None
        if d is not None and d.used_from == out.frame and d.blocked > 0:
            self._late(rt, d)

    def _late(self, rt: Any, d: Any) -> None:
        assert d.result is not None
        self._write(
            {
                "type": "late",
                "frame": d.frame,
                "detector": rt.names[d.action],
                "ready_frame": d.used_from,
                **_boxes(d.result.dets, self.names),
            }
        )

    def event(self, event: dict[str, Any]) -> None:
        self._write({"type": "fault", **event})

    def close(self, rt: Any) -> None:
        d = rt.decisions[-1] if rt.decisions else None
        if d is not None and d.result is not None and d.used_from is None:
            self._late(rt, d)  # finished after the last frame: only the paper credits it
        self.fh.close()


class MotSink:
    """MOT-challenge txt: frame (1-based), id (-1: detections), x, y, w, h, score, -1, -1, -1."""

    def __init__(self, path: Path) -> None:
        self.path = check_writable(path)
        self.fh: IO[str] = self.path.open("w", encoding="utf-8", buffering=1)

    def frame(self, rt: Any, out: Any, cap: Any) -> None:
        for (x1, y1, x2, y2), s in zip(out.dets.xyxy, out.dets.scores, strict=True):
            self.fh.write(
                f"{out.frame + 1},-1,{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{s:.4f},-1,-1,-1\n"
            )

    def close(self, rt: Any) -> None:
        self.fh.close()


class CocoSink:
    """COCO results JSON (image_id = frame index, category_id = class index + 1), streamed
    to a temporary file beside the target and renamed into place at the end."""

    def __init__(self, path: Path) -> None:
        import tempfile

        self.path = check_writable(path)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        self.tmp = Path(tmp)
        self.fh: IO[str] = os.fdopen(fd, "w", encoding="utf-8")
        self.fh.write("[")
        self.first = True

    def frame(self, rt: Any, out: Any, cap: Any) -> None:
        for (x1, y1, x2, y2), s, lab in zip(
            out.dets.xyxy, out.dets.scores, out.dets.labels, strict=True
        ):
            row = {
                "image_id": int(out.frame),
                "category_id": int(lab) + 1,
                "bbox": [round(float(v), 2) for v in (x1, y1, x2 - x1, y2 - y1)],
                "score": round(float(s), 5),
            }
            self.fh.write(("" if self.first else ",") + json.dumps(row, separators=(",", ":")))
            self.first = False

    def close(self, rt: Any) -> None:
        self.fh.write("]\n")
        self.fh.close()
        os.replace(self.tmp, self.path)


class VideoSink:
    """An annotated video: boxes, the detector whose prediction it is, its age, fps."""

    COLOURS = ((255, 80, 80), (80, 200, 255), (120, 255, 120), (255, 200, 60), (200, 120, 255))

    def __init__(self, path: Path, fps: float) -> None:
        self.path = check_writable(path)
        self.fps = fps
        self.writer: Any = None
        self.stamps: deque[float] = deque(maxlen=30)  # output times: the fps of the run

    def frame(self, rt: Any, out: Any, cap: Any) -> None:
        import cv2

        img = cap.images.get("rgb")
        if img is None:
            img = next(iter(cap.images.values()), None)
        if img is None:
            return
        canvas = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        src = out.source
        colour = self.COLOURS[(src.action if src else 0) % len(self.COLOURS)][::-1]
        for x1, y1, x2, y2 in out.dets.xyxy.astype(int):
            cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 1)
        now = time.perf_counter()
        self.stamps.append(now)
        fps = (len(self.stamps) - 1) / max(1e-9, now - self.stamps[0])
        label = "no prediction yet" if src is None else f"{rt.names[src.action]}  age {out.age}"
        label += f"  {fps:.1f} fps" if len(self.stamps) > 1 else ""
        cv2.putText(canvas, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
        if self.writer is None:
            h, w = canvas.shape[:2]
            self.writer = cv2.VideoWriter(
                str(self.path), cv2.VideoWriter.fourcc(*"mp4v"), self.fps, (w, h)
            )
        self.writer.write(canvas)

    def close(self, rt: Any) -> None:
        if self.writer is not None:
            self.writer.release()


class ConsoleSink:
    """One status line every ``every`` seconds: fps, dropped, usage, latency p50/p99."""

    def __init__(self, every: float = 2.0, stream: IO[str] = sys.stderr) -> None:
        self.every, self.stream = every, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = self.last = time.perf_counter()
        self.n = 0

    def frame(self, rt: Any, out: Any, cap: Any) -> None:
        self.n += 1
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        usage = np.array([rt.stats.usage.get(i, 0) for i in range(len(rt.names))])
        share = " ".join(
            f"{n} {100 * u / max(1, usage.sum()):.0f}%"
            for n, u in zip(rt.names, usage, strict=True)
        )
        lat = [
            v for vs in rt.stats.latency_ms.values() for v in itertools.islice(reversed(vs), 200)
        ]
        p50, p99 = np.percentile(lat, [50, 99]) if lat else (float("nan"),) * 2
        head, tail = ("\r", "") if self.tty else ("", "\n")  # a log file gets whole lines
        self.stream.write(
            f"{head}{self.n} frames  {self.n / (now - self.t0):.1f} fps  dropped {rt.counter.dropped if rt.counter else 0}  "
            f"latency p50 {p50:.0f} ms p99 {p99:.0f} ms  {share}   {tail}"
        )
        self.stream.flush()

    def close(self, rt: Any) -> None:
        if self.n and self.tty:
            self.stream.write("\n")
