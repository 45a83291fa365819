"""Where frames come from: video files, cameras, stream URLs, image folders, data sets.

Every source yields :class:`Capture` objects (frame number, capture time, one image per
modality, ground truth when the source has it). Files are paced at their frame rate by
:func:`paced` when the wall clock runs; live sources (cameras, URLs) are read by a thread
into a one-frame slot, so the runtime always works on the newest frame and counts the
frames it never saw. An unreadable frame is skipped with a logged error.
"""

from __future__ import annotations

import re
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.classes import ClassList
from edge_buffet.data.types import Frame
from edge_buffet.detections import GroundTruth
from edge_buffet.errors import InputError
from edge_buffet.table import FALLBACK_IMAGE_SIZE

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass
class Capture:
    """One frame as the runtime sees it."""

    index: int
    capture_time: float
    images: dict[str, np.ndarray] = field(default_factory=dict)
    gt: GroundTruth | None = None
    #: the data set frame, for recorded detectors that replay a table
    frame: Frame | None = None
    sequence: str = ""
    width: float = 0.0
    height: float = 0.0
    mean_pixel: float = float("nan")
    #: the frame's 84x84 RGB observation when the source has it ready (tables)
    rgb84: np.ndarray | None = None

    @property
    def size(self) -> tuple[float, float]:
        if self.width and self.height:
            return self.width, self.height
        for img in self.images.values():
            return float(img.shape[1]), float(img.shape[0])
        return FALLBACK_IMAGE_SIZE


@dataclass
class SourceInfo:
    name: str
    fps: float
    live: bool
    modalities: tuple[str, ...]
    classes: ClassList | None = None
    frames: int | None = None


class Counter:
    """Frames a source skipped: unreadable ones and, for live sources, dropped ones."""

    def __init__(self) -> None:
        self.dropped = 0
        self.unreadable = 0
        self.errors: deque[str] = deque(maxlen=100)  # the latest messages

    def bad(self, message: str) -> None:
        self.unreadable += 1
        self.errors.append(message)
        print(f"edge-buffet: skipped frame: {message}", file=sys.stderr)


def _brightness(modality: str, img: np.ndarray) -> float:
    """The mean pixel value the lighting heuristic reads: of RGB frames only."""
    return float(img.mean()) if modality == "rgb" else float("nan")


#: query parameters whose value is a secret (matched anywhere in the name, any case)
SECRET_PARAMS = ("token", "key", "pass", "pwd", "secret", "sig", "auth", "credential")
_USERINFO = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*://)([^?#]*)@")
_SECRET_QUERY = re.compile(
    r"([?&;][^=&#;]*(?:" + "|".join(SECRET_PARAMS) + r")[^=&#;]*=)[^&#;]*", re.IGNORECASE
)


def redact(uri: str) -> str:
    """A URL fit to print: the password of its user info replaced by ``***`` (everything up
    to the last ``@`` before the query counts, so a password holding ``@``, ``/`` or ``:``
    is hidden whole; user info without a user name is hidden whole), and the values of
    query parameters named like a secret (``token``, ``key``, ``password``, ``sig``...)."""
    m = _USERINFO.match(uri)
    if m:
        scheme, userinfo = m.groups()
        user, colon, _ = userinfo.partition(":")
        shown = f"{user}:***" if colon and user and "/" not in user else "***"
        uri = scheme + shown + "@" + uri[m.end() :]
    return _SECRET_QUERY.sub(r"\1***", uri)


class Source:
    """Base: ``info``, an iterator of captures and a counter of skipped frames."""

    info: SourceInfo

    def __init__(self) -> None:
        self.counter = Counter()

    def __iter__(self) -> Iterator[Capture]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class DatasetSource(Source):
    """One sequence of a data set (synthetic COCO-style or KITTI layout): every modality
    it has, and ground truth."""

    def __init__(self, dataset: Any, sequence: str | None = None, load_images: bool = True) -> None:
        super().__init__()
        seq = dataset.sequence(sequence) if sequence else dataset.sequences[0]
        self.seq, self.load_images = seq, load_images
        mods = sorted({m for f in seq.frames for m in f.image_paths})
        self.info = SourceInfo(
            f"{dataset.source or 'dataset'}:{seq.name}",
            seq.fps,
            False,
            tuple(mods),
            dataset.classes,
            len(seq),
        )

    def __iter__(self) -> Iterator[Capture]:
        t0 = self.seq.frames[0].timestamp if self.seq.frames else 0.0
        for i, f in enumerate(self.seq.frames):
            images: dict[str, np.ndarray] = {}
            if self.load_images:
                try:
                    images = {m: f.image(m) for m in f.image_paths if f.has_image(m)}
                except InputError as exc:
                    self.counter.bad(str(exc))
                    continue
            rgb = images.get("rgb")
            yield Capture(
                i,
                f.timestamp - t0,
                images,
                f.gt,
                f,
                self.seq.name,
                float(self.seq.width or 0),
                float(self.seq.height or 0),
                float(rgb.mean()) if rgb is not None else float("nan"),
            )


