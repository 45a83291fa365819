"""What a run writes: per-frame JSONL, MOT txt, COCO results, an annotated video, live
console stats, and the summary (printed and as JSON), and the folder that holds them.

A run owns its output folder (:class:`RunFolder`): it refuses one that holds an earlier run's
outputs unless told to overwrite them, marks the folder with a ``RUNNING`` file (pid and
start time as JSON) while it runs, and writes ``summary.json`` only at the end, atomically,
before it removes the marker. A folder with ``RUNNING`` and no ``summary.json`` is a run that
was killed (or is still going); ``"complete": false`` in the summary is a run stopped early.

``frames.jsonl`` has one ``{"type": "frame", ...}`` line per frame, written (line-buffered,
flushed) when the frame is answered, so a crash or Ctrl-C loses nothing already emitted;
``{"type": "late", ...}`` lines hold a decision frame's own prediction when it came after
that frame's deadline (the paper's accounting credits the frame with it), and
``{"type": "fault", ...}`` lines the detector faults. The MOT and COCO files are written to a
temporary file beside the target and renamed into place at the end (a killed run leaves no
partial file there, only a recognisable temporary one, see :mod:`edge_buffet.core.fileio`). The
video is written in place as AVI or Matroska (both play after a kill, up to what reached the
disk: see :data:`VIDEO_FORMATS`) or, as MP4, through a temporary file renamed at the end.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import itertools
import json
import os
import socket
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Protocol

import numpy as np

from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import atomic_write, check_writable, create_temp_beside, temps_of
from edge_buffet.stream.dispatch import Decision, FaultEvent, FrameOutput, Sink, Stats
from edge_buffet.stream.sources import Counter

if TYPE_CHECKING:
    #: an image as OpenCV takes and returns it
    from cv2.typing import MatLike as Pixels

#: a JSON document (a summary, a marker, a line of frames.jsonl)
JsonDoc = dict[str, object]

MARKER = "RUNNING"
FRAMES = "frames.jsonl"
SUMMARY = "summary.json"

#: ``--video`` containers: suffix -> (fourcc, OpenCV backend, written in place). AVI goes
#: through OpenCV's own MJPEG writer, which reaches the disk in 32 KiB blocks: a killed run's
#: AVI plays up to its last 32 KiB (a frame or a few). Matroska (MPEG-4 part 2, through
#: FFmpeg) is written cluster by cluster and plays when cut short too, but OpenCV's FFmpeg
#: writer reaches the disk in 256 KiB blocks, so a kill loses the last 256 KiB of video (a
#: short run killed early: all of it); it is about 10x smaller than the AVI. OpenCV's FFmpeg
#: writer passes no muxer options (OPENCV_FFMPEG_WRITER_OPTIONS reaches the encoder only), so
#: an MP4 cannot be fragmented and does not play without the index written at its end: it
#: goes to a temporary file beside the target that is renamed into place when it is closed.
VIDEO_FORMATS: dict[str, tuple[str, str, bool]] = {
    ".avi": ("MJPG", "mjpeg", True),
    ".mkv": ("mp4v", "ffmpeg", True),
    ".mp4": ("mp4v", "ffmpeg", False),
}
VIDEO_HELP = (
    ".avi (MJPEG; if the run is killed it plays up to its last 32 KiB), .mkv (smaller; a kill "
    "loses the last 256 KiB) or .mp4 (written to a temporary file, renamed at the end)"
)


def _same(a: Path, b: Path) -> bool:
    """Whether two paths name one file (symbolic links, ``..`` and hard links resolved)."""
    if os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b)):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this machine (POSIX; elsewhere: unknown, False)."""
    if os.name != "posix" or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def read_marker(folder: str | Path) -> JsonDoc | None:
    """The ``RUNNING`` marker of a run folder (``{}`` if unreadable), or None if none."""
    path = Path(folder) / MARKER
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError):
        return {}
    try:
        doc = json.loads(text)
    except ValueError:
        return {}
    return doc if isinstance(doc, dict) else {}


