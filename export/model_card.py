"""Write the demo buffet's MODEL_CARD.md from its prediction table and training runs.

    .venv/bin/python export/model_card.py --table build/demo-table.npz --runs build/demo-runs \
        --assets edge_buffet/assets/demo --data build/demo-data

Every AP figure is computed here from the prediction table (the exported ONNX models run
on the policy-train and test splits by ``edge-buffet table build --portfolio``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from edge_buffet.core.metrics import dataset_ap_settings
from edge_buffet.core.report import format_rows
from edge_buffet.data.coco import read_coco_dataset
from edge_buffet.data.table import PredictionTable

#: portfolio name -> (run folder, zoo arch, modality)
MODELS = {
    "resnet50-fpn-rgb": ("resnet-rgb", "resnet18-fpn-narrow", "rgb"),
    "resnet50-fpn-lidar": ("resnet-lidar", "resnet18-fpn-narrow", "lidar"),
    "fbnet-rgb": ("fbnet-rgb", "resnet18-fpn-slim", "rgb"),
    "fbnet-lidar": ("fbnet-lidar", "resnet18-fpn-slim", "lidar"),
}
#: columns of the per-condition table: (condition group, condition)
CONDITIONS = (
    ("lighting", "day"),
    ("lighting", "dusk"),
    ("lighting", "night"),
    ("lighting", "tunnel"),
    ("glare", "glare"),
    ("weather", "fog"),
    ("weather", "rain"),
    ("motion", "moving"),
    ("motion", "stopped"),
)


def _spread(epoch_seconds: list[float] | None) -> str:
    """``fastest-slowest`` minutes of a run's logged epochs ('-' where none are logged)."""
    if not epoch_seconds:
        return "-"
    return f"{min(epoch_seconds) / 60:.1f}-{max(epoch_seconds) / 60:.1f}"


