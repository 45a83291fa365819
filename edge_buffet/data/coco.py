"""COCO-style video JSON (ground truth) and COCO results JSON (predictions).

This is the bring-your-own-data format, and the bridge to other tools (pycocotools'
``COCOeval``, TAO / BDD100K-style video JSON). A ground-truth file is a COCO detection
file with a ``videos`` table and a video position on every image::

    {
      "info":        {...},                                       # optional, not read
      "categories":  [{"id": 3, "name": "car"}, ...],
      "videos":      [{"id": 1, "name": "0001", "fps": 10.0,
                       "width": 1242, "height": 375}, ...],        # width/height optional
      "images":      [{"id": 17, "video_id": 1, "frame_index": 0,
                       "file_name": "0001/000000.png",
                       "width": 1242, "height": 375,               # optional
                       "timestamp": 0.0,                           # optional, seconds
                       "tags": {"condition": "night"},             # optional
                       "modalities": {"lidar": "lidar/0001/000000.png"}},  # optional
                      ...],
      "annotations": [{"id": 1, "image_id": 17, "category_id": 3,
                       "bbox": [x, y, w, h], "area": 1234.0, "iscrowd": 0,
                       "track_id": 5,                              # optional
                       "ignore": 0}, ...]                          # optional
    }

Reading (:func:`read_coco_dataset`):

* ``categories`` (non-empty) becomes the :class:`~edge_buffet.core.classes.ClassList` in file
  order: label ``i`` is ``categories[i]``, whose ``id`` (any integer, e.g. 3, 7) is kept
  in ``ClassList.ids``. Names and ids must be unique.
* Each entry of ``videos`` becomes a :class:`~edge_buffet.data.types.Sequence`, in file
  order; ``name`` (unique, non-empty) is the sequence name, ``fps`` (> 0) its frame rate.
  Sequence ``width``/``height`` come from the video, or, where the video has none, from
  its images when they all agree.
* Each entry of ``images`` becomes a :class:`~edge_buffet.data.types.Frame` of the video
  ``video_id``, at index ``frame_index`` (an integer, unique within the video); frames are
  sorted by ``frame_index`` whatever the file order. ``timestamp`` defaults to
  ``frame_index / fps``. ``Frame.image_paths["rgb"]`` is ``image_root / file_name``
  (``file_name`` ``""`` means the frame has no RGB image); ``modalities`` maps further
  modality names (not ``"rgb"``) to paths relative to the same root. ``tags`` is copied
  into ``Frame.tags``, and the image's ``id`` is added as ``Frame.tags["coco_image_id"]``
  (:data:`IMAGE_ID_TAG`). ``image_root`` defaults to the JSON file's directory.
* Each entry of ``annotations`` becomes one ground-truth box of image ``image_id`` and
  class ``category_id``: ``xyxy = (x, y, x + w, y + h)`` computed in float64, then stored
  as float32. ``iscrowd`` (0/1, default 0) or ``ignore`` (0/1, default 0) set marks an
  ignore box of that class. ``track_id`` (integer or null) defaults to -1. ``area`` is
  checked (a finite number) when present but not used. Boxes keep the file order of the
  annotations. Images without annotations have empty ground truth.
* Other keys (``licenses``, ``segmentation``, ...) are ignored. Every error in the file
  (malformed JSON, a missing key, a wrong type, NaN or infinity, a negative width or
  height, a duplicate id, an ``image_id`` / ``category_id`` / ``video_id`` that names
  nothing) is an :class:`~edge_buffet.core.errors.InputError` of one line that names the file
  and the item, e.g. ``data.json: annotations[12]: bbox has negative width: [...]``.

Writing (:func:`write_coco_dataset`) is the inverse, atomically (a failed write leaves no
partial file). Categories are ``dataset.classes`` (names and ids); videos get ids ``1..S``
in sequence order; annotations get ids ``1..M``; images get ids from
:func:`coco_image_ids`. Boxes are written as float64 ``[x1, y1, x2 - x1, y2 - y1]`` with
``area = w * h``; an ignore box is written ``iscrowd: 1``. A box of label
:data:`~edge_buffet.core.detections.ANY_CLASS` (an all-class ignore region such as KITTI
``DontCare``) has no COCO equivalent and is written as one ``iscrowd: 1`` annotation per
category, which ``COCOeval`` scores identically; it reads back as one ignore box per
class. ``track_id`` is written only when it is not -1; ``tags`` only when non-empty
(without ``coco_image_id``, which is the image ``id``). Image paths are written relative
to ``image_root`` (default: the output file's directory) when they lie under it, else as
absolute paths. A dataset written and read back is equal in boxes (float32 exact),
labels, ignore flags, track ids, timestamps, tags (plus ``coco_image_id``), fps, sizes,
sequence names, frame indices, image paths and classes, except that an ``ANY_CLASS``
region comes back as its per-class ignore boxes (a second round trip is the identity).

Image ids (:func:`coco_image_ids`): if every frame of the dataset carries an integer
``Frame.tags["coco_image_id"]`` and these are unique (as after :func:`read_coco_dataset`),
they are the image ids, so files written for a dataset read from COCO keep the original
ids and results from other tools line up. Otherwise the frames are numbered ``1..N``,
sequences in order and frames in order. Readers and writers of results use the same
mapping, so ids are consistent for one dataset.

Predictions use the standard COCO results format, a JSON list of
``{"image_id", "category_id", "bbox": [x, y, w, h], "score"}`` (what ``COCO.loadRes``
reads). :func:`read_coco_results` aligns it with a dataset's frames (a frame with no
result gets an empty :class:`~edge_buffet.core.detections.Detections`);
:func:`write_coco_results` writes a :class:`~edge_buffet.data.types.PredictionSet`.
"""

