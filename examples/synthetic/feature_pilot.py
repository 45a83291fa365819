"""Would one more decision-state feature help the linear learner? A pilot on a built table.

Each candidate is one number per decision, read from what a robot has at that moment:

* from the held prediction (the latest one, made by the detector that ran last):
  ``conf`` its boxes' mean score, ``top`` their highest score, ``small`` the share of
  boxes under 24 px tall, ``height`` their median height (log scale), ``lowconf`` the
  number of boxes scored under 0.5;
* from the data set's frame tags (``--data``, the data set the table was built from):
  ``lag`` the age of the lidar sweep paired with the frame (a robot has both sensors'
  timestamps), ``speed`` the ego's speed and ``accel`` its change since the frame before
  (a robot has its odometry);
* from the frame's RGB image at full size (``--data``): ``contrast`` the standard
  deviation of its grey levels (fog and a low sun's veil flatten it), ``warm`` its mean
  red minus its mean blue (dusk and tunnel lamps tint it), ``dark`` the share of its
  pixels under grey level 16 (what the low beams leave black);
* yardsticks a robot does not have, from the table's own condition tags (a perfect
  sensor of the condition): ``true-glare``, ``true-rain``, ``true-fog`` and
  ``true-night``, 255 on the frames in that condition and 0 elsewhere;
* yardsticks that read the table's per-frame AP itself, for two detectors A and B
  (``--pair``, default big and small RGB), at the setting being fitted: ``recent-gap``
  A's fresh AP minus B's, averaged over the 10 frames before the decision (``--recent``:
  what a robot that knew how each had done in this drive lately would have), and
  ``hindsight-gap`` the AP of A's prediction of the decision frame, held over the frames
  a decision of A covers, minus B's fresh AP on those frames (hindsight on the decision's
  own outcome: it shows what a feature that carries the answer gives this learner), both
  as 128 + 255 x the difference, clipped;
* yardsticks with one column per detector of the buffet, from the table's per-frame AP
  at the setting being fitted: ``recent-all`` how each detector's prediction did over
  the ``--recent`` frames before the decision (the mean, over the frames r in that window
  whose whole decision would have ended before it, of the AP of its prediction of r held
  over the frames a decision of it covers: ground truth a robot does not have, the most a
  feature of how each detector has done lately could carry; with no such frame yet, its
  mean on the training sequences), and ``hindsight-all`` that value at the decision frame
  itself (foresight of every choice's own outcome), both as 255 x the AP;
* ``true-sizes``, a yardstick from the table's ground truth: the frame's boxes that count
  (not ignore regions) under 12, 12-24, 24-48 and over 48 px tall, and in all, 16 x each
  count clipped to 255 (a perfect sensor of the scene's make-up by size).

For each, the linear learner (``train --learner linear``'s fit: the probe with squares,
policy iteration on the training sequences, its round picked on the validation ones) is
fitted on ``none+state`` plus the candidate and scored on the validation sequences (never
the test ones), beside ``none+state`` alone, at each IoU setting (paper accounting, hold,
Jetson AGX Xavier profile).

A one-number candidate takes the slot of the ``sharp`` feature (the env's decision state carries
it as the sharpness that draws that plane value), so the learner, its squares and its
per-previous-action weights treat it as they would a real feature; no code of the
package changes. The per-detector yardsticks and ``true-sizes`` are appended as columns
instead (``fit_probe``'s ``extra``), which the learner treats the same way.

    python examples/synthetic/feature_pilot.py --table build/demo-table.npz \\
        --data build/demo-data conf top small height lowconf lag speed accel
        # about 20 s a feature and setting on 2 cores
    python examples/synthetic/feature_pilot.py recent-all hindsight-all --recent 5  # 2 min

The default split is ``run.sh``'s (40 training, 16 validation sequences).
"""

from __future__ import annotations

import argparse
import functools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

