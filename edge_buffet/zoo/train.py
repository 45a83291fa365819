"""``edge-buffet detector train``: train one detector of the buffet (needs torch).

Read top to bottom: arguments, data (folds split by sequence), model, loop (warm-up,
AdamW or SGD, AMP on CUDA), checkpoint every epoch, validation AP every epoch.

``--folds K --holdout i`` trains on every fold but i (sequences are assigned to folds in
name order), as the paper does so that each training frame gets a prediction from a model
that never saw it; validation is then fold i. Without folds the model trains on every
sequence of the training split. Ground-truth boxes marked ignore are left out of the
targets (torchvision has no ignore regions); frames without boxes are kept as negatives.
Checkpoints hold only tensors and plain values and are loaded with ``weights_only=True``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import load_torch_state
from edge_buffet.data.types import Dataset, Frame


@dataclass
class TrainArgs:
    """Everything a training run depends on (saved in the checkpoint)."""

    arch: str
    """zoo architecture, e.g. fbnet-fpn-lite"""
    modality: str
    """which image the detector sees: rgb or lidar"""
    data: str
    """COCO-style video JSON, or a folder holding annotations.json"""
    out: str
    """output folder: checkpoint.pt, log.jsonl"""
    split: str | None = None
    """train only on sequences whose frames carry this split tag (e.g. detector-train)"""
    folds: int = 0
    """number of folds (0: no folds)"""
    holdout: int = 0
    """the fold left out for validation"""
    epochs: int = 10
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.05
    optimizer: str = "adamw"
    """adamw or sgd (momentum 0.9)"""
    warmup_iters: int = 100
    schedule: str = "constant"
    """learning rate after warm-up: constant, or cosine (decays to 0 at the last iteration,
    ``max_iters`` or else ``epochs`` full epochs)"""
    roi_samples: int = 512
    """proposals per image sampled for the box head's loss (torchvision's default 512);
    fewer is faster on a CPU, where RoIAlign's backward pass dominates an iteration"""
    input_scale: float = 1.0
    """the model resizes its input by this factor first (0.5: a half-resolution detector)"""
    max_iters: int = 0
    """stop after this many iterations in total (0: no limit), for smoke tests"""
    seed: int = 0
    threads: int = 2
    val_frames: int = 200
    """validation frames at most (evenly spread)"""


@dataclass
class Sample:
    frame: Frame
    flip: bool = False


def load_training_data(args: TrainArgs) -> tuple[Dataset, list[Frame], list[Frame]]:
    from edge_buffet.data.coco import read_coco_dataset

    path = Path(args.data)
    path = path / "annotations.json" if path.is_dir() else path
    dataset = read_coco_dataset(path)
    seqs = list(dataset.sequences)
    if args.split is not None:
        seqs = [s for s in seqs if s.frames and s.frames[0].tags.get("split") == args.split]
        if not seqs:
            raise InputError(f"{path}: no sequence has split {args.split!r}")
    seqs.sort(key=lambda s: s.name)
    if args.folds:
        if args.folds < 2 or not 0 <= args.holdout < args.folds:
            raise InputError(
                f"--holdout must be in 0..{args.folds - 1} and --folds >= 2, got {args.holdout}/{args.folds}"
            )
        if len(seqs) < args.folds:
            raise InputError(f"{len(seqs)} sequences cannot make {args.folds} folds")
        train = [f for i, s in enumerate(seqs) if i % args.folds != args.holdout for f in s.frames]
        val = [f for i, s in enumerate(seqs) if i % args.folds == args.holdout for f in s.frames]
    else:
        train = [f for s in seqs for f in s.frames]
        val = [
            f
            for s in dataset.sequences
            if s not in seqs
            for f in s.frames
            if f.tags.get("split") == "test"
        ]
    missing = [f for f in train[:1] if not f.has_image(args.modality)]
    if missing:
        raise InputError(f"{path}: frames have no {args.modality!r} image")
    return dataset, train, val