class TableSource(Source):
    """A sequence of a prediction table, without images (pure replay of recorded outputs)."""

    def __init__(self, table: Any, sequence: str | None = None) -> None:
        super().__init__()
        seq = table.sequence(sequence) if sequence else table.sequences[0]
        self.table, self.seq = table, seq
        has_obs = bool((table.obs_index[seq.start : seq.start + seq.length] >= 0).all())
        self.info = SourceInfo(
            f"table:{seq.name}",
            seq.fps,
            False,
            ("rgb84",) if has_obs else (),
            table.classes,
            seq.length,
        )

    def __iter__(self) -> Iterator[Capture]:
        from edge_buffet.table import image_size

        t, s = self.table, self.seq
        w, h = image_size(t, s)  # the env's size, so observations and clipping agree
        for i, row in enumerate(range(s.start, s.start + s.length)):
            gt = t.gt(row)
            f = Frame(s.name, int(t.frame_index[row]), float(i / s.fps), gt)
            yield Capture(
                i,
                i / s.fps,
                {},
                gt,
                f,
                s.name,
                w,
                h,
                float(t.mean_pixel[row]),
                t.observation(row),
            )


class SynthStreamSource(Source):
    """Synthetic frames rendered on the fly (both modalities and ground truth)."""

    def __init__(self, config: Any) -> None:
        super().__init__()
        from edge_buffet.data.synth import FPS, SYNTH_CLASSES

        self.config = config
        self.info = SourceInfo(
            f"synthetic:{config.seed}",
            FPS,
            False,
            ("lidar", "rgb"),
            SYNTH_CLASSES,
            config.sequences * config.frames,
        )

    def __iter__(self) -> Iterator[Capture]:
        from edge_buffet.data.synth import generate

        for i, f in enumerate(generate(self.config)):
            yield Capture(
                i,
                i / self.info.fps,
                {"rgb": f.rgb, "lidar": f.lidar},
                f.gt,
                None,
                f.sequence,
                float(f.rgb.shape[1]),
                float(f.rgb.shape[0]),
                float(f.rgb.mean()),
            )


class ImageFolderSource(Source):
    """Images of a folder in name order, at ``fps`` (default 10)."""

    def __init__(self, path: Path, fps: float | None = None, modality: str = "rgb") -> None:
        super().__init__()
        self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise InputError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.modality = modality
        self.info = SourceInfo(str(path), fps or 10.0, False, (modality,), None, len(self.files))

    def __iter__(self) -> Iterator[Capture]:
        from edge_buffet.data.types import read_image

        for i, p in enumerate(self.files):
            try:
                img = read_image(p)
            except InputError as exc:
                self.counter.bad(str(exc))
                continue
            yield Capture(
                i,
                i / self.info.fps,
                {self.modality: img},
                width=float(img.shape[1]),
                height=float(img.shape[0]),
                mean_pixel=_brightness(self.modality, img),
            )


class VideoSource(Source):
    """Anything OpenCV opens: a video file, a camera (``0``, ``/dev/video0``) or a URL."""

    def __init__(self, uri: str, fps: float | None = None, modality: str = "rgb") -> None:
        super().__init__()
        import cv2

        self.cv2 = cv2
        self.uri, self.modality = uri, modality
        live = uri.isdigit() or uri.startswith("/dev/video") or "://" in uri
        target: Any = int(uri) if uri.isdigit() else uri
        if not live and not Path(uri).is_file():
            raise InputError(f"video file not found: {uri}")
        self.cap = cv2.VideoCapture(target)
        if not self.cap.isOpened():
            raise InputError(f"cannot open video source {redact(uri)}")
        rate = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        rate = fps or (rate if 0 < rate < 1000 else 10.0)
        count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.info = SourceInfo(
            redact(uri), rate, live, (modality,), None, count if count > 0 and not live else None
        )

    def _read(self) -> np.ndarray | None:
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            return None
        return np.ascontiguousarray(self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB))

    def _capture(self, i: int, img: np.ndarray, t: float) -> Capture:
        return Capture(
            i,
            t,
            {self.modality: img},
            width=float(img.shape[1]),
            height=float(img.shape[0]),
            mean_pixel=_brightness(self.modality, img),
        )

    def __iter__(self) -> Iterator[Capture]:
        if not self.info.live:
            i = 0
            while (img := self._read()) is not None:
                yield self._capture(i, img, i / self.info.fps)
                i += 1
            return
        yield from _newest_first(self._read, self._capture, self.counter)

    def close(self) -> None:
        self.cap.release()


