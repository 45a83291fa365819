"""Prediction tables: every detector's prediction on every frame, with an AP cache.

The paper trains its agent on "a lookup table" of detector predictions (§III-B) so that
the environment only reads predictions and scores; this table also caches the scores.
A :class:`PredictionTable` holds, for a set of sequences:

* the ground truth and each detector's prediction on every frame (ragged arrays:
  one flat array of boxes plus per-frame offsets);
* per-frame image statistics (mean pixel value, for the lighting heuristic) and the
  84x84 RGB observation of each frame that has an image;
* ``ap[s, d, g, a]``: the per-frame AP (IoU setting ``s``) of detector ``d``'s
  prediction *made on frame g* when it is scored on frame ``g + a`` of the same sequence,
  for ages ``a = 0..max_age``. Age 0 is the fresh prediction; older ages are what a frame
  gets while a slow detector blocks (the prediction is held). NaN past a sequence's end.
  :meth:`PredictionTable.ap` computes (and remembers) ages beyond ``max_age`` on demand.

File format (``.npz``, uncompressed, loaded without pickle): ``meta`` is UTF-8 JSON
(format name and version, classes, sequences with frame counts and fps, detectors with
modality, IoU settings and their thresholds, ``max_age``, source and build time); the
arrays are ``frame_index``, ``timestamp``, ``mean_pixel``, ``obs_index`` (row of ``obs``
or -1), ``obs`` (K, 3, 84, 84) uint8, ``gt_offsets``/``gt_xyxy``/``gt_labels``/
``gt_ignore``/``gt_track``, per detector ``pred{i}_offsets``/``_xyxy``/``_scores``/
``_labels``, ``ap`` (S, D, F, max_age + 1) float64 and ``empty_ap`` (F,); and, where the
data tags its frames, ``cond_<group>`` (F,) unicode: each frame's condition in a group
(``lighting``, ``weather``, ``glare``, ``motion``; see :func:`frame_conditions`), for
per-condition reports (:mod:`edge_buffet.lab.regime`).
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Callable, Iterable, Mapping
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
from edge_buffet.core.errors import InputError, shown, suggest
from edge_buffet.core.fileio import atomic_write, finite_number
from edge_buffet.core.metrics import (
    PAPER_SETTINGS,
    IouSetting,
    dataset_ap_settings,
    frame_ap_settings,
    iou_thresholds,
)
from edge_buffet.data.types import (
    FALLBACK_IMAGE_SIZE,
    OBS_SIZE,
    Dataset,
    PredictionSet,
    observation,
)

FORMAT = "edge-buffet-table"
VERSION = 1
DEFAULT_MAX_AGE = 15


@dataclass(frozen=True)
class SequenceInfo:
    name: str
    fps: float
    start: int  # first row of the sequence in the table's frame arrays
    length: int
    width: int | None = None
    height: int | None = None

    @property
    def rows(self) -> range:
        return range(self.start, self.start + self.length)


@dataclass(frozen=True)
class DetectorInfo:
    name: str
    modality: str


@dataclass
class _Ragged:
    """Per-frame variable-length rows: ``fields[k][offsets[i]:offsets[i+1]]`` is frame i."""

    offsets: npt.NDArray[np.int64]
    fields: dict[str, np.ndarray]

    def rows(self, i: int) -> dict[str, np.ndarray]:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return {k: v[a:b] for k, v in self.fields.items()}


@dataclass
class PredictionTable:
    """Predictions, ground truth and cached per-frame AP for a set of sequences."""

    classes: ClassList
    sequences: tuple[SequenceInfo, ...]
    detectors: tuple[DetectorInfo, ...]
    settings: tuple[str, ...]  # display names, e.g. ("AP@0.7", "AP@0.5", "AP@0.5:0.95")
    thresholds: tuple[npt.NDArray[np.float64], ...]
    frame_index: npt.NDArray[np.int64]
    timestamp: npt.NDArray[np.float64]
    mean_pixel: npt.NDArray[np.float32]
    obs_index: npt.NDArray[np.int64]
    obs: npt.NDArray[np.uint8]
    gt_rows: _Ragged
    pred_rows: tuple[_Ragged, ...]
    ap_cache: npt.NDArray[np.float64]  # (S, D, F, max_age + 1)
    empty_ap: npt.NDArray[np.float64]  # (F,)
    meta: dict[str, Any] = field(default_factory=dict)
    #: per condition group, each frame's condition (e.g. "lighting": "night"); may be empty
    conditions: dict[str, npt.NDArray[np.str_]] = field(default_factory=dict)
    _extra: dict[tuple[int, int, int, int], float] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ construction

    @classmethod
    def build(
        cls,
        dataset: Dataset,
        predictions: Seq[PredictionSet],
        settings: Mapping[str, IouSetting] | None = None,
        max_age: int = DEFAULT_MAX_AGE,
        images: bool = True,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
        source: str = "",
    ) -> PredictionTable:
        """Build a table from a dataset and one :class:`PredictionSet` per detector.

        ``images``: compute the 84x84 observation and mean pixel value of frames whose RGB
        image exists. ``progress(iterable, total, description)`` wraps the slow loops.
        """
        if not predictions:
            raise InputError("a prediction table needs at least one detector")
        names = [p.detector for p in predictions]
        if len(set(names)) != len(names):
            raise InputError(f"detector names must be unique, got {names}")
        if max_age < 0:
            raise InputError(f"max_age must be >= 0, got {max_age}")
        settings = dict(settings or PAPER_SETTINGS)
        wrap = progress or (lambda it, total, desc: it)

        seq_infos, start = [], 0
        for s in dataset.sequences:
            seq_infos.append(SequenceInfo(s.name, float(s.fps), start, len(s), s.width, s.height))
            start += len(s)
        frames = [f for s in dataset.sequences for f in s.frames]
        gts = [f.gt for f in frames]
        preds = [[d for s in dataset.sequences for d in p.for_sequence(s)] for p in predictions]
        n = len(frames)

        mean_pixel = np.full(n, np.nan, np.float32)
        obs_index = np.full(n, -1, np.int64)
        obs_list: list[np.ndarray] = []
        if images:
            for i, f in wrap(enumerate(frames), n, "images"):
                if f.has_image("rgb"):
                    img = f.image("rgb")
                    mean_pixel[i] = float(img.mean())
                    obs_index[i] = len(obs_list)
                    obs_list.append(observation(img))
        obs = np.stack(obs_list) if obs_list else np.zeros((0, 3, OBS_SIZE, OBS_SIZE), np.uint8)
        try:  # free-form tags: a data set's file may hold anything there
            conditions = frame_conditions([f.tags for f in frames])
        except InputError as exc:
            raise InputError(f"{source or dataset.source or 'data set'}: {exc}") from None

        table = cls(
            classes=dataset.classes,
            sequences=tuple(seq_infos),
            detectors=tuple(DetectorInfo(p.detector, p.modality) for p in predictions),
            settings=tuple(settings),
            thresholds=tuple(iou_thresholds(v) for v in settings.values()),
            frame_index=np.array([f.index for f in frames], np.int64),
            timestamp=np.array([f.timestamp for f in frames], np.float64),
            mean_pixel=mean_pixel,
            obs_index=obs_index,
            obs=obs,
            gt_rows=_pack_gt(gts),
            pred_rows=tuple(_pack_dets(p) for p in preds),
            ap_cache=np.full((len(settings), len(predictions), n, max_age + 1), np.nan),
            empty_ap=np.array([1.0 if g.num_evaluated == 0 else 0.0 for g in gts]),
            meta={
                "source": source or dataset.source,
                "built": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            },
            conditions=conditions,
        )
        seq_of = table.sequence_of_rows()
        ends = np.array([s.start + s.length for s in table.sequences], np.int64)[seq_of]
        jobs = [(d, a) for d in range(len(predictions)) for a in range(max_age + 1)]
        for d, a in wrap(jobs, len(jobs), "AP cache"):
            g = np.flatnonzero(np.arange(n) + a < ends)
            if g.size == 0:
                continue
            table.ap_cache[:, d, g, a] = frame_ap_settings(
                [gts[i + a] for i in g], [preds[d][i] for i in g], list(table.thresholds)
            )
        return table

    # ------------------------------------------------------------------------ access

    @property
    def num_frames(self) -> int:
        return int(self.frame_index.size)

    @property
    def max_age(self) -> int:
        return int(self.ap_cache.shape[3]) - 1

    @property
    def detector_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.detectors)

    def detector(self, name: str | int) -> int:
        """Index of a detector by name (or index)."""
        if isinstance(name, int):
            if not 0 <= name < len(self.detectors):
                raise InputError(f"detector index {name} out of range 0..{len(self.detectors) - 1}")
            return name
        names = self.detector_names
        if name not in names:
            raise InputError(
                f"no detector {name!r} in the table{suggest(name, names)}; has: {', '.join(names)}"
            )
        return names.index(name)

    def setting(self, name: str | int) -> int:
        """Index of an IoU setting by display name (``AP@0.5``), alias (``0.5``, ``coco``) or index."""
        if isinstance(name, int):
            if not 0 <= name < len(self.settings):
                raise InputError(f"IoU setting index {name} out of range")
            return name
        if name in self.settings:
            return self.settings.index(name)
        try:
            thr = iou_thresholds(name)
        except InputError:
            thr = None
        if thr is not None:
            for i, t in enumerate(self.thresholds):
                if t.size == thr.size and np.array_equal(t, thr):
                    return i
        raise InputError(
            f"no IoU setting {name!r} in the table{suggest(name, self.settings)}; has: {', '.join(self.settings)}"
        )

    def sequence_of_rows(self) -> npt.NDArray[np.int64]:
        """Sequence number of every frame row."""
        return np.repeat(np.arange(len(self.sequences)), [s.length for s in self.sequences])

    def sequence(self, name: str) -> SequenceInfo:
        for s in self.sequences:
            if s.name == name:
                return s
        names = [s.name for s in self.sequences]
        raise InputError(f"no sequence {name!r} in the table{suggest(name, names)}")

    def gt(self, row: int) -> GroundTruth:
        r = self.gt_rows.rows(row)
        return GroundTruth(r["xyxy"], r["labels"], r["ignore"], r["track"])

    def prediction(self, detector: str | int, row: int) -> Detections:
        r = self.pred_rows[self.detector(detector)].rows(row)
        return Detections(r["xyxy"], r["scores"], r["labels"])

    def observation(self, row: int) -> npt.NDArray[np.uint8] | None:
        """The frame's 84x84 RGB observation (3, 84, 84), or None if it had no image."""
        k = int(self.obs_index[row])
        return None if k < 0 else self.obs[k]

    def ap(
        self, detector: str | int, pred_row: int, eval_row: int, setting: str | int = "AP@0.5:0.95"
    ) -> float:
        """AP of ``detector``'s prediction made on ``pred_row`` scored on ``eval_row``.

        Both rows must be in the same sequence with ``eval_row >= pred_row``. Served from
        the cache up to ``max_age``; older predictions are computed once and remembered.
        """
        d, s = self.detector(detector), self.setting(setting)
        age = eval_row - pred_row
        if age < 0:
            raise InputError(
                f"a prediction made on row {pred_row} cannot be scored on earlier row {eval_row}"
            )
        if age <= self.max_age:
            value = float(self.ap_cache[s, d, pred_row, age])
            if not np.isnan(value):
                return value
        seq_of = self.sequence_of_rows()
        if seq_of[pred_row] != seq_of[eval_row]:
            raise InputError(f"rows {pred_row} and {eval_row} are in different sequences")
        key = (s, d, pred_row, age)
        if key not in self._extra:
            self._extra[key] = float(
                frame_ap_settings(
                    [self.gt(eval_row)], [self.prediction(d, pred_row)], [self.thresholds[s]]
                )[0, 0]
            )
        return self._extra[key]

    def fresh_ap(
        self, detector: str | int, setting: str | int = "AP@0.5:0.95"
    ) -> npt.NDArray[np.float64]:
        """Per-frame AP of the detector's own prediction on every frame (age 0): (F,)."""
        return self.ap_cache[self.setting(setting), self.detector(detector), :, 0].copy()

    def dataset_ap(self, detector: str | int) -> npt.NDArray[np.float64]:
        """Dataset-level COCO AP (paper Table I) of a detector at every setting: (S,)."""
        d = self.detector(detector)
        gts = [self.gt(i) for i in range(self.num_frames)]
        preds = [self.prediction(d, i) for i in range(self.num_frames)]
        return dataset_ap_settings(gts, preds, list(self.thresholds))

    def summary(self, dataset_level: bool = True) -> dict[str, Any]:
        """What ``edge-buffet table show`` prints, as plain data."""
        no_gt = int((self.empty_ap == 1.0).sum())
        out: dict[str, Any] = {
            "source": self.meta.get("source", ""),
            "built": self.meta.get("built", ""),
            "classes": list(self.classes.names),
            "sequences": [
                {"name": s.name, "frames": s.length, "fps": s.fps} for s in self.sequences
            ],
            "frames": self.num_frames,
            "frames_without_ground_truth": no_gt,
            "frames_with_observation": int((self.obs_index >= 0).sum()),
            "max_age": self.max_age,
            "settings": list(self.settings),
            "detectors": [],
        }
        for d, info in enumerate(self.detectors):
            row: dict[str, Any] = {
                "name": info.name,
                "modality": info.modality,
                "mean_frame_ap": {
                    s: float(np.mean(self.ap_cache[i, d, :, 0]))
                    for i, s in enumerate(self.settings)
                },
                "mean_boxes_per_frame": float(np.diff(self.pred_rows[d].offsets).mean())
                if self.num_frames
                else 0.0,
            }
            if dataset_level:
                ds = self.dataset_ap(d)
                row["dataset_ap"] = {s: float(ds[i]) for i, s in enumerate(self.settings)}
            out["detectors"].append(row)
        return out

    # ----------------------------------------------------------------------------- io

    def save(self, path: str | Path) -> None:
        """Write the table to one ``.npz`` file (atomically)."""
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "classes": self.classes.to_json(),
            "sequences": [vars(s) for s in self.sequences],
            "detectors": [vars(d) for d in self.detectors],
            "settings": [
                {"name": n, "thresholds": t.tolist()}
                for n, t in zip(self.settings, self.thresholds, strict=True)
            ],
            **self.meta,
        }
        arrays: dict[str, np.ndarray] = {
            "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8),
            "frame_index": self.frame_index,
            "timestamp": self.timestamp,
            "mean_pixel": self.mean_pixel,
            "obs_index": self.obs_index,
            "obs": self.obs,
            "gt_offsets": self.gt_rows.offsets,
            **{f"gt_{k}": v for k, v in self.gt_rows.fields.items()},
            "ap": self.ap_cache,
            "empty_ap": self.empty_ap,
            **{f"cond_{k}": v for k, v in self.conditions.items()},
        }
        for i, rows in enumerate(self.pred_rows):
            arrays[f"pred{i}_offsets"] = rows.offsets
            arrays.update({f"pred{i}_{k}": v for k, v in rows.fields.items()})
        with atomic_write(path, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: str | Path) -> PredictionTable:
        """Read a table written by :meth:`save`. Everything is checked (:func:`_read_npz`,
        :func:`_parse_meta`, :meth:`_check`): a file that is not a table, a damaged or
        foreign one, is a one-line :class:`InputError` naming it, never another exception,
        and memory is bounded by what the file really holds."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"prediction table not found: {path}")
        data = _read_npz(path)
        if "meta" not in data:
            raise InputError(f"{path} is not a prediction table: no readable 'meta' entry")
        meta = _parse_meta(path, data.pop("meta"))
        n_det = len(meta["detectors"])
        names = [
            "frame_index",
            "timestamp",
            "mean_pixel",
            "obs_index",
            "obs",
            "gt_offsets",
            *(f"gt_{k}" for k in _GT_FIELDS),
            "ap",
            "empty_ap",
            *(f"pred{i}_{k}" for i in range(n_det) for k in ("offsets", *_PRED_FIELDS)),
        ]
        missing = [k for k in names if k not in data]
        if missing:
            raise InputError(f"{path}: prediction table is missing entry {missing[0]!r}")
        table = cls(
            classes=meta["classes"],
            sequences=meta["sequences"],
            detectors=meta["detectors"],
            settings=tuple(name for name, _ in meta["settings"]),
            thresholds=tuple(thr for _, thr in meta["settings"]),
            frame_index=data["frame_index"],
            timestamp=data["timestamp"],
            mean_pixel=data["mean_pixel"],
            obs_index=data["obs_index"],
            obs=data["obs"],
            gt_rows=_Ragged(data["gt_offsets"], {k: data[f"gt_{k}"] for k in _GT_FIELDS}),
            pred_rows=tuple(
                _Ragged(data[f"pred{i}_offsets"], {k: data[f"pred{i}_{k}"] for k in _PRED_FIELDS})
                for i in range(n_det)
            ),
            ap_cache=data["ap"],
            empty_ap=data["empty_ap"],
            meta={k: meta[k] for k in ("source", "built") if k in meta},
            conditions={k[5:]: data[k] for k in data if k.startswith("cond_")},
        )
        table._check(path)
        return table

    def _check(self, path: Path) -> None:
        """Every array of a loaded table: its dtype kind, shape and values (the one place a
        table file is validated; the arrays are cast to their stored dtypes here)."""

        def fail(what: str) -> InputError:
            return InputError(f"{path}: {what}")

        n, k_obs = self.num_frames, None
        if self.frame_index.ndim != 1:
            raise fail(f"entry 'frame_index' must be 1-d, got shape {list(self.frame_index.shape)}")
        if sum(s.length for s in self.sequences) != n:
            raise fail(f"sequence lengths do not add up to the {n} frames")
        self.frame_index = _array(path, "frame_index", self.frame_index, "i", (n,))
        self.timestamp = _array(path, "timestamp", self.timestamp, "f", (n,))
        self.mean_pixel = _array(path, "mean_pixel", self.mean_pixel, "f", (n,), np.float32)
        self.obs = _array(path, "obs", self.obs, "u", (None, 3, OBS_SIZE, OBS_SIZE), np.uint8)
        k_obs = int(self.obs.shape[0])
        self.obs_index = _array(path, "obs_index", self.obs_index, "i", (n,), lo=-1, hi=k_obs - 1)
        s, d = len(self.settings), len(self.detectors)
        self.ap_cache = _array(path, "ap", self.ap_cache, "f", (s, d, n, None), lo=0.0, hi=1.0)
        if self.ap_cache.shape[3] < 1:
            raise fail("entry 'ap' has no ages (its last axis is empty)")
        self.empty_ap = _array(path, "empty_ap", self.empty_ap, "f", (n,), lo=0.0, hi=1.0)
        n_cls = len(self.classes)
        self.gt_rows = _check_ragged(
            path,
            "gt",
            self.gt_rows,
            n,
            {
                "xyxy": ("f", (4,), np.float32, None, None),
                "labels": ("i", (), np.int64, ANY_CLASS, n_cls - 1),
                "ignore": ("b", (), np.bool_, None, None),
                "track": ("i", (), np.int64, None, None),
            },
        )
        gt = self.gt_rows.fields
        if ((gt["labels"] == ANY_CLASS) & ~gt["ignore"]).any():
            raise fail("entry 'gt_labels' has an all-class box (-1) that is not marked ignore")
        self.pred_rows = tuple(
            _check_ragged(
                path,
                f"pred{i}",
                rows,
                n,
                {
                    "xyxy": ("f", (4,), np.float32, None, None),
                    "scores": ("f", (), np.float32, None, None),
                    "labels": ("i", (), np.int64, 0, n_cls - 1),
                },
            )
            for i, rows in enumerate(self.pred_rows)
        )
        self.conditions = {
            k: _array(path, f"cond_{k}", v, "U", (n,)) for k, v in self.conditions.items()
        }


#: the ragged fields of the ground truth and of each detector's predictions, in file order
_GT_FIELDS = ("xyxy", "labels", "ignore", "track")
_PRED_FIELDS = ("xyxy", "scores", "labels")
#: dtype kinds an array may have for each kind it is read as ("i": any integer)
_KINDS = {"i": "iu", "f": "fiu", "u": "u", "b": "b", "U": "U"}


def memory_limit() -> int:
    """The most bytes a table's arrays may claim in all: half this machine's physical
    memory (a zip bomb, a few KB of deflated zeros claiming gigabytes, is refused before
    it is inflated; a real table that big would not fit anyway)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows): 8 GiB
        return 8 * 2**30