def training_of(run: Path, onnx_path: Path) -> dict[str, Any]:
    """How a model was trained: read from its run folder (``checkpoint.pt`` and the
    ``done`` file of ``export/demo_assets.sh``: wall seconds) when that is here, else from
    the ``training`` record its ONNX metadata carries (a buffet whose runs were trained
    on another machine or in an earlier checkout)."""
    if (run / "checkpoint.pt").is_file():
        from edge_buffet.lab.calibrate import machine_name
        from edge_buffet.zoo.export import training_record
        from edge_buffet.zoo.train import load_checkpoint

        model, state = load_checkpoint(run / "checkpoint.pt")
        rec = training_record(model, state, run)  # seconds and epoch_seconds from its log
        if (run / "done").is_file():  # wall seconds; a resumed run's times its last leg only
            done = int((run / "done").read_text().strip())
            rec["seconds"] = max(done, round(float(rec.get("seconds", 0))))
        rec.setdefault("machine", machine_name())  # a log without it was written here
        return rec
    import onnx

    from edge_buffet.detectors.metadata import KEY, parse_metadata

    props = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    if KEY not in props:
        raise SystemExit(f"{onnx_path}: no edge_buffet metadata")
    rec = parse_metadata(props[KEY], str(onnx_path)).extra.get("training")
    need = ("parameters", "iterations", "seconds", "lr", "batch_size", "threads")
    if not isinstance(rec, dict) or any(k not in rec for k in need):
        raise SystemExit(
            f"{run}/checkpoint.pt is missing and {onnx_path} records no training "
            f"({', '.join(need)}): rerun export/demo_assets.sh"
        )
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--table", type=Path, required=True)
    ap.add_argument("--runs", type=Path, required=True)
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=Path("build/demo-data"))
    args = ap.parse_args()

    t = PredictionTable.load(args.table)
    test = [s for s in t.sequences if s.name.startswith("test-")]
    rows = np.concatenate([np.arange(s.start, s.start + s.length) for s in test])
    gts = [t.gt(int(r)) for r in rows]
    ds = read_coco_dataset(args.data / "annotations.json")
    train_seqs = [s for s in ds.sequences if s.frames[0].tags.get("split") == "detector-train"]
    n_train = sum(len(s) for s in train_seqs)
    if not t.conditions:
        raise SystemExit(f"{args.table}: no per-frame conditions; rebuild it with this version")
    cond = {(g, c): t.conditions[g][rows] == c for g, c in CONDITIONS if g in t.conditions}

    table1, by_light, info, recipe = [], [], [], []
    train_seconds: list[float] = []
    coco = t.setting("AP@0.5:0.95")
    night_idx = np.flatnonzero(cond[("lighting", "night")])
    night_gts = [gts[i] for i in night_idx]
    dataset_night = {}  # dataset-level AP@0.5:0.95 on the night frames
    for name, (run, arch, modality) in MODELS.items():
        d = t.detector(name)
        preds = [t.prediction(d, int(r)) for r in rows]
        dap = dataset_ap_settings(gts, preds, list(t.thresholds))
        night_preds = [preds[i] for i in night_idx]
        dataset_night[name] = float(
            dataset_ap_settings(night_gts, night_preds, [t.thresholds[coco]])[0]
        )
        fap = t.ap_cache[:, d, rows, 0].mean(axis=1)
        table1.append([name, modality, *dap.tolist(), *fap.tolist()])
        per = t.ap_cache[coco, d, rows, 0]
        by_light.append([name, *(float(per[m].mean()) if m.any() else "-" for m in cond.values())])
        rec = training_of(args.runs / run, args.assets / f"{run}.onnx")
        train_seconds.append(float(rec["seconds"]))
        size = (args.assets / f"{run}.onnx").stat().st_size / 2**20
        info.append(
            [
                name,
                arch,
                modality,
                rec["parameters"],
                f"{size:.1f}",
                rec["iterations"],
                f"{rec['seconds'] / 60:.1f}",
                _spread(rec.get("epoch_seconds")),
                rec.get("machine", "not recorded"),
            ]
        )
        recipe.append(
            [
                name,
                f"{rec['lr']:g}",
                rec.get("schedule", "constant"),
                rec.get("roi_samples", 512),
                rec.get("input_scale", 1.0),
                rec["batch_size"],
                rec["threads"],
            ]
        )
    train_min = sum(train_seconds) / 60
    counts = {c: int(m.sum()) for (_, c), m in cond.items()}
    # the order of the paper's Table I, checked on these numbers: mean per-frame AP@0.5:0.95
    # (the agent's reward) and dataset-level COCO AP@0.5:0.95 (the metric of Table I)
    n_set = len(t.settings)  # table1 rows: name, modality, dataset APs, frame APs
    night_col = 1 + list(cond).index(("lighting", "night"))
    metrics = {  # metric -> (overall, night) AP by detector
        "per-frame": (
            {row[0]: row[2 + n_set + coco] for row in table1},
            {row[0]: row[night_col] for row in by_light},
        ),
        "dataset-level": ({row[0]: row[2 + coco] for row in table1}, dataset_night),
    }
    big_rgb, big_lidar = "resnet50-fpn-rgb", "resnet50-fpn-lidar"
    small_rgb, small_lidar = "fbnet-rgb", "fbnet-lidar"
    # (what, whether on the night frames, the (better, worse) pairs that must all hold)
    orders = [
        ("big RGB beats big lidar overall", False, [(big_rgb, big_lidar)]),
        ("small RGB beats small lidar overall", False, [(small_rgb, small_lidar)]),
        (
            "each lidar model beats its RGB twin at night",
            True,
            [(big_lidar, big_rgb), (small_lidar, small_rgb)],
        ),
        (
            "each big model beats its small twin",
            False,
            [(big_rgb, small_rgb), (big_lidar, small_lidar)],
        ),
    ]

    def verdict(metric: str, at_night: bool, pairs: list[tuple[str, str]]) -> str:
        ap = metrics[metric][at_night]
        ok = all(ap[a] > ap[b] for a, b in pairs)
        figures = ", ".join(f"{ap[a]:.3f} vs {ap[b]:.3f}" for a, b in pairs)
        return f"{metric} {'yes' if ok else '**no**'} ({figures})"

    card = [
        "# Demo buffet: model card",
        "",
        "Four detectors mirroring the paper's buffet, {big, small} x {RGB, lidar}, trained from random",
        "initialisation on the synthetic world's `detector-train` split",
        f"({len(train_seqs)} sequences, {n_train:,} frames of",
        "`edge-buffet dataset synth --preset demo --seed 0`) on a 2-core development VM",
        "(CPU only, 2 threads; which CPU trained each model is in the table below), exported to",
        "ONNX with a passing parity check.",
        "They are small on purpose, so that all four fit in 30 MB and train on a CPU: they stand in",
        "for the paper's ResNet-50-FPN and FBNet models, whose Jetson AGX Xavier timings",
        "(`profiles/jetson-agx-xavier.yaml`) they borrow by name. The lidar models see the demo",
        "preset's 8-beam lidar; the world is the demo preset's urban one (twice the default",
        "traffic, rain on the windshield up to 0.4 of the image between two sweeps of the",
        "wiper; the CHANGELOG keeps the earlier worlds and buffets).",
        "",
        f"Rebuild all of it with `make demo-assets`: its four trainings took {train_min:.0f} minutes",
        "(each run's wall time, or the sum of its logged epochs where that is more, as for a",
        "resumed run; which CPU ran it is in the table below). All four were trained on",
        "2026-12-25 on the preset's 64 detector-training drives (16 until then: the previous",
        "buffet, trained on those 16, is in the CHANGELOG and in",
        "`examples/synthetic/HISTORY.md`). That day on the 2-core AMD EPYC VM the data took",
        "5 minutes, the exports 1 and the table of the 72 policy-training and test sequences",
        "18 (each training's minutes are in the table below).",
        "A model whose run folder is not here has its row read from the training record in",
        "its ONNX file.",
        "",
        "## Models",
        "",
        "```",
        format_rows(
            [
                "portfolio name",
                "arch",
                "modality",
                "parameters",
                "ONNX MiB",
                "iterations",
                "train min",
                "epoch min",
                "trained on",
            ],
            info,
        ),
        "```",
        "",
        "Training command (per model): `edge-buffet detector train --arch ARCH --modality M",
        "--data build/demo-data --split detector-train --max-iters N --batch-size 4 --lr LR",
        "--warmup 100 --schedule S --roi-samples R --input-scale X --seed 0` (AdamW, weight decay 0.05,",
        "horizontal flips; brightness and contrast jitter for RGB), with these settings (read",
        "from each checkpoint):",
        "",
        "```",
        format_rows(
            ["portfolio name", "lr", "schedule", "roi samples", "input scale", "batch", "threads"],
            recipe,
        ),
        "```",
        "",
        "The big models are ResNet-18 at 3/8 width (`resnet18-fpn-narrow`), the small ones",
        "ResNet-18 at 1/4 width (`resnet18-fpn-slim`) that shrink each frame to 0.4 of its",
        "size before their backbone (`--input-scale 0.4`; boxes still in frame pixels). The",
        "zoo's FBNet-C x0.5 learned about three times slower from scratch (frame AP@0.5 0.14",
        "against the narrow ResNet's 0.42 after 960 iterations on the same RGB frames), and at",
        "full resolution the slim ResNet was as accurate as the big one (0.279 validation frame",
        "AP@0.5:0.95 after 1920 iterations against 0.291 at the end): the resolution is what",
        "makes it the small model, as small, far objects are what a fast detector misses. At",
        "half resolution the small models of an earlier buffet kept 0.58 (RGB) and 0.71",
        "(lidar) of the big ones' per-frame AP@0.5:0.95, where the paper's FBNets keep 0.52",
        "and 0.66 of ResNet-50-FPN's (its Table I): so close to the big ones that a big model",
        "never paid for the frames it blocks.",
        "",
        "Every model trains with a cosine-decayed rate from 2e-3 and 128 sampled proposals per",
        "image instead of torchvision's 512 (on this CPU RoIAlign's backward pass was half of an",
        "iteration at 512; 128 cut an iteration from 0.76 s to 0.44 s). The RGB models get twice",
        "the lidar models' iterations, the small one three times: from random initialisation",
        "they learn slowest (in an earlier buffet, trained alike, the small RGB model reached a",
        "third of the small lidar model's AP; at 3000 iterations it still trailed it), while",
        "the paper's RGB backbones started from ImageNet weights. Ground-truth",
        "boxes marked ignore are not training targets.",
        "",
        f"## Accuracy on the test split ({len(test)} sequences, {rows.size} frames)",
        "",
        "Dataset-level COCO AP (paper Table I layout) and the paper's metric, mean per-frame AP:",
        "",
        "```",
        format_rows(
            [
                "detector",
                "modality",
                "AP@0.7",
                "AP@0.5",
                "AP@0.5:0.95",
                "frame AP@0.7",
                "frame AP@0.5",
                "frame AP@0.5:0.95",
            ],
            table1,
        ),
        "```",
        "",
        "Mean per-frame AP@0.5:0.95 of fresh predictions (no blocking) by condition",
        f"(test frames: {json.dumps(counts)}):",
        "",
        "```",
        format_rows(["detector", *(c for _, c in cond)], by_light),
        "```",
        "",
        "The order of the paper's Table I (Waymo), checked on these numbers at AP@0.5:0.95, as",
        "the mean per-frame AP (the agent's reward) and as dataset-level COCO AP (the metric of",
        "Table I):",
        "",
        *(
            f"- {text}: " + "; ".join(verdict(m, at_night, pairs) for m in metrics)
            for text, at_night, pairs in orders
        ),
        "",
        "Conditions are not the only thing that differs between these columns: each comes from",
        "other sequences with other traffic. With blocking counted (the Jetson AGX Xavier",
        "profile), `edge-buffet dataset check build/demo-data --table build/demo-table.npz",
        "--sequences 'test-*'` shows which single detector is best in which condition.",
        "",
        "Computed by `python export/model_card.py` from the table written by `edge-buffet table build",
        "--portfolio edge_buffet/assets/demo/portfolio.yaml --data build/demo-data --splits",
        f"policy-train,test` (this card's held {len(t.sequences)} of those sequences, every",
        "test one among them).",
        "",
    ]
    (args.assets / "MODEL_CARD.md").write_text("\n".join(card))
    print("\n".join(card))


if __name__ == "__main__":
    main()
