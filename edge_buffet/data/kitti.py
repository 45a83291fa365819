"""KITTI tracking: ground truth from ``label_02`` and recorded detector outputs.

Layout under a root (the shipped subset or the full KITTI tracking training set)::

    seqmap.txt                      SEQ empty START NFRAMES   (frames 0..NFRAMES-1)
    label_02/SEQ.txt                frame track type trunc occ alpha x1 y1 x2 y2 h w l x y z ry
    image_02/SEQ/FRAME.png          camera images (optional; used when present)
    detections/NAME/CLASS/SEQ.txt   recorded outputs of detector NAME for CLASS (Car, Pedestrian)

Classes as KITTI's own tracking devkit (``evaluate_tracking.py``) treats the object types
of the tracking training labels:

* ``Car`` is ground truth of class ``car``; ``Van``, its neighbouring class, is an ignore
  box of class car (matching it is neither a true nor a false positive);
* ``Pedestrian`` is ground truth of class ``pedestrian``; ``Person_sitting`` is an ignore
  box of class pedestrian;
* ``DontCare`` is an ignore region for every class;
* ``Truck``, ``Tram``, ``Misc``, ``Cyclist`` and ``Person`` (in the tracking labels, e.g.
  sequences 0012 and 0017) are not evaluated and are dropped: neither ground truth nor
  ignore.

Any other type string (a typo such as ``Carr``) is an error naming file, line and the
closest known type, as is a malformed line.

Detection files, one line per box, in any of these formats (detected per file):

* 6 comma-separated fields, ``frame,x1,y1,x2,y2,score`` (e.g. RRC, a camera detector);
* 15 comma-separated fields,
  ``frame,type,x1,y1,x2,y2,score,h,w,l,x,y,z,ry,alpha`` (e.g. PointRCNN, a lidar detector
  projected to the image; type 1 pedestrian, 2 car, 3 cyclist);
* 18 space-separated fields, KITTI tracking results
  ``frame track type trunc occ alpha x1 y1 x2 y2 h w l x y z ry score``.

Scores are kept as recorded (PointRCNN's are unbounded logits): AP only uses their order.

Memory: every frame of a sequence is an object before the first one is read (images are
read lazily, when a frame is used), so what the files claim is bounded before anything
is made per frame: a read holds at most :data:`MAX_FRAMES` frames (all sequences
together), whether they come from ``seqmap.txt`` counts, label frame numbers or image
numbers; a claim beyond that is an error naming the file and line.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError, brief, shown, suggest, where
from edge_buffet.core.fileio import read_text
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

KITTI_CLASSES = ClassList(("car", "pedestrian"))
KITTI_FPS = 10.0
#: KITTI object type -> (class name or None for every class, is ignore); absent = dropped
_GT_TYPES: dict[str, tuple[str | None, bool]] = {
    "Car": ("car", False),
    "Van": ("car", True),
    "Pedestrian": ("pedestrian", False),
    "Person_sitting": ("pedestrian", True),
    "DontCare": (None, True),
}
#: types of the tracking training labels that the devkit does not evaluate
_DROPPED_TYPES = ("Truck", "Tram", "Misc", "Cyclist", "Person")
_ALL_TYPES = (*_GT_TYPES, *_DROPPED_TYPES)
#: detection class folder -> class name
_DET_DIRS = {"Car": "car", "Pedestrian": "pedestrian"}
#: PointRCNN-style type ids
_POINTRCNN_TYPES = {1: "pedestrian", 2: "car", 3: "cyclist"}
_KITTI_RESULT_TYPES = {"Car": "car", "Pedestrian": "pedestrian"}
#: modality of the detectors published with the data; others are guessed from the format
KNOWN_MODALITIES = {"rrc": "rgb", "pointrcnn": "lidar"}
#: the most frames one read may hold, all sequences together (each is an object in memory,
#: about 0.5 KiB, made before any is read: 50 MB at most): KITTI tracking has 8,008
#: training and 11,095 testing frames; 100,000 frames are 2.8 hours at 10 fps
MAX_FRAMES = 100_000


#: the largest magnitude a box coordinate or score may have: they are stored as float32
_F32_MAX = float(np.finfo(np.float32).max)
#: track ids are stored as int64
_MAX_TRACK = 2**63 - 1


def _too_many(what: str) -> str:
    return f"{what}, more than the {MAX_FRAMES:,} frames a KITTI read may hold"


def _lines(path: Path) -> list[str]:
    """The lines of a KITTI text file; a binary, missing or unreadable file is an InputError
    naming it."""
    return read_text(path).splitlines()


def _box_ok(box: list[float]) -> bool:
    """A box that float32 holds exactly enough: finite, within float32's range, x1 <= x2 and
    y1 <= y2."""
    return (
        len(box) == 4
        and all(np.isfinite(v) and abs(v) <= _F32_MAX for v in box)
        and box[0] <= box[2]
        and box[1] <= box[3]
    )


def read_seqmap(root: Path) -> dict[str, int]:
    """Sequence name -> number of frames from ``seqmap.txt``."""
    path = root / "seqmap.txt"
    out: dict[str, int] = {}
    for lineno, line in enumerate(_lines(path), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 4:
            raise InputError(
                f"{where(path, lineno)}: expected 'SEQ empty START NFRAMES', got {shown(line)}"
            )
        try:
            n = int(fields[3])
        except ValueError:
            raise InputError(
                f"{where(path, lineno)}: frame count {shown(fields[3])} is not an integer"
            ) from None
        if n < 0:
            raise InputError(f"{where(path, lineno)}: negative frame count {n}")
        if fields[0] in out:
            raise InputError(f"{where(path, lineno)}: sequence {brief(fields[0])} listed twice")
        total = sum(out.values()) + n
        if total > MAX_FRAMES:
            claim = f"sequence {brief(fields[0])} claims {n:,} frames"
            if out:
                claim += f" ({total:,} with the sequences before it)"
            raise InputError(f"{where(path, lineno)}: {_too_many(claim)}")
        out[fields[0]] = n
    return out


def _sequence_names(root: Path, sequences: Iterable[str] | None) -> dict[str, int | None]:
    labels = root / "label_02"
    if not labels.is_dir():
        raise InputError(f"{root} is not a KITTI tracking root: no label_02/ folder")
    available = sorted(p.stem for p in labels.glob("*.txt"))
    counts: dict[str, int | None] = dict.fromkeys(available)
    if (root / "seqmap.txt").is_file():
        counts = dict(read_seqmap(root))
        for name in counts:
            if name not in available:
                raise InputError(
                    f"{root / 'seqmap.txt'} lists sequence {name} but label_02/{name}.txt is missing"
                )
    if sequences is None:
        return counts
    chosen: dict[str, int | None] = {}
    for name in sequences:
        name = str(name).strip()
        if name.isdigit():
            name = f"{int(name):04d}"
        if name not in counts:
            raise InputError(f"no KITTI sequence {name!r} under {root}{suggest(name, counts)}")
        chosen[name] = counts[name]
    return chosen


def _parse_labels(path: Path) -> list[tuple[int, int, str, list[float]]]:
    rows = []
    for lineno, line in enumerate(_lines(path), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (17, 18):
            raise InputError(
                f"{where(path, lineno)}: expected 17 fields of a KITTI tracking label, got {len(fields)}"
            )
        kind = fields[2]
        if kind not in _ALL_TYPES:
            raise InputError(
                f"{where(path, lineno)}: unknown object type {shown(kind)}{suggest(kind, _ALL_TYPES)}"
            )
        try:
            frame, track = int(fields[0]), int(fields[1])
            box = [float(v) for v in fields[6:10]]
        except ValueError:
            raise InputError(
                f"{where(path, lineno)}: frame, track id or box is not a number"
            ) from None
        if frame < 0:
            raise InputError(f"{where(path, lineno)}: negative frame index {frame}")
        if frame >= MAX_FRAMES:
            raise InputError(f"{where(path, lineno)}: {_too_many(f'frame index {frame:,}')}")
        if not -_MAX_TRACK - 1 <= track <= _MAX_TRACK:
            raise InputError(
                f"{where(path, lineno)}: track id {shown(track)} out of the int64 range"
            )
        if not _box_ok(box):
            raise InputError(
                f"{where(path, lineno)}: invalid box {box} (need finite x1<=x2, y1<=y2 within "
                "float32's range)"
            )
        rows.append((frame, track, kind, box))
    return rows


def read_kitti_tracking(
    root: str | Path, sequences: Iterable[str] | None = None, fps: float = KITTI_FPS
) -> Dataset:
    """Read KITTI tracking ground truth (and camera image paths where present)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"KITTI root not found: {root}")
    seqs = []
    total = 0
    #: one read-only empty ground truth for every frame without labels
    empty = GroundTruth.empty()
    for array in (empty.xyxy, empty.labels, empty.ignore, empty.track_ids):
        array.flags.writeable = False
    for name, n_frames in _sequence_names(root, sequences).items():
        seq = _read_sequence(root, name, n_frames, total, fps, empty)
        total += len(seq.frames)
        seqs.append(seq)
    return Dataset(KITTI_CLASSES, tuple(seqs), source=f"kitti:{root}")