_F32_MAX = float(np.finfo(np.float32).max)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file, read without pickle. Before any array is made, each
    entry's header is read and must claim exactly the bytes the entry holds, and the whole
    must not expand beyond :data:`MAX_EXPANSION` times the file: a header claiming 10**12
    elements, or a zip bomb, is an error, not an allocation."""
    import zipfile

    from numpy.lib import format as npy

    def bad(what: object) -> InputError:
        return InputError(f"{path} is not a prediction table (.npz): {what}")

    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as exc:
        raise bad(f"not a zip archive ({exc})") from None
    out: dict[str, np.ndarray] = {}
    with archive:
        infos = [i for i in archive.infolist() if not i.is_dir()]
        total, limit = sum(i.file_size for i in infos), memory_limit()
        if total > limit:
            raise bad(
                f"its entries claim {total:,} bytes, more than half this machine's memory "
                f"({limit:,} bytes)"
            )
        for info in infos:
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            try:
                with archive.open(info) as fh:
                    version = npy.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = npy.read_array_header_1_0(fh)
                    elif version in ((2, 0), (3, 0)):
                        shape, _, dtype = npy.read_array_header_2_0(fh)
                    else:
                        raise ValueError(f"unknown .npy version {version}")
                    header = fh.tell()
                if dtype.hasobject:
                    raise bad(f"entry {key!r} holds Python objects (pickled data is not read)")
                size = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if header + size != info.file_size:
                    raise bad(
                        f"entry {key!r} claims shape {list(shape)} of {dtype} ({size:,} bytes) "
                        f"but holds {max(info.file_size - header, 0):,} bytes"
                    )
                with archive.open(info) as fh:
                    out[key] = npy.read_array(fh, allow_pickle=False)
            except InputError:
                raise
            except (
                zipfile.BadZipFile,
                OSError,
                EOFError,
                ValueError,
                TypeError,
                KeyError,
                RuntimeError,  # an encrypted entry
                NotImplementedError,  # a compression method zipfile lacks
            ) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise bad(f"entry {key!r} is damaged ({first})") from None
    return out


def _parse_meta(path: Path, raw: np.ndarray) -> dict[str, Any]:
    """The ``meta`` entry: UTF-8 JSON, checked key by key (classes, sequences, detectors,
    IoU settings) and turned into the table's objects."""

    def fail(what: str) -> InputError:
        return InputError(f"{path}: prediction table meta: {what}")

    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise InputError(f"{path} is not a prediction table: no readable 'meta' entry")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (ValueError, RecursionError):
        raise InputError(f"{path} is not a prediction table: no readable 'meta' entry") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path} is not a prediction table: its 'meta' is not a JSON object")
    if meta.get("format") != FORMAT:
        raise InputError(
            f"{path} is not an edge-buffet prediction table (format {shown(meta.get('format'))})"
        )
    version = meta.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise fail(f"version must be a whole number, got {shown(version)}")
    if version > VERSION:
        raise InputError(
            f"{path} has table format version {version}; this edge-buffet reads up to {VERSION}"
        )

    def whole(v: Any, lo: int, hi: int = 2**62) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi

    number = finite_number

    def records(key: str) -> list[dict[str, Any]]:
        items = meta.get(key)
        if not isinstance(items, list) or not all(isinstance(it, dict) for it in items):
            raise fail(f"{key} must be a list of objects, got {shown(items)}")
        return items

    class_items = records("classes")
    try:
        classes = ClassList.from_json(class_items)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise fail(f"classes: {exc}") from None
    seqs: list[SequenceInfo] = []
    start = 0
    for i, s in enumerate(records("sequences")):
        where = f"sequences[{i}]"
        extra = set(s) - {"name", "fps", "start", "length", "width", "height"}
        if extra:
            raise fail(f"{where}: unknown key {shown(sorted(map(str, extra))[0])}")
        name, fps = s.get("name"), s.get("fps")
        fps_value: Any = fps
        if not isinstance(name, str) or not name:
            raise fail(f"{where}: name must be text, got {shown(name)}")
        if not number(fps_value) or not fps_value > 0:
            raise fail(f"{where}: fps must be a positive number, got {shown(fps)}")
        if not whole(s.get("length"), 0) or s.get("start") != start:
            raise fail(
                f"{where}: start {shown(s.get('start'))} and length {shown(s.get('length'))} "
                f"must be whole numbers, the sequence starting where the one before ends ({start})"
            )
        for key in ("width", "height"):
            if s.get(key) is not None and not whole(s[key], 1, 2**31):
                raise fail(f"{where}: {key} must be a positive whole number, got {shown(s[key])}")
        seqs.append(
            SequenceInfo(
                name, float(fps_value), start, s["length"], s.get("width"), s.get("height")
            )
        )
        start += s["length"]
    if len({s.name for s in seqs}) != len(seqs):
        raise fail("two sequences have the same name")
    dets: list[DetectorInfo] = []
    for i, d in enumerate(records("detectors")):
        if set(d) != {"name", "modality"} or not all(
            isinstance(d[k], str) and d[k] for k in ("name", "modality")
        ):
            raise fail(f"detectors[{i}] must be {{name, modality}} (text), got {shown(d)}")
        dets.append(DetectorInfo(d["name"], d["modality"]))
    if not dets or len({d.name for d in dets}) != len(dets):
        raise fail("detectors must be a non-empty list of unique names")
    settings: list[tuple[str, npt.NDArray[np.float64]]] = []
    for i, st in enumerate(records("settings")):
        thr = st.get("thresholds")
        if (
            not isinstance(st.get("name"), str)
            or not isinstance(thr, list)
            or not thr
            or not all(number(t) and 0 <= t <= 1 for t in thr)
        ):
            raise fail(
                f"settings[{i}] must be {{name, thresholds: IoU values in [0, 1]}}, got {shown(st)}"
            )
        settings.append((st["name"], np.asarray(thr, np.float64)))
    if not settings:
        raise fail("settings must name at least one IoU setting")
    out = {k: meta[k] for k in ("source", "built") if isinstance(meta.get(k), str)}
    out.update(classes=classes, sequences=tuple(seqs), detectors=tuple(dets), settings=settings)
    return out


