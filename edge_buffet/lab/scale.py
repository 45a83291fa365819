"""``table build --engine ray``: the same prediction table as the local build, made on a
Ray cluster (the ``[scale]`` extra; Ray is imported only here, when the engine is made).

* Detectors: the frames still to run are a Ray dataset of (sequence, frame) rows, run
  through an actor pool (``map_batches``) of ``workers`` actors; each actor makes the
  portfolio's detectors once (an ONNX one: an ONNX Runtime session of ``threads`` intra-op
  threads, ``workers x threads <= CPUs``) and runs them all on its frames, so every image
  is read once. The frames' descriptions (ground truth, image paths) go to the actors as
  one Ray object; the actors read the image files themselves, so the data folder must be
  readable at the same path on every node (and edge-buffet installed there).
* Table: ground truth, image statistics, predictions and the AP cache are computed per
  sequence (a shard, one Ray task each) and joined in sequence order
  (:func:`join_shards`), array for array the table :meth:`PredictionTable.build` makes.
* Failures: a frame a detector fails on is run again, and a shard task is retried, up to
  :data:`ATTEMPTS` times in all; then a one-line :class:`InputError` names the sequence.

The driver (the machine running the command) keeps the partial results and writes the
table; the object store holds the frame descriptions, the predictions and the shard
tables while they move.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator
from collections.abc import Sequence as Seq
from dataclasses import replace
from types import TracebackType
from typing import Any

import numpy as np

from edge_buffet.core.detections import Detections
from edge_buffet.core.errors import InputError
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

#: how many times a frame or a shard is tried before the build fails
ATTEMPTS = 3
#: the most detector actors ``--workers`` defaults to (one per CPU up to this)
MAX_AUTO_WORKERS = 32
#: frames a detector actor gets at a time
BATCH_SIZE = 8
INSTALL_HINT = "--engine ray needs Ray: pip install 'edge-buffet[scale]'"

Progress = Callable[[Iterable[Any], int, str], Iterable[Any]]


def import_ray() -> Any:
    """The ``ray`` module (usage statistics off), or a one-line InputError saying how to
    install it."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
        import ray.data  # the [data] part of the extra
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return ray


