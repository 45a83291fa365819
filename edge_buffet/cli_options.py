"""The options of each ``edge-buffet`` command, one function per command (in the order
``--help`` lists them); the options several commands share come from
:mod:`edge_buffet.cli_types`. :func:`edge_buffet.cli.build_parser` puts them together.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from edge_buffet.cli_types import (
    FPS_RANGE,
    add_accounting,
    add_csv,
    add_extrapolate,
    add_flag,
    add_json,
    add_lighting,
    add_out,
    add_profile,
    add_providers,
    add_quiet,
    add_seed,
    add_table,
    add_threads,
    bounded,
    fps_list,
    output_file,
    range_arg,
    threads_or_auto,
)

Args = argparse.ArgumentParser
_F = TypeVar("_F", bound=Callable[[Args], None])

POLICY_HELP_CLI = (
    "a policy ONNX file, best:A.onnx[,B.onnx...] (the best of them and the single detectors by "
    "their recorded validation AP), single:NAME, random[:SEED], alternating, "
    "lighting:DARK,BRIGHT[,THRESHOLD] (default: the demo policy, else the lighting heuristic)"
)
_SEQUENCES = "comma-separated sequence names (default: all)"
_RECORDED = "comma-separated detector names (default: all recorded)"
_TABLE_OUT = "table file to write (.npz)"


@dataclass(frozen=True)
class Command:
    """A command of the parser: ``options`` declares its options (None: a group of
    actions, ``metavar`` naming them in its usage)."""

    help: str
    description: str
    options: Callable[[Args], None] | None = None
    metavar: str = "ACTION"


#: every command and group by its path, e.g. ("table", "build"), in ``--help`` order
COMMANDS: dict[tuple[str, ...], Command] = {}


def group(path: str, help: str, description: str, metavar: str = "ACTION") -> None:
    """Declare a command of actions (``table``, ...)."""
    COMMANDS[(path,)] = Command(help, description, None, metavar)


def command(*path: str, help: str, description: str) -> Callable[[_F], _F]:
    """Declare the command at ``path`` whose options the decorated function adds."""

    def register(options: _F) -> _F:
        COMMANDS[path] = Command(help, description, options)
        return options

    return register


group(
    "table",
    "build and inspect prediction tables",
    "Prediction tables hold every detector's prediction on every frame with cached per-frame AP.",
)


@command(
    "table",
    "build",
    help="build a prediction table from recorded detections",
    description="Build a prediction table from recorded detections (KITTI layout or COCO files).",
)
def table_build(p: Args) -> None:
    p.add_argument(
        "--from",
        dest="source",
        choices=["kitti", "coco"],
        help="recorded detections in this layout",
    )
    p.add_argument(
        "--portfolio", type=Path, help="run this portfolio's detectors instead (with --data)"
    )
    p.add_argument("--data", type=Path, help="data folder or COCO-style JSON for --portfolio")
    add_csv(p, "--splits", "with --portfolio: only sequences with these split tags")
    p.add_argument(
        "--root", type=Path, help="KITTI tracking root (label_02/, seqmap.txt, detections/)"
    )
    add_csv(p, "--sequences", _SEQUENCES)
    add_csv(p, "--detectors", _RECORDED)
    p.add_argument(
        "--gt", type=Path, help="COCO-style video JSON with the ground truth (--from coco)"
    )
    p.add_argument(
        "--pred",
        action="append",
        default=[],
        metavar="NAME=FILE[:MODALITY]",
        help="COCO results JSON of one detector (--from coco; repeat per detector)",
    )
    p.add_argument(
        "--image-root", type=Path, help="image folder for --gt (default: the JSON's folder)"
    )
    p.add_argument(
        "--max-age",
        type=bounded(int, 0, 1000, "--max-age"),
        default=15,
        help="cache the AP of predictions up to this many frames old (default 15, at most 1000)",
    )
    _table_build_engine(p)
    add_out(p, _TABLE_OUT)
    add_quiet(p, "no progress bar or summary line")


def _engine(p: Args, what: str) -> None:
    """``--engine local|ray`` and ``--address``."""
    p.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help=f"{what}: here (default) or on a Ray cluster (needs pip install 'edge-buffet[scale]')",
    )
    p.add_argument(
        "--address",
        help="with --engine ray: the Ray cluster to connect to, e.g. ray://HEAD:10001 or auto "
        "(default: start a local one on this machine's CPUs)",
    )


def _table_build_engine(p: Args) -> None:
    _engine(p, "where the detectors run and the AP cache is computed, the same table either way")
    p.add_argument(
        "--workers",
        type=bounded(int, 1, 1024, "--workers"),
        help="with --engine ray: detector actors (default one per CPU Ray reports, at most 32); "
        "each runs with CPUs // workers ONNX Runtime threads",
    )


@command(
    "table",
    "merge",
    help="join prediction tables of the same buffet into one",
    description="Join tables built with the same detectors, classes, IoU settings and max age "
    "(e.g. two recording sessions) into one table holding all their sequences.",
)
def table_merge(p: Args) -> None:
    p.add_argument("tables", type=Path, nargs="+", help="prediction tables (.npz), in order")
    p.add_argument(
        "--prefix",
        action="append",
        metavar="TEXT",
        help="put TEXT before the sequence names of a table (repeat once per table, in order; "
        "'' for none): needed when tables share sequence names",
    )
    add_out(p, _TABLE_OUT)
    add_quiet(p, "no summary line")


@command(
    "table",
    "show",
    help="print a table's sequences, detectors and per-frame AP",
    description="Print sequences, frames, detectors and each detector's mean per-frame AP.",
)
def table_show(p: Args) -> None:
    p.add_argument("table", type=Path, help="prediction table (.npz)")
    add_json(p)
    add_flag(p, "--no-dataset-ap", "skip the dataset-level COCO AP column")


group(
    "profile",
    "inspect latency profiles",
    "Latency profiles turn detector inference time into blocked frames at a frame rate.",
)


@command(
    "profile",
    "show",
    help="latency summary and blocked frames of each detector",
    description="Print each detector's latency summary and the frames it blocks.",
)
def profile_show(p: Args) -> None:
    p.add_argument("profile", help="profile name (see 'profile list') or YAML file")
    p.add_argument(
        "--fps",
        type=fps_list,
        default=[10.0, 15.0, 30.0],
        help="frame rate(s), comma-separated (default 10,15,30)",
    )
    p.add_argument(
        "--mode",
        choices=["quantile", "mean"],
        default="quantile",
        help="which latency sets the blocked frames (default quantile)",
    )
    p.add_argument(
        "--quantile", type=float, default=0.99, help="quantile for --mode quantile (default 0.99)"
    )
    add_json(p)


@command(
    "profile",
    "list",
    help="profiles on the search path",
    description="List the profiles found on $EDGE_BUFFET_PROFILE_PATH, ./profiles and the "
    "bundled folder.",
)
def profile_list(p: Args) -> None:
    """No options."""


@command(
    "calibrate",
    help="measure a latency profile on this device",
    description="Time ONNX models on this device and write a measured latency profile.",
)
def calibrate(p: Args) -> None:
    p.add_argument(
        "--model",
        action="append",
        default=[],
        metavar="NAME=PATH.onnx",
        help="a model to time (repeat per model)",
    )
    p.add_argument("--portfolio", type=Path, help="time every ONNX detector of a portfolio YAML")
    p.add_argument(
        "--policy",
        type=Path,
        action="append",
        default=[],
        help="a policy network (ONNX) to time as well; repeat (e.g. float and int8) to time "
        "them side by side on the same observations, interleaved",
    )
    add_out(p, "profile to write (e.g. profiles/my-device.yaml)")
    p.add_argument(
        "--device-name", help="device name in the profile (default: the --out file name)"
    )
    p.add_argument(
        "--runs",
        type=bounded(int, 1, 100_000, "--runs"),
        default=50,
        help="timed runs per model (default 50, at most 100000)",
    )
    p.add_argument(
        "--warmup",
        type=bounded(int, 0, 10_000, "--warmup"),
        default=5,
        help="untimed warm-up runs (default 5, at most 10000)",
    )
    p.add_argument(
        "--inputs",
        type=Path,
        help="real frames: image, image folder, video, COCO JSON or KITTI root",
    )
    add_providers(
        p, "execution providers in precedence order, e.g. tensorrt,cuda,cpu (default cpu)"
    )
    p.add_argument(
        "--fps", type=fps_list, default=[10.0], help="frame rate(s) for the blocked-frames table"
    )
    p.add_argument(
        "--plot",
        type=output_file,
        help="write a latency histogram per model (PNG; needs matplotlib)",
    )
    add_quiet(p, "no progress bars")


group(
    "detector",
    "train and export detectors (needs the train extra)",
    "Train detectors of the buffet and export them to ONNX.",
)


@command(
    "detector",
    "train",
    help="train one detector",
    description="Train one detector (torchvision Faster R-CNN).",
)
def detector_train(p: Args) -> None:
    _detector_train_data(p)
    _detector_train_schedule(p)
    _detector_train_model(p)
    p.add_argument(
        "--max-iters",
        type=bounded(int, 0, 10**12, "--max-iters"),
        default=0,
        help="stop after N iterations (0: no limit)",
    )
    add_seed(p, default=0)
    add_threads(p, default=2)
    add_flag(p, "--resume", "continue from OUT/checkpoint.pt")
    add_quiet(p)


def _detector_train_data(p: Args) -> None:
    """What to train and on what: architecture, modality, data, output, split and folds."""
    p.add_argument(
        "--arch", required=True, help="fbnet-fpn-lite, resnet18-fpn-lite, fbnet-fpn or resnet50-fpn"
    )
    p.add_argument("--modality", required=True, help="rgb or lidar")
    p.add_argument(
        "--data", type=Path, required=True, help="data folder (annotations.json) or COCO-style JSON"
    )
    add_out(p, "output folder (checkpoint.pt, log.jsonl)", file=False)
    p.add_argument(
        "--split", help="train only on sequences with this split tag, e.g. detector-train"
    )
    p.add_argument(
        "--folds",
        type=bounded(int, 0, 1000, "--folds"),
        default=0,
        help="K folds by sequence (paper: 5)",
    )
    p.add_argument(
        "--holdout",
        type=bounded(int, 0, 999, "--holdout"),
        default=0,
        help="the fold to leave out",
    )


def _detector_train_schedule(p: Args) -> None:
    """Epochs, batch size, optimiser and learning-rate schedule."""
    p.add_argument("--epochs", type=bounded(int, 1, 10**6, "--epochs"), default=10)
    p.add_argument("--batch-size", type=bounded(int, 1, 65536, "--batch-size"), default=4)
    p.add_argument(
        "--lr",
        type=bounded(float, 0.0, 10.0, "--lr"),
        default=1e-3,
        help="learning rate (default 0.001, at most 10)",
    )
    p.add_argument("--optimizer", choices=["adamw", "sgd"], default="adamw")
    p.add_argument(
        "--warmup",
        type=bounded(int, 0, 10**9, "--warmup"),
        default=100,
        help="linear warm-up iterations",
    )
    p.add_argument(
        "--schedule",
        choices=["constant", "cosine"],
        default="constant",
        help="learning rate after warm-up (cosine: decays to 0 at the last iteration)",
    )


def _detector_train_model(p: Args) -> None:
    """Box-head sampling and input resolution of the model."""
    p.add_argument(
        "--roi-samples",
        type=int,
        default=512,
        help="proposals per image in the box head's loss (default 512; fewer is faster on CPU)",
    )
    p.add_argument(
        "--input-scale",
        type=float,
        default=1.0,
        help="resize each frame by this factor inside the model (default 1; 0.5: a "
        "half-resolution detector, boxes still in frame pixels)",
    )


@command(
    "detector",
    "export",
    help="export a checkpoint to ONNX and check parity",
    description="Export to ONNX with metadata; fail unless ONNX Runtime matches PyTorch.",
)
def detector_export(p: Args) -> None:
    p.add_argument("--checkpoint", type=Path, required=True)
    add_out(p, "ONNX file to write")
    for side, other in (("height", "width"), ("width", "height")):
        p.add_argument(
            f"--{side}",
            type=bounded(int, 16, 8192, f"--{side}"),
            help=f"input {side}, with --{other} (default: the training size; 16-8192)",
        )
    add_flag(p, "--dynamic", "any input size")
    p.add_argument(
        "--frames",
        type=Path,
        help="real frames for the parity check (image folder, video, COCO JSON)",
    )


@command(
    "train",
    help="train a detector-choosing policy on a prediction table (needs the train extra)",
    description="Train the detector-choosing policy in BuffetEnv: the paper's Rainbow agent "
    "(default) or the guided learner on the table's exact action values. Validation is "
    "always on sequences that training does not use.",
)
def train(p: Args) -> None:
    add_table(p, help="prediction table (required unless --sweep)")
    p.add_argument("--profile", help="profile name or YAML file (required unless --sweep)")
    p.add_argument("--iou", default="coco", help="reward IoU setting: 0.5, 0.7 or coco (default)")
    add_out(p, "run folder (last.pt, best.pt, log.csv)", file=False)
    p.add_argument("--config", type=Path, help="YAML of agent settings (see RainbowConfig)")
    p.add_argument(
        "--steps",
        type=bounded(int, 1, 10**8, "--steps"),
        help="environment steps (default 300000, the paper's; at most 10^8)",
    )
    add_seed(p)
    p.add_argument(
        "--threads",
        type=threads_or_auto,
        help="torch threads of the updates, at most 1024, or auto (rainbow's default: a short "
        "probe at the start times 1, 2 and all usable CPUs; guided: default 1)",
    )
    _train_updates(p)
    _train_learner(p)
    _train_buffet(p)
    _train_sequences(p)
    add_flag(p, "--resume")
    add_quiet(p)
    p.add_argument(
        "--sweep",
        type=Path,
        metavar="SWEEP.yaml",
        help="train every trial of a sweep file (shared train options, a grid and/or a list "
        "of trials; see README 'Scaling out') into run folders under --out, skipping finished "
        "trials and resuming the others; the best of each IoU setting by validation is "
        "exported to OUT/best/policy-SETTING.onnx (the other training options come from the file)",
    )
    _engine(p, "with --sweep: where the trials run, one after another here or as Ray Tune trials")
    add_flag(
        p, "--dry-run", "with --sweep: check every trial and list them with their state; train none"
    )


def _train_updates(p: Args) -> None:
    """How the updates run and what the values mean: precision, discount, value support."""
    p.add_argument(
        "--precision",
        choices=["auto", "float32", "bf16"],
        help="network passes of the updates: auto (default: bf16 where the start's probe "
        "finds it >= 1.3x faster, as with AMX, else float32), float32 (bit-reproducible with "
        "the same --threads) or bf16",
    )
    p.add_argument(
        "--discount",
        choices=["decision", "frame"],
        help="per frame a decision spans (default; semi-MDP: a detector that blocks k frames "
        "is discounted gamma ** (k + 1), so every frame's AP counts alike, the paper's goal) or "
        "once per decision (the literal Rainbow, biased toward slow detectors)",
    )
    p.add_argument(
        "--support",
        choices=["reward", "frames"],
        help="C51 value support's upper end: (1 + k_max) / (1 - gamma) (reward, default), "
        "or that capped at the longest training sequence's frame count (frames)",
    )


def _train_learner(p: Args) -> None:
    """Which learner, and the guided learner's target, rounds, epochs and ensemble."""
    p.add_argument(
        "--learner",
        choices=["rainbow", "rainbow-all", "guided", "linear"],
        default="rainbow",
        help="rainbow: the paper's agent (default); rainbow-all: Rainbow whose every sampled "
        "state also learns every action's target from the table; guided: a policy network "
        "fitted to the table's exact action values (policy iteration from the best single, or "
        "the oracle's); linear: evaluate's learnability probe with squares as a policy, "
        "linear in the decision-state features and their squares (--observation none+state)",
    )
    p.add_argument(
        "--target",
        choices=["rollout", "oracle"],
        help="guided: fit the hindsight oracle's values (oracle, default) or those of the "
        "previous round's policy, starting from the best single (rollout); linear: the same "
        "choice, rollout by default",
    )
    for name, hi, what in (
        ("rounds", 1000, "policy-iteration rounds (guided and linear; default 3"),
        ("epochs", 10_000, "passes over the states per round (default 12"),
        ("members", 100, "networks averaged in an ensemble (default 5"),
    ):
        p.add_argument(
            f"--{name}",
            type=bounded(int, 1, hi, f"--{name}"),
            help=f"guided: {what}, at most {hi})",
        )


