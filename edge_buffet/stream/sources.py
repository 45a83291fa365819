"""Where frames come from: video files, cameras, stream URLs, image folders, data sets.

Every source yields :class:`Capture` objects (frame number, capture time, one image per
modality, ground truth when the source has it). Files are paced at their frame rate by
:func:`paced` when the wall clock runs; live sources (cameras, URLs) are read by a thread
into a one-frame slot, so the runtime always works on the newest frame and counts the
frames it never saw. An unreadable frame is skipped with a logged error.

Stopping: every wait here (the hand-over from a live reader, the sleep that paces a file)
looks at the run's stop event at least every :data:`STOP_POLL_S` seconds, and the stream
ends there. A live stream that ends or fails without being asked to is a *loss*
(:attr:`Source.lost`), which the run reports; a file, folder or table that ends is not.
A jump in capture times longer than :func:`max_gap` is a *discontinuity*: :func:`paced`
does not sleep through it (see there).

Secrets: a stream URL is only ever shown through :func:`redact`. OpenCV's and FFmpeg's
own log output (their C code writes to stderr, and can print the URL whole: FFmpeg's HLS
reader names each segment URL with its token, OpenCV names what it tries to open) is off
while edge-buffet reads video (:func:`quiet_video_logs`); with ``EDGE_BUFFET_CV_LOG=1``
it is shown, with the secrets of the URLs opened replaced on the way out.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import os
import re
import sys
import threading
import time
import urllib.parse
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, TypedDict, cast

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import GroundTruth
from edge_buffet.core.errors import InputError, brief
from edge_buffet.data.types import FALLBACK_IMAGE_SIZE, Dataset, Frame

#: a frame's image of one modality (H x W x 3, or H x W, uint8)
Image = npt.NDArray[np.uint8]

if TYPE_CHECKING:
    from edge_buffet.data.synth import SynthConfig
    from edge_buffet.data.table import PredictionTable

#: how often a wait of a run looks at its stop event (seconds): a stop (a signal,
#: :meth:`~edge_buffet.stream.dispatch.Runtime.stop`) ends any wait within this
STOP_POLL_S = 0.05
#: a jump between consecutive capture times longer than ``max(MAX_GAP_S, MAX_GAP_FRAMES
#: frame periods)`` (forward or back) is a discontinuity of the source's clock (a gap in a
#: recording, a bad timestamp), not a wait: pacing goes on one frame period after the
#: frame before it, and the run counts it (``"discontinuities"`` in the summary)
MAX_GAP_S = 1.0
MAX_GAP_FRAMES = 10
#: how long the end of a live stream waits for its reader thread (seconds); a reader stuck
#: in a read is left to finish it (a daemon thread; it releases the capture itself)
READER_JOIN_S = 0.2
#: a live stream's start (and each reconnect) is flushed: frames read faster than half a
#: frame period (of the source's rate, taken as at least FLUSH_MIN_FPS: a camera may say
#: less than it sends) were buffered while the source opened or the models loaded, and are
#: not live; the flush stops at the first read that waits, or after FLUSH_MAX_S seconds
FLUSH_MIN_FPS = 20.0
FLUSH_MAX_S = 3.0
#: the first wait before a reconnect (doubled at each try, at most RECONNECT_MAX_WAIT_S)
RECONNECT_WAIT_S = 0.5
RECONNECT_MAX_WAIT_S = 5.0
RTSP_TRANSPORTS = ("tcp", "udp")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")


#: the largest camera index a source may name (OpenCV takes a C int)
MAX_CAMERA_INDEX = 2**31 - 1


def _camera_index(spec: str) -> int | None:
    """A camera index (ASCII digits only: '\u00b2' is a digit to str.isdigit, not to int)."""
    return int(spec) if spec.isascii() and spec.isdigit() else None


@dataclass
class Capture:
    """One frame as the runtime sees it."""

    index: int
    capture_time: float
    images: dict[str, Image] = field(default_factory=dict)
    gt: GroundTruth | None = None
    #: the data set frame, for recorded detectors that replay a table
    frame: Frame | None = None
    sequence: str = ""
    width: float = 0.0
    height: float = 0.0
    mean_pixel: float = float("nan")
    #: the frame's 84x84 RGB observation when the source has it ready (tables)
    rgb84: Image | None = None
    #: the frame's sharpness when the source has it ready (tables; else NaN, and the
    #: scheduler computes it from the RGB frame when its policy reads ``sharp``)
    sharpness: float = float("nan")

    @property
    def size(self) -> tuple[float, float]:
        if self.width and self.height:
            return self.width, self.height
        for img in self.images.values():
            return float(img.shape[1]), float(img.shape[0])
        return FALLBACK_IMAGE_SIZE


def max_gap(fps: float) -> float:
    """The longest jump between consecutive capture times that pacing sleeps through
    (seconds): ``max(MAX_GAP_S, MAX_GAP_FRAMES / fps)``."""
    return max(MAX_GAP_S, MAX_GAP_FRAMES / fps)


def wait_for(stop: threading.Event | None, seconds: float) -> bool:
    """Sleep ``seconds``, waking at once when ``stop`` is set: True if the whole time
    passed, False if ``stop`` was set."""
    if stop is None:
        time.sleep(max(0.0, seconds))
        return True
    return not stop.wait(max(0.0, seconds))


@dataclass
class SourceInfo:
    name: str
    fps: float
    live: bool
    modalities: tuple[str, ...]
    classes: ClassList | None = None
    frames: int | None = None
    #: the frames' (width, height) when known before the first frame
    size: tuple[int, int] | None = None
    #: captures carry the data set's frame (recorded detectors can replay it)
    dataset_frames: bool = False


@dataclass(frozen=True)
class SourceLoss:
    """A live stream that ended or failed while the run still wanted frames."""

    at: float  #: time.monotonic() when the reader saw it
    frames: int  #: frames received before it (those dropped as too old included)
    error: str | None = None  #: the reader's exception, first line (None: the stream ended)


@dataclass(frozen=True)
class LiveOptions:
    """How a live source (camera, stream URL, GStreamer pipeline) is read: ``reconnect``
    tries after the stream ends, fails or stalls (0: none, the run ends with the source
    lost), ``stall_timeout`` seconds without a frame that count as a stall (network URLs,
    read through FFmpeg), ``open_timeout`` seconds to open one, and the RTSP transport
    (None: FFmpeg's default)."""

    reconnect: int = 3
    stall_timeout: float = 5.0
    open_timeout: float = 10.0
    rtsp_transport: str | None = None

    def __post_init__(self) -> None:
        if self.rtsp_transport not in (None, *RTSP_TRANSPORTS):
            raise InputError(
                f"RTSP transport {self.rtsp_transport!r}: use {' or '.join(RTSP_TRANSPORTS)}"
            )


@dataclass(frozen=True)
class Reconnect:
    """A live source lost and opened again: after ``frame`` frames, ``lost_s`` seconds
    without a frame (last frame before to the first after), about ``missed`` frames the
    source sent meanwhile (by its frame rate), on try ``tries``; ``error`` is why."""

    frame: int
    lost_s: float
    missed: int
    tries: int
    error: str | None = None


class Counter:
    """Frames a source skipped: unreadable ones and, for live sources, dropped ones (a
    newer frame came before the runtime took it), flushed ones (buffered before the stream
    was read live) and reconnects."""

    def __init__(self) -> None:
        self.dropped = 0
        self.unreadable = 0
        self.flushed = 0
        self.reconnects: list[Reconnect] = []
        self.errors: deque[str] = deque(maxlen=100)  # the latest messages

    def bad(self, message: str) -> None:
        self.unreadable += 1
        self.errors.append(message)
        print(f"edge-buffet: skipped frame: {message}", file=sys.stderr)


def _brightness(modality: str, img: Image) -> float:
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


def url_secrets(uri: str) -> list[str]:
    """What :func:`redact` hides in ``uri`` (the user info's password, or all of it
    without a user name; the values of secret-named query parameters), as written and
    percent-decoded."""
    found: list[str] = []
    m = _USERINFO.match(uri)
    if m:
        user, colon, password = m.group(2).partition(":")
        found.append(password if colon and user and "/" not in user else m.group(2))
        if colon:
            found.append(password)
    for q in _SECRET_QUERY.finditer(uri):
        found.append(re.split(r"[&#;]", uri[q.end(1) :], maxsplit=1)[0])
    out = {f for f in found if f} | {urllib.parse.unquote(f) for f in found if f}
    return sorted(out, key=len, reverse=True)


#: environment variable: ``1`` shows OpenCV's and FFmpeg's own log output, secrets
#: replaced (see :func:`quiet_video_logs`); unset or ``0``, it is off
CV_LOG_ENV = "EDGE_BUFFET_CV_LOG"
_URL_BYTES = re.compile(rb"[A-Za-z][A-Za-z0-9+.\-]*://[^\s'\"<>]+")
#: secrets shorter than this are hidden only inside URLs (not as bare text)
_MIN_BARE_SECRET = 3


class RedactedOutput:
    """Standard output and error (file descriptors 1 and 2) each through a pipe: a thread
    writes what arrives to the real one line by line, every URL in it :func:`redact`-ed
    and the known secrets replaced by ``***``. It catches what C libraries print (OpenCV
    logs INFO and below to stdout, warnings and errors to stderr; FFmpeg to stderr) and
    Python's own output too. Installed once per process (:meth:`install`); at exit the
    rest is written out and the descriptors restored."""

    _installed: RedactedOutput | None = None
    _lock = threading.Lock()

    def __init__(self, fds: tuple[int, ...] = (1, 2)) -> None:
        self.secrets: set[bytes] = set()
        self._pipes: list[tuple[int, int, threading.Thread]] = []  # (fd, real fd, pump)
        atexit.register(self.close)
        for fd in fds:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    stream.flush()
            real = os.dup(fd)
            read, write = os.pipe()
            os.dup2(write, fd)
            os.close(write)
            pump = threading.Thread(
                target=self._pump, args=(read, real), daemon=True, name=f"edge-buffet-fd{fd}"
            )
            pump.start()
            self._pipes.append((fd, real, pump))

    @classmethod
    def install(cls, secrets: list[str]) -> RedactedOutput:
        with cls._lock:
            if cls._installed is None:
                cls._installed = cls()
            cls._installed.secrets.update(s.encode() for s in secrets if s)
            return cls._installed

    def clean(self, data: bytes) -> bytes:
        def url(m: re.Match[bytes]) -> bytes:
            return redact(m.group().decode("utf-8", "surrogateescape")).encode(
                "utf-8", "surrogateescape"
            )

        data = _URL_BYTES.sub(url, data)
        for secret in sorted(self.secrets, key=len, reverse=True):
            if len(secret) >= _MIN_BARE_SECRET:
                data = data.replace(secret, b"***")
        return data

    def _pump(self, read: int, real: int) -> None:
        rest = b""
        while True:
            try:
                chunk = os.read(read, 65536)
            except OSError:
                break
            if not chunk:
                break
            rest += chunk
            lines = rest.split(b"\n")
            rest = lines.pop()
            if len(rest) > 65536:  # a line that does not end: written as it is
                lines.append(rest)
                rest = b""
            for line in lines:
                _write_all(real, self.clean(line) + b"\n")
        if rest:
            _write_all(real, self.clean(rest))
        os.close(read)

    def close(self) -> None:
        """Restore the descriptors and write out what the pipes still hold."""
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError, AttributeError):
                stream.flush()
        for fd, real, _ in self._pipes:
            os.dup2(real, fd)  # the pipe's last write end closes: its pump reads to EOF
        for _, _, pump in self._pipes:
            pump.join(2.0)


