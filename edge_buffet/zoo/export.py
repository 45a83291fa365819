"""Export a torchvision detector to ONNX, with its metadata, and prove the export right.

The TorchScript-based exporter (``dynamo=False``, opset 17) handles torchvision's Faster
R-CNN (the torch.export-based one fails inside ``batched_nms``). The graph takes one
``(1, 3, H, W)`` float image in [0, 1] and returns ``boxes`` (xyxy input pixels),
``scores`` and ``labels`` (0 is background, hence ``label_offset`` 1). Pre-processing is
written into the file (:mod:`edge_buffet.detectors.metadata`), and :func:`parity` runs
PyTorch eager and ONNX Runtime on the same frames: same number of boxes, and every eager
box has an ONNX twin of the same label within 0.5 px and 1e-4 in score (boxes whose scores
tie within float noise may swap places in the output order).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from edge_buffet.core.errors import InputError
from edge_buffet.core.fileio import replacing
from edge_buffet.detectors.metadata import DetectorMetadata, InputSpec, attach_metadata

BOX_TOL_PX = 0.5
SCORE_TOL = 1e-4


class _SingleImage(nn.Module):
    """(1, 3, H, W) -> boxes, scores, labels of that image (what ONNX Runtime sees)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.model([images[0]])[0]
        return out["boxes"], out["scores"], out["labels"]


def export_detector(
    model: nn.Module,
    path: str | Path,
    classes: Sequence[str],
    modality: str,
    image_size: tuple[int, int],
    dynamic: bool = False,
    opset: int = 17,
    extra: dict[str, object] | None = None,
) -> DetectorMetadata:
    """Write ``model`` as ONNX with metadata and check it with ``onnx.checker``."""
    import onnx

    h, w = image_size
    model.eval()
    wrapper = _SingleImage(model).eval()
    dummy = torch.rand(1, 3, h, w)
    path = Path(path)
    with replacing(path, ".onnx") as tmp:  # onto path only once it is whole and checked
        axes = {"images": {2: "height", 3: "width"}} if dynamic else None
        with torch.no_grad():
            torch.onnx.export(
                wrapper,
                (dummy,),
                str(tmp),
                dynamo=False,
                opset_version=opset,
                input_names=["images"],
                output_names=["boxes", "scores", "labels"],
                dynamic_axes=axes,
            )
        proto = onnx.load(str(tmp))
        meta = DetectorMetadata(
            classes=tuple(classes),
            modality=modality,
            input=InputSpec(
                "images",
                "nchw",
                3,
                "float32",
                None if dynamic else (h, w),
                1 / 255,
                (0.0,) * 3,
                (1.0,) * 3,
            ),
            label_offset=1,
            extra=dict(extra or {}),
        )
        attach_metadata(proto, meta)
        onnx.checker.check_model(proto)
        onnx.save(proto, str(tmp))
    return meta


@dataclass
class ParityReport:
    frames: int = 0
    boxes: int = 0
    counts_equal: bool = True
    labels_equal: bool = True
    max_box_diff: float = 0.0
    max_score_diff: float = 0.0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return (
            self.counts_equal
            and self.labels_equal
            and self.max_box_diff <= BOX_TOL_PX
            and self.max_score_diff <= SCORE_TOL
        )

    def summary(self) -> str:
        verdict = "OK" if self.ok else "FAILED"
        return (
            f"parity {verdict}: {self.frames} frames, {self.boxes} boxes, counts equal {self.counts_equal}, "
            f"labels equal {self.labels_equal}, max box diff {self.max_box_diff:.2e} px (<= {BOX_TOL_PX}), "
            f"max score diff {self.max_score_diff:.2e} (<= {SCORE_TOL})"
        )