def check_video_path(path: Path, option: str = "--video") -> tuple[str, str, bool]:
    """The container of a ``--video`` path (see :data:`VIDEO_FORMATS`), checked before the
    run: an unknown suffix, or one this OpenCV cannot write, is a one-line error."""
    suffix = path.suffix.lower()
    if suffix not in VIDEO_FORMATS:
        what = f"unknown video format {suffix!r}" if suffix else "no video format (no suffix)"
        raise InputError(f"{option} {path}: {what}; use {VIDEO_HELP}")
    fourcc, api, in_place = VIDEO_FORMATS[suffix]
    if not _can_write_video(suffix):
        others = [s for s in VIDEO_FORMATS if s != suffix and _can_write_video(s)]
        raise InputError(
            f"{option} {path}: this OpenCV build cannot write {suffix} video ({fourcc}); "
            + (
                f"use {' or '.join(others)}"
                if others
                else "it writes none of " + ", ".join(VIDEO_FORMATS)
            )
        )
    return fourcc, api, in_place


class _VideoWriter(Protocol):
    """What this module uses of OpenCV's ``cv2.VideoWriter``."""

    def isOpened(self) -> bool: ...

    def write(self, image: Pixels) -> None: ...

    def release(self) -> None: ...


def _writer(path: Path, fourcc: str, api: str, fps: float, size: tuple[int, int]) -> _VideoWriter:
    import cv2

    backend = cv2.CAP_OPENCV_MJPEG if api == "mjpeg" else cv2.CAP_FFMPEG
    return cv2.VideoWriter(str(path), backend, cv2.VideoWriter.fourcc(*fourcc), fps, size)


@functools.cache
def _can_write_video(suffix: str) -> bool:
    """Write two tiny frames in a temporary folder: does this OpenCV have the container?"""
    import tempfile

    fourcc, api, _ = VIDEO_FORMATS[suffix]
    with tempfile.TemporaryDirectory(prefix="edge-buffet-video-") as tmp:
        probe = Path(tmp) / f"probe{suffix}"
        writer = _writer(probe, fourcc, api, 10.0, (64, 48))
        ok = bool(writer.isOpened())
        if ok:
            for _ in range(2):
                writer.write(np.zeros((48, 64, 3), np.uint8))
        writer.release()
        return ok and probe.is_file() and probe.stat().st_size > 0


def finish_run(folder: str | Path, doc: Mapping[str, object]) -> None:
    """A run's end: ``summary.json`` written atomically, then the ``RUNNING`` marker removed."""
    folder = Path(folder)
    with atomic_write(folder / SUMMARY) as fh:
        json.dump(doc, fh, indent=2)
    (folder / MARKER).unlink(missing_ok=True)


