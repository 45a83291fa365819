"""Detector latencies on this machine, measured by ``edge-buffet calibrate``.

    .venv/bin/python bench/bench_latency.py [--runs 20]

1. The paper's detectors at 480x640 (Faster R-CNN with ResNet-50-FPN and with FBNet-C,
   random init: latency does not depend on the weights, except through the number of
   boxes that reach NMS), exported to ONNX in a temporary folder. Needs torch (the
   ``train`` extra); skipped without it. A lidar twin has the same graph as its RGB
   model (3-channel input), so one model per architecture is timed.
2. The bundled demo portfolio (four detectors) and the demo policy, at their own sizes.

Each is printed beside the Jetson AGX Xavier profile's timing for the same name, with
the frames it blocks at 10 fps here and there.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from speedrow import row

from edge_buffet.core.latency import LatencyProfile, Timing, load_profile

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "edge_buffet" / "assets" / "demo"
FPS = 10.0


def export_paper_models(folder: Path) -> dict[str, Path]:
    import torch

    from edge_buffet.zoo.export import export_detector
    from edge_buffet.zoo.models import build_detector

    torch.manual_seed(0)
    out = {}
    for arch, name in (("resnet50-fpn", "resnet50-fpn-rgb"), ("fbnet-fpn", "fbnet-rgb")):
        model = build_detector(arch, 3, (480, 640))
        path = folder / f"{name}.onnx"
        export_detector(model, path, ["car", "pedestrian", "cyclist"], "rgb", (480, 640))
        out[name] = path
    return out


def calibrate(args: list[str], out: Path, runs: int) -> LatencyProfile:
    cmd = [sys.executable, "-m", "edge_buffet", "calibrate", *args, "--out", str(out)]
    cmd += ["--runs", str(runs), "--quiet"]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if res.returncode:
        raise SystemExit(f"calibrate failed: {res.stderr.strip()[-500:]}")
    return load_profile(out)


def table(title: str, measured: LatencyProfile, reference: LatencyProfile) -> None:
    print(f"{title} (calibrate, ONNX Runtime {next(iter(measured.detectors.values())).provider})")
    print(
        f"  {'model':<22}{'input':>10}{'mean':>9}{'p50':>9}{'p99':>9}{'e2e p50':>9}"
        f"{'blocks@10fps':>14}{'Xavier mean':>13}{'Xavier blocks':>15}"
    )
    # (name, timing here, timing on the Xavier, blocked frames here and there)
    rows: list[tuple[str, Timing, Timing | None, object, object]] = [
        (
            name,
            t,
            reference.detectors.get(name),
            measured.blocked_frames(name, FPS),
            reference.blocked_frames(name, FPS) if name in reference.detectors else "-",
        )
        for name, t in measured.detectors.items()
    ]
    if measured.policy is not None:  # the policy blocks nothing by itself
        rows.append(("policy", measured.policy, reference.policy, "-", "-"))
    for name, t, ref, block, ref_block in rows:
        size = "x".join(map(str, t.input_size)) if t.input_size else "-"
        e2e = f"{t.end_to_end.p50:9.1f}" if t.end_to_end is not None else f"{'-':>9}"
        ref_mean = f"{ref.mean():13.1f}" if ref is not None else f"{'-':>13}"
        print(
            f"  {name:<22}{size:>10}{t.summary.mean:9.1f}{t.summary.p50:9.1f}{t.summary.p99:9.1f}"
            f"{e2e}{block:>14}{ref_mean}{ref_block:>15}"
        )
    print("  (ms; e2e: pre-processing of a frame + model + decoding)")
    size = next((t.input_size for _, t, *_ in rows if t.input_size), None)
    row(
        f"{title}"
        + (f" at {size[0]}x{size[1]}" if size and "at " not in title else "")
        + " (ONNX Runtime, CPU provider), mean ms",
        ", ".join(
            f"{name} {t.summary.mean:.1f}"
            + (f" ({block} blocked at 10 Hz)" if block != "-" else "")
            for name, t, _, block, _ in rows
        ),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="timed runs per model (default 20)")
    args = ap.parse_args()
    xavier = load_profile("jetson-agx-xavier")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        try:
            paper = export_paper_models(folder)
        except ImportError:
            print("paper detectors: skipped (torch is not installed; pip install '.[train]')")
        else:
            models = [a for n, p in paper.items() for a in ("--model", f"{n}={p}")]
            table(
                "paper detectors at 480x640",
                calibrate(models, folder / "paper.yaml", args.runs),
                xavier,
            )
        portfolio = ["--portfolio", str(DEMO / "portfolio.yaml")]
        portfolio += ["--policy", str(DEMO / "policy.onnx")]
        table(
            "demo portfolio",
            calibrate(portfolio, folder / "demo.yaml", max(args.runs, 50)),
            xavier,
        )


if __name__ == "__main__":
    main()
