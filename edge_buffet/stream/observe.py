"""The policy's observations, built the same way in training (env) and at run time.

* ``rgb84``: the RGB frame downsampled to 84x84 (area interpolation), uint8, channels first;
* ``raster84``: the latest available prediction drawn on 84x84 cells, one channel per
  class holding the box score (x255, at least 1; the highest score wins overlaps), plus a
  channel of its age in frames (255: no prediction yet);
* ``both``: the two, concatenated;
* ``none``: no image part (only decision-state planes, below).

**Decision state** (issue 14): any of these may follow the base kind, joined with ``+``
(``raster84+prev+age+boxes``, ``rgb84+prev+age+boxes+bright+motion+flow``; ``+state`` is
the first six, ``+state-noimage`` the three that need no image; ``sharp`` is named on its
own, ``none+state+sharp``). Each is one or more 84x84 uint8
planes after the base channels, in this order, made by :func:`state_planes` for the env,
the evaluation and the runtime alike:

* ``prev``: the action of the latest prediction, one-hot over the buffet (255 / 0; all 0
  before the first prediction);
* ``age``: that prediction's age in frames over ``age_scale`` (the buffet's largest
  blocked frames + 1), clipped to [0, 1], x255 (255 before the first prediction);
* ``boxes``: its number of boxes x 8, clipped to 255 (saturates at 32 boxes);
* ``bright``: the frame's mean pixel value (0..255) - needs images;
* ``motion``: |this frame - the latest prediction's frame|, the 84x84 RGB observations'
  absolute difference averaged over the colour channels (0 before the first prediction)
  - needs images;
* ``flow``: |this frame - the frame before it| in grey level, averaged over blocks of 7x7
  cells and x16 (:func:`flow_plane`; 0 on a stream's first frame) - needs images. Where
  ``motion`` says how far the scene moved since the held boxes were made (so it grows
  with their age), ``flow`` is the scene's speed whatever the age: a stop shows in it.
  The runtime takes the frame it handled before this one, whether or not it decided on
  it.
* ``sharp``: the frame's :func:`~edge_buffet.data.types.sharpness` (the variance of the
  Laplacian of its grey image at full resolution) as ``SHARP_SCALE * log2(1 + v)``,
  clipped to 255 - needs images. It sees what the 84x84 observation averages away: drops
  on the glass and fog take fine detail, rain streaks and the sensor noise of a dark
  frame add it (at night on the 40 training sequences of the demo world with
  ``--wet-glass 0.4``, it ranked a rainy frame above a clear one in 98 % of pairs, the
  frame's mean pixel in 84 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from edge_buffet.core.detections import Detections
from edge_buffet.data.types import OBS_SIZE, observation

if TYPE_CHECKING:
    from edge_buffet.core.latency import LatencyProfile

OBSERVATIONS = ("rgb84", "raster84", "both")
BASES = (*OBSERVATIONS, "none")
FEATURES = ("prev", "age", "boxes", "bright", "motion", "flow", "sharp")
#: the features that need the frame's image
IMAGE_FEATURES = ("bright", "motion", "flow", "sharp")
#: ``state`` stays the six of issue 14, so a policy trained on it keeps its input
ALIASES = {"state": FEATURES[:6], "state-noimage": ("prev", "age", "boxes")}
BOX_SCALE = 8
#: the ``sharp`` plane: 16 x log2(1 + variance of the Laplacian), 255 at a variance of
#: about 63,000 (the demo world's frames lie between about 2**8 and 2**14: about 2**10 by
#: day, 2**13.6 at night, where the sensor's noise dominates)
SHARP_SCALE = 16
#: the flow plane: blocks a side (84 = 12 x 7 cells) and the grey-level scale
FLOW_BLOCKS, FLOW_SCALE = 12, 16
U8 = npt.NDArray[np.uint8]
Ints = npt.NDArray[np.int_]


@dataclass(frozen=True)
class ObservationSpec:
    """A parsed observation kind: the base image part and the decision-state features."""

    base: str
    features: tuple[str, ...]

    @property
    def name(self) -> str:
        return "+".join((self.base, *self.features))

    @property
    def needs_images(self) -> bool:
        return self.base in ("rgb84", "both") or any(f in IMAGE_FEATURES for f in self.features)

    def channels(self, classes: int, actions: int) -> int:
        base = {"rgb84": 3, "raster84": classes + 1, "both": 3 + classes + 1, "none": 0}[self.base]
        return base + self.feature_channels(actions)

    def feature_channels(self, actions: int) -> int:
        """The decision-state planes' count (``prev`` is one plane per action)."""
        return sum(actions if f == "prev" else 1 for f in self.features)


