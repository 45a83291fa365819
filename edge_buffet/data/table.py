"""Prediction tables: every detector's prediction on every frame, with an AP cache.

The paper trains its agent on "a lookup table" of detector predictions (§III-B) so that
the environment only reads predictions and scores; this table also caches the scores.
A :class:`PredictionTable` holds, for a set of sequences:

* the ground truth and each detector's prediction on every frame (ragged arrays:
  one flat array of boxes plus per-frame offsets);
* per-frame image statistics (mean pixel value, for the lighting heuristic; sharpness, for
  the ``sharp`` decision-state feature) and the 84x84 RGB observation of each frame that
  has an image;
* ``ap[s, d, g, a]``: the per-frame AP (IoU setting ``s``) of detector ``d``'s
  prediction *made on frame g* when it is scored on frame ``g + a`` of the same sequence,
  for ages ``a = 0..max_age``. Age 0 is the fresh prediction; older ages are what a frame
  gets while a slow detector blocks (the prediction is held). NaN past a sequence's end.
  :meth:`PredictionTable.ap` computes (and remembers) ages beyond ``max_age`` on demand.

The file format is :mod:`edge_buffet.data.tablefile`; :func:`edge_buffet.data.merge.merge`
joins tables.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable, Iterable, Mapping
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.errors import InputError, shown, suggest
from edge_buffet.core.metrics import (
    PAPER_SETTINGS,
    IouSetting,
    dataset_ap_settings,
    frame_ap_settings,
    iou_thresholds,
)
from edge_buffet.data import tablefile
from edge_buffet.data.ragged import GT_FIELDS, PRED_FIELDS, Ragged, pack_dets, pack_gt
from edge_buffet.data.types import (
    FALLBACK_IMAGE_SIZE,
    OBS_SIZE,
    Dataset,
    DetectorInfo,
    Frame,
    PredictionSet,
    SequenceInfo,
    observation,
    sharpness,
)

DEFAULT_MAX_AGE = 15
F32 = npt.NDArray[np.float32]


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
    #: each frame's :func:`~edge_buffet.data.types.sharpness` (NaN: no RGB image, or a
    #: table file written before it was kept)
    sharpness: npt.NDArray[np.float32]
    obs_index: npt.NDArray[np.int64]
    obs: npt.NDArray[np.uint8]
    gt_rows: Ragged
    pred_rows: tuple[Ragged, ...]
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

        mean_pixel, sharp, obs_index, obs = _image_stats(frames, images, wrap)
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
            sharpness=sharp,
            obs_index=obs_index,
            obs=obs,
            gt_rows=pack_gt(gts),
            pred_rows=tuple(pack_dets(p) for p in preds),
            ap_cache=np.full((len(settings), len(predictions), n, max_age + 1), np.nan),
            empty_ap=np.array([1.0 if g.num_evaluated == 0 else 0.0 for g in gts]),
            meta={
                "source": source or dataset.source,
                "built": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            },
            conditions=conditions,
        )
        table._fill_ap_cache(gts, preds, wrap)
        return table

    def _fill_ap_cache(
        self,
        gts: list[GroundTruth],
        preds: list[list[Detections]],
        wrap: Callable[[Iterable[Any], int, str], Iterable[Any]],
    ) -> None:
        """Score every detector's prediction of every frame at every age up to ``max_age``
        (NaN where the age runs past the sequence's end)."""
        n = self.num_frames
        ends = np.array([s.start + s.length for s in self.sequences], np.int64)[
            self.sequence_of_rows()
        ]
        jobs = [(d, a) for d in range(len(preds)) for a in range(self.max_age + 1)]
        for d, a in wrap(jobs, len(jobs), "AP cache"):
            g = np.flatnonzero(np.arange(n) + a < ends)
            if g.size == 0:
                continue
            self.ap_cache[:, d, g, a] = frame_ap_settings(
                [gts[i + a] for i in g], [preds[d][i] for i in g], list(self.thresholds)
            )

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

    def require_sharpness(self, rows: npt.ArrayLike, reader: str, whose: str) -> None:
        """A one-line :class:`InputError` unless every frame of ``rows`` has its sharpness
        (a table written before it was kept has NaN): ``reader`` says who reads the 'sharp'
        feature ("observation X reads 'sharp'"), ``whose`` names this table."""
        if not np.isfinite(self.sharpness[np.asarray(rows)]).all():
            raise InputError(
                f"{reader}, and {whose} has no sharpness for its frames (written before it "
                "was kept): rebuild it with table build"
            )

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
        """Write the table to one ``.npz`` file, atomically (:func:`edge_buffet.data.tablefile.write`)."""
        tablefile.write(path, *self.contents())

    def contents(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """What :meth:`save` writes: the metadata and every array, by file name."""
        meta = {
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
            "frame_index": self.frame_index,
            "timestamp": self.timestamp,
            "mean_pixel": self.mean_pixel,
            "sharpness": self.sharpness,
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
        return meta, arrays

    @classmethod
    def load(cls, path: str | Path) -> PredictionTable:
        """Read a table written by :meth:`save`. Everything is checked
        (:func:`edge_buffet.data.tablefile.read`): a file that is not a table, a damaged or
        foreign one, is a one-line :class:`InputError` naming it, never another exception,
        and memory is bounded by what the file really holds."""
        meta, data = tablefile.read(Path(path))

        def rows(prefix: str, fields: Seq[str]) -> Ragged:
            return Ragged(data[f"{prefix}_offsets"], {k: data[f"{prefix}_{k}"] for k in fields})

        return cls(
            classes=meta["classes"],
            sequences=meta["sequences"],
            detectors=meta["detectors"],
            settings=tuple(name for name, _ in meta["settings"]),
            thresholds=tuple(thr for _, thr in meta["settings"]),
            frame_index=data["frame_index"],
            timestamp=data["timestamp"],
            mean_pixel=data["mean_pixel"],
            sharpness=data["sharpness"],
            obs_index=data["obs_index"],
            obs=data["obs"],
            gt_rows=rows("gt", GT_FIELDS),
            pred_rows=tuple(rows(f"pred{i}", PRED_FIELDS) for i in range(len(meta["detectors"]))),
            ap_cache=data["ap"],
            empty_ap=data["empty_ap"],
            meta={k: meta[k] for k in ("source", "built") if k in meta},
            conditions={k[5:]: data[k] for k in data if k.startswith("cond_")},
        )


def _image_stats(
    frames: Seq[Frame], images: bool, wrap: Callable[[Iterable[Any], int, str], Iterable[Any]]
) -> tuple[F32, F32, npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
    """The mean pixel value, sharpness, observation row (-1: none) and 84x84 observations
    of the frames, from the RGB image of each frame that has one (``images``: else none)."""
    n = len(frames)
    mean_pixel = np.full(n, np.nan, np.float32)
    sharp = np.full(n, np.nan, np.float32)
    obs_index = np.full(n, -1, np.int64)
    obs_list: list[np.ndarray] = []
    for i, f in wrap(enumerate(frames), n, "images") if images else ():
        if f.has_image("rgb"):
            img = f.image("rgb")
            mean_pixel[i] = float(img.mean())
            sharp[i] = sharpness(img)
            obs_index[i] = len(obs_list)
            obs_list.append(observation(img))
    obs = np.stack(obs_list) if obs_list else np.zeros((0, 3, OBS_SIZE, OBS_SIZE), np.uint8)
    return mean_pixel, sharp, obs_index, obs


def differences(a: PredictionTable, b: PredictionTable, ignore: Seq[str] = ("built",)) -> list[str]:
    """Where two tables differ, as they would be saved: every array (name, dtype, shape,
    bytes: NaN is equal to NaN only bit for bit) and every metadata entry but ``ignore``
    (the build time). Empty: the same table."""
    import json

    (meta_a, arr_a), (meta_b, arr_b) = a.contents(), b.contents()
    out = [f"array {k} only in one table" for k in sorted(set(arr_a) ^ set(arr_b))]
    for k in sorted(set(arr_a) & set(arr_b)):
        x, y = np.asarray(arr_a[k]), np.asarray(arr_b[k])
        if x.dtype != y.dtype or x.shape != y.shape:
            out.append(f"array {k}: {x.dtype}{list(x.shape)} vs {y.dtype}{list(y.shape)}")
        elif x.tobytes() != y.tobytes():
            out.append(f"array {k}: values differ")
    for k in sorted((set(meta_a) | set(meta_b)) - set(ignore)):
        if json.dumps(meta_a.get(k), sort_keys=True) != json.dumps(meta_b.get(k), sort_keys=True):
            out.append(f"metadata {k}: {meta_a.get(k)!r} vs {meta_b.get(k)!r}")
    return out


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