from __future__ import annotations

import difflib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError, where
from edge_buffet.core.fileio import atomic_write
from edge_buffet.core.schema import Reader, show_json
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

__all__ = [
    "IMAGE_ID_TAG",
    "coco_image_ids",
    "dataset_to_coco",
    "predictions_to_coco",
    "read_coco_dataset",
    "read_coco_results",
    "write_coco_dataset",
    "write_coco_results",
]

#: ``Frame.tags`` key that holds a frame's COCO image id
IMAGE_ID_TAG = "coco_image_id"

_F32_MAX = float(np.finfo(np.float32).max)
Box = tuple[float, float, float, float]


# --------------------------------------------------------------------------- validation


def _known_ids(ids: Mapping[int, Any]) -> str:
    keys = sorted(ids)
    if not keys:
        return " (there are none)"
    if len(keys) <= 10:
        return f" (ids: {', '.join(map(str, keys))})"
    if keys[-1] - keys[0] + 1 == len(keys):  # unique and sorted: consecutive (no list of
        # the span: ids 1 and 10**12 must not make a million million integers)
        return f" (ids {keys[0]}..{keys[-1]})"
    return f" ({len(keys)} ids from {keys[0]} to {keys[-1]})"


class _Check(Reader):
    """The :class:`~edge_buffet.core.schema.Reader` of one COCO JSON file, with its own
    values (ids, bounding boxes, references between entries); every failure names the file
    and the item."""

    def __init__(self, path: str | Path) -> None:
        super().__init__(where(path), json=True)

    def positive_int(self, obj: Mapping[str, Any], key: str, item: str) -> int | None:
        value = obj.get(key)
        if value is None:
            return None
        n = self.integer(value, item, key)
        if n <= 0:
            raise self.fail(item, f"{key} must be positive, got {n}")
        return n

    def flag_in(self, obj: Mapping[str, Any], key: str, item: str) -> bool:
        """``obj[key]`` as 0/1 (missing or null: 0)."""
        return self.flag(obj.get(key, 0), item, key)

    def bbox(self, value: Any, item: str) -> Box:
        """A COCO ``[x, y, w, h]`` as float64 ``(x1, y1, x2, y2)``."""
        if not isinstance(value, list) or len(value) != 4:
            raise self.fail(
                item, f"bbox must be a list [x, y, width, height], got {show_json(value)}"
            )
        x, y, w, h = (self.number(v, item, f"bbox[{i}]") for i, v in enumerate(value))
        if w < 0:
            raise self.fail(item, f"bbox has negative width: {show_json(value)}")
        if h < 0:
            raise self.fail(item, f"bbox has negative height: {show_json(value)}")
        box = (x, y, x + w, y + h)
        if not all(abs(v) <= _F32_MAX for v in box):
            raise self.fail(item, f"bbox is out of the float32 range: {show_json(value)}")
        return box

    def ref(
        self,
        obj: Mapping[str, Any],
        key: str,
        item: str,
        known: Mapping[int, Any],
        what: str,
        names: Mapping[str, int] | None = None,
    ) -> int:
        """An id that must name an entry of ``known`` (``names``: name -> id, for hints)."""
        value = self.key(obj, key, item)
        if isinstance(value, str) and names is not None:
            if value in names:
                hint = f" (the {what} named {value!r} has id {names[value]})"
            else:
                close = difflib.get_close_matches(value, list(names), n=1, cutoff=0.6)
                hint = (
                    f" (did you mean {what} {close[0]!r}, id {names[close[0]]}?)" if close else ""
                )
            raise self.fail(item, f"{key} must be an integer id, got {value!r}{hint}")
        ident = self.integer(value, item, key)
        if ident not in known:
            raise self.fail(item, f"{key} {ident} is not the id of any {what}{_known_ids(known)}")
        return ident