def _train_buffet(p: Args) -> None:
    """The buffet and the environment: detectors, observation, accounting, extrapolation."""
    add_csv(p, "--detectors", "the buffet: a subset of the table's detectors")
    p.add_argument(
        "--observation",
        default="rgb84",
        help="what the policy sees: rgb84 (the paper's), raster84, both or none, each optionally "
        "with decision-state features: +prev +age +boxes +bright +motion +flow, +state (those "
        "six), +state-noimage (prev, age, boxes), +sharp (the frame's full-resolution "
        "sharpness), e.g. raster84+state-noimage or none+state+sharp (default rgb84)",
    )
    add_accounting(p)
    add_extrapolate(p)


def _train_sequences(p: Args) -> None:
    """Which sequences train and which validate."""
    add_csv(p, "--train-sequences", "names or prefixes ending in * (default: all but validation)")
    add_csv(
        p,
        "--val-sequences",
        "validation sequences, never trained on (default: every 5th training sequence)",
    )


group("export", "export a trained policy to ONNX", "Export trained models to ONNX.", "WHAT")


@command(
    "export",
    "policy",
    help="the Q-network of a run",
    description="Export a run's Q-network with metadata.",
)
def export_policy(p: Args) -> None:
    p.add_argument("--run", type=Path, required=True, help="run folder (or a checkpoint file)")
    p.add_argument("--which", choices=["best", "last"], default="best")
    add_flag(
        p,
        "--safe",
        "if the policy lost to a single detector on its validation sequences (with --margin: "
        "the margined policy), write that detector as the policy instead (metadata says so)",
    )
    p.add_argument(
        "--margin",
        metavar="auto|off|DELTA",
        help="deploy the policy behind its fallback, the best single detector on its "
        "validation sequences: follow it only where its choice scores more than DELTA above "
        "the fallback's (in the network's units); auto: the best of a grid on the validation "
        "sequences (default: off)",
    )
    add_out(p)
    _export_reduction(p)