def _array(
    path: Path,
    key: str,
    a: np.ndarray,
    kind: str,
    shape: tuple[int | None, ...],
    dtype: Any = None,
    lo: float | None = None,
    hi: float | None = None,
    nan_ok: bool = True,
) -> np.ndarray:
    """One array of a table file checked: dtype kind, shape (None: any length), finite
    (NaN allowed where ``nan_ok``, as in the AP cache), within [lo, hi]; cast to ``dtype``
    (default: int64 for integers, float64 for floats)."""

    def fail(what: str) -> InputError:
        return InputError(f"{path}: entry {key!r} {what}")

    if a.dtype.kind not in _KINDS[kind] or (kind == "u" and a.dtype != np.uint8):
        expected = {"i": "integers", "f": "numbers", "u": "uint8", "b": "bool", "U": "text"}
        raise fail(f"has dtype {a.dtype}, expected {expected[kind]}")
    if a.ndim != len(shape) or any(
        w is not None and w != h for w, h in zip(shape, a.shape, strict=True)
    ):
        want = ["*" if w is None else w for w in shape]
        raise fail(f"has shape {list(a.shape)}, expected {want}")
    if dtype is None:
        dtype = {"i": np.int64, "f": np.float64}.get(kind, a.dtype)
    values = a
    if a.size and a.dtype.kind == "f":
        finite = np.isfinite(a)
        if not finite.all():
            if not nan_ok or np.isinf(a).any():
                raise fail("holds values that are not finite")
            values = a[finite]
        if np.dtype(dtype) == np.float32 and a.dtype.itemsize > 4 and values.size:
            if np.abs(values).max() > _F32_MAX:
                raise fail("holds values beyond the float32 range")
    elif a.size and a.dtype == np.uint64 and a.max() > np.iinfo(np.int64).max:
        raise fail("holds integers beyond the int64 range")
    if values.size and lo is not None and values.min() < lo:
        raise fail(f"holds values below {lo:g}")
    if values.size and hi is not None and values.max() > hi:
        raise fail(f"holds values above {hi:g}")
    return np.ascontiguousarray(a.astype(dtype, copy=False))