def _load_json(path: Path) -> Any:
    from edge_buffet.core.fileio import read_text

    text = read_text(path, encoding="utf-8-sig")
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(
            f"{where(path, e.lineno)}: not valid JSON: {e.msg} (column {e.colno})"
        ) from None
    except RecursionError:
        raise InputError(f"{where(path)}: not valid JSON: nested too deeply") from None
    except ValueError as e:  # int() of a number of 10,000 digits
        raise InputError(f"{where(path)}: not valid JSON: {str(e).split(';')[0]}") from None


# --------------------------------------------------------------------------- reading


@dataclass
class _Video:
    name: str
    fps: float
    width: int | None
    height: int | None
    #: frame_index -> image id
    images: dict[int, int] = field(default_factory=dict)


@dataclass
class _Image:
    item: str
    video_id: int
    index: int
    timestamp: float
    paths: dict[str, Path]
    tags: dict[str, Any]
    width: int | None
    height: int | None
    boxes: list[Box] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)
    ignore: list[bool] = field(default_factory=list)
    tracks: list[int] = field(default_factory=list)


def _read_categories(chk: _Check, top: Mapping[str, Any]) -> ClassList:
    items = chk.array(chk.key(top, "categories", "top level"), "categories")
    if not items:
        raise chk.fail("categories", "is empty (the dataset needs at least one category)")
    names: dict[str, int] = {}
    ids: dict[int, int] = {}
    for i, raw in enumerate(items):
        item = f"categories[{i}]"
        cat = chk.mapping(raw, item)
        ident = chk.integer(chk.key(cat, "id", item), item, "id")
        name = chk.text(chk.key(cat, "name", item), item, "name")
        if ident in ids:
            raise chk.fail(item, f"duplicate category id {ident} (also categories[{ids[ident]}])")
        if name in names:
            raise chk.fail(
                item, f"duplicate category name {name!r} (also categories[{names[name]}])"
            )
        ids[ident], names[name] = i, i
    return ClassList(tuple(names), tuple(ids))


def _read_videos(chk: _Check, top: Mapping[str, Any]) -> dict[int, _Video]:
    items = chk.array(chk.key(top, "videos", "top level"), "videos")
    videos: dict[int, _Video] = {}
    where_id: dict[int, str] = {}
    where_name: dict[str, str] = {}
    for i, raw in enumerate(items):
        item = f"videos[{i}]"
        vid = chk.mapping(raw, item)
        ident = chk.integer(chk.key(vid, "id", item), item, "id")
        name = chk.text(chk.key(vid, "name", item), item, "name")
        fps = chk.number(chk.key(vid, "fps", item), item, "fps")
        if fps <= 0:
            raise chk.fail(item, f"fps must be positive, got {fps}")
        if ident in where_id:
            raise chk.fail(item, f"duplicate video id {ident} (also {where_id[ident]})")
        if name in where_name:
            raise chk.fail(item, f"duplicate video name {name!r} (also {where_name[name]})")
        where_id[ident], where_name[name] = item, item
        videos[ident] = _Video(
            name, fps, chk.positive_int(vid, "width", item), chk.positive_int(vid, "height", item)
        )
    return videos