def _export_reduction(p: Args) -> None:
    """``--quantize`` / ``--precision`` and the gate's settings."""
    p.add_argument(
        "--quantize",
        choices=["int8"],
        help="int8: ONNX Runtime static quantization calibrated on observations of the run's "
        "training sequences (--run may then be an exported float policy .onnx)",
    )
    p.add_argument(
        "--precision",
        choices=["fp32", "fp16"],
        default="fp32",
        help="fp16: half precision, for GPU providers (checked on CPU; default fp32)",
    )
    p.add_argument(
        "--calibration-size",
        type=bounded(int, 1, 100_000, "--calibration-size"),
        default=1024,
        help="training observations int8 is calibrated on (default 1024, at most 100000)",
    )
    add_seed(p, default=0, help="seed of the calibration draw (default 0)")
    p.add_argument(
        "--min-agreement",
        type=bounded(float, 0.0, 1.0, "--min-agreement"),
        default=0.99,
        help="gate: share of validation observations where argmax equals the float "
        "model's (default 0.99)",
    )
    p.add_argument(
        "--max-ap-change",
        type=bounded(float, 0.0, 1.0, "--max-ap-change"),
        default=0.002,
        help="gate: largest |validation AP change| from the float model (default 0.002)",
    )
    add_table(p, help="table the gate plays on (default: the one the run was trained on)")
    p.add_argument(
        "--profile", help="latency profile of the gate (default: the one the run was trained with)"
    )