def plan(workers: int | None, cpus: int, node_cpus: int) -> tuple[int, int]:
    """(actors, ONNX Runtime threads per actor) for ``cpus`` in the cluster, the biggest
    node having ``node_cpus``: ``workers`` actors (default one per CPU, at most
    :data:`MAX_AUTO_WORKERS`), each with ``max(1, cpus // workers)`` threads, no more than
    a node has."""
    cpus, node_cpus = max(1, cpus), max(1, node_cpus)
    n = workers if workers is not None else min(cpus, MAX_AUTO_WORKERS)
    return n, max(1, min(cpus // n, node_cpus))


def first_line(exc: BaseException) -> str:
    """An exception's first non-empty line (its type's name where it says nothing)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


def connect(ray: Any, address: str | None) -> bool:
    """Connect ``ray`` to the cluster at ``address`` (None: the one ``RAY_ADDRESS`` names,
    else a local one on this machine's CPUs), quietly; True where this call started it
    (the caller shuts it down), False where Ray was running in this process already. A
    failure is a one-line InputError."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": "WARNING"}
    try:
        if address is not None:
            ray.init(address=address, **quiet)
        else:
            ray.init(num_cpus=len(os.sched_getaffinity(0)), **quiet)
    except Exception as exc:  # ConnectionError, ValueError, RuntimeError, ...
        where = f"at {address}" if address else "on this machine"
        raise InputError(f"cannot start Ray {where}: {first_line(exc)}") from None
    return True


def largest_node(ray: Any, default: int = 0) -> int:
    """The CPUs of the biggest live node of the cluster ``ray`` is connected to
    (``default`` where it reports none)."""
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return max((int(n.get("Resources", {}).get("CPU", 0)) for n in nodes), default=default)


class RayEngine:
    """A Ray connection for one table build: ``with RayEngine(address, workers) as e``.

    ``address`` connects to an existing cluster (``ray.init(address=...)``); None: the one
    ``RAY_ADDRESS`` names, else a local one started on this machine's CPUs. Where Ray is
    already initialised in this process, that one is used and left running. ``workers``:
    detector actors, ``attempts``: tries of a frame or a shard (see :func:`plan`).
    """

    def __init__(
        self, address: str | None = None, workers: int | None = None, attempts: int = ATTEMPTS
    ) -> None:
        self.ray = import_ray()
        self.address, self.attempts = address, max(1, attempts)
        self._workers = workers
        self._owned = False
        self.workers, self.threads, self._cpus = 1, 1, 1

    def __enter__(self) -> RayEngine:
        ray = self.ray
        self._owned = connect(ray, self.address)
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # its notes: not the user's
        ctx = self.ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # the build's own progress bars say it
        ctx.print_on_execution_start = False
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers, self.threads = plan(self._workers, cpus, largest_node(ray, cpus))
        self._cpus = cpus
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._owned:
            self.ray.shutdown()
            self._owned = False

    @property
    def sequences_per_pass(self) -> int:
        """How many sequences :meth:`predict` is given at a time by a portfolio build,
        which keeps each pass's finished sequences before the next pass starts (so an
        interrupted build loses at most one pass): four per detector actor."""
        return 4 * self.workers

    # ----------------------------------------------------------------------- detectors

    def predict(
        self, portfolio: Any, providers: Seq[str], seqs: Seq[Sequence], progress: Progress | None
    ) -> list[list[tuple[Detections, ...]]]:
        """Every detector of ``portfolio`` on every frame of ``seqs``: per sequence, one
        tuple of predictions per detector (as the local build makes them). Frames that
        fail are run again (up to :attr:`attempts` times in all); then the first failing
        shard is named in an InputError."""
        if not seqs:
            return []
        frames = self.ray.put([s.frames for s in seqs])
        todo = [(i, j) for i, s in enumerate(seqs) for j in range(len(s))]
        out: dict[tuple[int, int], list[Detections]] = {}
        errors: dict[tuple[int, int], str] = {}
        for attempt in range(1, self.attempts + 1):
            desc = "detectors" if attempt == 1 else f"detectors (retry {attempt - 1})"
            errors = self._detector_pass(portfolio, providers, todo, frames, out, progress, desc)
            todo = sorted(errors)
            if not todo:
                break
        if errors:
            i, j = min(errors)
            raise InputError(
                f"table build --engine ray: shard {seqs[i].name} failed {self.attempts} times "
                f"(frame {seqs[i].frames[j].index}): {errors[(i, j)]}"
            )
        return [
            [tuple(out[(i, j)][k] for j in range(len(s))) for k in range(len(portfolio.detectors))]
            for i, s in enumerate(seqs)
        ]

    def _detector_pass(
        self,
        portfolio: Any,
        providers: Seq[str],
        todo: list[tuple[int, int]],
        frames: Any,
        out: dict[tuple[int, int], list[Detections]],
        progress: Progress | None,
        desc: str,
    ) -> dict[tuple[int, int], str]:
        """One map_batches pass of the detectors' actor pool over the ``todo`` frames:
        their predictions go into ``out``; returns the frames that failed, with the cause."""
        ray = self.ray
        rows = [{"shard": i, "pos": j} for i, j in todo]
        blocks = max(1, min(len(rows), self.workers * 4))
        actors = min(self.workers, blocks)  # a retry of one frame needs one
        ds = ray.data.from_items(rows, override_num_blocks=blocks).map_batches(
            DetectorActor,
            fn_constructor_kwargs={
                "portfolio": portfolio,
                "providers": list(providers),
                "threads": self.threads,
                "frames": [frames],  # in a list: the actor gets the reference, not a copy
            },
            batch_size=BATCH_SIZE,
            batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=actors),
            num_cpus=min(float(self.threads), self._cpus / self.workers),
        )
        wrap = progress or (lambda it, total, d: it)
        errors: dict[tuple[int, int], str] = {}
        n = len(portfolio.detectors)
        try:
            for row in wrap(ds.iter_rows(), len(rows), desc):
                key = (int(row["shard"]), int(row["pos"]))
                if row["error"]:
                    errors[key] = str(row["error"])
                else:
                    out[key] = [decode(bytes(row[f"d{k}"])) for k in range(n)]
        except Exception as exc:  # Ray's own failures: an actor that cannot start, ...
            raise InputError(
                f"table build --engine ray: the detectors failed: {first_line(ray_cause(exc))}"
            ) from None
        return errors

    # --------------------------------------------------------------------------- table

    def table(
        self,
        dataset: Dataset,
        predictions: Seq[PredictionSet],
        max_age: int,
        progress: Progress | None = None,
        source: str = "",
    ) -> PredictionTable:
        """:meth:`PredictionTable.build` computed in shards of one sequence, one Ray task
        each (retried), joined in the data set's order."""
        seqs = [s for s in dataset.sequences]
        if not seqs:
            return PredictionTable.build(dataset, predictions, max_age=max_age, source=source)
        task = self.ray.remote(build_shard).options(
            max_retries=self.attempts - 1, retry_exceptions=True
        )
        refs = [
            task.remote(
                Dataset(dataset.classes, (s,), dataset.source),
                [
                    PredictionSet(p.detector, p.modality, {s.name: p.for_sequence(s)})
                    for p in predictions
                ],
                max_age,
                source or dataset.source,
            )
            for s in seqs
        ]
        shards: list[PredictionTable | None] = [None] * len(refs)
        wrap = progress or (lambda it, total, d: it)
        for i in wrap(self._as_done(refs), len(refs), "shards"):
            try:
                shards[i] = self.ray.get(refs[i])
            except Exception as exc:  # RayTaskError wrapping the cause, or a lost worker
                raise InputError(
                    f"table build --engine ray: shard {seqs[i].name} failed {self.attempts} "
                    f"times: {first_line(ray_cause(exc))}"
                ) from None
        table = join_shards([t for t in shards if t is not None])
        table.meta = {"source": source or dataset.source, **_stamp()}
        return table

    def _as_done(self, refs: list[Any]) -> Iterator[int]:
        """The indices of ``refs`` as their tasks finish (any order)."""
        index = {r: i for i, r in enumerate(refs)}
        pending = list(refs)
        while pending:
            ready, pending = self.ray.wait(pending, num_returns=1)
            for r in ready:
                yield index[r]


class DetectorActor:
    """A Ray Data actor: the portfolio's detectors, made once, run on batches of
    (shard, pos) rows; each row comes back with every detector's encoded predictions
    (columns ``d0``, ``d1``, ...) or the first error."""

    def __init__(
        self, portfolio: Any, providers: list[str], threads: int, frames: list[Any]
    ) -> None:
        import ray

        self.detectors = [
            make_detector(portfolio, k, providers, threads) for k in range(len(portfolio.detectors))
        ]
        self.frames: list[tuple[Frame, ...]] = ray.get(frames[0])

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        cols: list[list[bytes]] = [[] for _ in self.detectors]
        errors = []
        for i, j in zip(batch["shard"].tolist(), batch["pos"].tolist(), strict=True):
            frame, error = self.frames[i][j], ""
            for k, det in enumerate(self.detectors):
                try:
                    cols[k].append(encode(det.detect(frame)) if not error else b"")
                except Exception as exc:  # any failure is the frame's: the driver retries it
                    error = f"detector {det.name}: {first_line(exc)}"
                    cols[k].append(b"")
            errors.append(error)
        return {
            "shard": batch["shard"],
            "pos": batch["pos"],
            **{f"d{k}": np.array(c, dtype=object) for k, c in enumerate(cols)},
            "error": np.array(errors, dtype=object),
        }


def make_detector(portfolio: Any, index: int, providers: Seq[str], threads: int) -> Any:
    """Detector ``index`` of ``portfolio``; an ONNX one with at most ``threads`` intra-op
    threads (its own ``threads`` option, if smaller, is kept), OpenCV limited alike."""
    import cv2

    from edge_buffet.core.classes import ClassList
    from edge_buffet.detectors import build_detector

    cv2.setNumThreads(threads)
    spec = portfolio.detectors[index]
    if spec.kind == "onnx":
        own = spec.options.get("threads", threads)
        n = min(own, threads) if isinstance(own, int) and not isinstance(own, bool) else own
        spec = replace(spec, options={**spec.options, "threads": n})
    classes = ClassList(portfolio.classes) if portfolio.classes else None
    return build_detector(spec, classes, providers=providers, source=portfolio.path)


def encode(dets: Detections) -> bytes:
    """A frame's predictions as bytes: boxes (float32), scores (float32), labels (int64)."""
    return dets.xyxy.tobytes() + dets.scores.tobytes() + dets.labels.tobytes()


def decode(raw: bytes) -> Detections:
    """The predictions :func:`encode` wrote, exactly."""
    n = len(raw) // 28  # 16 + 4 + 8 bytes a box
    xyxy = np.frombuffer(raw, np.float32, 4 * n).reshape(n, 4)
    scores = np.frombuffer(raw, np.float32, n, 16 * n)
    labels = np.frombuffer(raw, np.int64, n, 20 * n)
    return Detections(xyxy.copy(), scores.copy(), labels.copy())


def build_shard(
    dataset: Dataset, predictions: list[PredictionSet], max_age: int, source: str
) -> PredictionTable:
    """One shard's table (a Ray task): :meth:`PredictionTable.build` of one sequence."""
    return PredictionTable.build(dataset, predictions, max_age=max_age, source=source)


def join_shards(shards: Seq[PredictionTable]) -> PredictionTable:
    """The shards' tables as one, in order: the table one build of all their sequences
    makes (a condition group is kept where every frame has it: shards without frames do
    not count)."""
    from edge_buffet.data.merge import merge

    table = merge(shards)
    full = [t for t in shards if t.num_frames]
    groups = [
        g for g in (full[0].conditions if full else {}) if all(g in t.conditions for t in full)
    ]
    table.conditions = {g: np.concatenate([t.conditions[g] for t in full]) for g in groups}
    return table


def _stamp() -> dict[str, str]:
    import datetime as _dt

    return {"built": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}


def ray_cause(exc: BaseException) -> BaseException:
    """The user's exception inside a Ray error (``RayTaskError.cause``), else ``exc``."""
    cause = getattr(exc, "cause", None)
    return cause if isinstance(cause, BaseException) else exc