class RunFolder:
    """A run's output folder and extra output files, checked when made (nothing written there):
    a path that cannot be written, two outputs on one file, an unknown ``--video`` format,
    or an earlier run's outputs (``frames.jsonl``, ``summary.json``, the ``RUNNING`` marker,
    a stale temporary file of ours, an existing ``--mot``/``--coco``/``--video`` file) without
    ``overwrite`` are one-line :class:`InputError` s. :meth:`claim` then removes exactly those
    earlier outputs (never anything else) and writes the marker; :meth:`finish` writes the
    summary and removes it."""

    def __init__(
        self,
        path: str | Path,
        *,
        mot: str | Path | None = None,
        coco: str | Path | None = None,
        video: str | Path | None = None,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.extra = {
            opt: Path(p)
            for opt, p in (("--mot", mot), ("--coco", coco), ("--video", video))
            if p is not None
        }
        self._check_folder()
        for opt, p in self.extra.items():
            self._check_extra(opt, p)
        self._check_collisions()
        if "--video" in self.extra:
            check_video_path(self.extra["--video"])
        self._refuse(self._earlier())

    @property
    def frames(self) -> Path:
        return self.path / FRAMES

    @property
    def marker(self) -> Path:
        return self.path / MARKER

    # --------------------------------------------------------------------- checks

    def _check_folder(self) -> None:
        p = self.path
        if p.exists():
            if not p.is_dir():
                raise InputError(f"output folder {p} is a file, not a folder")
            if not os.access(p, os.W_OK | os.X_OK):
                raise InputError(f"output folder {p} is not writable")
            return
        above = Path(os.path.abspath(p)).parent
        while not above.exists() and above != above.parent:
            above = above.parent
        if not above.is_dir():
            raise InputError(f"cannot create output folder {p}: {above} is a file, not a folder")
        if not os.access(above, os.W_OK | os.X_OK):
            raise InputError(f"cannot create output folder {p}: {above} is not writable")

    def _check_extra(self, opt: str, p: Path) -> None:
        parent = p.parent if str(p.parent) else Path(".")
        if not p.is_dir() and not self.path.exists() and _same(parent, self.path):
            return  # inside the folder the run creates
        try:
            check_writable(p)
        except InputError as exc:
            raise InputError(f"{opt} {p}: {exc}") from None

    def _check_collisions(self) -> None:
        own = [(name, self.path / name) for name in (FRAMES, SUMMARY, MARKER)]
        seen: list[tuple[str, Path]] = []
        for opt, p in self.extra.items():
            if _same(p, self.path):
                raise InputError(f"{opt} {p}: the same path as the output folder (--out)")
            for name, q in own:
                if _same(p, q):
                    raise InputError(
                        f"{opt} {p}: the same file as the run's {name} in its output folder "
                        f"{self.path}; give {opt} another path"
                    )
            for other, q in seen:
                if _same(p, q):
                    raise InputError(f"{other} {q} and {opt} {p} are the same file")
            seen.append((opt, p))

    def _earlier(self) -> dict[str, list[Path]]:
        """An earlier run's outputs, by where they are: ``folder`` (the run files and their
        temporary files, and those of the outputs the marker names) and each option."""
        found: dict[str, list[Path]] = {"folder": []}
        for name in (MARKER, FRAMES, SUMMARY):
            p = self.path / name
            if p.exists() or p.is_symlink():
                found["folder"].append(p)
            found["folder"] += temps_of(p)
        marker = read_marker(self.path) or {}
        recorded = marker.get("outputs")
        if isinstance(recorded, dict):
            for value in recorded.values():
                if isinstance(value, str):
                    found["folder"] += [t for t in temps_of(value) if t not in found["folder"]]
        for opt, p in self.extra.items():
            here = [p] if p.is_file() or p.is_symlink() else []
            found[opt] = here + [t for t in temps_of(p) if t not in found["folder"]]
        return found

    def _refuse(self, found: dict[str, list[Path]]) -> None:
        marker = read_marker(self.path)
        if marker is not None:
            pid = marker.get("pid")
            if (
                isinstance(pid, int)
                and pid != os.getpid()
                and marker.get("host") == socket.gethostname()
                and _alive(pid)
            ):
                raise InputError(
                    f"output folder {self.path} is in use by a run still going (pid {pid}, "
                    f"started {marker.get('started', '?')}): stop it, or choose another --out "
                    f"(or remove {self.marker} if process {pid} is no edge-buffet run)"
                )
        if self.overwrite:
            return
        if found["folder"]:
            what = (
                "the outputs of a run that did not finish"
                if marker is not None
                else "a run's outputs"
            )
            raise InputError(
                f"output folder {self.path} already holds {what} ({self._names(found['folder'])}): "
                "give --overwrite to replace them, or choose another --out"
            )
        for opt, paths in found.items():
            if opt == "folder" or not paths:
                continue
            target = self.extra[opt]
            exists = paths[0] == target
            temps = paths[1:] if exists else paths
            parts = ["already exists"] if exists else []
            if temps:
                parts.append(
                    f"has a stale temporary file of an earlier run beside it ({self._names(temps)})"
                )
            raise InputError(
                f"{opt} {target} {' and '.join(parts)}: give --overwrite to replace it, or "
                "choose another path"
            )

    def _names(self, paths: list[Path]) -> str:
        def name(p: Path) -> str:
            return p.name if p.parent == self.path else str(p)

        shown = [name(p) for p in paths[:6]]
        return ", ".join(shown) + (f" and {len(paths) - 6} more" if len(paths) > 6 else "")

    # ----------------------------------------------------------------- lifecycle

    def claim(self) -> None:
        """Check again, remove the earlier outputs (with ``overwrite``), create the folder
        and write the ``RUNNING`` marker (pid, host, start time, the extra outputs)."""
        found = self._earlier()
        self._refuse(found)
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"cannot create output folder {self.path}: {exc.strerror}") from None
        for p in (p for paths in found.values() for p in paths) if self.overwrite else ():
            try:
                p.unlink(missing_ok=True)
            except OSError as exc:
                raise InputError(f"cannot remove the earlier output {p}: {exc.strerror}") from None
        now = datetime.datetime.now(datetime.timezone.utc)
        doc = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": now.isoformat(timespec="seconds"),
            "started_unix": round(now.timestamp(), 3),
            "outputs": {opt[2:]: os.path.abspath(p) for opt, p in self.extra.items()},
        }
        try:
            fd = os.open(self.marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            raise InputError(
                f"output folder {self.path}: another run started in it meanwhile ({MARKER})"
            ) from None
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh)
            fh.write("\n")

    def finish(self, doc: Mapping[str, object]) -> None:
        """Write ``summary.json`` (atomically), then remove the marker."""
        finish_run(self.path, doc)

    def abandon(self) -> None:
        """Remove the marker of a run that failed before its first frame."""
        with contextlib.suppress(OSError):
            self.marker.unlink(missing_ok=True)