TRAIN = ",".join(f"policy-train-{i:03d}" for i in (*range(16, 32), *range(56, 80)))
VAL = ",".join(f"policy-train-{i:03d}" for i in (*range(48, 56), *range(80, 88)))
FROM_BOXES = ("conf", "top", "small", "height", "lowconf")
FROM_TAGS = {"lag": "lidar_lag", "speed": "ego_speed", "accel": "ego_speed"}
FROM_IMAGE = ("contrast", "warm", "dark")
#: the privileged yardsticks: (condition group, value) of the table's tags
FROM_CONDITIONS = {
    "true-glare": ("glare", "glare"),
    "true-rain": ("weather", "rain"),
    "true-fog": ("weather", "fog"),
    "true-night": ("lighting", "night"),
}
#: the yardsticks that read the table's per-frame AP of ``--pair``
FROM_GAPS = ("recent-gap", "hindsight-gap")
#: the yardsticks with a column per detector, from the table's per-frame AP
FROM_OWN = ("recent-all", "hindsight-all")
#: the ground-truth yardstick's height bins in pixels (its columns: one per bin, and all)
SIZE_BINS = (0.0, 12.0, 24.0, 48.0, float("inf"))
RECENT_FRAMES = 10
FROM_TRUTH = ("true-sizes",)
COLUMNS = (*FROM_OWN, *FROM_TRUTH)  # the candidates given as extra columns
CANDIDATES = (*FROM_BOXES, *FROM_TAGS, *FROM_IMAGE, *FROM_CONDITIONS, *FROM_GAPS, *COLUMNS)
SMALL_PX = 24.0  # a box under this many pixels tall counts as small


def box_value(feature: str, scores: np.ndarray, xyxy: np.ndarray) -> float:
    """A held-prediction candidate (0..255) from its boxes' scores and corners."""
    if len(scores) == 0:
        return 0.0
    h = xyxy[:, 3] - xyxy[:, 1]
    if feature == "conf":
        return 255 * float(scores.mean())
    if feature == "top":
        return 255 * float(scores.max())
    if feature == "small":
        return 255 * float((h < SMALL_PX).mean())
    if feature == "height":
        return min(255.0, 40 * float(np.log2(1 + np.median(h))))
    return min(255.0, 16 * float((scores < 0.5).sum()))  # lowconf


@functools.cache
def _pilot() -> dict[str, Any]:
    """contrast_pilot.py's names (its sequence window and window mean), loaded once."""
    import runpy

    return runpy.run_path(str(Path(__file__).with_name("contrast_pilot.py")))


def held_mean(table: Any, setting: str, detector: int, covered: int) -> np.ndarray:
    """At each row, the mean AP at ``setting`` of ``detector``'s prediction of that frame
    held over the ``covered`` frames from it (1 + the frames a decision of it blocks), cut
    to the row's sequence."""
    _, last, _ = _pilot()["sequence_window"](table, 0, covered - 1)
    return np.array(
        [
            np.mean([table.ap(detector, r, e, setting) for e in range(r, int(last[r]) + 1)])
            for r in range(table.num_frames)
        ]
    )


def gap_plane(
    feature: str,
    table: Any,
    setting: str,
    pair: tuple[str, str],
    covered: int,
    recent: int = RECENT_FRAMES,
) -> np.ndarray:
    """A :data:`FROM_GAPS` yardstick (0..255) at every row of ``table`` at ``setting``,
    for the detectors ``pair`` (A, B); ``covered``: the frames a decision of A covers
    (1 + the frames it blocks); ``recent``: the frames before a decision that
    ``recent-gap`` averages. A sequence's first frame has no recent frames: 128."""
    pilot = _pilot()
    a, b = table.detector(pair[0]), table.detector(pair[1])
    fresh = table.ap_cache[table.setting(setting), :, :, 0]
    if feature == "recent-gap":  # the window ends the row before: empty at a start
        lo, hi, _ = pilot["sequence_window"](table, recent, -1)
        diff = np.nan_to_num(pilot["window_mean"](fresh[a] - fresh[b], lo, hi), nan=0.0)
    else:  # A held over its decision's frames against B's fresh AP on the same frames
        _, last, _ = pilot["sequence_window"](table, 0, covered - 1)
        ahead = [float(np.mean(fresh[b, r : int(last[r]) + 1])) for r in range(table.num_frames)]
        diff = held_mean(table, setting, a, covered) - np.array(ahead)
    return np.clip(128 + 255 * diff, 0, 255)