def _check_ragged(
    path: Path,
    prefix: str,
    rows: _Ragged,
    n: int,
    fields: Mapping[str, tuple[str, tuple[int, ...], Any, float | None, float | None]],
) -> _Ragged:
    """A ragged block (``{prefix}_offsets`` and its fields) checked: offsets (n + 1,) from 0,
    non-decreasing, ending at the fields' length; fields of their kind, shape and range;
    boxes with x1 <= x2 and y1 <= y2."""
    offsets = _array(path, f"{prefix}_offsets", rows.offsets, "i", (n + 1,))
    if offsets[0] != 0 or (np.diff(offsets) < 0).any():
        raise InputError(f"{path}: entry '{prefix}_offsets' must start at 0 and never decrease")
    m = int(offsets[-1])
    out = {}
    for name, (kind, tail, dtype, lo, hi) in fields.items():
        out[name] = _array(
            path, f"{prefix}_{name}", rows.fields[name], kind, (m, *tail), dtype, lo, hi, False
        )
    boxes = out["xyxy"]
    if ((boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])).any():
        raise InputError(f"{path}: entry '{prefix}_xyxy' has a box with x2 < x1 or y2 < y1")
    return _Ragged(offsets, out)


#: (width, height) when nothing else tells: KITTI's camera image
def image_size(table: PredictionTable, seq: SequenceInfo) -> tuple[float, float]:
    """A sequence's image size: as recorded, else the extent of its ground-truth boxes
    (KITTI labels without images), else KITTI's 1242 x 375."""
    if seq.width and seq.height:
        return float(seq.width), float(seq.height)
    a, b = (
        int(table.gt_rows.offsets[seq.start]),
        int(table.gt_rows.offsets[seq.start + seq.length]),
    )
    boxes = table.gt_rows.fields["xyxy"][a:b]
    if boxes.size == 0:
        return FALLBACK_IMAGE_SIZE
    return float(max(boxes[:, 2].max(), 1.0)), float(max(boxes[:, 3].max(), 1.0))