def parity(model: nn.Module, onnx_path: str | Path, frames: Sequence[np.ndarray]) -> ParityReport:
    """Eager PyTorch vs ONNX Runtime on the same RGB frames (H x W x 3 uint8)."""
    from edge_buffet.detectors.onnxrt import create_session

    if not frames:
        raise InputError("parity needs at least one frame")
    sess = create_session(onnx_path)
    model.eval()
    rep = ParityReport()
    for i, frame in enumerate(frames):
        x = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).float().div(255.0)
        with torch.no_grad():
            eager = model([x])[0]
        b, s, lab = sess.run({"images": x[None].numpy()})
        eb, es, el = eager["boxes"].numpy(), eager["scores"].numpy(), eager["labels"].numpy()
        # a score below float32's normal range is zero to ONNX Runtime where it flushes
        # subnormals (seen on an AMD EPYC: eager kept a box scored 8.9e-41 that ONNX did
        # not); such a box is no detection on either side
        tiny = np.finfo(np.float32).tiny
        keep_e, keep_o = es >= tiny, s >= tiny
        eb, es, el = eb[keep_e], es[keep_e], el[keep_e]
        b, s, lab = b[keep_o], s[keep_o], lab[keep_o]
        rep.frames += 1
        rep.boxes += len(eb)
        if len(eb) != len(b):
            rep.counts_equal = False
            rep.problems.append(f"frame {i}: eager {len(eb)} boxes, onnx {len(b)}")
            continue
        if len(eb):
            # pair each eager box with its ONNX twin: same label, closest box. Boxes whose
            # scores tie within float noise may come out in either order.
            free = np.ones(len(b), bool)
            for k in range(len(eb)):
                cand = np.flatnonzero(free & (lab == el[k]))
                if cand.size == 0:
                    rep.labels_equal = False
                    rep.problems.append(
                        f"frame {i}: eager box {k} (label {el[k]}) has no ONNX twin"
                    )
                    continue
                j = int(cand[np.argmin(np.abs(b[cand] - eb[k]).max(axis=1))])
                free[j] = False
                rep.max_box_diff = max(rep.max_box_diff, float(np.abs(b[j] - eb[k]).max()))
                rep.max_score_diff = max(rep.max_score_diff, float(abs(s[j] - es[k])))
    return rep


#: the training settings a detector's ONNX metadata records (``extra.training``)
TRAINING_FIELDS = (
    "split",
    "optimizer",
    "lr",
    "weight_decay",
    "schedule",
    "warmup_iters",
    "roi_samples",
    "input_scale",
    "batch_size",
    "threads",
    "seed",
)


def training_record(model: nn.Module, state: dict[str, Any], run: Path) -> dict[str, Any]:
    """How a checkpoint was trained, for its ONNX metadata: the recipe (``TRAINING_FIELDS``
    of its arguments), the iterations done, the parameter count and, where the run's
    ``log.jsonl`` is beside it, the seconds its epochs took (``seconds`` in all,
    ``epoch_seconds`` of each full epoch: a last one cut short by ``--max-iters`` is left
    out, so their spread says how much of the time was the machine's other work) and the
    machines they ran on (``machine``, in order, joined by '; ')."""
    from edge_buffet.zoo.models import count_parameters

    args = state.get("args", {})
    record: dict[str, Any] = {k: args[k] for k in TRAINING_FIELDS if k in args}
    record["iterations"] = int(state.get("iteration", 0))
    record["parameters"] = count_parameters(model)
    log = run / "log.jsonl"
    if log.is_file():
        lines = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        timed = [r for r in lines if isinstance(r.get("seconds"), (int, float))]
        if timed:
            record["seconds"] = round(float(sum(r["seconds"] for r in timed)), 1)
            its = [int(r["iteration"]) if isinstance(r.get("iteration"), int) else 0 for r in timed]
            steps = np.diff([0, *its])
            record["epoch_seconds"] = [
                round(float(r["seconds"]), 2)
                for r, n in zip(timed, steps, strict=True)
                if n >= steps.max()
            ]
        machines = [str(r["machine"]) for r in lines if isinstance(r.get("machine"), str)]
        if machines:
            record["machine"] = "; ".join(dict.fromkeys(machines))
    return record


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    size: tuple[int, int] | None = None,
    dynamic: bool = False,
    frames_from: str | Path | None = None,
) -> ParityReport:
    """``detector export``: the detector checkpoint as ONNX at ``out`` (input ``size``
    (height, width), default the training size), written only once its outputs match
    torch's on up to 8 frames of ``frames_from`` (an image folder, video or COCO JSON;
    default 4 random frames), resized to the fixed input size unless ``dynamic``. A
    failed check is a one-line :class:`InputError` and leaves ``out`` as it was."""
    import cv2

    from edge_buffet.zoo.train import load_checkpoint

    model, state = load_checkpoint(checkpoint)
    h, w = (int(v) for v in (size or state["image_size"]))
    modality = state["args"]["modality"]
    frames: list[np.ndarray]
    if frames_from is not None:
        from edge_buffet.data.images import load_frames

        frames = list(load_frames(frames_from, limit=8, modality=modality))
    else:
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(4)]
    if not dynamic:
        frames = [cv2.resize(f, (w, h)) if f.shape[:2] != (h, w) else f for f in frames]
    with replacing(out, ".onnx") as tmp:
        export_detector(
            model,
            tmp,
            state["classes"],
            modality,
            (h, w),
            dynamic=dynamic,
            extra={
                "arch": state["args"]["arch"],
                "epochs": state.get("epoch"),
                "training": training_record(model, state, Path(checkpoint).parent),
            },
        )
        report = parity(model, tmp, frames)
        if not report.ok:
            raise InputError(
                f"export of {checkpoint} failed the parity check "
                f"({'; '.join(report.problems) or report.summary()}); {out} was not written"
            )
    return report