def _write_all(fd: int, data: bytes) -> None:
    while data:
        try:
            data = data[os.write(fd, data) :]
        except OSError:  # the real output is gone: nothing to show it on
            return


#: FFmpeg's options for every capture OpenCV opens in this process ("key;value|key;value")
FFMPEG_OPTIONS_ENV = "OPENCV_FFMPEG_CAPTURE_OPTIONS"


def _ffmpeg_option(key: str, value: str) -> None:
    """Set one FFmpeg capture option (kept with those the user set in the environment)."""
    items = [i for i in os.environ.get(FFMPEG_OPTIONS_ENV, "").split("|") if i]
    items = [i for i in items if i.split(";", 1)[0] != key] + [f"{key};{value}"]
    os.environ[FFMPEG_OPTIONS_ENV] = "|".join(items)


def quiet_video_logs(uri: str) -> None:
    """Before OpenCV opens ``uri``: its own log output and FFmpeg's, which can print a
    stream URL whole (password, token), are turned off, unless ``EDGE_BUFFET_CV_LOG=1``:
    then they are shown, through :class:`RedactedOutput`, with the URL's secrets (and any
    URL's, as :func:`redact` sees them) replaced.

    Found by experiment with opencv-python-headless 4.14 (FFmpeg backend): FFmpeg's own
    log is set by ``OPENCV_FFMPEG_LOGLEVEL`` (``-8``: AV_LOG_QUIET), which OpenCV reads
    once, when its FFmpeg backend first starts in the process (the first VideoCapture or
    VideoWriter): set here before every video source opens, for files too, as a URL
    opened later in the same process would find it already read. OpenCV's own log
    (``cv2.utils.logging``, e.g. ``CAP_IMAGES: File does not exist: <url>``) is set to
    silent when ``uri`` is a URL; ``OPENCV_LOG_LEVEL`` alone does not reach FFmpeg."""
    import cv2

    url = "://" in uri
    if os.environ.get(CV_LOG_ENV, "").strip() not in ("", "0"):
        if url:
            try:
                RedactedOutput.install(url_secrets(uri))
                return
            except OSError:  # no stderr to route: the logs stay off
                pass
        else:
            return
    os.environ["OPENCV_FFMPEG_LOGLEVEL"] = "-8"
    if url:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)