def _read_images(
    chk: _Check, top: Mapping[str, Any], videos: dict[int, _Video], root: Path
) -> dict[int, _Image]:
    items = chk.array(chk.key(top, "images", "top level"), "images")
    video_names = {v.name: ident for ident, v in videos.items()}
    images: dict[int, _Image] = {}
    for i, raw in enumerate(items):
        item = f"images[{i}]"
        img = chk.mapping(raw, item)
        ident = chk.integer(chk.key(img, "id", item), item, "id")
        if ident in images:
            raise chk.fail(item, f"duplicate image id {ident} (also {images[ident].item})")
        video_id = chk.ref(img, "video_id", item, videos, "video", video_names)
        video = videos[video_id]
        index = chk.integer(chk.key(img, "frame_index", item), item, "frame_index")
        if index in video.images:
            other = images[video.images[index]].item
            raise chk.fail(item, f"video {video.name!r} already has frame_index {index} ({other})")
        file_name = chk.text(chk.key(img, "file_name", item), item, "file_name", empty_ok=True)
        paths = {"rgb": root / file_name} if file_name else {}
        mods = img.get("modalities")
        if mods is not None:
            for name, rel in chk.mapping(mods, f"{item}.modalities").items():
                if name == "rgb":
                    raise chk.fail(item, "modalities must not name 'rgb' (that is file_name)")
                paths[name] = root / chk.text(rel, item, f"modalities[{name!r}]")
        tags_raw = img.get("tags")
        tags = dict(chk.mapping(tags_raw, f"{item}.tags")) if tags_raw is not None else {}
        tags[IMAGE_ID_TAG] = ident
        stamp = img.get("timestamp")
        timestamp = index / video.fps if stamp is None else chk.number(stamp, item, "timestamp")
        if not math.isfinite(timestamp):  # frame_index 10**18 at 1e-300 fps
            raise chk.fail(
                item, f"frame_index {index} at {video.fps:g} fps has no finite timestamp"
            )
        width, height = chk.positive_int(img, "width", item), chk.positive_int(img, "height", item)
        video.images[index] = ident
        images[ident] = _Image(item, video_id, index, timestamp, paths, tags, width, height)
    return images


def _read_annotations(
    chk: _Check, top: Mapping[str, Any], images: dict[int, _Image], classes: ClassList
) -> None:
    items = chk.array(chk.key(top, "annotations", "top level"), "annotations")
    category_ids = {ident: label for label, ident in enumerate(classes.ids)}
    category_names = dict(zip(classes.names, classes.ids, strict=True))
    seen: dict[int, int] = {}
    for i, raw in enumerate(items):
        item = f"annotations[{i}]"
        ann = chk.mapping(raw, item)
        ident = chk.integer(chk.key(ann, "id", item), item, "id")
        if ident in seen:
            raise chk.fail(
                item, f"duplicate annotation id {ident} (also annotations[{seen[ident]}])"
            )
        seen[ident] = i
        image = images[chk.ref(ann, "image_id", item, images, "image")]
        label = category_ids[
            chk.ref(ann, "category_id", item, category_ids, "category", category_names)
        ]
        box = chk.bbox(chk.key(ann, "bbox", item), item)
        if ann.get("area") is not None:
            chk.number(ann["area"], item, "area")
        ignore = chk.flag_in(ann, "iscrowd", item) | chk.flag_in(ann, "ignore", item)
        track = ann.get("track_id")
        image.boxes.append(box)
        image.labels.append(label)
        image.ignore.append(ignore)
        image.tracks.append(-1 if track is None else chk.integer(track, item, "track_id"))


def _ground_truth(image: _Image) -> GroundTruth:
    if not image.boxes:
        return GroundTruth.empty()
    return GroundTruth(
        np.asarray(image.boxes, dtype=np.float64).astype(np.float32),
        np.asarray(image.labels, dtype=np.int64),
        np.asarray(image.ignore, dtype=bool),
        np.asarray(image.tracks, dtype=np.int64),
    )