def _tensor(
    frame: Frame, modality: str, flip: bool, rng: np.random.Generator, photometric: bool
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    img = frame.image(modality).astype(np.float32) / 255.0
    keep = ~frame.gt.ignore
    boxes = frame.gt.xyxy[keep].copy()
    labels = frame.gt.labels[keep] + 1
    w = img.shape[1]
    if flip:
        img = img[:, ::-1]
        boxes[:, [0, 2]] = w - boxes[:, [2, 0]]
    if photometric:  # brightness and contrast: day to dusk, sensor gain
        img = np.clip((img - 0.5) * rng.uniform(0.7, 1.3) + 0.5 * rng.uniform(0.5, 1.3), 0, 1)
    ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
    x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float()
    target = {
        "boxes": torch.from_numpy(boxes[ok]).float().reshape(-1, 4),
        "labels": torch.from_numpy(labels[ok]).long(),
    }
    return x, target


def evaluate(model: torch.nn.Module, frames: Sequence[Frame], modality: str) -> dict[str, float]:
    """Mean per-frame AP and dataset AP at the paper's settings on ``frames``."""
    from edge_buffet.core.detections import Detections
    from edge_buffet.core.metrics import dataset_ap_settings, frame_ap_settings

    model.eval()
    preds = []
    with torch.no_grad():
        for f in frames:
            x = torch.from_numpy(f.image(modality).astype(np.float32).transpose(2, 0, 1) / 255.0)
            out = model([x])[0]
            preds.append(
                Detections(out["boxes"].numpy(), out["scores"].numpy(), out["labels"].numpy() - 1)
            )
    gts = [f.gt for f in frames]
    settings: list[Any] = [0.7, 0.5, "coco"]
    fa = frame_ap_settings(gts, preds, settings).mean(axis=1)
    da = dataset_ap_settings(gts, preds, settings)
    model.train()
    return {
        "frame_ap@0.7": float(fa[0]),
        "frame_ap@0.5": float(fa[1]),
        "frame_ap@0.5:0.95": float(fa[2]),
        "ap@0.5:0.95": float(da[2]),
    }


def learning_rate(args: TrainArgs, iteration: int, total: int) -> float:
    """The rate of 0-based ``iteration`` of ``total``: linear warm-up, then the schedule."""
    warm = min(1.0, (iteration + 1) / max(1, args.warmup_iters))
    if args.schedule == "constant" or iteration < args.warmup_iters:
        return args.lr * warm
    span = max(1, total - args.warmup_iters)
    done = min(1.0, (iteration - args.warmup_iters) / span)
    return args.lr * 0.5 * (1.0 + math.cos(math.pi * done))


def _check_args(args: TrainArgs) -> None:
    """Reject a schedule or RoI sample count that training cannot use."""
    if args.schedule not in ("constant", "cosine"):
        raise InputError(f"schedule must be constant or cosine, got {args.schedule!r}")
    if args.roi_samples < 1:
        raise InputError(f"roi_samples must be >= 1, got {args.roi_samples}")


def _optimizer(args: TrainArgs, params: list[torch.nn.Parameter]) -> torch.optim.Optimizer:
    """AdamW or SGD (momentum 0.9) over ``params``, as ``args.optimizer`` says."""
    if args.optimizer == "adamw":
        return torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    if args.optimizer == "sgd":
        return torch.optim.SGD(params, lr=args.lr, momentum=0.9, weight_decay=args.weight_decay)
    raise InputError(f"unknown optimizer {args.optimizer!r}; use adamw or sgd")


def _resume(
    ckpt_path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, seed: int
) -> tuple[int, int, np.random.Generator]:
    """Load the model and optimiser state saved at ``ckpt_path`` and set the random streams
    where it left them; returns the epochs done, the iteration reached and the NumPy stream
    (a checkpoint written before 2026-12-18 holds no streams: then one drawn from the seed
    and the epoch, as those runs resumed). A missing or foreign checkpoint is a one-line
    InputError."""
    if not ckpt_path.is_file():
        raise InputError(f"--resume: no checkpoint at {ckpt_path}")
    state = load_torch_state(ckpt_path, "detector checkpoint")
    try:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        epoch, iteration = int(state["epoch"]), int(state["iteration"])
        rng = np.random.default_rng([seed, epoch])
        if "rng" in state:
            rng.bit_generator.state = json.loads(state["rng"]["numpy"])
            torch.set_rng_state(state["rng"]["torch"])
        return epoch, iteration, rng
    except (KeyError, TypeError, ValueError, RuntimeError, json.JSONDecodeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise InputError(
            f"--resume: {ckpt_path}: not a checkpoint of this training ({first})"
        ) from None


def _spread(frames: list[Frame], most: int) -> list[Frame]:
    """At most ``most`` of ``frames``, evenly spread."""
    if len(frames) <= most:
        return frames
    return [frames[i] for i in np.linspace(0, len(frames) - 1, most).round().astype(int)]


class _Loop:
    """One run's training loop: the model on its device, its optimiser, the random generator
    (its draws: each epoch's order, then each frame's flip and photometric factors) and the
    iteration count, which goes on across epochs."""

    def __init__(
        self,
        args: TrainArgs,
        model: torch.nn.Module,
        opt: torch.optim.Optimizer,
        frames: list[Frame],
        rng: np.random.Generator,
        iteration: int,
    ) -> None:
        """Move ``model`` to the GPU if there is one; ``iteration`` is where a resumed run
        left off."""
        self.args, self.model, self.opt, self.frames = args, model, opt, frames
        self.rng, self.iteration = rng, iteration
        self.params = [p for g in opt.param_groups for p in g["params"]]
        self.use_amp = torch.cuda.is_available()
        self.device = torch.device("cuda" if self.use_amp else "cpu")
        model.to(self.device).train()
        self.photometric = args.modality == "rgb"
        self.per_epoch = math.ceil(len(frames) / args.batch_size)
        self.total = args.max_iters or self.per_epoch * args.epochs

    def done(self) -> bool:
        """Whether ``max_iters`` (if set) is reached."""
        return bool(self.args.max_iters and self.iteration >= self.args.max_iters)

    def _step(self, idx: np.ndarray) -> float:
        """One optimiser step on the frames ``idx`` (each flipped with probability 1/2);
        returns the loss."""
        args = self.args
        items = [
            _tensor(
                self.frames[i],
                args.modality,
                bool(self.rng.random() < 0.5),
                self.rng,
                self.photometric,
            )
            for i in idx
        ]
        images = [x.to(self.device) for x, _ in items]
        targets = [{k: v.to(self.device) for k, v in t.items()} for _, t in items]
        for g in self.opt.param_groups:
            g["lr"] = learning_rate(args, self.iteration, self.total)
        with torch.autocast("cuda", enabled=self.use_amp):
            loss_dict = self.model(images, targets)
            loss = sum(loss_dict.values(), torch.zeros((), device=self.device))
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, 10.0)
        self.opt.step()
        self.iteration += 1
        return float(loss.detach())

    def epoch(
        self, epoch: int, progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None
    ) -> tuple[list[float], float]:
        """One pass over the frames in a random order (cut short at ``max_iters``); returns
        its losses and the time it started."""
        args = self.args
        order = self.rng.permutation(len(self.frames))
        batches: Iterable[int] = range(self.per_epoch)
        if progress is not None:
            batches = progress(batches, self.per_epoch, f"epoch {epoch + 1}/{args.epochs}")
        losses: list[float] = []
        t0 = time.perf_counter()
        for b in batches:
            losses.append(self._step(order[b * args.batch_size : (b + 1) * args.batch_size]))
            if hasattr(batches, "set_postfix"):
                batches.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            if self.done():
                break
        return losses, t0

    def save(self, path: Path, epoch: int, dataset: Dataset, size: tuple[int, int]) -> None:
        """Write the checkpoint after ``epoch`` epochs (through a .tmp file)."""
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "epoch": epoch,
            "iteration": self.iteration,
            "args": asdict(self.args),
            "classes": list(dataset.classes.names),
            "image_size": list(size),
            # the random streams where this epoch left them (frame order, flips, jitter,
            # RoI sampling), so that a resumed run goes on as the uninterrupted one would
            "rng": {
                "numpy": json.dumps(self.rng.bit_generator.state),
                "torch": torch.get_rng_state(),
            },
        }
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)