def parse_observation(kind: str) -> ObservationSpec:
    """``BASE[+FEATURE...]`` (see the module docstring); features in canonical order."""
    from edge_buffet.core.errors import InputError, suggest

    base, *rest = str(kind).split("+")
    if base not in BASES:
        raise InputError(
            f"unknown observation {kind!r}{suggest(base, BASES)}; use {', '.join(BASES)}"
        )
    feats: list[str] = []
    for f in rest:
        expanded = ALIASES.get(f, (f,))
        for e in expanded:
            if e not in FEATURES:
                raise InputError(
                    f"unknown decision-state feature {f!r} in observation {kind!r}"
                    f"{suggest(f, (*FEATURES, *ALIASES))}; use {', '.join((*FEATURES, *ALIASES))}"
                )
            if e not in feats:
                feats.append(e)
    if base == "none" and not feats:
        raise InputError(f"observation {kind!r} has nothing to observe: add features (none+state)")
    return ObservationSpec(base, tuple(f for f in FEATURES if f in feats))


@dataclass(frozen=True)
class DecisionState:
    """What the decision-state features are made of, at one decision frame."""

    actions: int  # the buffet's size
    age_scale: float  # the buffet's largest blocked frames + 1
    prev_action: int = -1  # action of the latest prediction (-1: none yet)
    age: int = 0  # its age in frames
    boxes: int = 0  # its number of boxes
    mean_pixel: float = float("nan")  # this frame's mean pixel value
    sharpness: float = float("nan")  # this frame's sharpness (data.types.sharpness)
    rgb84: U8 | None = None  # this frame's 84x84 RGB observation
    prev_rgb84: U8 | None = None  # the latest prediction's frame's
    last_rgb84: U8 | None = None  # the frame before this one's (None: the first frame)


def default_age_scale(
    profile: LatencyProfile, fps: float, names: Sequence[str], quantile: float = 0.99
) -> float:
    """The ``age`` feature's scale for a buffet: its largest blocked frames at the
    profile's ``quantile`` latency, + 1 (the env and the runtime both use this)."""
    from edge_buffet.core.latency import LatencyModel

    model = LatencyModel(profile, fps, "quantile", quantile)
    return 1.0 + max(model.blocked_frames(n) for n in names)


def state_values(spec: ObservationSpec, st: DecisionState) -> U8:
    """The features as one uint8 value each (``prev``: one per action; ``motion`` and
    ``flow``: the mean of their plane), in plane order: the learnability probe's input."""
    return state_planes(spec, st).mean(axis=(1, 2)).round().astype(np.uint8)


def state_planes(spec: ObservationSpec, st: DecisionState) -> U8:
    """The decision-state planes of ``spec`` (F, 84, 84), uint8."""
    planes = spec.feature_channels(st.actions)
    return write_state_planes(np.empty((planes, OBS_SIZE, OBS_SIZE), np.uint8), spec, st)


def write_state_planes(out: U8, spec: ObservationSpec, st: DecisionState) -> U8:
    """:func:`state_planes` drawn into ``out`` ((F, 84, 84) uint8, every plane written),
    which is returned: the runtime's decision path reuses one buffer."""
    from edge_buffet.core.errors import InputError

    none = st.prev_action < 0
    i = 0
    for f in spec.features:
        if f == "prev":
            onehot = out[i : i + st.actions]
            onehot.fill(0)
            if not none:
                onehot[st.prev_action] = 255
            i += st.actions
            continue
        if f == "age":
            v = 255 if none else round(255 * min(1.0, max(0, st.age) / max(st.age_scale, 1e-9)))
        elif f == "boxes":
            v = 0 if none else min(255, BOX_SCALE * max(0, st.boxes))
        elif f == "bright":
            if not np.isfinite(st.mean_pixel):
                raise InputError("decision-state feature 'bright' needs the frame's image")
            v = int(np.clip(round(st.mean_pixel), 0, 255))
        elif f == "sharp":
            if not np.isfinite(st.sharpness):
                raise InputError(
                    "decision-state feature 'sharp' needs the frame's image (a prediction "
                    "table written before the sharpness was kept has none: rebuild it)"
                )
            v = int(np.clip(round(SHARP_SCALE * np.log2(1 + max(0.0, st.sharpness))), 0, 255))
        else:  # motion (against the held boxes' frame), flow (against the frame before)
            if st.rgb84 is None:
                raise InputError(f"decision-state feature {f!r} needs the frame's image")
            other = st.last_rgb84 if f == "flow" else (None if none else st.prev_rgb84)
            if other is None:
                out[i].fill(0)
            elif f == "flow":
                out[i] = flow_plane(st.rgb84, other)
            else:
                diff = np.abs(st.rgb84.astype(np.int16) - other.astype(np.int16))
                out[i] = np.round(diff.mean(axis=0))
            i += 1
            continue
        out[i].fill(v)
        i += 1
    return out