def _common(values: list[int | None]) -> int | None:
    return values[0] if values and values[0] is not None and len(set(values)) == 1 else None


def read_coco_dataset(path: str | Path, image_root: str | Path | None = None) -> Dataset:
    """Read a COCO-style video JSON (see the module docstring) as a :class:`Dataset`.

    Image paths are ``image_root / file_name``; ``image_root`` defaults to the JSON file's
    directory. Raises :class:`InputError` naming the file and item for any bad input.
    """
    path = Path(path)
    chk = _Check(path)
    doc = _load_json(path)
    if not isinstance(doc, dict):
        hint = (
            " (a list is a COCO results file; use read_coco_results)"
            if isinstance(doc, list)
            else ""
        )
        raise chk.fail(
            "", f"must hold a JSON object with categories, videos, images and annotations{hint}"
        )
    if doc.get("info") is not None:
        chk.mapping(doc["info"], "info")
    root = Path(image_root) if image_root is not None else path.parent
    classes = _read_categories(chk, doc)
    videos = _read_videos(chk, doc)
    images = _read_images(chk, doc, videos, root)
    _read_annotations(chk, doc, images, classes)
    sequences = []
    for video in videos.values():
        members = [images[video.images[k]] for k in sorted(video.images)]
        frames = tuple(
            Frame(video.name, im.index, im.timestamp, _ground_truth(im), im.paths, im.tags)
            for im in members
        )
        width = video.width if video.width is not None else _common([m.width for m in members])
        height = video.height if video.height is not None else _common([m.height for m in members])
        sequences.append(Sequence(video.name, video.fps, frames, width, height))
    return Dataset(classes, tuple(sequences), source=f"coco:{path}")


def read_coco_results(
    path: str | Path, dataset: Dataset, detector: str, modality: str = "rgb"
) -> PredictionSet:
    """Read a COCO results list as ``detector``'s predictions on ``dataset``'s frames.

    Image ids are resolved with :func:`coco_image_ids`; category ids with
    ``dataset.classes.ids``. Frames without results get ``Detections.empty()``.
    """
    path = Path(path)
    chk = _Check(path)
    doc = _load_json(path)
    if not isinstance(doc, list):
        hint = (
            " (is this a ground-truth file?)" if isinstance(doc, dict) and "images" in doc else ""
        )
        raise chk.fail(
            "",
            "must hold a JSON list of results {image_id, category_id, bbox, score}" + hint,
        )
    ids = coco_image_ids(dataset)
    slots: dict[int, tuple[int, int]] = {}
    for s, seq in enumerate(dataset.sequences):
        for f, frame in enumerate(seq.frames):
            slots[ids[(seq.name, frame.index)]] = (s, f)
    category_ids = {ident: label for label, ident in enumerate(dataset.classes.ids)}
    category_names = dict(zip(dataset.classes.names, dataset.classes.ids, strict=True))
    found: dict[tuple[int, int], tuple[list[Box], list[float], list[int]]] = {}
    for i, raw in enumerate(doc):
        item = f"results[{i}]"
        res = chk.mapping(raw, item)
        slot = slots[chk.ref(res, "image_id", item, slots, "image of the dataset")]
        label = category_ids[
            chk.ref(res, "category_id", item, category_ids, "category", category_names)
        ]
        box = chk.bbox(chk.key(res, "bbox", item), item)
        score = chk.number(chk.key(res, "score", item), item, "score")
        if abs(score) > _F32_MAX:
            raise chk.fail(item, f"score is out of the float32 range: {score}")
        boxes, scores, labels = found.setdefault(slot, ([], [], []))
        boxes.append(box)
        scores.append(score)
        labels.append(label)
    per_sequence: dict[str, tuple[Detections, ...]] = {}
    for s, seq in enumerate(dataset.sequences):
        dets = []
        for f in range(len(seq.frames)):
            if (s, f) not in found:
                dets.append(Detections.empty())
                continue
            boxes, scores, labels = found[(s, f)]
            dets.append(
                Detections(
                    np.asarray(boxes, dtype=np.float64).astype(np.float32),
                    np.asarray(scores, dtype=np.float64).astype(np.float32),
                    np.asarray(labels, dtype=np.int64),
                )
            )
        per_sequence[seq.name] = tuple(dets)
    return PredictionSet(detector, modality, per_sequence)