def _boxes(dets: Detections, names: tuple[str, ...] | None) -> JsonDoc:
    labels = dets.labels.tolist()
    return {
        "boxes": np.round(dets.xyxy.astype(np.float64), 2).tolist(),
        "scores": np.round(dets.scores.astype(np.float64), 4).tolist(),
        "labels": [names[i] if names and 0 <= i < len(names) else i for i in labels],
    }


class JsonlSink(Sink):
    """``frames.jsonl``: a frame line per output, a late line when a decision's result
    came after its frame's deadline, a fault line per detector fault."""

    def __init__(self, path: Path, class_names: tuple[str, ...] | None) -> None:
        self.path = check_writable(path)
        self.names = class_names
        self.fh: IO[str] = self.path.open("w", encoding="utf-8", buffering=1)
        #: the latest decision dispatched, and its detector's name
        self._last: tuple[Decision, str] | None = None

    def _write(self, doc: JsonDoc) -> None:
        self.fh.write(json.dumps(doc, separators=(",", ":")) + "\n")

    def write(self, out: FrameOutput) -> None:
        src = out.source
        doc: JsonDoc = {
            "type": "frame",
            "frame": out.frame,
            "capture_time": round(out.capture_time, 6),
            "emit_time": round(out.emit_time, 6),
            "detector": out.detector,
            "pred_frame": None if src is None else src.frame,
            "age": out.age,
            "extrapolated": bool(out.age),
            "decision": out.decision_name,
            "blocked": out.blocked,
            "late": out.late,
            **_boxes(out.dets, self.names),
        }
        self._write(doc)
        if out.dispatched is not None and out.decision_name is not None:
            self._last = (out.dispatched, out.decision_name)
        d = out.ready
        if d is not None and d.blocked > 0 and out.detector is not None:
            self._late(d, out.detector)  # its result is the prediction carried now

    def _late(self, d: Decision, detector: str) -> None:
        assert d.result is not None
        self._write(
            {
                "type": "late",
                "frame": d.frame,
                "detector": detector,
                "ready_frame": d.used_from,
                **_boxes(d.result.dets, self.names),
            }
        )

    def event(self, event: FaultEvent) -> None:
        self._write({"type": "fault", **event})

    def close(self) -> None:
        if self._last is not None:
            d, detector = self._last
            if d.result is not None and d.used_from is None:
                self._late(d, detector)  # finished after the last frame: only the paper credits it
        self.fh.close()

    def discard(self) -> None:
        """Close and remove the file (a run that failed before its first frame)."""
        self.fh.close()
        self.path.unlink(missing_ok=True)


