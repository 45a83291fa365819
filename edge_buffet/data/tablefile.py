"""The prediction table's file: one ``.npz``, read without pickle and checked entry by entry.

File format (``.npz``, uncompressed, loaded without pickle): ``meta`` is UTF-8 JSON
(format name and version, classes, sequences with frame counts and fps, detectors with
modality, IoU settings and their thresholds, ``max_age``, source and build time); the
arrays are ``frame_index``, ``timestamp``, ``mean_pixel``, ``sharpness`` (optional: NaN
where a file written before it lacks it), ``obs_index`` (row of ``obs``
or -1), ``obs`` (K, 3, 84, 84) uint8, ``gt_offsets``/``gt_xyxy``/``gt_labels``/
``gt_ignore``/``gt_track``, per detector ``pred{i}_offsets``/``_xyxy``/``_scores``/
``_labels``, ``ap`` (S, D, F, max_age + 1) float64 and ``empty_ap`` (F,); and, where the
data tags its frames, ``cond_<group>`` (F,) unicode: each frame's condition in a group
(``lighting``, ``weather``, ``glare``, ``motion``; see :func:`edge_buffet.data.table.frame_conditions`), for
per-condition reports (:mod:`edge_buffet.lab.regime`).

:func:`read` returns a file's ``meta`` (parsed by :func:`parse_meta` with the
:class:`~edge_buffet.core.schema.Reader` every input format uses) and its arrays, each
checked for dtype kind, shape and range (:func:`check_array`); anything wrong is a one-line
:class:`InputError` naming the file and the entry, and memory stays bounded by what the
file really holds (:func:`read_npz`). :func:`write` writes one atomically.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import ANY_CLASS
from edge_buffet.core.errors import InputError, shown
from edge_buffet.core.fileio import atomic_write
from edge_buffet.core.schema import Reader, finite_number, whole_number
from edge_buffet.data.ragged import GT_FIELDS, PRED_FIELDS
from edge_buffet.data.types import OBS_SIZE, DetectorInfo, SequenceInfo

FORMAT = "edge-buffet-table"
VERSION = 1
#: dtype kinds an array may have for each kind it is read as ("i": any integer)
_KINDS = {"i": "iu", "f": "fiu", "u": "u", "b": "b", "U": "U"}
_F32_MAX = float(np.finfo(np.float32).max)


def write(path: str | Path, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    """Write a table's ``meta`` (format and version added) and arrays, atomically."""
    doc = {"format": FORMAT, "version": VERSION, **meta}
    entries = {"meta": np.frombuffer(json.dumps(doc).encode(), np.uint8), **arrays}
    with atomic_write(path, "wb") as fh:
        np.savez(fh, **entries)  # type: ignore[arg-type]


