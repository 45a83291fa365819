"""Building prediction tables: every detector of a buffet on every frame of a data set
(recorded KITTI or COCO-style outputs, or a portfolio of detectors run here, with a
per-sequence cache so an interrupted build goes on where it stopped). The table's
storage, loading and merging are :mod:`edge_buffet.data.table`; this is the offline lab that
fills it (it imports the detectors, which the table does not)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import atomic_write
from edge_buffet.data.ragged import Ragged, pack_dets
from edge_buffet.data.table import DEFAULT_MAX_AGE, PredictionTable
from edge_buffet.data.tablefile import read_npz
from edge_buffet.data.types import PredictionSet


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
    from edge_buffet.detectors.portfolio import load_portfolio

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
        rows = pack_dets(list(p))
        arrays[f"d{k}_offsets"] = rows.offsets
        arrays.update({f"d{k}_{f}": v for f, v in rows.fields.items()})
    with atomic_write(_partial_path(work, seq), "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]


def _load_partial(
    work: Path | None, seq: str, names: list[str], n: int, digest: str
) -> list[tuple[Detections, ...]] | None:
    """A finished sequence's predictions from the work folder, or None where there are none
    to reuse: none made yet, made by another buffet or on other frames, or a file that is
    not a readable partial result (it is a cache: the sequence is run again)."""
    if work is None or not _partial_path(work, seq).is_file():
        return None
    try:
        z = read_npz(_partial_path(work, seq))
        if json.loads(z["names"].tobytes().decode()) != names:
            return None  # made with another portfolio: run again
        if "digest" not in z or z["digest"].tobytes().decode() != digest:
            return None  # other model files or other frames under the same names: run again
        out = []
        for k in range(len(names)):
            rows = Ragged(
                z[f"d{k}_offsets"], {f: z[f"d{k}_{f}"] for f in ("xyxy", "scores", "labels")}
            )
            if rows.offsets.shape != (n + 1,):
                return None
            out.append(
                tuple(Detections(**{f: v for f, v in rows.rows(i).items()}) for i in range(n))
            )
    except (KeyError, TypeError, ValueError, IndexError, RecursionError):  # InputError too
        return None
    return out


def build_table(
    out: Path,
    source: str | None = None,
    portfolio: str | Path | None = None,
    data: str | Path | None = None,
    splits: Iterable[str] | None = None,
    root: str | Path | None = None,
    sequences: Iterable[str] | None = None,
    detectors: Iterable[str] | None = None,
    gt: str | Path | None = None,
    pred: Iterable[str] = (),
    image_root: str | Path | None = None,
    max_age: int = DEFAULT_MAX_AGE,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> PredictionTable:
    """``table build``: from recorded outputs (``source`` ``kitti``: a KITTI tracking
    ``root``; ``coco``: ground truth ``gt`` and ``pred`` NAME=FILE results) or by running
    a ``portfolio`` on ``data`` (its finished sequences kept in ``OUT.parts/``, so an
    interrupted build goes on); exactly one of ``source`` and ``portfolio``. Returns the
    table (the caller saves it to ``out``)."""
    if (source is None) == (portfolio is None):
        raise InputError("table build needs either --from kitti|coco or --portfolio FILE")
    if portfolio is not None:
        if data is None:
            raise InputError(
                "table build --portfolio needs --data DIR (a data folder or COCO-style JSON)"
            )
        work = out.with_name(out.name + ".parts")
        return build_from_portfolio(portfolio, data, splits, work, max_age, progress=progress)
    if source == "kitti":
        if root is None:
            raise InputError("table build --from kitti needs --root DIR (a KITTI tracking folder)")
        return build_from_kitti(root, sequences, detectors, max_age, progress=progress)
    pred = list(pred or ())
    if gt is None or not pred:
        raise InputError(
            "table build --from coco needs --gt FILE.json and at least one --pred NAME=FILE.json"
        )
    return build_from_coco(gt, pred, image_root, max_age, progress=progress)