def merge(
    tables: Seq[PredictionTable],
    prefixes: Seq[str] | None = None,
    labels: Seq[str] | None = None,
) -> PredictionTable:
    """One table holding every sequence of ``tables``, in order.

    The tables must agree on classes, detectors (names, modalities, order), IoU settings
    and ``max_age``. ``prefixes`` (one per table) are put before that table's sequence
    names, so tables whose sequences share names (two recordings numbered alike) can be
    merged; the result's names must be unique. ``labels`` name the tables in errors.
    """
    if not tables:
        raise InputError("merge needs at least one prediction table")
    labels = list(labels) if labels is not None else [f"table {i + 1}" for i in range(len(tables))]
    prefixes = list(prefixes) if prefixes is not None else [""] * len(tables)
    if len(prefixes) != len(tables) or len(labels) != len(tables):
        raise InputError(
            f"merge: {len(tables)} tables but {len(prefixes)} prefixes and {len(labels)} labels"
        )
    first, label0 = tables[0], labels[0]
    for t, label in zip(tables[1:], labels[1:], strict=True):
        checks = (
            ("classes", first.classes.to_json(), t.classes.to_json()),
            (
                "detectors",
                [(d.name, d.modality) for d in first.detectors],
                [(d.name, d.modality) for d in t.detectors],
            ),
            (
                "IoU settings",
                [(n, th.tolist()) for n, th in zip(first.settings, first.thresholds, strict=True)],
                [(n, th.tolist()) for n, th in zip(t.settings, t.thresholds, strict=True)],
            ),
            ("max_age", first.max_age, t.max_age),
        )
        for what, a, b in checks:
            if a != b:
                raise InputError(f"cannot merge {label} into {label0}: {what} differ ({b} vs {a})")
    seqs: list[SequenceInfo] = []
    seen: dict[str, str] = {}
    base = 0  # first row of the table in the merged one
    for t, prefix, label in zip(tables, prefixes, labels, strict=True):
        for s in t.sequences:
            name = prefix + s.name
            if name in seen:
                raise InputError(
                    f"sequence {name!r} is in both {seen[name]} and {label}; "
                    "give the tables name prefixes (--prefix)"
                )
            seen[name] = label
            seqs.append(replace(s, name=name, start=base + s.start))
        base += t.num_frames
    obs_shift = _offsets([t.obs.shape[0] for t in tables])
    obs_index = np.concatenate(
        [
            np.where(t.obs_index >= 0, t.obs_index + int(b), -1)
            for t, b in zip(tables, obs_shift[:-1], strict=True)
        ]
    ).astype(np.int64)
    sources = [str(t.meta.get("source", "")) or lab for t, lab in zip(tables, labels, strict=True)]
    return PredictionTable(
        classes=first.classes,
        sequences=tuple(seqs),
        detectors=first.detectors,
        settings=first.settings,
        thresholds=first.thresholds,
        frame_index=np.concatenate([t.frame_index for t in tables]),
        timestamp=np.concatenate([t.timestamp for t in tables]),
        mean_pixel=np.concatenate([t.mean_pixel for t in tables]),
        obs_index=obs_index,
        obs=np.concatenate([t.obs for t in tables]),
        gt_rows=_concat_ragged([t.gt_rows for t in tables]),
        pred_rows=tuple(
            _concat_ragged([t.pred_rows[d] for t in tables]) for d in range(len(first.detectors))
        ),
        ap_cache=np.concatenate([t.ap_cache for t in tables], axis=2),
        empty_ap=np.concatenate([t.empty_ap for t in tables]),
        meta={
            "source": "merged: " + " + ".join(sources),
            "built": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        },
        conditions={  # groups every table has
            k: np.concatenate([t.conditions[k] for t in tables])
            for k in first.conditions
            if all(k in t.conditions for t in tables)
        },
    )