@command(
    "run",
    help="run the buffet on a video stream (no arguments: the bundled demo)",
    description="Schedule a detector buffet over a stream in real time: one decision whenever "
    "the device is free, one output per frame (the latest prediction carried forward). "
    "With no arguments: the bundled demo (a synthetic day-to-night stream with RGB and lidar, "
    "the demo portfolio and policy, the Jetson AGX Xavier profile on a simulated device clock). "
    "A policy or buffet that cannot act on the source (a named detector whose modality it "
    "lacks, no detector it can feed, a --modality-source of another frame size) is refused "
    "before the first frame unless --allow-fallback. SIGINT/SIGTERM stop the run within half "
    "a second and write the summary (complete: false); a second signal ends it at once, "
    "still writing the summary. Exit status: 0 the run ended (the source's end, --frames, "
    "or a SIGINT/SIGTERM), 2 bad input (one line, before the first frame), 3 a live source "
    "was lost mid-run (summary: source_lost), 130 a second signal.",
)
def run(p: Args) -> None:
    """The source, the buffet and the policy, the clock; then :func:`_run_timing`,
    :func:`_run_outputs`, the comparison and what is printed."""
    p.add_argument(
        "--source",
        help="video file, camera (0, /dev/video0), stream URL (rtsp://, tcp:// or udp:// "
        "MPEG-TS, http(s):// MJPEG), GStreamer pipeline ('... ! appsink'), image folder, or a "
        "data set (folder with annotations.json, COCO-style JSON, KITTI tracking root)",
    )
    p.add_argument(
        "--modality-source",
        action="append",
        default=[],
        metavar="MODALITY=SOURCE",
        help="a second source for one modality, paired frame by frame (e.g. lidar=DIR); repeat",
    )
    p.add_argument("--sequence", help="data set or table sequence (default: the first)")
    add_table(p, help="prediction table: replay its detectors' outputs")
    p.add_argument("--portfolio", type=Path, help="portfolio YAML (default: the demo buffet)")
    p.add_argument("--policy", help=POLICY_HELP_CLI)
    add_profile(p, "")
    p.add_argument(
        "--clock",
        default="device",
        help="device[:PROFILE] (simulated device: profile latencies, seeded; default) or wall "
        "(real inference times on this machine)",
    )
    _run_timing(p)
    _run_live(p)
    _run_outputs(p)
    add_seed(p, default=0)
    p.add_argument(
        "--compare",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="then replay the same stream with each detector alone and print their AP beside "
        "the run's (default: on for the bundled demo and for --table sources; a file or "
        "folder source is read again, a live one cannot be)",
    )
    add_flag(
        p,
        "--allow-fallback",
        "run a policy or buffet that cannot act on the source anyway, with the fallback "
        "(said on stderr and in the summary's fallback): a detector the source cannot feed is "
        "masked (the first one it can feed runs instead); with none it can feed, every frame is "
        "answered with no boxes; --modality-source frames of another size are scaled to the "
        "main source's (default: refuse before the first frame)",
    )
    add_json(p, "print the summary as JSON")
    add_quiet(p, "no live console line")