def _read_sequence(
    root: Path, name: str, n_frames: int | None, total: int, fps: float, empty: GroundTruth
) -> Sequence:
    """One sequence: its labels, its images where present; ``n_frames`` from seqmap.txt (None:
    from the labels and images), ``total`` the frames of the sequences read before it."""
    path = root / "label_02" / f"{name}.txt"
    rows = _parse_labels(path)
    last = max((r[0] for r in rows), default=-1)
    images_dir = root / "image_02" / name
    images = (
        {int(p.stem): p for p in images_dir.glob("*.png") if p.stem.isdigit()}
        if images_dir.is_dir()
        else {}
    )
    n_frames = _frame_count(path, name, n_frames, last, images, total)
    frames = _label_frames(name, n_frames, rows, images, fps, empty)
    width = height = None
    if images:
        width, height = _image_size(next(iter(images.values())))
    return Sequence(name, fps, tuple(frames), width, height)


def _frame_count(
    path: Path, name: str, n_frames: int | None, last: int, images: dict[int, Path], total: int
) -> int:
    """The frames of a sequence: seqmap.txt's count (``n_frames``), which must hold its last
    labelled frame ``last``, or else as many as its labels and images reach, within
    :data:`MAX_FRAMES` with the ``total`` frames before it."""
    if n_frames is None:
        top = max(images, default=-1)
        if top >= MAX_FRAMES:
            raise InputError(f"{images[top]}: {_too_many(f'image number {top:,}')}")
        n_frames = max(last + 1, top + 1)
        if total + n_frames > MAX_FRAMES:
            raise InputError(
                f"{path}: "
                + _too_many(
                    f"sequence {name} has {n_frames:,} frames ({total + n_frames:,} with "
                    "the sequences before it)"
                )
            )
    elif last >= n_frames:
        raise InputError(
            f"{path}: frame {last} is beyond the {n_frames} frames seqmap.txt gives for {name}"
        )
    return n_frames