def read(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A table file's parsed ``meta`` and its arrays, every one checked (:func:`check_arrays`)."""
    if not path.is_file():
        raise InputError(f"prediction table not found: {path}")
    data = read_npz(path)
    if "meta" not in data:
        raise InputError(f"{path} is not a prediction table: no readable 'meta' entry")
    meta = parse_meta(path, data.pop("meta"))
    n_det = len(meta["detectors"])
    names = [
        "frame_index",
        "timestamp",
        "mean_pixel",
        "obs_index",
        "obs",
        "gt_offsets",
        *(f"gt_{k}" for k in GT_FIELDS),
        "ap",
        "empty_ap",
        *(f"pred{i}_{k}" for i in range(n_det) for k in ("offsets", *PRED_FIELDS)),
    ]
    missing = [k for k in names if k not in data]
    if missing:
        raise InputError(f"{path}: prediction table is missing entry {missing[0]!r}")
    return meta, check_arrays(path, meta, data)


def memory_limit() -> int:
    """The most bytes a table's arrays may claim in all: half this machine's physical
    memory (a zip bomb, a few KB of deflated zeros claiming gigabytes, is refused before
    it is inflated; a real table that big would not fit anyway)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows): 8 GiB
        return 8 * 2**30


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file, read without pickle. Before any array is made, each
    entry's header is read and must claim exactly the bytes the entry holds, and all entries
    together must claim at most :func:`memory_limit` bytes: a header claiming 10**12
    elements, or a zip bomb, is an error, not an allocation."""
    import zipfile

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
                out[key] = _entry(archive, info, key, bad)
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


def _entry(archive: Any, info: Any, key: str, bad: Callable[[object], InputError]) -> np.ndarray:
    """One ``.npy`` entry of an archive, once its header claims exactly the bytes it holds
    and no Python objects."""
    from numpy.lib import format as npy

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
        return npy.read_array(fh, allow_pickle=False)


def parse_meta(path: Path, raw: np.ndarray) -> dict[str, Any]:
    """The ``meta`` entry: UTF-8 JSON, checked key by key (classes, sequences, detectors,
    IoU settings) and turned into the table's objects."""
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
    r = Reader(path, "prediction table meta", json=True)
    version = meta.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise r.fail("", f"version must be a whole number, got {shown(version)}")
    if version > VERSION:
        raise InputError(
            f"{path} has table format version {version}; this edge-buffet reads up to {VERSION}"
        )
    try:
        classes = ClassList.from_json(_records(r, meta, "classes"))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise r.fail("", f"classes: {exc}") from None
    out = {k: meta[k] for k in ("source", "built") if isinstance(meta.get(k), str)}
    out.update(
        classes=classes,
        sequences=_sequences(r, _records(r, meta, "sequences")),
        detectors=_detectors(r, _records(r, meta, "detectors")),
        settings=_settings(r, _records(r, meta, "settings")),
    )
    return out


def _records(r: Reader, meta: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
    items = meta.get(key)
    if not isinstance(items, list) or not all(isinstance(it, dict) for it in items):
        raise r.fail("", f"{key} must be a list of objects, got {shown(items)}")
    return items


def _sequences(r: Reader, items: list[dict[str, Any]]) -> tuple[SequenceInfo, ...]:
    """Each sequence's name, fps, rows (the one before it ends where it starts) and size."""
    seqs: list[SequenceInfo] = []
    start = 0
    for i, s in enumerate(items):
        where = f"sequences[{i}]"
        r.mapping(s, where, ("name", "fps", "start", "length", "width", "height"))
        name: Any = s.get("name")
        fps: Any = s.get("fps")
        length: Any = s.get("length")
        if not isinstance(name, str) or not name:
            raise r.fail(where, f"name must be text, got {shown(name)}")
        if not finite_number(fps) or not fps > 0:
            raise r.fail(where, f"fps must be a positive number, got {shown(fps)}")
        if not whole_number(length, 0, 2**62) or s.get("start") != start:
            raise r.fail(
                where,
                f"start {shown(s.get('start'))} and length {shown(length)} must be whole "
                f"numbers, the sequence starting where the one before ends ({start})",
            )
        for key in ("width", "height"):
            if s.get(key) is not None and not whole_number(s[key], 1, 2**31):
                raise r.fail(where, f"{key} must be a positive whole number, got {shown(s[key])}")
        seqs.append(SequenceInfo(name, float(fps), start, length, s.get("width"), s.get("height")))
        start += length
    if len({s.name for s in seqs}) != len(seqs):
        raise r.fail("", "two sequences have the same name")
    return tuple(seqs)


def _detectors(r: Reader, items: list[dict[str, Any]]) -> tuple[DetectorInfo, ...]:
    dets: list[DetectorInfo] = []
    for i, d in enumerate(items):
        if set(d) != {"name", "modality"} or not all(
            isinstance(d[k], str) and d[k] for k in ("name", "modality")
        ):
            raise r.fail("", f"detectors[{i}] must be {{name, modality}} (text), got {shown(d)}")
        dets.append(DetectorInfo(d["name"], d["modality"]))
    if not dets or len({d.name for d in dets}) != len(dets):
        raise r.fail("", "detectors must be a non-empty list of unique names")
    return tuple(dets)


def _settings(r: Reader, items: list[dict[str, Any]]) -> list[tuple[str, npt.NDArray[np.float64]]]:
    settings: list[tuple[str, npt.NDArray[np.float64]]] = []
    for i, st in enumerate(items):
        thr = st.get("thresholds")
        if (
            not isinstance(st.get("name"), str)
            or not isinstance(thr, list)
            or not thr
            or not all(finite_number(t) and 0 <= t <= 1 for t in thr)
        ):
            raise r.fail(
                "",
                f"settings[{i}] must be {{name, thresholds: IoU values in [0, 1]}}, got {shown(st)}",
            )
        settings.append((st["name"], np.asarray(thr, np.float64)))
    if not settings:
        raise r.fail("", "settings must name at least one IoU setting")
    return settings


def check_arrays(
    path: Path, meta: Mapping[str, Any], data: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Every array of a table file: its dtype kind, shape and values, cast to its stored
    dtype (the one place a table file's arrays are validated)."""

    def fail(what: str) -> InputError:
        return InputError(f"{path}: {what}")

    n = int(data["frame_index"].size)
    if data["frame_index"].ndim != 1:
        raise fail(f"entry 'frame_index' must be 1-d, got shape {list(data['frame_index'].shape)}")
    if sum(s.length for s in meta["sequences"]) != n:
        raise fail(f"sequence lengths do not add up to the {n} frames")
    out = dict(data)
    out["frame_index"] = check_array(path, "frame_index", data["frame_index"], "i", (n,))
    out["timestamp"] = check_array(path, "timestamp", data["timestamp"], "f", (n,))
    out["mean_pixel"] = check_array(path, "mean_pixel", data["mean_pixel"], "f", (n,), np.float32)
    if "sharpness" in data:  # tables written before it have none: the feature is unavailable
        out["sharpness"] = check_array(
            path, "sharpness", data["sharpness"], "f", (n,), np.float32, lo=0.0
        )
    else:
        out["sharpness"] = np.full(n, np.nan, np.float32)
    out["obs"] = check_array(path, "obs", data["obs"], "u", (None, 3, OBS_SIZE, OBS_SIZE), np.uint8)
    k_obs = int(out["obs"].shape[0])
    out["obs_index"] = check_array(
        path, "obs_index", data["obs_index"], "i", (n,), lo=-1, hi=k_obs - 1
    )
    s, d = len(meta["settings"]), len(meta["detectors"])
    out["ap"] = check_array(path, "ap", data["ap"], "f", (s, d, n, None), lo=0.0, hi=1.0)
    if out["ap"].shape[3] < 1:
        raise fail("entry 'ap' has no ages (its last axis is empty)")
    out["empty_ap"] = check_array(path, "empty_ap", data["empty_ap"], "f", (n,), lo=0.0, hi=1.0)
    n_cls = len(meta["classes"])
    gt_fields = {
        "xyxy": ("f", (4,), np.float32, None, None),
        "labels": ("i", (), np.int64, ANY_CLASS, n_cls - 1),
        "ignore": ("b", (), np.bool_, None, None),
        "track": ("i", (), np.int64, None, None),
    }
    out.update(check_ragged(path, "gt", data, n, gt_fields))
    if ((out["gt_labels"] == ANY_CLASS) & ~out["gt_ignore"]).any():
        raise fail("entry 'gt_labels' has an all-class box (-1) that is not marked ignore")
    pred_fields = {
        "xyxy": ("f", (4,), np.float32, None, None),
        "scores": ("f", (), np.float32, None, None),
        "labels": ("i", (), np.int64, 0, n_cls - 1),
    }
    for i in range(d):
        out.update(check_ragged(path, f"pred{i}", data, n, pred_fields))
    for k in data:
        if k.startswith("cond_"):
            out[k] = check_array(path, k, data[k], "U", (n,))
    return out


def check_array(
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


def check_ragged(
    path: Path,
    prefix: str,
    data: Mapping[str, np.ndarray],
    n: int,
    fields: Mapping[str, tuple[str, tuple[int, ...], Any, float | None, float | None]],
) -> dict[str, np.ndarray]:
    """A ragged block (``{prefix}_offsets`` and its fields) checked: offsets (n + 1,) from 0,
    non-decreasing, ending at the fields' length; fields of their kind, shape and range;
    boxes with x1 <= x2 and y1 <= y2. Returns the checked entries by their file names."""
    offsets = check_array(path, f"{prefix}_offsets", data[f"{prefix}_offsets"], "i", (n + 1,))
    if offsets[0] != 0 or (np.diff(offsets) < 0).any():
        raise InputError(f"{path}: entry '{prefix}_offsets' must start at 0 and never decrease")
    m = int(offsets[-1])
    out = {f"{prefix}_offsets": offsets}
    for name, (kind, tail, dtype, lo, hi) in fields.items():
        key = f"{prefix}_{name}"
        out[key] = check_array(path, key, data[key], kind, (m, *tail), dtype, lo, hi, False)
    boxes = out[f"{prefix}_xyxy"]
    if ((boxes[:, 2] < boxes[:, 0]) | (boxes[:, 3] < boxes[:, 1])).any():
        raise InputError(f"{path}: entry '{prefix}_xyxy' has a box with x2 < x1 or y2 < y1")
    return out
