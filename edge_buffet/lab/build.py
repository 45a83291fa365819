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
    engine: Any = None,
) -> PredictionTable:
    """A table from a KITTI tracking root and its recorded detections (all by default).
    ``engine``: a :class:`~edge_buffet.lab.scale.RayEngine` computes the table in shards
    (None: here)."""
    from edge_buffet.data.kitti import kitti_detectors, read_kitti_detections, read_kitti_tracking

    dataset = read_kitti_tracking(root, sequences)
    names = list(detectors) if detectors is not None else kitti_detectors(root)
    if not names:
        raise InputError(f"no recorded detections under {Path(root) / 'detections'}")
    predictions = [read_kitti_detections(root, name, dataset) for name in names]
    return _table(engine, dataset, predictions, max_age, progress)


def _table(
    engine: Any,
    dataset: Any,
    predictions: Seq[PredictionSet],
    max_age: int,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
    source: str = "",
) -> PredictionTable:
    """:meth:`PredictionTable.build` here (``engine`` None) or by the engine, in shards."""
    if engine is None:
        return PredictionTable.build(
            dataset, predictions, max_age=max_age, progress=progress, source=source
        )
    return engine.table(dataset, predictions, max_age=max_age, progress=progress, source=source)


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
    engine: Any = None,
) -> PredictionTable:
    """A table from a COCO-style video JSON and one COCO results file per detector.

    ``predictions`` are ``NAME=FILE[:MODALITY]`` specifications; ``engine`` as for
    :func:`build_from_kitti`.
    """
    from edge_buffet.data.coco import read_coco_dataset, read_coco_results

    dataset = read_coco_dataset(gt, image_root)
    sets = []
    for spec in predictions:
        name, path, modality = parse_prediction_spec(spec)
        sets.append(read_coco_results(path, dataset, name, modality))
    return _table(engine, dataset, sets, max_age, progress)


def build_from_portfolio(
    portfolio: str | Path,
    data: str | Path,
    splits: Iterable[str] | None = None,
    work_dir: str | Path | None = None,
    max_age: int = DEFAULT_MAX_AGE,
    providers: Seq[str] = ("cpu",),
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
    engine: Any = None,
    sequences: Iterable[str] | None = None,
) -> PredictionTable:
    """A table by running every detector of a portfolio on every frame of a data set.

    ``splits`` keeps only sequences whose frames carry one of these ``split`` tags, and
    ``sequences`` only those named (in the data set's order).
    Finished sequences are kept in ``work_dir`` (one ``.npz`` per sequence; an engine's
    after each of its passes), so an interrupted build resumes where it stopped. ``engine``: a
    :class:`~edge_buffet.lab.scale.RayEngine` runs the detectors and computes the table on
    a Ray cluster, the same table (None: here, one frame at a time).
    """
    from edge_buffet.data.types import Dataset as _Dataset
    from edge_buffet.detectors import build_portfolio

    spec, dataset, seqs = portfolio_sequences(portfolio, data, splits, sequences)
    detectors = build_portfolio(spec, providers=providers)  # checked here, before any run
    names, modalities = [d.name for d in detectors], [d.modality for d in detectors]
    buffet = _buffet_digest(spec)
    work = Path(work_dir) if work_dir is not None else None
    if work is not None:
        work.mkdir(parents=True, exist_ok=True)
    digests = [_sequence_digest(seq, buffet) for seq in seqs]
    done = [
        _load_partial(work, s.name, names, len(s), h) for s, h in zip(seqs, digests, strict=True)
    ]
    todo = [i for i, c in enumerate(done) if c is None]
    runs: Iterable[list[tuple[Detections, ...]]]
    if engine is not None:
        del detectors  # the engine makes its own, on the cluster
        # a pass at a time, each pass's sequences kept before the next one starts
        step = max(1, int(engine.sequences_per_pass))
        runs = (
            preds
            for c in range(0, len(todo), step)
            for preds in engine.predict(
                spec, providers, [seqs[i] for i in todo[c : c + step]], progress
            )
        )
    else:
        runs = (_run_sequence(detectors, seqs[i], progress) for i in todo)
    for i, preds in zip(todo, runs, strict=True):
        _save_partial(work, seqs[i].name, names, preds, digests[i])
        done[i] = preds
    sets = [
        PredictionSet(name, modality, {s.name: c[k] for s, c in zip(seqs, done, strict=True) if c})
        for k, (name, modality) in enumerate(zip(names, modalities, strict=True))
    ]
    subset = _Dataset(dataset.classes, tuple(seqs), dataset.source)
    return _table(engine, subset, sets, max_age, progress, source=f"portfolio:{portfolio}")


