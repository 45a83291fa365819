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
per-condition reports (:mod:`edge_buffet.regime`).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.classes import ClassList
from edge_buffet.data.types import Dataset, PredictionSet
from edge_buffet.detections import Detections, GroundTruth
from edge_buffet.errors import InputError, suggest
from edge_buffet.fileio import atomic_write
from edge_buffet.metrics import (
    PAPER_SETTINGS,
    IouSetting,
    dataset_ap_settings,
    frame_ap_settings,
    iou_thresholds,
)

FORMAT = "edge-buffet-table"
VERSION = 1
OBS_SIZE = 84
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
            conditions=frame_conditions([f.tags for f in frames]),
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
        """Read a table written by :meth:`save`."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"prediction table not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{path} is not a prediction table (.npz): {exc}") from None
        try:
            meta = json.loads(bytes(data.pop("meta")).decode())
        except (KeyError, ValueError):
            raise InputError(
                f"{path} is not a prediction table: no readable 'meta' entry"
            ) from None
        if meta.get("format") != FORMAT:
            raise InputError(
                f"{path} is not an edge-buffet prediction table (format {meta.get('format')!r})"
            )
        if int(meta.get("version", 0)) > VERSION:
            raise InputError(
                f"{path} has table format version {meta['version']}; this edge-buffet reads up to {VERSION}"
            )
        try:
            detectors = tuple(DetectorInfo(**d) for d in meta["detectors"])
            table = cls(
                classes=ClassList.from_json(meta["classes"]),
                sequences=tuple(SequenceInfo(**s) for s in meta["sequences"]),
                detectors=detectors,
                settings=tuple(s["name"] for s in meta["settings"]),
                thresholds=tuple(np.asarray(s["thresholds"], np.float64) for s in meta["settings"]),
                frame_index=data["frame_index"],
                timestamp=data["timestamp"],
                mean_pixel=data["mean_pixel"],
                obs_index=data["obs_index"],
                obs=data["obs"],
                gt_rows=_Ragged(
                    data["gt_offsets"],
                    {k: data[f"gt_{k}"] for k in ("xyxy", "labels", "ignore", "track")},
                ),
                pred_rows=tuple(
                    _Ragged(
                        data[f"pred{i}_offsets"],
                        {k: data[f"pred{i}_{k}"] for k in ("xyxy", "scores", "labels")},
                    )
                    for i in range(len(detectors))
                ),
                ap_cache=data["ap"],
                empty_ap=data["empty_ap"],
                meta={k: meta[k] for k in ("source", "built") if k in meta},
                conditions={k[5:]: data[k] for k in data if k.startswith("cond_")},
            )
        except (KeyError, TypeError) as exc:
            raise InputError(
                f"{path}: prediction table is missing or has malformed entry {exc}"
            ) from None
        table._check(path)
        return table

    def _check(self, path: Path) -> None:
        n = self.num_frames
        if sum(s.length for s in self.sequences) != n:
            raise InputError(f"{path}: sequence lengths do not add up to the {n} frames")
        shapes_ok = (
            self.ap_cache.shape[:3] == (len(self.settings), len(self.detectors), n)
            and self.empty_ap.shape == (n,)
            and self.gt_rows.offsets.shape == (n + 1,)
            and all(r.offsets.shape == (n + 1,) for r in self.pred_rows)
            and all(v.shape == (n,) for v in self.conditions.values())
        )
        if not shapes_ok:
            raise InputError(f"{path}: array shapes do not match the table's {n} frames")


#: (width, height) when nothing else tells: KITTI's camera image
FALLBACK_IMAGE_SIZE = (1242.0, 375.0)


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


def observation(rgb: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The paper's state: the RGB frame downsampled to 84x84, uint8, channels first."""
    import cv2

    small = cv2.resize(rgb, (OBS_SIZE, OBS_SIZE), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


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
        "motion": ("ego_speed", lambda v: "stopped" if float(v) < STOPPED_SPEED else "moving"),
    }
    for group in CONDITION_GROUPS:
        tag, read = readers[group]
        if all(tag in t for t in tags):
            out[group] = np.array([read(t[tag]) for t in tags])
    return out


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