#: the condition groups a table keeps, and how each is read from a frame's tags
CONDITION_GROUPS = ("lighting", "weather", "glare", "motion")
#: ego speed (m/s) under which a frame counts as stopped
STOPPED_SPEED = 0.5


def frame_conditions(tags: Seq[Mapping[str, Any]]) -> dict[str, npt.NDArray[np.str_]]:
    """Each frame's condition per group, from its tags: ``lighting`` (the tag: day, dusk,
    night, tunnel), ``weather`` (clear, fog, rain), ``glare`` (glare / no glare) and
    ``motion`` (stopped below 0.5 m/s of ``ego_speed``, else moving). A group is kept only
    when every frame has its tag."""
    out: dict[str, npt.NDArray[np.str_]] = {}
    if not tags:
        return out
    #: group -> (the tag it is read from, how)
    readers: dict[str, tuple[str, Callable[[Any], str]]] = {
        "lighting": ("lighting", str),
        "weather": ("weather", str),
        "glare": ("glare", lambda v: "glare" if v else "no glare"),
        "motion": ("ego_speed", lambda v: "stopped" if _speed(v) < STOPPED_SPEED else "moving"),
    }
    for group in CONDITION_GROUPS:
        tag, read = readers[group]
        if all(tag in t for t in tags):
            out[group] = np.array([read(t[tag]) for t in tags])
    return out