def portfolio_sequences(
    portfolio: str | Path,
    data: str | Path,
    splits: Iterable[str] | None,
    sequences: Iterable[str] | None = None,
) -> tuple[Any, Any, list[Any]]:
    """The portfolio spec, the data set and its sequences of ``splits`` named in
    ``sequences`` (names or prefixes ending in ``*``; all: None); one that matches none
    is an :class:`InputError`."""
    from edge_buffet.data.coco import read_coco_dataset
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
    if sequences is not None:  # names, or prefixes ending in * (as evaluate and train take)
        from edge_buffet.lab.learn import match_sequences

        where = f" with split {', '.join(sorted(set(splits)))}" if splits else ""
        keep = set(match_sequences([s.name for s in seqs], sequences, f"{path}: ", where))
        seqs = [s for s in seqs if s.name in keep]
    return spec, dataset, seqs


def _run_sequence(
    detectors: Seq[Any],
    seq: Any,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
) -> list[tuple[Detections, ...]]:
    """Every detector on every frame of ``seq``, here: one tuple per detector."""
    wrap = progress or (lambda it, total, desc: it)
    rows: list[list[Detections]] = [[] for _ in detectors]
    for frame in wrap(seq.frames, len(seq), f"{seq.name}"):
        for k, det in enumerate(detectors):
            rows[k].append(det.detect(frame))
    return [tuple(r) for r in rows]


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
    engine: str = "local",
    address: str | None = None,
    workers: int | None = None,
) -> PredictionTable:
    """``table build``: from recorded outputs (``source`` ``kitti``: a KITTI tracking
    ``root``; ``coco``: ground truth ``gt`` and ``pred`` NAME=FILE results) or by running
    a ``portfolio`` on ``data`` (its finished sequences kept in ``OUT.parts/``, so an
    interrupted build goes on); exactly one of ``source`` and ``portfolio``. ``engine``
    ``ray`` builds the same table on a Ray cluster (``address``: an existing one, else a
    local one; ``workers``: detector actors, default one per CPU). Returns the table (the
    caller saves it to ``out``)."""
    pred = list(pred or ())
    _check_sources(source, portfolio, data, root, gt, pred)  # before a cluster starts
    if engine != "ray" and (address is not None or workers is not None):
        raise InputError("table build: --address and --workers need --engine ray")
    args = (out, source, portfolio, data, splits, root, sequences, detectors, gt, pred)
    if engine == "ray":
        from edge_buffet.lab.scale import RayEngine

        with RayEngine(address, workers) as ray_engine:
            return _build(*args, image_root, max_age, progress, ray_engine)
    return _build(*args, image_root, max_age, progress, None)


def _build(
    out: Path,
    source: str | None,
    portfolio: str | Path | None,
    data: str | Path | None,
    splits: Iterable[str] | None,
    root: str | Path | None,
    sequences: Iterable[str] | None,
    detectors: Iterable[str] | None,
    gt: str | Path | None,
    pred: Iterable[str],
    image_root: str | Path | None,
    max_age: int,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
    engine: Any,
) -> PredictionTable:
    """:func:`build_table` with its engine made (None: local), its sources checked."""
    if portfolio is not None:
        assert data is not None
        work = out.with_name(out.name + ".parts")
        if detectors is not None:
            raise InputError(
                "table build --portfolio runs every detector of the portfolio: "
                "--detectors is for recorded outputs (write a portfolio of just those)"
            )
        return build_from_portfolio(
            portfolio,
            data,
            splits,
            work,
            max_age,
            progress=progress,
            engine=engine,
            sequences=sequences,
        )
    if source == "kitti":
        assert root is not None
        return build_from_kitti(root, sequences, detectors, max_age, progress, engine)
    assert gt is not None
    return build_from_coco(gt, list(pred), image_root, max_age, progress, engine)


def _check_sources(
    source: str | None,
    portfolio: str | Path | None,
    data: str | Path | None,
    root: str | Path | None,
    gt: str | Path | None,
    pred: list[str],
) -> None:
    """Exactly one of ``source`` and ``portfolio``, with the inputs it needs."""
    if (source is None) == (portfolio is None):
        raise InputError("table build needs either --from kitti|coco or --portfolio FILE")
    if portfolio is not None and data is None:
        raise InputError(
            "table build --portfolio needs --data DIR (a data folder or COCO-style JSON)"
        )
    if source == "kitti" and root is None:
        raise InputError("table build --from kitti needs --root DIR (a KITTI tracking folder)")
    if source == "coco" and (gt is None or not pred):
        raise InputError(
            "table build --from coco needs --gt FILE.json and at least one --pred NAME=FILE.json"
        )