# --------------------------------------------------------------------------- writing


def coco_image_ids(dataset: Dataset) -> dict[tuple[str, int], int]:
    """COCO image id of every frame, keyed by ``(sequence name, frame index)``.

    The frames' ``tags["coco_image_id"]`` when every frame has an integer one and they are
    unique; else ``1..N`` with sequences in order and frames in order.
    """
    keys: list[tuple[str, int]] = []
    tagged: list[int] = []
    names: set[str] = set()
    for seq in dataset.sequences:
        if seq.name in names:
            raise InputError(
                f"{dataset.source or 'dataset'}: two sequences are named {seq.name!r}; "
                "COCO video names must be unique"
            )
        names.add(seq.name)
        for frame in seq.frames:
            keys.append((seq.name, int(frame.index)))
            tag = frame.tags.get(IMAGE_ID_TAG)
            if isinstance(tag, (int, np.integer)) and not isinstance(tag, bool):
                tagged.append(int(tag))
    if keys and len(tagged) == len(keys) and len(set(tagged)) == len(tagged):
        return dict(zip(keys, tagged, strict=True))
    return {k: i for i, k in enumerate(keys, start=1)}


def _relative(path: str | Path, root: Path) -> str:
    """``path`` relative to ``root`` (POSIX separators) if it lies under it, else absolute."""
    full, base = os.path.abspath(path), os.path.abspath(root)
    try:
        if os.path.commonpath([full, base]) == base:
            return Path(os.path.relpath(full, base)).as_posix()
    except ValueError:  # different drives
        pass
    return Path(full).as_posix()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serializable")


def _jsonable(value: Any, what: str) -> Any:
    """``value`` as plain JSON data (numpy scalars converted), or an :class:`InputError`."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, default=_json_default))
    except (TypeError, ValueError) as e:
        raise InputError(f"{what}: not JSON-serializable ({e})") from None


def _xywh(box: list[float]) -> list[float]:
    x1, y1, x2, y2 = (float(v) for v in box)
    return [x1, y1, x2 - x1, y2 - y1]


def dataset_to_coco(dataset: Dataset, image_root: str | Path) -> dict[str, Any]:
    """The COCO video JSON of ``dataset`` as a dict (what :func:`write_coco_dataset` writes).

    It is also a valid pycocotools ground truth: ``coco = COCO(); coco.dataset = ...;
    coco.createIndex()``.
    """
    root = Path(image_root)
    classes = dataset.classes
    ids = coco_image_ids(dataset)
    videos: list[dict[str, Any]] = []
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    for v, seq in enumerate(dataset.sequences, start=1):
        video: dict[str, Any] = {"id": v, "name": seq.name, "fps": float(seq.fps)}
        size: dict[str, Any] = {}
        if seq.width is not None:
            size["width"] = int(seq.width)
        if seq.height is not None:
            size["height"] = int(seq.height)
        videos.append(video | size)
        for frame in seq.frames:
            what = f"frame {seq.name}/{frame.index}"
            image_id = ids[(seq.name, int(frame.index))]
            images.append(_image_entry(frame, image_id, v, size, root, what))
            annotations += _annotations(frame.gt, classes, image_id, len(annotations), what)
    info = {"description": "COCO-style video JSON written by edge-buffet"}
    if dataset.source:
        info["source"] = dataset.source
    return {
        "info": info,
        "categories": classes.to_json(),
        "videos": videos,
        "images": images,
        "annotations": annotations,
    }


def _image_entry(
    frame: Frame, image_id: int, video: int, size: dict[str, Any], root: Path, what: str
) -> dict[str, Any]:
    """One frame's ``images`` entry: ids, file names relative to ``root``, size, timestamp,
    tags and the other modalities' files."""
    timestamp = float(frame.timestamp)
    if not math.isfinite(timestamp):
        raise InputError(f"{what}: timestamp must be finite, got {timestamp}")
    rgb = frame.image_paths.get("rgb")
    image: dict[str, Any] = {
        "id": image_id,
        "video_id": video,
        "frame_index": int(frame.index),
        "file_name": _relative(rgb, root) if rgb is not None else "",
        **size,
        "timestamp": timestamp,
    }
    tags = {k: t for k, t in frame.tags.items() if k != IMAGE_ID_TAG}
    if any(not isinstance(k, str) for k in tags):
        raise InputError(f"{what}: tag names must be strings, got {list(tags)}")
    if tags:
        image["tags"] = _jsonable(tags, f"{what}: tags")
    mods = {m: _relative(p, root) for m, p in frame.image_paths.items() if m != "rgb"}
    if mods:
        image["modalities"] = mods
    return image