class Source:
    """Base: ``info``, an iterator of captures and a counter of skipped frames.

    ``stop_event`` is the run's stop (see :meth:`link_stop`): a source that waits (a live
    reader) ends its stream when it is set. :attr:`lost` says whether a live stream was lost
    (ended or failed without being asked to)."""

    info: SourceInfo

    def __init__(self) -> None:
        self.counter = Counter()
        self.stop_event = threading.Event()

    def link_stop(self, event: threading.Event) -> None:
        """Use ``event`` (the runtime's stop) as this source's stop."""
        self.stop_event = event

    @property
    def lost(self) -> SourceLoss | None:
        return None

    def __iter__(self) -> Iterator[Capture]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class LiveSource(Source):
    """Base of live sources (cameras, stream URLs): a :class:`LiveReader` thread calls
    :meth:`read_frame` (None: the stream ended) and keeps only the newest frame. Subclasses
    give ``info``, :meth:`read_frame`, and :meth:`release` (called once the reader is done,
    by the reader thread itself if a read is still under way when the source is closed)."""

    modality = "rgb"

    def __init__(self) -> None:
        super().__init__()
        self._reader: LiveReader | None = None

    def read_frame(self) -> Image | None:
        raise NotImplementedError

    def make_capture(self, i: int, img: Image, t: float) -> Capture:
        return Capture(
            i,
            t,
            {self.modality: img},
            width=float(img.shape[1]),
            height=float(img.shape[0]),
            mean_pixel=_brightness(self.modality, img),
        )

    def release(self) -> None:
        pass

    def __iter__(self) -> Iterator[Capture]:
        self._reader = LiveReader(self.read_frame, self.make_capture, self.counter, self.stop_event)
        yield from self._reader

    @property
    def lost(self) -> SourceLoss | None:
        return None if self._reader is None else self._reader.lost

    def close(self) -> None:
        if self._reader is None:
            self.release()
        else:
            self._reader.after(self.release)