def flow_plane(now: U8, before: U8) -> U8:
    """The ``flow`` plane of two 84x84 RGB observations: the absolute difference of their
    grey levels averaged over each of 12x12 blocks of 7x7 cells (which averages the
    sensor's per-pixel noise away: at night it was as large as a car's motion), times
    :data:`FLOW_SCALE`, clipped to 255, each block's value on its 49 cells."""
    k = OBS_SIZE // FLOW_BLOCKS

    def blocks(a: U8) -> npt.NDArray[np.float32]:
        grey = a.astype(np.float32).mean(axis=0)
        return grey.reshape(FLOW_BLOCKS, k, FLOW_BLOCKS, k).mean(axis=(1, 3))

    v = np.clip(np.round(FLOW_SCALE * np.abs(blocks(now) - blocks(before))), 0, 255)
    return np.repeat(np.repeat(v.astype(np.uint8), k, axis=0), k, axis=1)


def raster_cells(
    xyxy: npt.NDArray[np.float32], wh: npt.NDArray[np.float32], scores: npt.NDArray[np.float32]
) -> tuple[Ints, Ints, Ints, Ints, Ints]:
    """Boxes in 84x84 cells: x1, y1, x2, y2 (exclusive, at least one cell) and values."""
    b = np.clip(xyxy / np.maximum(wh, 1) * OBS_SIZE, 0, OBS_SIZE)
    x1, y1 = np.floor(b[:, 0]).astype(int), np.floor(b[:, 1]).astype(int)
    x2 = np.maximum(np.ceil(b[:, 2]).astype(int), x1 + 1)
    y2 = np.maximum(np.ceil(b[:, 3]).astype(int), y1 + 1)
    vals = np.clip(np.round(scores * 255), 1, 255).astype(int)
    return x1, y1, x2, y2, vals


def raster84(
    dets: Detections | None, image_size: tuple[float, float], classes: int, age: int
) -> U8:
    """The ``raster84`` observation of one prediction (None: no prediction yet)."""
    return write_raster84(
        np.empty((classes + 1, OBS_SIZE, OBS_SIZE), np.uint8), dets, image_size, classes, age
    )


def write_raster84(
    out: U8, dets: Detections | None, image_size: tuple[float, float], classes: int, age: int
) -> U8:
    """:func:`raster84` drawn into ``out`` ((classes + 1, 84, 84) uint8), which is returned."""
    out.fill(0)
    if dets is None:
        out[-1] = 255
        return out
    if len(dets):
        w, h = image_size
        wh = np.array([w, h, w, h], np.float32)  # broadcast over the boxes: same arithmetic
        x1, y1, x2, y2, vals = (v.tolist() for v in raster_cells(dets.xyxy, wh, dets.scores))
        labels = np.asarray(dets.labels).tolist()
        for k in np.argsort(dets.scores, kind="stable").tolist():
            c = labels[k]
            if 0 <= c < classes:
                out[c, y1[k] : y2[k], x1[k] : x2[k]] = vals[k]
    out[-1] = min(255, age)
    return out


def build_observation(
    kind: str,
    rgb: U8 | None,
    latest: Detections | None,
    image_size: tuple[float, float],
    classes: int,
    age: int,
    rgb84: U8 | None = None,
    state: DecisionState | None = None,
) -> U8:
    """The observation of ``kind`` for a live frame (``rgb``: H x W x 3, or None;
    ``rgb84``: its 84x84 observation when already made, e.g. by a prediction table;
    ``state``: what the decision-state features are made of, needed when ``kind`` has any);
    a new array (see :func:`write_observation`)."""
    spec = parse_observation(kind)
    actions = state.actions if state is not None else 0
    out = np.empty((spec.channels(classes, actions), OBS_SIZE, OBS_SIZE), np.uint8)
    return write_observation(out, spec, rgb, latest, image_size, classes, age, rgb84, state)


def write_observation(
    out: U8,
    spec: ObservationSpec,
    rgb: U8 | None,
    latest: Detections | None,
    image_size: tuple[float, float],
    classes: int,
    age: int,
    rgb84: U8 | None = None,
    state: DecisionState | None = None,
) -> U8:
    """:func:`build_observation` of a parsed ``spec`` drawn into ``out`` ((C, 84, 84)
    uint8, every plane written), which is returned: the runtime reuses one buffer."""
    i = 0
    if spec.base in ("rgb84", "both"):
        if rgb84 is None:
            if rgb is None:
                from edge_buffet.core.errors import InputError

                raise InputError(f"observation {spec.name} needs the frame's RGB image")
            rgb84 = observation(rgb)
        out[:3] = rgb84
        i = 3
    if spec.base in ("raster84", "both"):
        write_raster84(out[i : i + classes + 1], latest, image_size, classes, age)
        i += classes + 1
    if spec.features:
        if state is None:
            raise ValueError(f"observation {spec.name} needs the decision state")
        write_state_planes(out[i:], spec, state)
    return out