def _annotations(
    gt: GroundTruth, classes: ClassList, image_id: int, first: int, what: str
) -> list[dict[str, Any]]:
    """A frame's ground truth as ``annotations`` (ids from ``first + 1``); an all-class box
    becomes one crowd annotation per category."""
    out: list[dict[str, Any]] = []
    for box, label, ignore, track in zip(
        gt.xyxy.tolist(), gt.labels.tolist(), gt.ignore.tolist(), gt.track_ids.tolist(), strict=True
    ):
        if label >= len(classes):
            raise InputError(
                f"{what}: ground-truth label {label} is outside the class list "
                f"(0..{len(classes) - 1})"
            )
        bbox = _xywh(box)
        cats = classes.ids if label == ANY_CLASS else (classes.ids[label],)
        for cat in cats:
            ann: dict[str, Any] = {
                "id": first + len(out) + 1,
                "image_id": image_id,
                "category_id": cat,
                "bbox": bbox,
                "area": bbox[2] * bbox[3],
                "iscrowd": int(ignore),
            }
            if track != -1:
                ann["track_id"] = track
            out.append(ann)
    return out


def write_coco_dataset(
    dataset: Dataset, path: str | Path, image_root: str | Path | None = None
) -> None:
    """Write ``dataset`` as a COCO video JSON at ``path``, atomically.

    Image paths are written relative to ``image_root`` (default: ``path``'s directory)
    when they lie under it, else absolute.
    """
    path = Path(path)
    root = Path(image_root) if image_root is not None else path.parent
    try:
        doc = dataset_to_coco(dataset, root)
    except InputError as e:
        raise InputError(f"cannot write {where(path)}: {e}") from None
    _write_json(doc, path)


def predictions_to_coco(dataset: Dataset, predictions: PredictionSet) -> list[dict[str, Any]]:
    """``predictions`` as a COCO results list (what :func:`write_coco_results` writes)."""
    ids = coco_image_ids(dataset)
    classes = dataset.classes
    results: list[dict[str, Any]] = []
    for seq in dataset.sequences:
        for frame, dets in zip(seq.frames, predictions.for_sequence(seq), strict=True):
            image_id = ids[(seq.name, int(frame.index))]
            for box, score, label in zip(
                dets.xyxy.tolist(), dets.scores.tolist(), dets.labels.tolist(), strict=True
            ):
                if label >= len(classes):
                    raise InputError(
                        f"detector {predictions.detector!r}: frame {seq.name}/{frame.index}: "
                        f"label {label} is outside the class list (0..{len(classes) - 1})"
                    )
                results.append(
                    {
                        "image_id": image_id,
                        "category_id": classes.ids[label],
                        "bbox": _xywh(box),
                        "score": float(score),
                    }
                )
    return results


def write_coco_results(dataset: Dataset, predictions: PredictionSet, path: str | Path) -> None:
    """Write ``predictions`` on ``dataset`` as a COCO results JSON list, atomically.

    Image ids are :func:`coco_image_ids` of ``dataset``, category ids its class ids.
    """
    path = Path(path)
    try:
        results = predictions_to_coco(dataset, predictions)
    except InputError as e:
        raise InputError(f"cannot write {where(path)}: {e}") from None
    _write_json(results, path)


def _write_json(doc: Any, path: Path) -> None:
    text = json.dumps(doc, allow_nan=False)
    with atomic_write(path) as fh:
        fh.write(text)
        fh.write("\n")