def _run_timing(p: Args) -> None:
    """``run``'s timing: latencies, extrapolation, frame rate and count, pacing, faults."""
    p.add_argument("--latency-mode", choices=["quantile", "mean", "sampled"], default="quantile")
    add_extrapolate(p)
    p.add_argument(
        "--fps",
        type=bounded(float, *FPS_RANGE, "--fps"),
        help="frame rate (default: the source's)",
    )
    p.add_argument(
        "--frames",
        type=bounded(int, 1, 10**12, "--frames"),
        help="stop after N frames (demo default 600)",
    )
    add_flag(p, "--realtime", "device clock: pace at the frame rate")
    p.add_argument(
        "--timeout-ms",
        type=bounded(float, 1.0, 3.6e6, "--timeout-ms"),
        help="detector timeout, one for all (default per detector: max(1 s, 5x its profile p99), "
        "on both clocks)",
    )
    p.add_argument(
        "--cooldown",
        type=bounded(int, 0, 10**9, "--cooldown"),
        default=50,
        help="frames a faulty detector stays masked (50)",
    )
    add_providers(p, "ONNX Runtime providers")


def _run_live(p: Args) -> None:
    """``run``'s live sources: reconnects, stall timeout, RTSP transport."""
    p.add_argument(
        "--reconnect",
        type=bounded(int, 0, 1000, "--reconnect"),
        default=3,
        help="a live source that ends, fails or stalls is opened again up to N times, waiting "
        "0.5 s doubling (at most 5 s) before each (default 3; 0: the run ends, source lost)",
    )
    p.add_argument(
        "--stall-timeout",
        type=bounded(float, 0.1, 3600.0, "--stall-timeout"),
        default=5.0,
        help="seconds without a frame from a stream URL that count as a stall (then "
        "--reconnect; default 5)",
    )
    p.add_argument(
        "--rtsp-transport",
        choices=["tcp", "udp"],
        help="transport of an rtsp:// source (default: FFmpeg's, UDP then TCP)",
    )
    p.add_argument(
        "--serve",
        metavar="[HOST:]PORT",
        help="serve a live view of the run at http://HOST:PORT/ (the annotated frames, the "
        "detector per frame, age and latency plots, counts, faults; HOST defaults to "
        "127.0.0.1, this machine only)",
    )