def own_values(table: Any, setting: str, covered: list[int]) -> np.ndarray:
    """(rows, detectors): at each row, the mean AP at ``setting`` of each detector's
    prediction of that frame held over the ``covered[d]`` frames from it (1 + the frames
    a decision of it blocks), cut to the row's sequence."""
    return np.stack([held_mean(table, setting, d, c) for d, c in enumerate(covered)], axis=1)


def own_plane(
    feature: str,
    table: Any,
    setting: str,
    covered: list[int],
    fill_rows: np.ndarray,
    recent: int = RECENT_FRAMES,
    own: np.ndarray | None = None,
) -> np.ndarray:
    """A :data:`FROM_OWN` yardstick (rows, detectors), 255 x the AP: ``hindsight-all``
    :func:`own_values` at the row itself, ``recent-all`` their mean over the rows r' from
    ``recent`` before the row whose covered frames all lie before it (r' + covered - 1 <
    row); where there is none, the mean of :func:`own_values` over ``fill_rows`` (the
    training sequences' rows). ``own``: those values if already computed."""
    own = own_values(table, setting, covered) if own is None else own
    if feature == "hindsight-all":
        return 255 * own
    pilot = _pilot()
    out = np.zeros_like(own)
    for d, c in enumerate(covered):
        lo, hi, _ = pilot["sequence_window"](table, recent, -c)
        hi = np.maximum(hi, lo - 1)  # empty, and never before the table's first row
        out[:, d] = pilot["window_mean"](own[:, d], lo, hi)
    fill = own[fill_rows].mean(axis=0)
    return 255 * np.where(np.isnan(out), fill[None, :], out)


def size_counts(table: Any) -> np.ndarray:
    """``true-sizes`` (rows, bins + 1): each frame's ground-truth boxes that count, by
    height in :data:`SIZE_BINS`, and in all; 16 x the count, clipped to 255."""
    out = np.zeros((table.num_frames, len(SIZE_BINS)))
    for r in range(table.num_frames):
        gt = table.gt(r)
        keep = ~np.asarray(gt.ignore, bool)
        h = (gt.xyxy[:, 3] - gt.xyxy[:, 1])[keep]
        out[r, :-1] = np.histogram(h, bins=SIZE_BINS)[0]
        out[r, -1] = keep.sum()
    return np.minimum(255.0, 16 * out)


def frame_tags(data: Path, table: Any, tag: str) -> np.ndarray:
    """One numeric tag's value at every table row, from the data set the table was built
    from (``ap_by_tag.py``'s reader); a frame without a finite value is one line naming it."""
    import runpy

    from edge_buffet.core.errors import InputError

    reader = runpy.run_path(str(Path(__file__).with_name("ap_by_tag.py")))["tag_values"]
    out = np.asarray(reader(table, str(data), tag), np.float64)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        r = int(bad[0])
        q = table.sequences[int(table.sequence_of_rows()[r])]
        raise InputError(
            f"{data}: frame {int(table.frame_index[r])} of {q.name!r} has no numeric {tag!r} tag"
        )
    return out


def image_stats(data: Path, table: Any, sequences: list[str]) -> dict[str, np.ndarray]:
    """Each :data:`FROM_IMAGE` candidate (0..255) at every row of ``table`` in
    ``sequences``, from the RGB images of the data set the table was built from (0 on the
    other rows, which no fit reads)."""
    from edge_buffet.core.errors import InputError
    from edge_buffet.data.coco import read_coco_dataset

    dataset = read_coco_dataset(data / "annotations.json" if data.is_dir() else data)
    out = {f: np.zeros(table.num_frames) for f in FROM_IMAGE}
    grey_weights = np.array([0.299, 0.587, 0.114])
    for q in table.sequences:
        if q.name not in sequences:
            continue
        frames = {f.index: f for f in dataset.sequence(q.name).frames}
        for r in range(q.start, q.start + q.length):
            frame = frames.get(int(table.frame_index[r]))
            if frame is None or "rgb" not in frame.modalities:
                raise InputError(
                    f"{data}: no RGB image for frame {int(table.frame_index[r])} of {q.name!r}"
                )
            img = frame.image("rgb").astype(np.float32)
            grey = img @ grey_weights.astype(np.float32)
            out["contrast"][r] = min(255.0, 4 * float(grey.std()))
            warm = float(img[..., 0].mean() - img[..., 2].mean())
            out["warm"][r] = float(np.clip(128 + 4 * warm, 0, 255))
            out["dark"][r] = 255 * float((grey < 16).mean())
    return out