class DatasetSource(Source):
    """One sequence of a data set (synthetic COCO-style or KITTI layout): every modality
    it has, and ground truth."""

    def __init__(
        self, dataset: Dataset, sequence: str | None = None, load_images: bool = True
    ) -> None:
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
            (int(seq.width), int(seq.height)) if seq.width and seq.height else None,
            True,
        )

    def __iter__(self) -> Iterator[Capture]:
        t0 = self.seq.frames[0].timestamp if self.seq.frames else 0.0
        for i, f in enumerate(self.seq.frames):
            images: dict[str, Image] = {}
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

    def __init__(self, table: PredictionTable, sequence: str | None = None) -> None:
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
            dataset_frames=True,
        )

    def __iter__(self) -> Iterator[Capture]:
        from edge_buffet.data.table import image_size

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
                float(t.sharpness[row]),
            )


class SynthStreamSource(Source):
    """Synthetic frames rendered on the fly (both modalities and ground truth)."""

    def __init__(self, config: SynthConfig) -> None:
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
            (int(config.width), int(config.height)),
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
        self.info = SourceInfo(
            str(path), fps or 10.0, False, (modality,), None, len(self.files), self._first_size()
        )

    def _first_size(self) -> tuple[int, int] | None:
        """The first image's (width, height), or None if it cannot be read."""
        from edge_buffet.data.types import read_image

        try:
            img = read_image(self.files[0])
        except InputError:
            return None
        return int(img.shape[1]), int(img.shape[0])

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


class _Capture(Protocol):
    """What a source uses of ``cv2.VideoCapture``."""

    def read(self) -> tuple[bool, Image | None]: ...

    def release(self) -> None: ...

    def get(self, prop: int) -> float: ...

    def isOpened(self) -> bool: ...


def is_pipeline(spec: str) -> bool:
    """A GStreamer pipeline (``nvarguscamerasrc ! ... ! appsink``), not a path or URL."""
    return " ! " in spec or (spec.rstrip().endswith("appsink") and "!" in spec)