def build_from_kitti(
    root: str | Path,
    sequences: Iterable[str] | None = None,
    detectors: Iterable[str] | None = None,
    max_age: int = DEFAULT_MAX_AGE,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> PredictionTable:
    """A table from a KITTI tracking root and its recorded detections (all by default)."""
    from edge_buffet.data.kitti import kitti_detectors, read_kitti_detections, read_kitti_tracking

    dataset = read_kitti_tracking(root, sequences)
    names = list(detectors) if detectors is not None else kitti_detectors(root)
    if not names:
        raise InputError(f"no recorded detections under {Path(root) / 'detections'}")
    predictions = [read_kitti_detections(root, name, dataset) for name in names]
    return PredictionTable.build(dataset, predictions, max_age=max_age, progress=progress)


def parse_prediction_spec(spec: str) -> tuple[str, Path, str]:
    """``NAME=FILE[:MODALITY]`` -> (name, file, modality); modality defaults to ``rgb``."""
    name, sep, rest = spec.partition("=")
    if not sep or not name.strip() or not rest.strip():
        raise InputError(
            f"prediction {spec!r} must look like NAME=FILE.json or NAME=FILE.json:MODALITY"
        )
    path, modality = rest, "rgb"
    head, colon, tail = rest.rpartition(":")
    if colon and tail and "/" not in tail and "." not in tail:
        path, modality = head, tail
    return name.strip(), Path(path), modality


def build_from_coco(
    gt: str | Path,
    predictions: Iterable[str],
    image_root: str | Path | None = None,
    max_age: int = DEFAULT_MAX_AGE,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> PredictionTable:
    """A table from a COCO-style video JSON and one COCO results file per detector.

    ``predictions`` are ``NAME=FILE[:MODALITY]`` specifications.
    """
    from edge_buffet.data.coco import read_coco_dataset, read_coco_results

    dataset = read_coco_dataset(gt, image_root)
    sets = []
    for spec in predictions:
        name, path, modality = parse_prediction_spec(spec)
        sets.append(read_coco_results(path, dataset, name, modality))
    return PredictionTable.build(dataset, sets, max_age=max_age, progress=progress)


def build_from_portfolio(
    portfolio: str | Path,
    data: str | Path,
    splits: Iterable[str] | None = None,
    work_dir: str | Path | None = None,
    max_age: int = DEFAULT_MAX_AGE,
    providers: Seq[str] = ("cpu",),
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> PredictionTable:
    """A table by running every detector of a portfolio on every frame of a data set.

    ``splits`` keeps only sequences whose frames carry one of these ``split`` tags.
    Finished sequences are kept in ``work_dir`` (one ``.npz`` per sequence), so an
    interrupted build resumes where it stopped.
    """
    from edge_buffet.data.coco import read_coco_dataset
    from edge_buffet.data.types import Dataset as _Dataset
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.portfolio import load_portfolio

    spec = load_portfolio(portfolio)
    path = Path(data)
    dataset = read_coco_dataset(path / "annotations.json" if path.is_dir() else path)
    seqs = list(dataset.sequences)
    if splits is not None:
        wanted = set(splits)
        seqs = [s for s in seqs if s.frames and s.frames[0].tags.get("split") in wanted]
        if not seqs:
            raise InputError(f"{path}: no sequence has split {', '.join(sorted(wanted))}")
    detectors = build_portfolio(spec, providers=providers)
    names = [d.name for d in detectors]
    buffet = _buffet_digest(spec)
    work = Path(work_dir) if work_dir is not None else None
    if work is not None:
        work.mkdir(parents=True, exist_ok=True)
    per_det: list[dict[str, tuple[Detections, ...]]] = [{} for _ in detectors]
    wrap = progress or (lambda it, total, desc: it)
    for seq in seqs:
        digest = _sequence_digest(seq, buffet)
        cached = _load_partial(work, seq.name, names, len(seq), digest)
        if cached is None:
            rows: list[list[Detections]] = [[] for _ in detectors]
            for frame in wrap(seq.frames, len(seq), f"{seq.name}"):
                for k, det in enumerate(detectors):
                    rows[k].append(det.detect(frame))
            cached = [tuple(r) for r in rows]
            _save_partial(work, seq.name, names, cached, digest)
        for k in range(len(detectors)):
            per_det[k][seq.name] = cached[k]
    subset = _Dataset(dataset.classes, tuple(seqs), dataset.source)
    sets = [PredictionSet(d.name, d.modality, per_det[k]) for k, d in enumerate(detectors)]
    return PredictionTable.build(
        subset, sets, max_age=max_age, progress=progress, source=f"portfolio:{portfolio}"
    )


def _buffet_digest(spec: Any) -> str:
    """What the detectors' outputs depend on: each spec and its model file's bytes."""
    h = hashlib.sha256()
    for d in spec.detectors:
        h.update(json.dumps([d.name, d.modality, d.kind, dict(d.options)], sort_keys=True).encode())
        if d.model is not None and Path(d.model).is_file():
            h.update(hashlib.sha256(Path(d.model).read_bytes()).digest())
    return h.hexdigest()


def _sequence_digest(seq: Any, buffet: str) -> str:
    """The buffet's digest and every image file of the sequence (path, size, mtime): a
    partial result is reused only for the same models on the same files."""
    h = hashlib.sha256(buffet.encode())
    for f in seq.frames:
        for m, p in sorted(f.image_paths.items()):
            st = Path(p).stat() if Path(p).is_file() else None
            h.update(json.dumps([m, str(p), st and st.st_size, st and st.st_mtime_ns]).encode())
    return h.hexdigest()


def _partial_path(work: Path, seq: str) -> Path:
    return work / f"{seq}.npz"


def _save_partial(
    work: Path | None,
    seq: str,
    names: list[str],
    preds: list[tuple[Detections, ...]],
    digest: str,
) -> None:
    if work is None:
        return
    arrays: dict[str, np.ndarray] = {
        "names": np.frombuffer(json.dumps(names).encode(), np.uint8),
        "digest": np.frombuffer(digest.encode(), np.uint8),
    }
    for k, p in enumerate(preds):
        rows = _pack_dets(list(p))
        arrays[f"d{k}_offsets"] = rows.offsets
        arrays.update({f"d{k}_{f}": v for f, v in rows.fields.items()})
    with atomic_write(_partial_path(work, seq), "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]


def _load_partial(
    work: Path | None, seq: str, names: list[str], n: int, digest: str
) -> list[tuple[Detections, ...]] | None:
    if work is None or not _partial_path(work, seq).is_file():
        return None
    with np.load(_partial_path(work, seq), allow_pickle=False) as z:
        if json.loads(bytes(z["names"]).decode()) != names:
            return None  # made with another portfolio: run again
        if "digest" not in z or bytes(z["digest"]).decode() != digest:
            return None  # other model files or other frames under the same names: run again
        out = []
        for k in range(len(names)):
            rows = _Ragged(
                z[f"d{k}_offsets"], {f: z[f"d{k}_{f}"] for f in ("xyxy", "scores", "labels")}
            )
            if rows.offsets.size != n + 1:
                return None
            out.append(
                tuple(Detections(**{f: v for f, v in rows.rows(i).items()}) for i in range(n))
            )
    return out