def _speed(value: Any) -> float:
    """A frame's ``ego_speed`` tag as a number (an InputError when it is not one)."""
    try:
        return float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(
            f"frame tag ego_speed must be a number (m/s), got {shown(value)}"
        ) from None


def _concat_ragged(parts: Seq[_Ragged]) -> _Ragged:
    shifts = _offsets([int(p.offsets[-1]) for p in parts])
    offsets = np.concatenate(
        [shifts[:1]] + [p.offsets[1:] + b for p, b in zip(parts, shifts[:-1], strict=True)]
    )
    return _Ragged(
        offsets, {k: np.concatenate([p.fields[k] for p in parts]) for k in parts[0].fields}
    )


def _offsets(lengths: list[int]) -> npt.NDArray[np.int64]:
    return np.concatenate(([0], np.cumsum(lengths, dtype=np.int64))).astype(np.int64)


def _pack(items: Seq[Any], fields: Mapping[str, tuple[str, Any, tuple[int, ...]]]) -> _Ragged:
    """Concatenate per-frame arrays: ``fields`` maps a stored name to (attribute, dtype, row shape)."""
    return _Ragged(
        _offsets([len(it) for it in items]),
        {
            name: np.concatenate([getattr(it, attr) for it in items])
            .reshape(-1, *shape)
            .astype(dtype)
            if items
            else np.zeros((0, *shape), dtype)
            for name, (attr, dtype, shape) in fields.items()
        },
    )


def _pack_gt(gts: Seq[GroundTruth]) -> _Ragged:
    return _pack(
        gts,
        {
            "xyxy": ("xyxy", np.float32, (4,)),
            "labels": ("labels", np.int64, ()),
            "ignore": ("ignore", np.bool_, ()),
            "track": ("track_ids", np.int64, ()),
        },
    )


def _pack_dets(dets: Seq[Detections]) -> _Ragged:
    return _pack(
        dets,
        {
            "xyxy": ("xyxy", np.float32, (4,)),
            "scores": ("scores", np.float32, ()),
            "labels": ("labels", np.int64, ()),
        },
    )