class _Staged:
    """A text file written to a temporary file beside ``path`` and renamed into place by
    :meth:`commit`; :meth:`discard` removes it."""

    def __init__(self, path: Path) -> None:
        self.path = check_writable(path)
        self.tmp, fd = create_temp_beside(self.path)
        self.fh: IO[str] = os.fdopen(fd, "w", encoding="utf-8")

    def commit(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        self.fh.close()
        self.tmp.unlink(missing_ok=True)


class MotSink(Sink):
    """MOT-challenge txt: frame (1-based), id (-1: detections), x, y, w, h, score, -1, -1, -1;
    staged in a temporary file beside the target and renamed into place at the end."""

    def __init__(self, path: Path) -> None:
        self.out = _Staged(path)
        self.path = self.out.path

    def write(self, out: FrameOutput) -> None:
        for (x1, y1, x2, y2), s in zip(out.dets.xyxy, out.dets.scores, strict=True):
            self.out.fh.write(
                f"{out.frame + 1},-1,{x1:.2f},{y1:.2f},{x2 - x1:.2f},{y2 - y1:.2f},{s:.4f},-1,-1,-1\n"
            )

    def close(self) -> None:
        self.out.commit()

    def discard(self) -> None:
        self.out.discard()


class CocoSink(Sink):
    """COCO results JSON (image_id = frame index, category_id = class index + 1), streamed
    to a temporary file beside the target and renamed into place at the end."""

    def __init__(self, path: Path) -> None:
        self.out = _Staged(path)
        self.path = self.out.path
        self.out.fh.write("[")
        self.first = True

    def write(self, out: FrameOutput) -> None:
        for (x1, y1, x2, y2), s, lab in zip(
            out.dets.xyxy, out.dets.scores, out.dets.labels, strict=True
        ):
            row = {
                "image_id": int(out.frame),
                "category_id": int(lab) + 1,
                "bbox": [round(float(v), 2) for v in (x1, y1, x2 - x1, y2 - y1)],
                "score": round(float(s), 5),
            }
            self.out.fh.write(("" if self.first else ",") + json.dumps(row, separators=(",", ":")))
            self.first = False

    def close(self) -> None:
        self.out.fh.write("]\n")
        self.out.commit()

    def discard(self) -> None:
        self.out.discard()


def letterbox(img: Pixels, size: tuple[int, int]) -> Pixels:
    """``img`` scaled to fit ``size`` (width, height), aspect kept, centred on black."""
    import cv2

    w, h = size
    ih, iw = img.shape[:2]
    scale = min(w / iw, h / ih)
    nw, nh = max(1, min(w, round(iw * scale))), max(1, min(h, round(ih * scale)))
    out = np.zeros((h, w, *img.shape[2:]), img.dtype)
    x, y = (w - nw) // 2, (h - nh) // 2
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    out[y : y + nh, x : x + nw] = cv2.resize(img, (nw, nh), interpolation=interp)
    return out


#: the colour (RGB) of each detector's boxes, by its index in the buffet
COLOURS = ((255, 80, 80), (80, 200, 255), (120, 255, 120), (255, 200, 60), (200, 120, 255))


def annotate(out: FrameOutput, suffix: str = "") -> Pixels | None:
    """The frame as BGR (its RGB image, else its first modality's) with the output's boxes
    in the colour of the detector whose prediction they are, and a label: that detector,
    the prediction's age, then ``suffix``. None: the capture has no image."""
    import cv2

    images = {} if out.capture is None else out.capture.images
    img = images.get("rgb")
    if img is None:
        img = next(iter(images.values()), None)
    if img is None:
        return None
    img = np.asarray(img)
    if img.ndim == 2:
        canvas = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        canvas = cv2.cvtColor(img, cv2.COLOR_RGBA2BGR)
    else:
        canvas = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    src = out.source
    colour = COLOURS[(src.action if src else 0) % len(COLOURS)][::-1]
    for x1, y1, x2, y2 in out.dets.xyxy.astype(int):
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 1)
    label = "no prediction yet" if src is None else f"{out.detector}  age {out.age}"
    cv2.putText(canvas, label + suffix, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1)
    return canvas