def candidate_values(
    feature: str, table: Any, data: Path | None, read: dict[str, np.ndarray] | None = None
) -> Any:
    """``value(key)`` for the env's observation keys (row, detector, prediction row, seq);
    ``read``: the tags already read, by name (``speed`` and ``accel`` share one)."""
    from edge_buffet.core.errors import InputError

    if feature in FROM_BOXES:
        rows = table.pred_rows

        def held(key: tuple[int, int, int, int]) -> float:
            _, det, prow, _ = key
            if det < 0:
                return 0.0
            r = rows[det]
            a, e = int(r.offsets[prow]), int(r.offsets[prow + 1])
            return box_value(feature, r.fields["scores"][a:e], r.fields["xyxy"][a:e])

        return held
    if feature in FROM_CONDITIONS:
        group, value = FROM_CONDITIONS[feature]
        if group not in table.conditions:
            raise InputError(
                f"candidate {feature!r}: the table's frames carry no {group!r} condition tags"
            )
        flag = np.where(table.conditions[group] == value, 255.0, 0.0)
        return lambda key: float(flag[key[0]])
    if data is None:
        raise InputError(f"candidate {feature!r} reads the data set's frames: pass --data")
    read = {} if read is None else read
    if feature in FROM_IMAGE:
        if feature not in read:
            raise InputError(f"candidate {feature!r}: the images were not read (image_stats)")
        plane = read[feature]
        return lambda key: float(plane[key[0]])
    tag = FROM_TAGS[feature]
    if tag not in read:
        read[tag] = frame_tags(data, table, tag)
    tags = read[tag]
    first = np.zeros(table.num_frames, bool)
    first[[q.start for q in table.sequences]] = True

    def tagged(key: tuple[int, int, int, int]) -> float:
        row = key[0]
        if feature == "lag":
            return min(255.0, 255 * tags[row] / 0.1)  # 0.1 s: a sweep of a 10 Hz lidar
        if feature == "speed":
            return min(255.0, 255 * tags[row] / 15)  # 15 m/s: above the urban cruise
        dv = 0.0 if first[row] else tags[row] - tags[row - 1]
        return float(np.clip(128 + 128 * dv / 0.5, 0, 255))  # accel: +-0.5 m/s a frame

    return tagged


def without_sharpness(table: Any) -> Any:
    """A shallow copy of ``table`` whose sharpness is 0 on every frame: the candidate
    takes that feature's slot, so a table kept without sharpness is not refused."""
    import copy

    out = copy.copy(table)
    out.sharpness = np.zeros(table.num_frames, np.float32)
    return out