def _label_frames(
    name: str,
    n_frames: int,
    rows: list[tuple[int, int, str, list[float]]],
    images: dict[int, Path],
    fps: float,
    empty: GroundTruth,
) -> list[Frame]:
    """The frames of a sequence with their evaluated labels (``empty`` where there are none)
    and camera images."""
    per_frame: list[list[tuple[int, int, bool, list[float]]]] = [[] for _ in range(n_frames)]
    for frame, track, kind, box in rows:
        if kind not in _GT_TYPES:
            continue
        cls, ignore = _GT_TYPES[kind]
        label = ANY_CLASS if cls is None else KITTI_CLASSES.label(cls)
        per_frame[frame].append((label, track, ignore, box))
    frames = []
    for i, items in enumerate(per_frame):
        if items:
            gt = GroundTruth(
                np.array([it[3] for it in items], np.float32),
                np.array([it[0] for it in items], np.int64),
                np.array([it[2] for it in items], bool),
                np.array([it[1] for it in items], np.int64),
            )
        else:
            gt = empty
        paths = {"rgb": images[i]} if i in images else {}
        frames.append(Frame(name, i, i / fps, gt, paths))
    return frames


def _image_size(path: Path) -> tuple[int | None, int | None]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return (None, None) if img is None else (int(img.shape[1]), int(img.shape[0]))


def kitti_detectors(root: str | Path) -> list[str]:
    """Names of the recorded detectors under ``root/detections``."""
    det = Path(root) / "detections"
    return sorted(p.name for p in det.iterdir() if p.is_dir()) if det.is_dir() else []