class MergedSource(Source):
    """A primary source plus one source per extra modality (e.g. projected lidar images
    in a folder beside an RGB video), paired frame by frame; ends with the shortest."""

    def __init__(self, primary: Source, extra: dict[str, Source]) -> None:
        super().__init__()
        self.primary, self.extra = primary, extra
        info = primary.info
        self.info = SourceInfo(
            info.name + "".join(f" + {m}:{s.info.name}" for m, s in extra.items()),
            info.fps,
            info.live,
            tuple(sorted(set(info.modalities) | set(extra))),
            info.classes,
            info.frames,
        )

    def __iter__(self) -> Iterator[Capture]:
        """Pairs by frame number: a frame one side skipped (unreadable) is not paired with
        the other side's next frame; it just lacks that modality."""
        others = {m: iter(s) for m, s in self.extra.items()}
        ahead: dict[str, Capture | None] = dict.fromkeys(others)
        seen_dropped = 0
        for cap in self.primary:
            self.counter.dropped += self.primary.counter.dropped - seen_dropped  # live drops
            seen_dropped = self.primary.counter.dropped
            for m, it in others.items():
                nxt = ahead[m]
                while nxt is None or nxt.index < cap.index:
                    nxt = next(it, None)
                    if nxt is None:
                        return
                ahead[m] = nxt
                if nxt.index == cap.index:
                    img = next(iter(nxt.images.values()), None)
                    if img is not None:
                        cap.images[m] = img
            self.counter.unreadable = self.primary.counter.unreadable + sum(
                s.counter.unreadable for s in self.extra.values()
            )
            yield cap

    def close(self) -> None:
        self.primary.close()
        for s in self.extra.values():
            s.close()


def _newest_first(
    read: Callable[[], np.ndarray | None],
    make: Callable[[int, np.ndarray, float], Capture],
    counter: Counter,
) -> Iterator[Capture]:
    """Live sources: a reader thread keeps only the newest frame; overwritten ones count
    as dropped, so nothing queues up when the consumer falls behind. The reader owns the
    capture while it runs; it is joined before the source may be closed."""
    slot: list[tuple[int, np.ndarray, float] | None] = [None]
    cond = threading.Condition()
    done = threading.Event()
    failure: list[BaseException] = []

    def reader() -> None:
        i = 0
        t0 = time.monotonic()
        try:
            while not done.is_set():
                img = read()
                if img is None:
                    break
                with cond:
                    if slot[0] is not None:
                        counter.dropped += 1
                    slot[0] = (i, img, time.monotonic() - t0)
                    cond.notify()
                i += 1
        except Exception as exc:  # a decoder error ends the stream, it does not hang it
            failure.append(exc)
        finally:
            done.set()
            with cond:
                cond.notify()

    thread = threading.Thread(target=reader, daemon=True, name="edge-buffet-reader")
    thread.start()
    try:
        while True:
            with cond:
                while slot[0] is None and not done.is_set():
                    cond.wait(0.5)
                item, slot[0] = slot[0], None
            if item is None:
                if failure:
                    counter.bad(f"the stream failed: {str(failure[0]).splitlines()[0]}")
                return
            yield make(*item)
    finally:
        done.set()
        thread.join(timeout=5.0)


def paced(captures: Iterator[Capture], fps: float, counter: Counter) -> Iterator[Capture]:
    """Yield file frames no earlier than their arrival time; a frame whose next frame is
    already due is dropped (the runtime works on the newest frame)."""
    t0 = time.monotonic()
    period = 1.0 / fps
    for cap in captures:
        due = t0 + cap.capture_time
        now = time.monotonic()
        if now > due + period:  # behind by more than a frame: skip to the newest
            counter.dropped += 1
            continue
        if due > now:
            time.sleep(due - now)
        yield cap


def open_source(
    spec: str | None,
    fps: float | None = None,
    sequence: str | None = None,
    table: Any = None,
    modality: str = "rgb",
) -> Source:
    """A source from a command-line value: a video file, a camera, a URL, an image folder,
    a data set (folder with annotations.json, a COCO-style JSON, or a KITTI tracking
    root), or, with ``table`` and no ``spec``, the table's sequence."""
    if spec is None:
        if table is None:
            raise InputError("no source: give --source (or --table for a pure replay)")
        return TableSource(table, sequence)
    if spec.isdigit() or spec.startswith("/dev/video") or "://" in spec:
        return VideoSource(spec, fps, modality)
    path = Path(spec)
    if not path.exists():
        raise InputError(f"source not found: {spec}")
    if path.is_file() and path.suffix.lower() == ".json":
        from edge_buffet.data.coco import read_coco_dataset

        return DatasetSource(read_coco_dataset(path), sequence)
    if path.is_dir() and (path / "annotations.json").is_file():
        from edge_buffet.data.coco import read_coco_dataset

        return DatasetSource(read_coco_dataset(path / "annotations.json"), sequence)
    if path.is_dir() and ((path / "label_02").is_dir() or (path / "training").is_dir()):
        from edge_buffet.data.kitti import read_kitti_tracking

        root = path / "training" if (path / "training").is_dir() else path
        return DatasetSource(read_kitti_tracking(root, [sequence] if sequence else None), sequence)
    if path.is_dir():
        return ImageFolderSource(path, fps, modality)
    if path.suffix.lower() in VIDEO_SUFFIXES or path.is_file():
        return VideoSource(spec, fps, modality)
    raise InputError(f"cannot tell what kind of source {spec} is")