class VideoSource(LiveSource):
    """Anything OpenCV opens: a video file, a camera (``0``, ``/dev/video0``), a URL
    (``rtsp://``, ``tcp://`` / ``udp://`` MPEG-TS, ``http(s)://`` MJPEG, read through
    FFmpeg with open and read timeouts) or a GStreamer pipeline string (a Jetson's CSI
    camera through ``nvarguscamerasrc``, where OpenCV has GStreamer). The last four are
    live: read by a :class:`LiveReader`, which flushes what they buffered before frame 0
    and reconnects as ``live`` says."""

    def __init__(
        self,
        uri: str,
        fps: float | None = None,
        modality: str = "rgb",
        live_options: LiveOptions | None = None,
    ) -> None:
        super().__init__()
        import cv2

        self.cv2 = cv2
        self.uri, self.modality = uri, modality
        self.options = live_options or LiveOptions()
        self.index = index = _camera_index(uri)
        self.pipeline = is_pipeline(uri)
        live = index is not None or uri.startswith("/dev/video") or "://" in uri or self.pipeline
        if not live and not Path(uri).is_file():
            raise InputError(f"video file not found: {uri}")
        if self.pipeline and "GStreamer:                   YES" not in cv2.getBuildInformation():
            raise InputError(
                f"{brief(uri)}: a GStreamer pipeline, and this OpenCV was built without "
                "GStreamer (use the system OpenCV on a Jetson: JetPack's has it)"
            )
        quiet_video_logs(uri)
        self.cap = self._open()
        if not self.cap.isOpened():
            self.cap.release()
            shown = os.environ.get(CV_LOG_ENV, "").strip() not in ("", "0")
            raise InputError(
                f"cannot open video source {redact(uri)}"
                + (
                    ""
                    if shown
                    else f" ({CV_LOG_ENV}=1 shows why: OpenCV's and FFmpeg's own messages, "
                    "off by default as they can show a URL's secrets)"
                )
            )
        rate = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        rate = fps or (rate if 0 < rate < 1000 else 10.0)
        count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        w = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
        h = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        self.info = SourceInfo(
            redact(uri),
            rate,
            live,
            (modality,),
            None,
            count if count > 0 and not live else None,
            (w, h) if w > 0 and h > 0 else None,
        )

    def _open(self) -> _Capture:
        """The capture: a URL through FFmpeg with the open and read timeouts (a stalled
        stream's read returns after ``stall_timeout``), a pipeline through GStreamer, a
        camera or file as OpenCV chooses."""
        cv2, opts = self.cv2, self.options
        if self.pipeline:
            return cv2.VideoCapture(self.uri, cv2.CAP_GSTREAMER)
        if "://" in self.uri:
            if opts.rtsp_transport and self.uri.lower().startswith("rtsp"):
                _ffmpeg_option("rtsp_transport", opts.rtsp_transport)
            params = [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                int(opts.open_timeout * 1000),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                int(opts.stall_timeout * 1000),
            ]
            return cv2.VideoCapture(self.uri, cv2.CAP_FFMPEG, params)
        return cv2.VideoCapture(self.uri if self.index is None else self.index)

    def reopen(self) -> bool:
        """Release the capture and open the source again (the reader's reconnect)."""
        self.cap.release()
        self.cap = self._open()
        return bool(self.cap.isOpened())

    def __iter__(self) -> Iterator[Capture]:
        if not self.info.live:
            i = 0
            while (img := self.read_frame()) is not None:
                yield self.make_capture(i, img, i / self.info.fps)
                i += 1
            return
        self._reader = LiveReader(
            self.read_frame,
            self.make_capture,
            self.counter,
            self.stop_event,
            fps=self.info.fps,
            reopen=self.reopen if self.options.reconnect > 0 else None,
            tries=self.options.reconnect,
            stall_s=self.options.stall_timeout if "://" in self.uri else None,
            flush=True,
        )
        yield from self._reader

    def read_frame(self) -> Image | None:
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            return None
        return np.ascontiguousarray(self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB))

    def release(self) -> None:
        self.cap.release()


class Ended(TypedDict):
    """A ``--modality-source`` that ran out before the main source, after ``frames``."""

    modality: str
    frames: int