def candidate_env(
    table: Any, prof: Any, setting: str, seqs: list[str], obs: str, value: Any
) -> Any:
    """A BuffetEnv whose decision state carries ``value(key)`` (0..255, or None: the
    env's own) as the sharpness that draws that plane value of ``sharp``."""
    from edge_buffet.lab.env import BuffetEnv
    from edge_buffet.stream.observe import SHARP_SCALE

    class Env(BuffetEnv):
        def decision_state(self, key: tuple[int, int, int, int]) -> Any:
            st = super().decision_state(key)
            if value is None:
                return st
            v = float(value(tuple(int(k) for k in key)))
            return replace(st, sharpness=2 ** (v / SHARP_SCALE) - 1)

    return Env(table, prof, None, setting, sequences=seqs, observation=obs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("features", nargs="+", help=f"candidates: {', '.join(CANDIDATES)}")
    ap.add_argument("--table", default="build/demo-table.npz")
    ap.add_argument("--data", type=Path, default=None, help="the table's data set (tags)")
    ap.add_argument("--train", default=TRAIN)
    ap.add_argument("--val", default=VAL)
    ap.add_argument("--profile", default="jetson-agx-xavier")
    ap.add_argument("--settings", default=None, help="comma-separated (default: all)")
    ap.add_argument(
        "--pair",
        default="resnet50-fpn-rgb,fbnet-rgb",
        metavar="A,B",
        help="the two detectors the recent-gap and hindsight-gap yardsticks compare "
        "(default: big and small RGB)",
    )
    ap.add_argument(
        "--recent",
        type=int,
        default=RECENT_FRAMES,
        metavar="N",
        help="the frames before a decision that recent-gap and recent-all average (default "
        f"{RECENT_FRAMES})",
    )
    args = ap.parse_args(argv)

    from edge_buffet.core.errors import InputError, suggest
    from edge_buffet.core.latency import load_profile
    from edge_buffet.core.report import format_rows
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.env import BuffetEnv
    from edge_buffet.lab.learn import fit_probe, split_sequences

    for f in args.features:
        if f not in CANDIDATES:
            raise InputError(
                f"unknown candidate {f!r}{suggest(f, CANDIDATES)}; use {', '.join(CANDIDATES)}"
            )
    table = PredictionTable.load(args.table)
    if not np.isfinite(table.mean_pixel).all():
        raise InputError(f"{args.table}: the table has no images (none+state needs them)")
    prof = load_profile(args.profile)
    train, val, _ = split_sequences(table, args.train.split(","), args.val.split(","))
    settings = args.settings.split(",") if args.settings else list(table.settings)
    pair = tuple(args.pair.split(","))
    if any(f in FROM_GAPS for f in args.features):
        if len(pair) != 2 or pair[0] == pair[1]:
            raise InputError(f"--pair {args.pair!r}: name two detectors of the table, A,B")
        for name in pair:
            table.detector(name)  # one line naming it, and the table's detectors
    if any(f in (*FROM_GAPS, *FROM_OWN) for f in args.features) and args.recent < 1:
        raise InputError(f"--recent must be >= 1 frame, got {args.recent}")
    read: dict[str, np.ndarray] = {}
    if args.data is not None and any(f in FROM_IMAGE for f in args.features):
        read |= image_stats(args.data, table, [*train, *val])
    values = {
        f: candidate_values(f, table, args.data, read)
        for f in args.features
        if f not in (*FROM_GAPS, *COLUMNS)
    }
    train_rows = np.concatenate(
        [np.arange(q.start, q.start + q.length) for q in table.sequences if q.name in train]
    )
    slot = without_sharpness(table)

    def fit(setting: str, value: Any, extra: Any = None) -> float:
        obs = "none+state" if value is None else "none+state+sharp"

        def env_of(seqs: list[str]) -> Any:
            return candidate_env(slot, prof, setting, seqs, obs, value)

        _, history = fit_probe(env_of(train), env_of(val), squares=True, spec=obs, extra=extra)
        return max(r.val_ap for r in history)

    sizes = size_counts(table) if any(f in FROM_TRUTH for f in args.features) else None
    rows: list[list[object]] = []
    for setting in settings:
        base = fit(setting, None)
        rows.append([setting, "none+state", f"{base:.4f}", ""])
        probe = BuffetEnv(table, prof, None, setting, sequences=train, observation="none+prev")
        # the frames a decision of each table detector covers
        covered = [1 + probe.blocked(probe.names.index(n)) for n in table.detector_names]
        own = None  # own_values at this setting, once for both FROM_OWN yardsticks
        for f in args.features:
            if f in FROM_GAPS:
                a = covered[table.detector(pair[0])]
                plane = gap_plane(f, table, setting, (pair[0], pair[1]), a, args.recent)
                got = fit(setting, lambda key, plane=plane: float(plane[key[0]]))
            elif f in FROM_OWN:
                own = own_values(table, setting, covered) if own is None else own
                cols = own_plane(f, table, setting, covered, train_rows, args.recent, own)
                got = fit(setting, None, lambda keys, cols=cols: cols[keys[:, 0]])
            elif sizes is not None and f in FROM_TRUTH:
                got = fit(setting, None, lambda keys, cols=sizes: cols[keys[:, 0]])
            else:
                got = fit(setting, values[f])
            rows.append(["", f"+ {f}", f"{got:.4f}", f"{got - base:+.4f}"])
    print(
        f"{args.table}: the linear learner fitted on {len(train)} sequences, validation AP on {len(val)}"
    )
    print(format_rows(["setting", "state", "validation AP", "vs none+state"], rows))
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "feature_pilot.py"))