def _parse_detections(
    path: Path, cls: str, n_frames: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(frames, boxes, scores, format) of one detection file for class ``cls``."""
    frames: list[int] = []
    boxes: list[list[float]] = []
    scores: list[float] = []
    fmt = ""
    for lineno, line in enumerate(_lines(path), start=1):
        line = line.strip()
        if not line:
            continue
        fields = line.split(",") if "," in line else line.split()
        fmt = _detection_format(fields, fmt, path, lineno)
        try:
            parsed = _detection_fields(fields, fmt, cls, path, lineno)
        except InputError:  # a ValueError too: its own message (a type of another class)
            raise
        except ValueError:
            raise InputError(
                f"{where(path, lineno)}: frame, box or score is not a number"
            ) from None
        if parsed is None:
            continue
        frame, box, score = parsed
        _check_detection(frame, box, score, n_frames, path, lineno)
        frames.append(frame)
        boxes.append(box)
        scores.append(score)
    return (
        np.array(frames, np.int64),
        np.array(boxes, np.float32).reshape(-1, 4),
        np.array(scores, np.float32),
        fmt,
    )


def _detection_format(fields: list[str], fmt: str, path: Path, lineno: int) -> str:
    """The format of a detection line by its field count; it must be the file's ``fmt``
    (``""`` before the first line)."""
    n = len(fields)
    line_fmt = {6: "2d", 15: "pointrcnn", 18: "kitti"}.get(n)
    if line_fmt is None:
        raise InputError(
            f"{where(path, lineno)}: {n} fields; expected 6 (frame,x1,y1,x2,y2,score), "
            "15 (PointRCNN) or 18 (KITTI tracking results)"
        )
    if fmt and line_fmt != fmt:
        raise InputError(f"{where(path, lineno)}: line format changes within the file")
    return line_fmt


def _detection_fields(
    fields: list[str], fmt: str, cls: str, path: Path, lineno: int
) -> tuple[int, list[float], float] | None:
    """(frame, box, score) of a detection line in format ``fmt``; None for a KITTI result of
    another class. Raises ValueError for a field that is not a number."""
    if fmt == "2d":
        return int(fields[0]), [float(v) for v in fields[1:5]], float(fields[5])
    if fmt == "pointrcnn":
        frame, box, score = int(fields[0]), [float(v) for v in fields[2:6]], float(fields[6])
        kind = _POINTRCNN_TYPES.get(int(fields[1]))
        if kind != cls:
            raise InputError(
                f"{where(path, lineno)}: type {brief(fields[1])} ({kind}) in the folder "
                f"for class {cls}"
            )
        return frame, box, score
    frame, box, score = int(fields[0]), [float(v) for v in fields[6:10]], float(fields[17])
    if _KITTI_RESULT_TYPES.get(fields[2]) != cls:
        return None
    return frame, box, score


def _check_detection(
    frame: int, box: list[float], score: float, n_frames: int, path: Path, lineno: int
) -> None:
    """Refuse a frame outside the sequence, or a box or score that float32 cannot hold."""
    if not 0 <= frame < n_frames:
        raise InputError(
            f"{where(path, lineno)}: frame {shown(frame)} outside the sequence's 0..{n_frames - 1}"
        )
    if not (_box_ok(box) and np.isfinite(score) and abs(score) <= _F32_MAX):
        raise InputError(
            f"{where(path, lineno)}: invalid box {box} or score {score} (need finite "
            "x1<=x2, y1<=y2 and score within float32's range)"
        )


def read_kitti_detections(
    root: str | Path, detector: str, dataset: Dataset, modality: str | None = None
) -> PredictionSet:
    """Recorded outputs of ``detector`` for every frame of ``dataset`` (empty where none)."""
    root = Path(root)
    det_root = root / "detections" / detector
    if not det_root.is_dir():
        names = kitti_detectors(root)
        raise InputError(
            f"no recorded detector {detector!r} under {root / 'detections'}{suggest(detector, names)}"
            + (f"; found: {', '.join(names)}" if names else "")
        )
    class_dirs = {
        d: c for d, c in _DET_DIRS.items() if (det_root / d).is_dir() and c in dataset.classes.names
    }
    if not class_dirs:
        raise InputError(f"{det_root} has none of the class folders {', '.join(_DET_DIRS)}")
    formats: set[str] = set()
    per_sequence: dict[str, tuple[Detections, ...]] = {}
    for seq in dataset.sequences:
        parts = []
        for folder, cls in class_dirs.items():
            path = det_root / folder / f"{seq.name}.txt"
            if not path.is_file():
                raise InputError(
                    f"detector {detector!r} has no file for sequence {seq.name}: {path} is missing"
                )
            frames, boxes, scores, fmt = _parse_detections(path, cls, len(seq))
            if fmt:
                formats.add(fmt)
            labels = np.full(frames.shape, dataset.classes.label(cls), np.int64)
            parts.append((frames, boxes, scores, labels))
        frames = np.concatenate([p[0] for p in parts])
        boxes = np.concatenate([p[1] for p in parts])
        scores = np.concatenate([p[2] for p in parts])
        labels = np.concatenate([p[3] for p in parts])
        order = np.argsort(frames, kind="stable")
        frames, boxes, scores, labels = frames[order], boxes[order], scores[order], labels[order]
        bounds = np.searchsorted(frames, np.arange(len(seq) + 1))
        per_sequence[seq.name] = tuple(
            Detections(boxes[a:b], scores[a:b], labels[a:b])
            for a, b in itertools.pairwise(bounds.tolist())
        )
    if modality is None:
        modality = KNOWN_MODALITIES.get(
            detector.lower(), "lidar" if formats == {"pointrcnn"} else "rgb"
        )
    return PredictionSet(detector, modality, per_sequence)