class MergedSource(Source):
    """A primary source plus one source per extra modality (e.g. projected lidar images
    in a folder beside an RGB video), paired frame by frame; ends with the shortest (a
    modality source that ends first is recorded in :attr:`ended`; the run says it).

    Every side's frames must be of one size, or a detector's boxes would be in another
    frame's pixels: :meth:`size_mismatches` compares the declared sizes before the run, and
    each pair is checked too (an :class:`InputError`), unless ``resize``: then an extra
    frame of another size is scaled to the primary's (nearest neighbour: sparse lidar
    projections keep their values), counted per modality in :attr:`resized`."""

    def __init__(self, primary: Source, extra: dict[str, Source], resize: bool = False) -> None:
        super().__init__()
        self.primary, self.extra = primary, extra
        self.resize = resize
        self.resized: dict[str, int] = {}
        #: {"modality", "frames"}: the modality source that ran out before the primary
        self.ended: Ended | None = None
        info = primary.info
        self.info = SourceInfo(
            info.name + "".join(f" + {m}:{s.info.name}" for m, s in extra.items()),
            info.fps,
            info.live,
            tuple(sorted(set(info.modalities) | set(extra))),
            info.classes,
            info.frames,
            info.size,
            info.dataset_frames,
        )

    def link_stop(self, event: threading.Event) -> None:
        super().link_stop(event)
        for s in (self.primary, *self.extra.values()):
            s.link_stop(event)

    @property
    def lost(self) -> SourceLoss | None:
        for s in (self.primary, *self.extra.values()):
            if s.lost is not None:
                return s.lost
        return None

    def size_mismatches(self) -> list[tuple[str, tuple[int, int], tuple[int, int]]]:
        """(modality, its frame size, the primary's) for each extra source whose declared
        frame size differs from the primary's (sizes not known before the first frame are
        checked on each pair instead)."""
        main = self.primary.info.size
        return [
            (m, s.info.size, main)
            for m, s in self.extra.items()
            if main is not None and s.info.size is not None and s.info.size != main
        ]

    def _fit(self, modality: str, img: Image, cap: Capture) -> Image:
        w, h = (round(v) for v in cap.size)
        if (img.shape[1], img.shape[0]) == (w, h):
            return img
        if not self.resize:
            raise InputError(
                f"--modality-source {modality}: frame {cap.index} is {img.shape[1]}x"
                f"{img.shape[0]}, the main source's {w}x{h}: boxes on {modality} would be in "
                f"another frame's pixels; give frames of one size (or --allow-fallback to scale "
                f"{modality} to the main source's size)"
            )
        import cv2

        self.resized[modality] = self.resized.get(modality, 0) + 1
        return cast(Image, cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST))

    def __iter__(self) -> Iterator[Capture]:
        """Pairs by frame number: a frame one side skipped (unreadable) is not paired with
        the other side's next frame; it just lacks that modality."""
        others = {m: iter(s) for m, s in self.extra.items()}
        ahead: dict[str, Capture | None] = dict.fromkeys(others)
        seen_dropped = 0
        paired = 0
        for cap in self.primary:
            self.counter.dropped += self.primary.counter.dropped - seen_dropped  # live drops
            seen_dropped = self.primary.counter.dropped
            for m, it in others.items():
                nxt = ahead[m]
                while nxt is None or nxt.index < cap.index:
                    nxt = next(it, None)
                    if nxt is None:
                        if not self.stop_event.is_set():
                            self.ended = {"modality": m, "frames": paired}
                        return
                ahead[m] = nxt
                if nxt.index == cap.index:
                    img = next(iter(nxt.images.values()), None)
                    if img is not None:
                        cap.images[m] = self._fit(m, img, cap)
            self.counter.unreadable = self.primary.counter.unreadable + sum(
                s.counter.unreadable for s in self.extra.values()
            )
            paired += 1
            yield cap

    def close(self) -> None:
        self.primary.close()
        for s in self.extra.values():
            s.close()