def _epoch_record(epoch: int, iteration: int, losses: list[float], t0: float) -> dict[str, Any]:
    """The record of an epoch (validation AP is added to it), with the machine it ran on
    (a resumed run may move)."""
    from edge_buffet.lab.calibrate import machine_name

    return {
        "machine": machine_name(),
        "epoch": epoch,
        "iteration": iteration,
        "loss_first": losses[0] if losses else None,
        "loss_last": losses[-1] if losses else None,
        "losses": losses,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def train(
    args: TrainArgs,
    resume: bool = False,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> dict[str, Any]:
    """Train; returns the final record (epoch, iteration, losses, validation AP)."""
    from edge_buffet.zoo.models import build_detector

    _check_args(args)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    dataset, train_frames, val_frames = load_training_data(args)
    if not train_frames:
        raise InputError(f"{args.data}: no training frames")
    h, w = train_frames[0].image(args.modality).shape[:2]
    model = build_detector(
        args.arch,
        len(dataset.classes),
        (h, w),
        roi_samples=args.roi_samples,
        input_scale=args.input_scale,
    )
    opt = _optimizer(args, [p for p in model.parameters() if p.requires_grad])
    start_epoch, iteration = 0, 0
    if resume:
        start_epoch, iteration, rng = _resume(ckpt_path, model, opt, args.seed)
    loop = _Loop(args, model, opt, train_frames, rng, iteration)
    record: dict[str, Any] = {}
    val = _spread(val_frames, args.val_frames)
    for epoch in range(start_epoch, args.epochs):
        losses, t0 = loop.epoch(epoch, progress)
        loop.save(ckpt_path, epoch + 1, dataset, (h, w))
        record = _epoch_record(epoch + 1, loop.iteration, losses, t0)
        if val:
            record["val"] = evaluate(model, val, args.modality)
        with (out / "log.jsonl").open("a", encoding="utf-8") as fh:
            fh.write(json.dumps({k: v for k, v in record.items() if k != "losses"}) + "\n")
        if loop.done():
            break
    return record


def load_checkpoint(path: str | Path) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Model and its saved training state (``weights_only=True``: no pickled objects)."""
    from edge_buffet.zoo.models import build_detector

    path = Path(path)
    state = load_torch_state(path, "detector checkpoint")
    for key in ("model", "args", "classes", "image_size"):
        if key not in state:
            raise InputError(f"{path}: not an edge-buffet detector checkpoint (no {key!r})")
    try:
        args = state["args"]
        if not all(isinstance(args.get(k), str) for k in ("arch", "modality")):
            raise ValueError("its args lack the arch and modality")
        h, w = (int(v) for v in state["image_size"])
        if not (0 < h <= 8192 and 0 < w <= 8192):
            raise ValueError(f"image size {h} x {w}")
        if not state["classes"] or not all(isinstance(c, str) for c in state["classes"]):
            raise ValueError("no class names")
        model = build_detector(
            args["arch"],
            len(state["classes"]),
            (h, w),
            input_scale=float(args.get("input_scale", 1.0)),
        )
        model.load_state_dict(state["model"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: not a valid edge-buffet detector checkpoint ({first})") from None
    model.eval()
    return model, state


__all__ = ["TrainArgs", "evaluate", "load_checkpoint", "train"]