class VideoSink(Sink):
    """An annotated video (:func:`annotate`: boxes, the detector whose prediction it is, its
    age) with the run's fps. The first frame sets the video's size; a frame of another size
    is letterboxed into it (scaled to fit, padded) and counted. See :data:`VIDEO_FORMATS`
    for the containers."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path = check_writable(path)
        self.fourcc, self.api, in_place = check_video_path(self.path)
        self.fps = fps
        self.writer: _VideoWriter | None = None
        self.size: tuple[int, int] | None = None
        self.written = self.resized = self.no_image = 0
        self.stamps: deque[float] = deque(maxlen=30)  # output times: the fps of the run
        self.tmp: Path | None = None
        if not in_place:  # reserve a temporary name (OpenCV opens the file itself)
            self.tmp, fd = create_temp_beside(self.path, self.path.suffix.lower())
            os.close(fd)
        self.target = self.tmp or self.path

    def write(self, out: FrameOutput) -> None:
        now = time.perf_counter()
        self.stamps.append(now)
        fps = (len(self.stamps) - 1) / max(1e-9, now - self.stamps[0])
        canvas = annotate(out, f"  {fps:.1f} fps" if len(self.stamps) > 1 else "")
        if canvas is None:
            self.no_image += 1
            return
        h, w = canvas.shape[:2]
        if self.writer is None:
            self.size = (w, h)
            self.writer = _writer(self.target, self.fourcc, self.api, self.fps, self.size)
            if not self.writer.isOpened():
                raise InputError(
                    f"--video {self.path}: OpenCV cannot write {w}x{h} frames as {self.path.suffix}"
                )
        elif (w, h) != self.size:
            assert self.size is not None
            canvas = letterbox(canvas, self.size)
            self.resized += 1
        self.writer.write(canvas)
        self.written += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
        if self.tmp is not None:
            if self.writer is not None:
                os.replace(self.tmp, self.path)
            else:  # no frame: no video
                self.tmp.unlink(missing_ok=True)

    def discard(self) -> None:
        """Release and remove the video (a run that failed before its first frame)."""
        if self.writer is not None:
            self.writer.release()
        if self.tmp is not None or self.writer is not None:
            self.target.unlink(missing_ok=True)

    def summary(self) -> JsonDoc:
        """For the run's summary: the path, frames written, and how many were letterboxed."""
        doc: JsonDoc = {"path": str(self.path), "frames": self.written}
        doc["resized"] = self.resized
        if self.size is not None:
            doc["size"] = list(self.size)
        if self.no_image:
            doc["no_image"] = self.no_image
        return doc


class ConsoleSink(Sink):
    """One status line every ``every`` seconds: fps, dropped, usage, latency p50/p99 (of
    the run's ``stats``, for the detectors ``names``; dropped: the source's ``counter``)."""

    def __init__(
        self,
        stats: Stats,
        names: Sequence[str],
        counter: Counter | None = None,
        every: float = 2.0,
        stream: IO[str] = sys.stderr,
    ) -> None:
        self.stats, self.names, self.counter = stats, list(names), counter
        self.every, self.stream = every, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = self.last = time.perf_counter()
        self.n = 0

    def write(self, out: FrameOutput) -> None:
        self.n += 1
        now = time.perf_counter()
        if now - self.last < self.every:
            return
        self.last = now
        usage = np.array([self.stats.usage.get(i, 0) for i in range(len(self.names))])
        share = " ".join(
            f"{n} {100 * u / max(1, usage.sum()):.0f}%"
            for n, u in zip(self.names, usage, strict=True)
        )
        lat = [
            v for vs in self.stats.latency_ms.values() for v in itertools.islice(reversed(vs), 200)
        ]
        p50, p99 = np.percentile(lat, [50, 99]) if lat else (float("nan"),) * 2
        head, tail = ("\r", "") if self.tty else ("", "\n")  # a log file gets whole lines
        self.stream.write(
            f"{head}{self.n} frames  {self.n / (now - self.t0):.1f} fps  dropped {self.counter.dropped if self.counter else 0}  "
            f"latency p50 {p50:.0f} ms p99 {p99:.0f} ms  {share}   {tail}"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.n and self.tty:
            self.stream.write("\n")