def _run_outputs(p: Args) -> None:
    """``run``'s output folder and extra output files."""
    add_out(
        p,
        "output folder (default ./edge-buffet-out): frames.jsonl as it goes, summary.json "
        "at the end; a RUNNING file while the run goes (it stays, with no summary.json, if the "
        "run is killed)",
        file=False,
        default=Path("edge-buffet-out"),
    )
    add_flag(
        p,
        "--overwrite",
        "replace an earlier run's outputs in --out (frames.jsonl, summary.json, RUNNING, "
        "stale temporary files) and the --mot/--coco/--video files; nothing else is removed "
        "(default: refuse them)",
    )
    p.add_argument("--mot", type=output_file, help="also write MOT-challenge txt here (at the end)")
    p.add_argument(
        "--coco", type=output_file, help="also write COCO results JSON here (at the end)"
    )
    p.add_argument(
        "--video",
        type=output_file,
        help="also write an annotated video here: .avi (MJPEG; if the run is killed it plays up "
        "to its last 32 KiB), .mkv (smaller; a kill loses the last 256 KiB) or .mp4 (renamed "
        "into place at the end)",
    )


@command(
    "evaluate",
    help="mean per-frame AP of every policy (paper Table III)",
    description="Evaluate single detectors, random, alternating, the lighting heuristic and the "
    "hindsight oracle on a prediction table under a latency profile.",
)
def evaluate(p: Args) -> None:
    add_table(p, required=True)
    add_profile(p)
    add_csv(p, "--detectors", "the buffet: a subset of the table's detectors (default all)")
    add_accounting(p)
    add_extrapolate(p)
    p.add_argument("--without", help="also evaluate random and alternating without this detector")
    add_lighting(p, "lighting heuristic detectors")
    p.add_argument(
        "--policy",
        action="append",
        default=[],
        help="a learned policy (ONNX), or best:A.onnx,B.onnx (the best of them and the singles by "
        "recorded validation); repeat",
    )
    p.add_argument(
        "--sweep",
        type=Path,
        metavar="DIR",
        help="a train --sweep folder: every finished trial's policy is evaluated, and one "
        "table lists the trials with their validation AP and the one picked per setting",
    )
    add_csv(
        p,
        "--sequences",
        "evaluate on these sequences only: names or prefixes ending in * (default all)",
    )
    add_out(
        p,
        "write results.json, .csv and .md here, and the plots ap.png, usage.png and "
        "timeline.png (with matplotlib)",
        file=False,
        required=False,
    )
    add_flag(p, "--no-plots", "with --out: tables only")
    add_json(p, None)
    add_csv(
        p,
        "--probe-train",
        "sequences to fit the learnability probe (and, where frames carry lighting and "
        "motion tags, the known-conditions yardstick) and to tune the lighting heuristic's "
        "threshold on (default: the table's sequences that are not evaluated; at least 2 for "
        "the probe; with none, the heuristic is tuned on the evaluated ones and says so)",
    )
    add_flag(p, "--no-probe", "leave out the probe and known-conditions rows")
    add_flag(
        p,
        "--probe-squares",
        "the probe also weighs each feature's square, so one feature can send both its ends "
        "to one detector (the darkest frames and a low sun's glare both to lidar)",
    )
    p.add_argument(
        "--bootstrap",
        type=bounded(int, 0, 1_000_000, "--bootstrap"),
        default=10_000,
        metavar="N",
        help="draws of a paired bootstrap over the evaluated sequences of each learned "
        "policy's and the lighting heuristic's lead over the best single detector: a 90 %% "
        "interval of the lead and of its share of the gap (default 10000; 0: none)",
    )