class LiveReader:
    """A live stream read by a thread into a one-frame slot: the newest frame (one it
    overwrites counts as dropped), so nothing queues up when the consumer falls behind.

    With ``flush`` the stream's start is flushed (:meth:`_flush`): what the source buffered while it
    opened and the models loaded is read and counted as ``flushed``, not dropped, and
    frame 0 is the first frame that arrives live; capture times are arrival times from it.
    A read that ends the stream (None), fails or stalls (the source's read timeout) is a
    loss; with ``reopen`` the reader opens the source again up to ``tries`` times, waiting
    :data:`RECONNECT_WAIT_S` doubling before each, flushes again and goes on, the
    reconnect counted (:class:`Reconnect`).

    Iterating waits for the next frame, looking at ``stop`` at least every
    :data:`STOP_POLL_S`; the stream ends when ``stop`` is set, when the consumer stops
    iterating, or when the reader ends. A reader that ended while frames were still
    wanted is :attr:`lost`. The reader owns the capture while it runs; at the stream's end
    the consumer waits :data:`READER_JOIN_S` at most for it (a read that hangs is left to
    its own timeout, in a daemon thread), and :meth:`after` runs the capture's release
    once the reader is done."""

    def __init__(
        self,
        read: Callable[[], Image | None],
        make: Callable[[int, Image, float], Capture],
        counter: Counter,
        stop: threading.Event,
        *,
        fps: float = 10.0,
        reopen: Callable[[], bool] | None = None,
        tries: int = 0,
        stall_s: float | None = None,
        flush: bool = False,
    ) -> None:
        self.read, self.make, self.counter, self.stop = read, make, counter, stop
        self.fps, self.reopen, self.tries, self.stall_s = fps, reopen, tries, stall_s
        self.flush = flush
        self.lost: SourceLoss | None = None
        self.received = 0
        self._slot: tuple[int, Image, float] | None = None
        self._cond = threading.Condition()
        self._done = threading.Event()  # the consumer wants no more frames
        self._ended = False  # the reader is done (under the condition)
        self._on_end: list[Callable[[], None]] = []
        self._t0 = 0.0  # arrival of frame 0
        self._last = 0.0  # arrival of the latest frame
        self._stalled = False  # a read waited out the stall timeout
        self._thread = threading.Thread(target=self._run, daemon=True, name="edge-buffet-reader")

    def _wanted(self) -> bool:
        return not self._done.is_set() and not self.stop.is_set()

    def _read(self) -> tuple[Image | None, str | None]:
        """One read: the frame, or None and why (None: the stream ended)."""
        start = time.monotonic()
        try:
            img = self.read()
        except Exception as exc:  # a decoder error is a loss: it does not hang the run
            return None, _first_line(exc)
        # a read that hit the stall timeout can still hand over a frame or two FFmpeg had
        # decoded; the read after those fails at once: still the stall
        if self.stall_s and time.monotonic() - start >= 0.9 * self.stall_s:
            self._stalled = True
        if img is None and self._stalled:
            self._stalled = False
            return None, f"stalled: no frame for {self.stall_s:g} s"
        return img, None

    def _flush(self) -> tuple[Image | None, str | None]:
        """Read and discard what the source had buffered (reads faster than half a frame
        period), for at most :data:`FLUSH_MAX_S`: the first frame that arrives live (or, if
        the stream ends first, the newest buffered one), or None and why the stream ended."""
        if not self.flush:
            return self._read()
        fast, start = 0.5 / max(self.fps, FLUSH_MIN_FPS), time.monotonic()
        newest: Image | None = None
        while self._wanted():
            before = time.monotonic()
            img, error = self._read()
            now = time.monotonic()
            if img is None:
                if newest is not None:  # it ended in its backlog: its newest frame
                    self.counter.flushed -= 1
                return newest if newest is not None else None, error
            if now - before >= fast or now - start >= FLUSH_MAX_S:
                return img, None
            newest = img
            self.counter.flushed += 1
        return None, None

    def _put(self, img: Image) -> None:
        now = time.monotonic()
        with self._cond:
            if self.received == 0:
                self._t0 = now
            if self._slot is not None:
                self.counter.dropped += 1
            self._slot = (self.received, img, now - self._t0)
            self.received += 1
            self._last = now
            self._cond.notify()

    def _reconnect(self, error: str | None) -> Image | None:
        """Open the source again after a loss (``error``: why; None: the stream ended):
        the first live frame, or None once the tries are spent or the run stops."""
        if self.reopen is None:
            return None
        why = error or "the stream ended"
        for k in range(1, self.tries + 1):
            wait = min(RECONNECT_MAX_WAIT_S, RECONNECT_WAIT_S * 2 ** (k - 1))
            print(
                f"edge-buffet: live source lost after {self.received} frames ({why}); "
                f"reconnecting in {wait:g} s (try {k} of {self.tries})",
                file=sys.stderr,
            )
            if not wait_for(self.stop, wait) or not self._wanted():
                return None
            try:
                opened = self.reopen()
            except Exception as exc:  # an open that fails is one failed try
                print(f"edge-buffet: reconnecting failed: {_first_line(exc)}", file=sys.stderr)
                continue
            img, err = self._flush() if opened else (None, "it did not open")
            if img is None:
                why = err or why
                continue
            gap = time.monotonic() - (self._last or self._t0)
            missed = max(0, round(gap * self.fps) - 1)
            self.counter.reconnects.append(
                Reconnect(self.received, round(gap, 3), missed, k, error)
            )
            print(
                f"edge-buffet: reconnected after {gap:.1f} s without frames "
                f"(about {missed} frames missed)",
                file=sys.stderr,
            )
            return img
        return None

    def _run(self) -> None:
        error: str | None = None
        try:
            img, error = self._flush()
            while self._wanted():
                if img is None:
                    img = self._reconnect(error)
                    if img is None:
                        break
                    error = None
                self._put(img)
                img, error = self._read()
        finally:
            with self._cond:
                if self._wanted():
                    self.lost = SourceLoss(time.monotonic(), self.received, error)
                self._ended = True
                self._cond.notify()
                todo, self._on_end = self._on_end, []
            for fn in todo:
                try:
                    fn()
                except Exception as exc:  # a release that fails: said, not raised in a thread
                    print(f"edge-buffet: closing the live source failed: {exc}", file=sys.stderr)

    def __iter__(self) -> Iterator[Capture]:
        self._thread.start()
        try:
            while True:
                with self._cond:
                    while self._slot is None and not self._ended and not self.stop.is_set():
                        self._cond.wait(STOP_POLL_S)
                    if self.stop.is_set():
                        return
                    item, self._slot = self._slot, None
                if item is None:
                    return
                yield self.make(*item)
        finally:
            self._done.set()
            self._thread.join(READER_JOIN_S)

    def after(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` (the capture's release) now if the reader is done (or never
        started), else by the reader thread when its read returns."""
        with self._cond:
            if not self._ended and self._thread.is_alive():
                self._on_end.append(fn)
                return
        fn()


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def paced(
    captures: Iterator[Capture],
    fps: float,
    counter: Counter,
    stop: threading.Event | None = None,
    on_gap: Callable[[Capture, float], None] | None = None,
) -> Iterator[Capture]:
    """Yield file frames no earlier than their arrival time (their capture time after the
    start); a frame whose next frame is already due is dropped (the runtime works on the
    newest frame). The sleep wakes on ``stop`` (the stream ends there).

    A jump between consecutive capture times longer than :func:`max_gap` (either way) is a
    discontinuity, not slept through: the frame after it is due one period after the one
    before, ``on_gap(capture, jump)`` is told, and this and later captures come with their
    capture time moved by the shift (so the runtime's deadlines follow the pacing). A first
    capture time other than 0 is moved to 0 the same way, silently."""
    t0 = time.monotonic()
    period = 1.0 / fps
    bound = max_gap(fps)
    shift = 0.0
    prev: float | None = None
    for cap in captures:
        if prev is None:
            shift = cap.capture_time
        elif abs(cap.capture_time - prev) > bound:
            shift += cap.capture_time - prev - period
            if on_gap is not None:
                on_gap(cap, cap.capture_time - prev)
        prev = cap.capture_time
        if shift:
            cap = dataclasses.replace(cap, capture_time=cap.capture_time - shift)
        due = t0 + cap.capture_time
        now = time.monotonic()
        if now > due + period:  # behind by more than a frame: skip to the newest
            counter.dropped += 1
            continue
        if due > now and not wait_for(stop, due - now):
            return
        yield cap


def open_source(
    spec: str | None,
    fps: float | None = None,
    sequence: str | None = None,
    table: PredictionTable | None = None,
    modality: str = "rgb",
    live: LiveOptions | None = None,
) -> Source:
    """A source from a command-line value: a video file, a camera, a URL, a GStreamer
    pipeline, an image folder, a data set (folder with annotations.json, a COCO-style JSON,
    or a KITTI tracking root), or, with ``table`` and no ``spec``, the table's sequence.
    ``live`` says how a live one is read (:class:`LiveOptions`)."""
    if spec is None:
        if table is None:
            raise InputError("no source: give --source (or --table for a pure replay)")
        return TableSource(table, sequence)
    index = _camera_index(spec)
    if index is not None or spec.startswith("/dev/video") or "://" in spec or is_pipeline(spec):
        if index is not None and index > MAX_CAMERA_INDEX:
            raise InputError(f"camera index {spec} out of range (0 .. {MAX_CAMERA_INDEX})")
        return VideoSource(spec, fps, modality, live)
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
        return VideoSource(spec, fps, modality, live)
    raise InputError(f"cannot tell what kind of source {spec} is")