group("dataset", "convert datasets", "Convert datasets between layouts.")


@command(
    "dataset",
    "export",
    help="write a KITTI tracking root as COCO-style JSON",
    description="Write ground truth (gt.json) and each recorded detector (NAME.results.json) "
    "of a KITTI tracking root as COCO-style files.",
)
def dataset_export(p: Args) -> None:
    p.add_argument("--from", dest="source", choices=["kitti"], default="kitti", help="input layout")
    p.add_argument("--root", type=Path, required=True, help="KITTI tracking root")
    add_csv(p, "--sequences", _SEQUENCES)
    add_csv(p, "--detectors", _RECORDED)
    add_out(p, "output folder (created)", file=False)


@command(
    "dataset",
    "synth",
    help="generate the synthetic RGB + lidar driving world",
    description="Generate 10 Hz synthetic driving sequences (RGB camera and projected lidar, "
    "ground truth, condition tags) in the COCO-style layout.",
)
def dataset_synth(p: Args) -> None:
    add_out(p, "output folder (must not hold a data set yet)", file=False)
    p.add_argument(
        "--preset",
        choices=["tiny", "demo", "stream"],
        help="a named configuration (flags override it)",
    )
    p.add_argument(
        "--sequences",
        type=bounded(int, 1, 10_000, "--sequences"),
        help="number of sequences (default 4, or the preset's; at most 10000)",
    )
    p.add_argument(
        "--frames",
        type=bounded(int, 1, 100_000, "--frames"),
        help="frames per sequence (default 100, or the preset's; at most 100000)",
    )
    add_seed(p, default=0, help="random seed (default 0): same seed, same bytes")
    p.add_argument("--width", type=int, help="image width (default 480)")
    p.add_argument("--height", type=int, help="image height (default 288)")
    p.add_argument(
        "--rgb-format",
        choices=["png", "jpg"],
        help="RGB file format (default png; jpg is ~10x smaller)",
    )
    p.add_argument(
        "--lidar-beams",
        type=int,
        choices=[8, 16, 32],
        help="lidar beams (default 32, or the preset's: the demo and stream presets use 8)",
    )
    p.add_argument(
        "--lidar-lag",
        type=float,
        metavar="S",
        help="the lidar scan paired with an image is up to S seconds older (default 0.1: "
        "one sweep of an untriggered 10 Hz lidar; 0: synchronous)",
    )
    p.add_argument(
        "--cruise",
        type=range_arg,
        metavar="MIN,MAX",
        help="the ego's cruising speed range in m/s (default 6,11: urban)",
    )
    p.add_argument(
        "--stop-probability",
        type=float,
        metavar="P",
        help="chance of a stop at each intersection (default 0.6; 0: never stops)",
    )
    p.add_argument(
        "--stop-wait",
        type=range_arg,
        metavar="MIN,MAX",
        help="how long a stop lasts in s (default 4,25)",
    )
    p.add_argument(
        "--traffic",
        type=bounded(float, 0, 10, "--traffic"),
        metavar="X",
        help="density of the road users beside the ego lane, relative to the defaults "
        "(default 1, or the preset's: the demo and stream presets use 2; 0: only the cars "
        "ahead; at most 10)",
    )
    p.add_argument(
        "--max-exposure",
        type=bounded(float, 0, 0.1, "--max-exposure"),
        metavar="S",
        help="the camera's longest exposure in s: the auto-exposure lengthens it in the dark "
        "and the ego's motion blurs the image over it (default 0: every image sharp; "
        "at most 0.1, a frame)",
    )
    p.add_argument(
        "--lamp-glare",
        type=bounded(float, 0, 100, "--lamp-glare"),
        metavar="G",
        help="the veiling glare of oncoming headlights in the dark: a halo around each "
        "lamp, G times full scale at its centre for a lamp 25 m away (default 0: only the "
        "lamps' own glow; at most 100)",
    )
    p.add_argument(
        "--wet-glass",
        type=bounded(float, 0, 0.9, "--wet-glass"),
        metavar="F",
        help="rain on the windshield: drops gather between two sweeps of the wiper until "
        "they cover F of the image, show the scene out of focus and scatter the lamps' "
        "light (default: the preset's, 0.4 for demo and stream, else 0, a dry windshield; "
        "at most 0.9)",
    )
    p.add_argument(
        "--lamp-layout",
        type=bounded(float, 0, 1, "--lamp-layout"),
        metavar="X",
        help="how much the places of the cars' lamps vary from car to car: at 1 they lie "
        "0.25-0.45 of the width out and 0.46-1.3 m up (default 0: every car's at 0.35 of "
        "its width and 0.6 of its body's height; at most 1)",
    )
    p.add_argument(
        "--preview", type=output_file, help="write a contact sheet PNG of the first sequence"
    )
    add_quiet(p, "no progress bar")


@command(
    "dataset",
    "check",
    help="how hard a data set is: simple lidar baseline and per-sensor detectability",
    description="Score a lidar connected-components baseline and count the objects the RGB "
    "camera and the lidar can see, overall, per lighting condition and per size.",
)
def dataset_check(p: Args) -> None:
    p.add_argument("data", type=Path, help="data folder (with annotations.json) or COCO-style JSON")
    p.add_argument(
        "--max-frames",
        type=bounded(int, 1, 10**9, "--max-frames"),
        default=400,
        help="frames to sample at most (default 400)",
    )
    add_table(
        p,
        help="a prediction table of a buffet on this data: also show the regime per condition "
        "(best single and best fixed pattern with blocking counted, lighting heuristic, "
        "probe and known-conditions yardstick fitted on the table's other sequences, oracle)",
    )
    add_profile(p, " for --table")
    add_csv(
        p,
        "--sequences",
        "with --table: the sequences to report (names or globs; default all, no probe)",
    )
    add_lighting(p, "with --table: add the lighting heuristic with these two detectors")
    add_json(p)
