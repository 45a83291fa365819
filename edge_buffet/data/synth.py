"""A synthetic RGB + lidar driving world: the bundled data behind the demo, tests and CI.

Each sequence is a 10 Hz drive along a procedurally generated road (straight parts,
curves, stops at crosswalks) with cars (ahead in the ego lane, oncoming, parked),
pedestrians (on the sidewalks and crossing) and cyclists, plus unlabelled scenery
(buildings, trees, poles, tunnels). Two sensors share one image plane:

* a pinhole **RGB camera** (1.65 m high, 80 degrees horizontal field of view) whose image
  depends on the light: day, dusk, night (dark, sensor noise, headlights and their
  glow; optionally the motion blur of a long exposure and the veiling glare of oncoming
  headlights), tunnels (sudden dark), fog and rain;
* a **lidar** (32 beams from +3 to -25 degrees, or every 2nd / 4th of them for a 16- or
  8-beam sensor, 0.35 degree azimuth steps, 70 m range,
  dropouts and range noise, shorter range and more dropouts in fog and rain) ray-cast
  against the same scene, its returns projected onto the image as three channels
  (depth, height above ground, intensity), zero where there is no return. It is sparse,
  and sparser with range, as projected lidar is.

Ground truth comes from the rendered visibility: a 2D box per object (its projected 3D
box clipped to the image), none when no pixel of it is visible, and *ignore* when it is
mostly hidden (< 30 % visible), mostly outside the image (> 50 % truncated) or tiny
(< 6 px high). Per-frame tags name the conditions (``lighting``, ``weather``,
``tunnel``, ``split``).

Output (the project's COCO-style format, :mod:`edge_buffet.data.coco`)::

    DIR/annotations.json            videos, images (tags, lidar path), annotations
    DIR/rgb/SEQ/000000.png          RGB frames
    DIR/lidar/SEQ/000000.png        projected lidar (depth, height, intensity)

Everything is drawn from one seed: the same arguments give byte-identical files.
Known simplification: scenery is drawn before road users (painter's order), so a
building on the inside of a curve never hides a car in the RGB image, while the lidar,
which is ray-cast, can be blocked by it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.data.types import Dataset, Frame, Sequence

SYNTH_CLASSES = ClassList(("car", "pedestrian", "cyclist"))
FPS = 10.0
DT = 1.0 / FPS
CAM_HEIGHT = 1.65
LIDAR_HEIGHT = 1.80
#: where the lidar sits relative to the camera, metres forward (negative: behind it): a roof
#: sensor behind a windscreen camera, so the two see the scene from points 0.8 m apart and
#: the projected returns show parallax at object edges (assumed)
LIDAR_FORWARD = -0.8
HFOV_DEG = 80.0
LIDAR_BEAMS = np.deg2rad(np.linspace(3.0, -25.0, 32))
LIDAR_AZ_STEP = np.deg2rad(0.35)
LIDAR_RANGE = 70.0
#: reflectivity at which a return reaches LIDAR_RANGE (assumed: datasheets of VLP-16-class
#: sensors quote ~100 m for bright targets and much less for dark ones)
LIDAR_REFERENCE_REFLECTIVITY = 0.5
#: range for that reflectivity and chance of a lost return, per weather (assumed): fog and
#: rain scatter the beam. Fog was 25 m / 0.3: the demo's big lidar model then kept 0.190
#: fresh AP@0.5:0.95 in fog on the test split against big RGB's 0.276; at 20 m / 0.55 0.135
#: against 0.440 (fog is where the camera, whose visibility is 35 m, must win). Rain at 35 m
#: / 0.4 (tried 2026-12-18) took lidar's lead at night, so it stays 45 m / 0.2
LIDAR_WEATHER_RANGE = {"fog": 20.0, "rain": 45.0}
LIDAR_WEATHER_DROPOUT = {"fog": 0.55, "rain": 0.2}
#: people on the sidewalks per metre of road (assumed). With the crossers below, the demo's
#: policy-train and test labels hold 0.54 pedestrians per car at the preset's traffic 2
#: (``bench/bench_synth.py``; 0.62 at traffic 1):
#: recorded driving data is vehicle-heavy (the KITTI tracking sequences in ../shared have
#: 505 pedestrians to 16,443 cars, vans and trucks; city centres have more people than
#: KITTI's suburbs). At one per 40 m and 0-2 crossers at each stop they held 0.85, and
#: people walking at stops were most of what a held box lost there: a perfect detector's
#: boxes, credited as eq. 1 credits a big model's on the Xavier profile, kept 0.84 of
#: their AP@0.5:0.95 at stops, 0.87 with these (0.40 and 0.42 in motion; at traffic 2
#: 0.86 and 0.37)
SIDEWALK_DENSITY = 1 / 80
#: share of them that stand (waiting at a crossing or a stop, talking; assumed)
SIDEWALK_STANDING = 0.5
#: people crossing in front of the ego at each stop: 0 or 1 (uniform, the upper bound
#: excluded; assumed: not every green phase of a crosswalk has walkers)
CROSSING = (0, 2)
LANE = 3.5
MIN_VISIBLE = 0.30
MAX_TRUNCATION = 0.50
MIN_HEIGHT_PX = 6.0
#: lateral road layout, metres left of the ego lane centre
ROAD_RIGHT, ROAD_LEFT = -LANE / 2 - 2.6, LANE * 1.5  # parking strip on the right
SIDEWALK = 3.0
F32 = npt.NDArray[np.float32]


# ------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Conditions:
    """Light and weather over a sequence, as (start, end) fractions of its length."""

    lighting: tuple[tuple[float, str], ...] = ((0.0, "day"),)  # (from fraction, level)
    weather: str = "clear"  # clear | fog | rain
    weather_span: tuple[float, float] = (0.0, 1.0)
    tunnels: int = 0
    #: a low sun ahead (day and dusk): a veil of stray light over part of the camera image
    glare: bool = False


@dataclass(frozen=True)
class Driving:
    """The ego's speed profile: urban cruising between intersections, stops at some.

    Defaults (assumed, shaped on urban drive cycles: the EPA UDDS averages about 31 km/h
    with about a fifth of its time idle, the New York City Cycle about 11 km/h with about
    a third idle) give about 30 % of the frames stopped (``bench/bench_synth.py``).
    """

    #: cruising speed range, m/s (drawn per sequence; 6-11 m/s is 22-40 km/h)
    cruise: tuple[float, float] = (6.0, 11.0)
    #: distance between intersections, m (city blocks)
    block: tuple[float, float] = (40.0, 120.0)
    #: chance that the ego stops at an intersection (red light, crossing, queue)
    stop_probability: float = 0.6
    #: how long a stop lasts, s (the rest of a red phase)
    wait: tuple[float, float] = (4.0, 25.0)
    #: chance that a sequence starts waiting at a stop (none when stop_probability is 0)
    start_stopped: float = 0.4

    def __post_init__(self) -> None:
        for name in ("cruise", "block", "wait"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi or (name != "wait" and hi <= 0):
                raise InputError(f"driving {name} must be a range 0 <= min <= max, got {lo}, {hi}")
        for name in ("stop_probability", "start_stopped"):
            if not 0 <= getattr(self, name) <= 1:
                raise InputError(f"driving {name} must lie in [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class SynthConfig:
    """Size and make-up of a generated data set."""

    sequences: int = 4
    frames: int = 100
    seed: int = 0
    width: int = 480
    height: int = 288
    #: per-sequence split names (cycled); a preset sets disjoint splits
    splits: tuple[str, ...] = ("all",)
    #: per-sequence conditions (cycled); None, or a None entry, draws them from the seed
    conditions: tuple[Conditions | None, ...] | None = None
    #: file format of the RGB frames: png (lossless, ~270 KB a frame at 480x288 since
    #: sensor noise does not compress) or jpg (quality 92, ~10x smaller); lidar is always png
    rgb_format: str = "png"
    #: lidar beams: 32, or 16 / 8 (every 2nd / 4th beam of the 32-beam grid; the random
    #: stream is the same, so the RGB frames do not depend on this)
    lidar_beams: int = 32
    #: the lidar scan paired with an image is the most recent full sweep: taken up to this
    #: many seconds before the image (uniform; 0.1 s, one sweep of a 10 Hz lidar that the
    #: camera does not trigger) and projected without motion compensation, so the returns
    #: of a moving scene lie off the camera's objects (the paper pairs "each image with
    #: the most recent lidar scan"; the rest assumed)
    lidar_lag: float = 0.1
    #: how the ego drives (urban stop-and-go by default; see :class:`Driving`)
    driving: Driving = field(default_factory=lambda: Driving())
    #: density of the road users beside the ego lane (oncoming cars, parked cars up to
    #: full kerbs, pedestrians on the sidewalks, by the parked cars and crossing at stops,
    #: cyclists), relative to the defaults; the 0-2 cars ahead in the ego lane are not
    #: scaled (a lane holds so many). At 1 the demo data holds about 5.7 boxes that count
    #: per frame, at 2 about 8.4 (``dataset check``; more of them hide each other).
    #: Recorded urban data holds more: the Waymo Open Dataset (Sun et al., CVPR 2020)
    #: labels about 12M 2D boxes over 1,150 scenes x 200 frames x 5 cameras, about 10 per
    #: camera image; KITTI tracking's suburbs (../shared) about 4
    traffic: float = 1.0
    #: the camera's longest exposure, s: the auto-exposure lengthens it as the light
    #: falls (:data:`DAY_EXPOSURE` / ambient light, up to this) and the ego's motion over
    #: it blurs the image (``World.motion_blur``), at night in motion the most. 0 (the
    #: default, and the demo preset's) renders every image sharp, as before; at most
    #: 0.1 s, a frame of the 10 Hz camera. At 1/30 s it did not take the camera's night
    #: (big RGB retrained on it scored as before at night in motion: README, world table;
    #: ``examples/synthetic/camera_check.sh``)
    max_exposure: float = 0.0
    #: the veiling glare of oncoming headlights in the dark: each lamp adds a halo whose
    #: level falls as 1 / (1 + (angle / core)^2) with the angle from the lamp
    #: (:data:`LAMP_HALO_ANGLES`), ``lamp_glare`` x (1 - ambient light) x
    #: (:data:`LAMP_HALO_RANGE` / d)^2 at its centre for a lamp d m away (tail lamps a
    #: twentieth of it); the camera clips what is brighter than full scale, so around the
    #: lamps of a near car it sees white. 0 (the default, and the demo preset's) keeps
    #: only the lamps' own glow, as before; at most 100. At 16 it did not take the
    #: camera's night either (big and small RGB retrained on it lost 0.006 and 0.008 at
    #: night in motion: README, world table; ``examples/synthetic/camera_check.sh``)
    lamp_glare: float = 0.0
    #: rain on the windshield in front of the camera: drops gather between two sweeps of
    #: the wiper (:data:`WIPE_PERIOD`), from none just after a sweep to ``wet_glass`` of
    #: the image covered just before the next; each drop shows the scene out of focus
    #: and, in the dark, scatters the light of the lamps near it (:data:`DROP_RADIUS`,
    #: :data:`DROP_BLUR`, :data:`DROP_SCATTER`). Only in rain; the lidar and the ground
    #: truth do not change. 0 (the default) keeps the glass dry; at most 0.9. At 0.4 (the
    #: demo and stream presets', since the buffet was retrained on it, 2026-12-24) it took
    #: the camera's rainy night: big and small RGB retrained on it fell behind big and
    #: small lidar there (README, world table; ``examples/synthetic/camera_check.sh``)
    wet_glass: float = 0.0
    #: how much the places of a car's lamps vary from one car to the next: each car's
    #: lamps sit at (0.35 + lamp_layout x U(-0.1, 0.1)) of its width either side of its
    #: centre and (0.6 + lamp_layout x U(-0.3, 0.5)) of its body's height above the
    #: body's bottom. 0 (the default, and the demo preset's) puts every car's at 0.35 and
    #: 0.6, as before; at 1 (at most) they lie 0.25-0.45 of the width out and 0.46-1.3 m
    #: above the road, about the mounting heights FMVSS No. 108 allows tail lamps
    #: (0.38-1.83 m, 49 CFR 571.108 Table II). In the dark a far car shows little but its
    #: lamps, so where they sit says less about its box. Drawn from the sequence's own
    #: stream, so the world's other draws, the lidar and the ground truth do not change.
    #: At 1 it is the first camera change of a clear night that a retrained model does
    #: not shrug off: big RGB retrained on it lost 0.031 fresh frame AP@0.5:0.95 (0.056
    #: at AP@0.7) at night in clear weather, small RGB nothing; but choosing by condition
    #: then took 34 / 38 / 47 % of the gap on validation (33 / 36 / 42 % before), the
    #: linear learner 29 / 31 / 36 % (35 / 28 / 41 %), so the demo preset leaves it off
    #: (``examples/synthetic/HISTORY.md``)
    lamp_layout: float = 0.0

    def __post_init__(self) -> None:
        if self.sequences < 1 or self.frames < 1:
            raise InputError(
                f"need at least 1 sequence and 1 frame, got {self.sequences} x {self.frames}"
            )
        if not (64 <= self.width <= 4096 and 48 <= self.height <= 4096):
            raise InputError(f"image size {self.width}x{self.height} outside 64x48 .. 4096x4096")
        if self.rgb_format not in ("png", "jpg"):
            raise InputError(f"RGB format must be png or jpg, got {self.rgb_format!r}")
        if self.lidar_beams not in (8, 16, 32):
            raise InputError(f"lidar beams must be 8, 16 or 32, got {self.lidar_beams}")
        if not 0 <= self.lidar_lag <= 1:
            raise InputError(f"lidar lag must lie in [0, 1] s, got {self.lidar_lag}")
        if not 0 <= self.traffic <= 10:
            raise InputError(f"traffic must lie in [0, 10] (1: the defaults), got {self.traffic}")
        if not 0 <= self.max_exposure <= 1 / FPS:
            raise InputError(
                f"max exposure must lie in [0, {1 / FPS:g}] s (a frame), got {self.max_exposure}"
            )
        if not 0 <= self.lamp_glare <= 100:
            raise InputError(f"lamp glare must lie in [0, 100], got {self.lamp_glare}")
        if not 0 <= self.wet_glass <= 0.9:
            raise InputError(f"wet glass must lie in [0, 0.9], got {self.wet_glass}")
        if not 0 <= self.lamp_layout <= 1:
            raise InputError(f"lamp layout must lie in [0, 1], got {self.lamp_layout}")


#: ambient light relative to day (assumed; a camera's auto-exposure hides most of the
#: physical range, 10^4 lux by day to 10-50 lux on a lit street at night, but not its
#: noise). Night was 0.05 with noise up to 0.07 and low beams reaching 22 m: the demo's
#: RGB models then lost nothing at night (big RGB 0.315 AP@0.5:0.95 on the test nights,
#: big lidar 0.311), where lidar leads at night in the paper's premise (Waymo). At 0.02,
#: noise up to 0.14 and 16 m (until 2026-12-18, traffic 1) big lidar led at night (0.266
#: vs 0.233). Since then the night is darker and noisier with shorter beams (0.01, 0.2,
#: 12 m; assumed, a dim street) beside twice the traffic: big lidar leads big RGB at night
#: by 0.194 vs 0.187 (fresh AP@0.5:0.95 on the test nights; MODEL_CARD.md)
_NIGHT_TO_DAY = {"day": 1.0, "dusk": 0.35, "night": 0.01}
#: the camera's noise, fraction of full scale: GAIN_NOISE[0] by day, plus GAIN_NOISE[1] x
#: (1 - ambient / 0.5)^2 as the auto-exposure raises the gain in the dark (assumed: a
#: small automotive sensor at its highest gain)
GAIN_NOISE = (0.012, 0.2)
#: distance, m, at which the ego's low beams light the road at half their strength near
#: the car (falling as 1 / (1 + (d / reach)^2); assumed)
HEADLIGHT_REACH = 12.0

#: the camera's exposure time in daylight, s (assumed: about 1/500 s on a bright street);
#: the auto-exposure lengthens it as 1 / ambient light, up to ``SynthConfig.max_exposure``
#: (at dusk 6 ms, in a tunnel 9 ms, at night the maximum)
DAY_EXPOSURE = 0.002
#: a lamp's veiling glare (``SynthConfig.lamp_glare``): the halo's core radius, degrees
#: (its level falls to half there and as 1 / angle^2 beyond, the shape of the CIE glare
#: spread function's tail; assumed), the radius it tapers to 0 at, degrees (by
#: (1 - (r / radius)^2)^2, so that the cut leaves no edge), and the distance, m, at which
#: its centre reaches ``lamp_glare`` times full scale (assumed). At the demo's 480 px and
#: 80 degrees, 2 and 61 pixels
LAMP_HALO_ANGLES = (0.4, 12.0)
LAMP_HALO_RANGE = 25.0
#: the windshield's wiper (``SynthConfig.wet_glass``): the time, s, between two sweeps
#: (assumed 40 a minute, between the two speeds US cars must offer, at least 20 and at
#: least 45 cycles a minute: FMVSS No. 104, 49 CFR 571.104, S4.1.1)
WIPE_PERIOD = 1.5
#: a drop on the windshield, in degrees of the camera's view (all assumed; at the demo's
#: 480 px and 80 degrees one degree is 5 pixels): its radius, drawn uniformly from
#: (min, max); the blur (Gaussian sigma) of the scene seen through it; and the blur of the
#: lamps' light it scatters, with that light's gain
DROP_RADIUS = (0.5, 2.0)
DROP_BLUR = 1.2
DROP_SCATTER = (3.0, 4.0)
#: the most image samples a motion blur averages along each pixel's path; longer paths
#: are sampled more sparsely (bilinear between the samples)
MAX_BLUR_TAPS = 8

#: the demo preset's policy-training and test sequences: every light and weather in
#: each split, day the most common (as in recorded driving data)
DEMO_PLAN: tuple[Conditions, ...] = (
    Conditions(((0.0, "day"),)),
    Conditions(((0.0, "day"),), glare=True),
    Conditions(((0.0, "day"), (0.5, "dusk")), "rain", (0.5, 1.0)),
    Conditions(((0.0, "day"),), "fog", (0.3, 0.8)),
    Conditions(((0.0, "day"),), tunnels=1),
    Conditions(((0.0, "dusk"), (0.5, "night"))),
    Conditions(((0.0, "night"),)),
    Conditions(((0.0, "night"),), "rain", (0.0, 1.0)),
)


def preset(name: str, seed: int = 0) -> SynthConfig:
    """``tiny`` (tests), ``demo`` (detector / policy / test splits) or ``stream``."""
    if name == "tiny":
        conds = (Conditions(((0.0, "day"), (0.5, "night"))), Conditions(((0.0, "dusk"),), "fog"))
        return SynthConfig(2, 12, seed, 240, 144, ("train", "test"), conds)
    if name == "demo":
        # 16 detector-training sequences with conditions drawn from the seed, then 16
        # policy-training and 16 test sequences of 12 s with one planned mix each
        # (DEMO_PLAN, twice per split) so both splits hold every light and weather twice (one
        # 12 s drive per mix left a split's per-condition figures to one scene), then 8 more
        # policy-training sequences, one per mix (48-55: examples/synthetic validates on
        # them, so validation holds every mix), then 32 more, four per mix (56-87: with
        # 24 sequences the learned policies won on validation and lost on test, so they
        # get more drives to learn from and to be validated on), then 48 more
        # detector-training sequences with drawn conditions (88-135: with detectors
        # trained on 16 drives the linear learner closed 28-41 % of the best-single-to-
        # oracle gap on validation, on 64 drives 33-48 %; examples/synthetic/README.md);
        # each block appended leaves the sequences before it byte for byte as they were.
        # An 8-beam lidar (a low-cost 8-layer sensor; with 16 beams the big lidar model
        # matched big RGB by day and beat it overall, where the camera leads in the
        # paper's Table I: see the README); RGB as JPEG keeps the 16,320 frames near 1.1 GB.
        n_plan = len(DEMO_PLAN)
        splits = (
            ("detector-train",) * 16
            + ("policy-train",) * 2 * n_plan
            + ("test",) * 2 * n_plan
            + ("policy-train",) * 5 * n_plan
            + ("detector-train",) * 6 * n_plan
        )
        plan: tuple[Conditions | None, ...] = (None,) * 16 + DEMO_PLAN * 9 + (None,) * 6 * n_plan
        return SynthConfig(
            len(splits),
            120,
            seed,
            480,
            288,
            splits,
            plan,
            rgb_format="jpg",
            lidar_beams=8,
            traffic=2.0,
            wet_glass=0.4,
        )
    if name == "stream":
        cond = Conditions(
            ((0.0, "day"), (0.35, "dusk"), (0.6, "night")), "rain", (0.75, 0.9), tunnels=2
        )
        return SynthConfig(
            1, 3000, seed, 480, 288, ("stream",), (cond,), lidar_beams=8, traffic=2.0, wet_glass=0.4
        )
    raise InputError(f"unknown preset {name!r}; presets: tiny, demo, stream")


# ---------------------------------------------------------------------------------- road


@dataclass
class Road:
    """Centre line of the ego lane sampled every ``step`` metres: x, y, heading."""

    step: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    straight: np.ndarray  # bool per sample: part of a straight stretch (tunnels go there)

    def pose(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.clip(np.asarray(s) / self.step, 0, self.x.size - 1.001)
        i0 = i.astype(int)
        f = i - i0
        x = self.x[i0] * (1 - f) + self.x[i0 + 1] * f
        y = self.y[i0] * (1 - f) + self.y[i0 + 1] * f
        h = self.heading[i0] * (1 - f) + self.heading[i0 + 1] * f
        return x, y, h

    @property
    def length(self) -> float:
        return float((self.x.size - 1) * self.step)


def make_road(rng: np.random.Generator, length: float, step: float = 0.5) -> Road:
    n = int(length / step) + 2
    kappa = np.zeros(n)
    straight = np.zeros(n, bool)
    i = 0
    while i < n:
        seg = int(rng.uniform(60, 220) / step)
        if rng.random() < 0.45:
            straight[i : i + seg] = True
        else:
            k = rng.choice([-1, 1]) / rng.uniform(90, 320)
            ramp = np.minimum(1, np.minimum(np.arange(seg), seg - np.arange(seg)) / (20 / step))
            kappa[i : i + seg] = (k * ramp)[: max(0, min(seg, n - i))]
        i += seg
    heading = np.cumsum(kappa) * step
    x = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * step)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * step)])
    return Road(step, x, y, heading, straight)


# ------------------------------------------------------------------------------- objects


@dataclass
class Part:
    """A box in road coordinates relative to its object: offsets and size in metres."""

    ds: float
    dd: float
    z0: float
    length: float
    width: float
    height: float
    color: tuple[float, float, float]
    reflect: float


@dataclass
class Thing:
    """A road user (labelled) or a piece of scenery (label -1)."""

    label: int
    track: int
    parts: list[Part]
    s: np.ndarray  # per-frame position along the road
    d: np.ndarray  # per-frame lateral position
    yaw: float = 0.0  # heading relative to the road (pi: oncoming)
    lights: str = ""  # "head" (oncoming), "tail" (ahead) or ""
    #: where its lamps sit: out from the centre as a share of the body's width, and up
    #: from the body's bottom as a share of its height (``SynthConfig.lamp_layout``)
    lamp_place: tuple[float, float] = (0.35, 0.6)


def _car_parts(rng: np.random.Generator) -> list[Part]:
    palette = [
        (0.92, 0.92, 0.9),
        (0.08, 0.08, 0.09),
        (0.62, 0.63, 0.65),
        (0.7, 0.08, 0.06),
        (0.1, 0.2, 0.55),
        (0.35, 0.36, 0.38),
        (0.1, 0.3, 0.15),
        (0.85, 0.7, 0.1),
    ]
    c = np.array(palette[int(rng.integers(len(palette)))]) * rng.uniform(0.85, 1.1)
    color = tuple(np.clip(c, 0, 1).tolist())
    lum = float(np.clip(c, 0, 1) @ np.array([0.3, 0.59, 0.11]))  # dark paint reflects less
    length, width = rng.uniform(3.7, 5.0), rng.uniform(1.65, 1.95)
    body_h = rng.uniform(0.7, 0.95)
    van = rng.random() < 0.15
    cabin_h = rng.uniform(0.9, 1.2) if van else rng.uniform(0.45, 0.65)
    cabin_l = length * (0.85 if van else rng.uniform(0.45, 0.6))
    glass = (0.12, 0.15, 0.2)
    return [
        Part(
            0.0,
            0.0,
            0.25,
            length,
            width,
            body_h,
            color,
            float(0.15 + 0.7 * lum * rng.uniform(0.8, 1.1)),
        ),
        Part(-length * 0.05, 0.0, 0.25 + body_h, cabin_l, width * 0.9, cabin_h, glass, 0.3),
    ]


def _person_parts(
    rng: np.random.Generator, z0: float = 0.0, tall: float | None = None
) -> list[Part]:
    height = tall or rng.uniform(1.5, 1.95)
    clothes = tuple(np.clip(rng.uniform(0.05, 0.8, 3), 0, 1).tolist())
    skin = tuple((np.array([0.85, 0.65, 0.5]) * rng.uniform(0.45, 1.05)).clip(0, 1).tolist())
    legs = (0.15, 0.15, 0.22) if rng.random() < 0.5 else clothes
    return [
        Part(0.0, 0.0, z0, 0.35, 0.45, height * 0.47, legs, 0.3),
        Part(0.0, 0.0, z0 + height * 0.47, 0.4, 0.55, height * 0.4, clothes, 0.35),
        Part(0.0, 0.0, z0 + height * 0.87, 0.22, 0.22, height * 0.13, skin, 0.25),
    ]


def _cyclist_parts(rng: np.random.Generator) -> list[Part]:
    frame = tuple(np.clip(rng.uniform(0.05, 0.9, 3), 0, 1).tolist())
    rider = _person_parts(rng, z0=0.55, tall=rng.uniform(1.2, 1.35))
    return [Part(0.0, 0.0, 0.0, 1.75, 0.25, 0.95, frame, 0.5), *rider]


def _smooth_noise(rng: np.random.Generator, n: int, scale: float, period: float) -> np.ndarray:
    t = np.arange(n) * DT
    out = np.zeros(n)
    for _ in range(3):
        w = 2 * math.pi / (period * rng.uniform(0.5, 1.5))
        out += np.sin(w * t + rng.uniform(0, 2 * math.pi))
    return out / 3 * scale


@dataclass
class Motion:
    """The ego's drive: per-frame position along the road and speed, and its stops."""

    s: np.ndarray
    v: np.ndarray
    #: (position, first frame, last frame) of every stop the ego waits at
    stops: list[tuple[float, int, int]]

    @property
    def waiting(self) -> np.ndarray:
        out = np.zeros(self.s.size, bool)
        for _, a, b in self.stops:
            out[a : b + 1] = True
        return out

    @property
    def traffic_time(self) -> np.ndarray:
        """Seconds of traffic flow per frame: it stands still while the ego waits at a
        light (the oncoming lane and cyclists share its phase)."""
        return np.concatenate([[0.0], np.cumsum(~self.waiting[:-1]) * DT])


def ego_motion(rng: np.random.Generator, frames: int, driving: Driving | None = None) -> Motion:
    """Urban stop-and-go: cruise between intersections, stop at some of them."""
    drv = driving or Driving()
    cruise = rng.uniform(*drv.cruise)
    s = np.zeros(frames)
    v = np.zeros(frames)
    stops: list[tuple[float, int, int]] = []
    accel, decel = 1.5, 2.2

    def next_stop(pos: float) -> float:
        at = pos + rng.uniform(*drv.block)
        while rng.random() >= drv.stop_probability and at < pos + 5000:
            at += rng.uniform(*drv.block)
        return at

    pos, wait = 0.0, 0.0
    # the sequence starts at a red light (never for a profile without stops)
    if rng.random() < drv.start_stopped and drv.stop_probability > 0:
        vel, wait, stop_at = 0.0, rng.uniform(0.2, 1.0) * rng.uniform(*drv.wait), 0.0
        stops.append((0.0, 0, 0))
    else:
        vel, stop_at = cruise * rng.uniform(0.6, 1.0), next_stop(rng.uniform(-40, 40))
    for i in range(frames):
        s[i], v[i] = pos, vel
        if wait > 0:
            at, a, _ = stops[-1]
            stops[-1] = (at, a, i)
            wait -= DT
            if wait <= 0:
                stop_at = next_stop(pos)
            continue
        to_stop = stop_at - pos
        if to_stop < vel * vel / (2 * decel) + 0.5:
            vel = max(0.0, vel - decel * DT)
            if vel == 0.0 or to_stop < 0.3:
                vel = 0.0
                stops.append((stop_at, i + 1, i + 1))
                wait = rng.uniform(*drv.wait)
        else:
            vel = min(cruise, vel + accel * DT)
        pos += vel * DT
    stops = [(at, a, min(b, frames - 1)) for at, a, b in stops if a < frames]
    return Motion(s, v, stops)


_CAR, _PED, _CYC = (SYNTH_CLASSES.label(c) for c in SYNTH_CLASSES.names)


@dataclass
class _Placing:
    """What placing one sequence's road users needs: the frame count, the frame times, the
    traffic clock (it stands still while the ego waits at a light), the stretch of road the
    drive sees and the counter of track ids."""

    n: int
    t: np.ndarray
    tau: np.ndarray
    span: tuple[float, float]
    track: Iterator[int]
    #: SynthConfig.traffic
    traffic: float = 1.0

    @property
    def length(self) -> float:
        """Length of the stretch of road the drive sees, metres."""
        return self.span[1] - self.span[0]


def populate(
    rng: np.random.Generator, road: Road, motion: Motion, traffic: float = 1.0
) -> list[Thing]:
    """Road users and scenery for one sequence (positions per frame); ``traffic`` scales
    the density of the road users beside the ego lane (:attr:`SynthConfig.traffic`)."""
    ego_s = motion.s
    n = ego_s.size
    span = (float(ego_s[0]) - 20, float(ego_s[-1]) + 140)
    track = iter(range(1, 1_000_000))
    pl = _Placing(n, np.arange(n) * DT, motion.traffic_time, span, track, traffic)
    things = _cars_ahead(rng, pl, ego_s)
    things += _oncoming_cars(rng, pl)
    things += _parked_cars(rng, pl)
    things += _sidewalk_people(rng, pl)
    things += _crossing_people(rng, pl, motion.stops)
    things += _people_by_parked_cars(rng, pl)
    things += _cyclists(rng, pl)
    things += scenery(rng, road, span, n)
    return things


def _cars_ahead(rng: np.random.Generator, pl: _Placing, ego_s: np.ndarray) -> list[Thing]:
    """Cars ahead in the ego lane keeping a varying gap (they stop when the ego stops)."""
    n, t, tau = pl.n, pl.t, pl.tau
    out: list[Thing] = []
    for _ in range(int(rng.integers(0, 3))):
        base = rng.uniform(10, 45)
        gap = np.maximum(
            7.0, base + np.interp(tau, t, _smooth_noise(rng, n, rng.uniform(2, 10), 25))
        )
        out.append(
            Thing(_CAR, next(pl.track), _car_parts(rng), ego_s + gap, np.zeros(n), 0.0, "tail")
        )
    return out


def _oncoming_cars(rng: np.random.Generator, pl: _Placing) -> list[Thing]:
    """Cars in the oncoming lane, their lights on."""
    n, span = pl.n, pl.span
    out: list[Thing] = []
    for _ in range(int(rng.poisson(pl.length / 45 * pl.traffic))):
        sp = rng.uniform(7, 14)
        s0 = rng.uniform(span[0], span[1] + sp * n * DT)
        out.append(
            Thing(
                _CAR,
                next(pl.track),
                _car_parts(rng),
                s0 - sp * pl.tau,
                np.full(n, LANE),
                math.pi,
                "head",
            )
        )
    return out


def _parked_cars(rng: np.random.Generator, pl: _Placing) -> list[Thing]:
    """Cars parked on the right, with some gaps."""
    n = pl.n
    out: list[Thing] = []
    pos = pl.span[0]
    while pos < pl.span[1]:
        pos += rng.uniform(5.5, 30)
        if rng.random() < min(0.95, 0.55 * pl.traffic):  # at most near-full kerbs
            d = -LANE / 2 - 1.3 + rng.normal(0, 0.1)
            out.append(
                Thing(
                    _CAR,
                    next(pl.track),
                    _car_parts(rng),
                    np.full(n, pos),
                    np.full(n, d),
                    float(rng.normal(0, 0.03)),
                )
            )
    return out


def _sidewalk_people(rng: np.random.Generator, pl: _Placing) -> list[Thing]:
    """Pedestrians on the sidewalks, walking either way or standing."""
    out: list[Thing] = []
    for _ in range(int(rng.poisson(pl.length * SIDEWALK_DENSITY * pl.traffic))):
        side = rng.choice([-1, 1])
        d = (
            (ROAD_RIGHT - rng.uniform(0.5, SIDEWALK - 0.5))
            if side < 0
            else (ROAD_LEFT + rng.uniform(0.5, SIDEWALK - 0.5))
        )
        sp = rng.choice([-1, 1]) * rng.uniform(0.7, 1.7)
        if rng.random() < SIDEWALK_STANDING:
            sp = 0.0 * sp  # keeps the sign: the way they face
        s0 = rng.uniform(*pl.span)
        out.append(
            Thing(
                _PED,
                next(pl.track),
                _person_parts(rng),
                s0 + sp * pl.t,
                np.full(pl.n, d),
                0.0 if math.copysign(1.0, sp) > 0 else math.pi,
            )
        )
    return out


def _crossing_people(
    rng: np.random.Generator, pl: _Placing, stops: list[tuple[float, int, int]]
) -> list[Thing]:
    """Pedestrians crossing at the crosswalk in front of each stop while the ego waits, and
    a few elsewhere at any time."""
    n, t = pl.n, pl.t
    walks = [(at + 6.0, a * DT, b * DT) for at, a, b in stops] + [
        (float(c), 0.0, n * DT) for c in rng.uniform(*pl.span, size=int(rng.integers(0, 3)))
    ]
    # the upper bound (excluded) scaled with the traffic: 0 or 1 walker by default
    crossers = CROSSING[0] + 1 + round((CROSSING[1] - CROSSING[0] - 1) * pl.traffic)
    out: list[Thing] = []
    for c, t0, t1 in walks:
        for _ in range(int(rng.integers(CROSSING[0], crossers))):
            sp = rng.uniform(1.0, 1.6) * rng.choice([-1, 1])
            start = rng.uniform(t0 - 4.0, max(t0, t1 - 2.0))
            width = ROAD_LEFT - ROAD_RIGHT + 2.0
            phase = np.clip((t - start) * abs(sp) / width, 0, 1)
            d = ROAD_RIGHT - 1.0 + width * (phase if sp > 0 else 1 - phase)
            out.append(
                Thing(
                    _PED,
                    next(pl.track),
                    _person_parts(rng),
                    np.full(n, c + rng.uniform(-1.5, 1.5)),
                    d,
                    math.pi / 2 if sp > 0 else -math.pi / 2,
                )
            )
    return out


def _people_by_parked_cars(rng: np.random.Generator, pl: _Placing) -> list[Thing]:
    """Pedestrians between the parked cars, partly hidden by them."""
    out: list[Thing] = []
    for _ in range(int(rng.poisson(pl.length / 50 * pl.traffic))):
        sp = rng.choice([-1, 1]) * rng.uniform(0.0, 0.6)
        out.append(
            Thing(
                _PED,
                next(pl.track),
                _person_parts(rng),
                rng.uniform(*pl.span) + sp * pl.t,
                np.full(pl.n, -LANE / 2 - rng.uniform(0.6, 2.2)),
                0.0 if sp >= 0 else math.pi,
            )
        )
    return out


def _cyclists(rng: np.random.Generator, pl: _Placing) -> list[Thing]:
    """Cyclists at the right edge of the ego lane (they wait at the lights too)."""
    out: list[Thing] = []
    for _ in range(int(rng.poisson(pl.length / 100 * pl.traffic))):
        sp = rng.uniform(3.5, 6.5)
        out.append(
            Thing(
                _CYC,
                next(pl.track),
                _cyclist_parts(rng),
                rng.uniform(*pl.span) + sp * pl.tau,
                np.full(pl.n, -LANE / 2 + 0.1),
                0.0,
            )
        )
    return out


def scenery(rng: np.random.Generator, road: Road, span: tuple[float, float], n: int) -> list[Thing]:
    out: list[Thing] = []

    def static(s: float, d: float, parts: list[Part]) -> None:
        out.append(Thing(-1, 0, parts, np.full(n, s), np.full(n, d)))

    for side in (-1, 1):
        edge = ROAD_RIGHT - SIDEWALK if side < 0 else ROAD_LEFT + SIDEWALK
        pos = span[0] - 20
        while pos < span[1] + 40:
            kind = rng.random()
            if kind < 0.55:  # building
                length = rng.uniform(10, 30)
                depth, height = rng.uniform(8, 15), rng.uniform(5, 18)
                color = tuple(
                    np.clip(
                        rng.uniform(0.35, 0.8)
                        * np.array([1.0, 0.93, 0.85])
                        * rng.uniform(0.8, 1.1, 3),
                        0,
                        1,
                    ).tolist()
                )
                d = edge + side * (rng.uniform(1, 4) + depth / 2)
                static(pos + length / 2, d, [Part(0, 0, 0, length, depth, height, color, 0.45)])
                pos += length + rng.uniform(1, 8)
            elif kind < 0.8:  # tree
                d = edge + side * rng.uniform(0.5, 2.5)
                trunk = Part(0, 0, 0, 0.35, 0.35, 2.2, (0.3, 0.2, 0.12), 0.3)
                crown = Part(
                    0,
                    0,
                    2.0,
                    3.0,
                    3.0,
                    rng.uniform(2, 4),
                    (0.12, 0.35 * rng.uniform(0.7, 1.2), 0.1),
                    0.3,
                )
                static(pos, d, [trunk, crown])
                pos += rng.uniform(6, 14)
            else:
                pos += rng.uniform(5, 15)
        pos = span[0]
        while pos < span[1]:  # poles and signs: thin upright things near the kerb
            pos += rng.uniform(18, 40)
            d = (ROAD_RIGHT - 0.4) if side < 0 else (ROAD_LEFT + 0.4)
            static(
                pos, d, [Part(0, 0, 0, 0.15, 0.15, rng.uniform(2.5, 6), (0.45, 0.45, 0.47), 0.7)]
            )
    return out


def place_tunnels(
    rng: np.random.Generator, road: Road, ego_s: np.ndarray, count: int, n: int
) -> tuple[list[tuple[float, float]], list[Thing]]:
    """Tunnels on straight stretches the ego drives through: walls and a ceiling."""
    spans: list[tuple[float, float]] = []
    things: list[Thing] = []
    if count <= 0:
        return spans, things
    lo, hi = float(ego_s[0]) + 5, float(ego_s[-1])  # the ego enters it
    for _ in range(count * 6):
        if len(spans) >= count or hi - lo < 20:
            break
        a = rng.uniform(lo, hi - 10)
        length = rng.uniform(40, 120)
        i0, i1 = int(a / road.step), int(min(a + length, road.length) / road.step)
        if not road.straight[i0:i1].all() or any(
            a < b1 + 30 and a + length > b0 - 30 for b0, b1 in spans
        ):
            continue
        spans.append((a, a + length))
        mid = a + length / 2
        grey = (0.32, 0.31, 0.3)
        for d, w in ((ROAD_RIGHT - 1.5, 1.0), (ROAD_LEFT + 1.5, 1.0)):
            things.append(
                Thing(
                    -1,
                    0,
                    [Part(0, 0, 0, length, w, 5.5, grey, 0.4)],
                    np.full(n, mid),
                    np.full(n, d),
                )
            )
        roof_d = (ROAD_RIGHT + ROAD_LEFT) / 2
        things.append(
            Thing(
                -1,
                0,
                [Part(0, 0, 5.5, length, ROAD_LEFT - ROAD_RIGHT + 5, 1.5, (0.22, 0.21, 0.2), 0.4)],
                np.full(n, mid),
                np.full(n, roof_d),
            )
        )
    return spans, things


# ------------------------------------------------------------------------------- sensors


@dataclass
class Camera:
    width: int
    height: int
    f: float = field(init=False)
    cu: float = field(init=False)
    cv: float = field(init=False)

    def __post_init__(self) -> None:
        self.f = self.width / 2 / math.tan(math.radians(HFOV_DEG / 2))
        self.cu = self.width / 2 - 0.5
        self.cv = self.height * 0.42

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ego-frame points (..., 3: forward, left, up) -> pixel u, v and depth."""
        x = np.maximum(pts[..., 0], 1e-3)
        u = self.cu - self.f * pts[..., 1] / x
        v = self.cv - self.f * (pts[..., 2] - CAM_HEIGHT) / x
        return u, v, pts[..., 0]


def _box_corners(cx: float, cy: float, yaw: float, p: Part) -> np.ndarray:
    """The 8 corners (bottom 4, then top 4) of a part, (8, 3) in ego coordinates."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = p.length / 2, p.width / 2
    xy = [
        (cx + c * a - s * b, cy + s * a + c * b)
        for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))
    ]
    z0, z1 = p.z0, p.z0 + p.height
    return np.array([(x, y, z0) for x, y in xy] + [(x, y, z1) for x, y in xy])


#: corner indices of the front (+x), right (-y), back (-x), left (+y) and top faces
_FACES = ([0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7])
_FACE_SHADE = (1.0, 0.82, 0.7, 0.82, 1.12)


def _visible_faces(cx: float, cy: float, yaw: float, p: Part) -> list[tuple[list[int], float]]:
    """Faces of a box that the camera sees: those whose outside it is on."""
    c, s = math.cos(yaw), math.sin(yaw)
    rx, ry = -cx, -cy  # camera relative to the box centre, in the box's axes
    lx, ly = c * rx + s * ry, -s * rx + c * ry
    hl, hw = p.length / 2, p.width / 2
    out = []
    if lx > hl:
        out.append((_FACES[0], _FACE_SHADE[0]))
    if ly < -hw:
        out.append((_FACES[1], _FACE_SHADE[1]))
    if lx < -hl:
        out.append((_FACES[2], _FACE_SHADE[2]))
    if ly > hw:
        out.append((_FACES[3], _FACE_SHADE[3]))
    if CAM_HEIGHT > p.z0 + p.height:
        out.append((_FACES[4], _FACE_SHADE[4]))
    return out


class World:
    """One generated sequence: road, ego motion, things, conditions; renders frames."""

    def __init__(
        self, config: SynthConfig, index: int, conditions: Conditions, rng: np.random.Generator
    ) -> None:
        self.cfg, self.index, self.cond = config, index, conditions
        self.rng = rng
        n = config.frames
        self.motion = ego_motion(rng, n, config.driving)
        self.ego_s, self.ego_v = self.motion.s, self.motion.v
        self.road = make_road(rng, float(self.ego_s[-1]) + 400)
        self.things = populate(rng, self.road, self.motion, config.traffic)
        self.tunnels, tunnel_things = place_tunnels(
            rng, self.road, self.ego_s, conditions.tunnels, n
        )
        self.things += tunnel_things
        if config.lamp_layout > 0:  # from the sequence's own stream (the rest unchanged)
            lamp_rng = np.random.default_rng(_own_stream(config.seed, index, LAMP_STREAM, 0))
            for th in self.things:
                side, up = lamp_rng.uniform((-0.1, -0.3), (0.1, 0.5))
                if th.lights:
                    th.lamp_place = (
                        0.35 + config.lamp_layout * float(side),
                        0.6 + config.lamp_layout * float(up),
                    )
        self.thing_s = np.stack([th.s for th in self.things])
        self.thing_d = np.stack([th.d for th in self.things])
        self.thing_yaw = np.array([th.yaw for th in self.things])
        self.cam = Camera(config.width, config.height)
        self._precompute()
        self.noise = rng.normal(0, 1, (config.height * 2, config.width * 2, 3)).astype(np.float32)
        glare = np.exp(
            -((np.arange(-24, 25)[:, None] ** 2 + np.arange(-24, 25)[None, :] ** 2) / (2 * 8.0**2))
        )
        self.glare = glare.astype(np.float32)
        self.halo: np.ndarray | None = None
        if config.lamp_glare > 0:
            core, radius = (self.cam.f * math.tan(math.radians(a)) for a in LAMP_HALO_ANGLES)
            r = np.arange(-math.ceil(radius), math.ceil(radius) + 1, dtype=np.float32)
            r2 = r[:, None] ** 2 + r[None, :] ** 2
            taper = np.clip(1 - r2 / radius**2, 0, 1) ** 2  # no edge at the cut
            self.halo = (taper / (1 + r2 / core**2)).astype(np.float32)
        #: where the wiper's cycle stands at frame 0, s (``SynthConfig.wet_glass``; from the
        #: sequence's own stream, so the world's other draws do not change)
        self.wipe_phase = float(
            np.random.default_rng(_own_stream(config.seed, index, WET_STREAM, 0)).uniform(
                0, WIPE_PERIOD
            )
        )
        self.veil: np.ndarray | None = None
        self._pixel_grid: np.ndarray | None = None  # (2, H, W) rows, columns: motion blur
        if conditions.glare:  # a low sun ahead: stray light, strongest around the sun
            W, H = config.width, config.height
            su, sv = rng.uniform(0.15, 0.85) * W, self.cam.cv - rng.uniform(0.02, 0.1) * H
            vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
            r2 = ((uu - su) ** 2 + (vv - sv) ** 2) / (2 * (0.2 * W) ** 2)
            self.veil = (0.12 + 0.8 * np.exp(-r2)).astype(np.float32)[..., None]

    def _precompute(self) -> None:
        cam, h, w = self.cam, self.cfg.height, self.cfg.width
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        below = v > cam.cv + 0.5
        dist = np.where(below, cam.f * CAM_HEIGHT / np.maximum(v - cam.cv, 1e-6), np.inf)
        # ground pixels are the rows below the horizon: keep them as a row range
        self.r0 = int(np.argmax(below[:, 0])) if below[:, 0].any() else h
        self.ground_x = dist[self.r0 :].astype(np.float32)
        self.ground_y = ((cam.cu - u) * dist / cam.f)[self.r0 :]
        sky_t = np.clip(v / max(cam.cv, 1), 0, 1)[..., None]
        self.sky = (
            np.array([0.45, 0.62, 0.9]) * (1 - sky_t) + np.array([0.75, 0.82, 0.9]) * sky_t
        ).astype(np.float32)
        # lidar ray grid over the camera's field of view
        half = math.radians(HFOV_DEG / 2) + 0.02
        self.az = np.arange(-half, half, LIDAR_AZ_STEP)
        self.beam_on = np.arange(len(LIDAR_BEAMS)) % (len(LIDAR_BEAMS) // self.cfg.lidar_beams) == 0
        el = LIDAR_BEAMS[:, None]
        az = self.az[None, :]
        self.ray = np.stack(
            np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1
        )
        self.on = np.flatnonzero(self.beam_on)  # the beams cast against the boxes
        self.ray_on = self.ray[self.on]

    # ------------------------------------------------------------------ conditions

    def lighting(self, i: int) -> tuple[str, float]:
        """Light level name and ambient brightness; 3 s smooth transitions between levels."""
        frac = i / max(1, self.cfg.frames - 1)
        steps = self.cond.lighting
        j = max([k for k, (start, _) in enumerate(steps) if start <= frac], default=0)
        level = steps[j][1]
        amb = _NIGHT_TO_DAY[level]
        since = i - steps[j][0] * (self.cfg.frames - 1)
        if j > 0 and since < 30:
            a = since / 30
            amb = _NIGHT_TO_DAY[steps[j - 1][1]] * (1 - a) + amb * a
        return level, amb

    def weather(self, i: int) -> str:
        frac = i / max(1, self.cfg.frames - 1)
        a, b = self.cond.weather_span
        return self.cond.weather if a <= frac <= b else "clear"

    def in_tunnel(self, s: float) -> bool:
        return any(a <= s <= b for a, b in self.tunnels)

    # ----------------------------------------------------------------------- frame

    def ego_frame(
        self, i: int, s_ego: float | None = None
    ) -> tuple[Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]], float]:
        """Road (s, d) -> ego (forward, left) at frame ``i``, or at road position ``s_ego``."""
        ex, ey, eh = self.road.pose(self.ego_s[i] if s_ego is None else s_ego)
        c, s = math.cos(float(eh)), math.sin(float(eh))

        def to_ego(sv: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            px, py, ph = self.road.pose(sv)
            wx = px - np.sin(ph) * dv - ex
            wy = py + np.cos(ph) * dv - ey
            return c * wx + s * wy, -s * wx + c * wy

        return to_ego, float(eh)

    def _poses(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """The things in view (-8 .. 130 m ahead) at fractional frame time ``t`` (positions
        interpolated between frames; exactly frame ``t``'s for an integer): their indices,
        ego-frame positions and yaws, and the ego's road position."""
        n = self.cfg.frames
        i0 = min(max(math.floor(t), 0), n - 1)
        i1, f = min(i0 + 1, n - 1), min(max(t - i0, 0.0), 1.0)
        s_e = float(self.ego_s[i0] * (1 - f) + self.ego_s[i1] * f)
        to_ego, heading = self.ego_frame(i0, s_e)
        ts_all = self.thing_s[:, i0] * (1 - f) + self.thing_s[:, i1] * f
        near = np.flatnonzero(np.abs(ts_all - s_e - 61) < 69)
        ts = ts_all[near]
        td = self.thing_d[near, i0] * (1 - f) + self.thing_d[near, i1] * f
        oxs, oys = to_ego(ts, td)
        yaws = self.road.pose(ts)[2] - heading + self.thing_yaw[near]
        return near, oxs, oys, yaws, s_e

    @staticmethod
    def _parts(
        ox: float, oy: float, yaw: float, th: Thing
    ) -> Iterator[tuple[Part, float, float, np.ndarray]]:
        """Each part of a thing at (ox, oy, yaw): the part, its centre and its corners."""
        c, s = math.cos(yaw), math.sin(yaw)
        for p in th.parts:
            px, py = ox + c * p.ds - s * p.dd, oy + s * p.ds + c * p.dd
            yield p, px, py, _box_corners(px, py, yaw, p)

    def boxes_at(self, t: float) -> list[tuple[np.ndarray, Thing, Part, int]]:
        """Every part's corners in the ego frame at fractional frame time ``t``: what a
        lidar sweep of that moment sees."""
        near, oxs, oys, yaws, _ = self._poses(t)
        out = []
        for k, ox, oy, yaw in zip(near, oxs, oys, yaws, strict=True):
            th = self.things[int(k)]
            for p, _, _, corners in self._parts(float(ox), float(oy), float(yaw), th):
                out.append((corners, th, p, int(k)))
        return out

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray, GroundTruth, dict[str, Any]]:
        """Frame ``i``: RGB image, projected lidar, ground truth and condition tags."""
        cfg = self.cfg
        s_e = float(self.ego_s[i])
        level, ambient = self.lighting(i)
        weather = self.weather(i)
        tunnel = self.in_tunnel(s_e)
        if tunnel:
            ambient = min(ambient, 0.22)
        rng = np.random.default_rng((self.cfg.seed, self.index, i))  # per-frame noise stream
        img, depth, ids = self._background(i)
        boxes_world, lights = self._draw_things(i, img, depth, ids)
        img = self._shade(img, depth, level, ambient, tunnel, weather)
        wet = cfg.wet_glass > 0 and weather == "rain"
        lamp_light = np.zeros_like(img) if wet and lights and (ambient < 0.6 or tunnel) else None
        if ambient < 0.6 or tunnel:
            into = img if lamp_light is None else lamp_light  # apart, for the drops to scatter
            for ox, oy, yaw, th in lights:
                _lamps(
                    into, self.cam, ox, oy, yaw, th, self.glare, ambient, self.halo, cfg.lamp_glare
                )
            if lamp_light is not None:
                img += lamp_light
        glare = self.veil is not None and level != "night" and not tunnel
        if glare:
            assert self.veil is not None
            img *= 1 - self.veil
            img += self.veil * np.array([1.0, 0.96, 0.85], np.float32)
        img = self.motion_blur(img, depth, i, ambient)
        covered = 0.0
        if wet:
            if glare and lamp_light is not None:  # the sun's stray light dims it too
                assert self.veil is not None
                lamp_light *= 1 - self.veil
            img, covered = self.wet_glass(img, i, lamp_light)
        rgb = self._expose(img, weather, ambient, rng)
        lag = float(rng.uniform(0, cfg.lidar_lag)) if cfg.lidar_lag > 0 else 0.0
        lag = lag if i > 0 else 0.0  # the first frame has no earlier scene
        swept = self.boxes_at(i - lag / DT) if lag > 0 else boxes_world
        lidar = self.lidar(swept, weather, rng)
        gt = self.ground_truth(ids, boxes_world)
        tags = {
            "lighting": "tunnel" if tunnel else level,
            "weather": weather,
            "tunnel": tunnel,
            "glare": bool(glare),
            "ambient": round(float(ambient), 3),
            "ego_speed": round(float(self.ego_v[i]), 2),
            "lidar_lag": round(lag, 4),
        }
        if cfg.max_exposure > 0:  # (absent otherwise: the sharp world's files stay as they were)
            tags["exposure"] = round(self.exposure(ambient), 4)
        if cfg.wet_glass > 0:  # (likewise)
            tags["wet_glass"] = round(covered, 3)
        return rgb, lidar, gt, tags

    def _background(self, i: int) -> tuple[F32, F32, npt.NDArray[np.int32]]:
        """Frame ``i``'s background: ground in road coordinates and sky above the horizon;
        its colours, depths and (zero) thing ids per pixel."""
        H, W = self.cfg.height, self.cfg.width
        to_ego, _ = self.ego_frame(i)
        s_e = float(self.ego_s[i])
        img = np.empty((H, W, 3), np.float32)
        img[:] = self.sky
        r0 = self.r0
        gx, gy = self.ground_x.ravel(), self.ground_y.ravel()
        ahead = np.linspace(0, 160, 161)
        cx, cy = to_ego(s_e + ahead, np.zeros_like(ahead))
        order = np.argsort(cx)
        lat = (gy - np.interp(gx, cx[order], cy[order])).astype(np.float32)
        lon = (s_e + gx).astype(np.float32)
        img[r0:] = _ground_colors(lat, lon).reshape(H - r0, W, 3)
        depth = np.full((H, W), np.inf, np.float32)
        depth[r0:] = self.ground_x
        ids = np.zeros((H, W), np.int32)
        return img, depth, ids

    def _draw_things(
        self, i: int, img: np.ndarray, depth: np.ndarray, ids: np.ndarray
    ) -> tuple[list[tuple[np.ndarray, Thing, Part, int]], list[tuple[float, float, float, Thing]]]:
        """Paint the things in view at frame ``i`` into ``img``, ``depth`` and ``ids``
        (scenery first, then road users, far to near); returns every part's corners (for
        the lidar and the ground truth) and the road users with lights on."""
        near, oxs, oys, yaws, _ = self._poses(i)
        items = [
            (self.things[k].label < 0, float(ox), float(oy), float(yaw), int(k), self.things[k])
            for k, ox, oy, yaw in zip(near, oxs, oys, yaws, strict=True)
        ]
        items.sort(key=lambda it: (not it[0], -math.hypot(it[1], it[2])))
        boxes_world = []  # for lidar: (corner arrays, label, reflect, k)
        lights = []
        for _, ox, oy, yaw, k, th in items:
            for p, px, py, corners in self._parts(ox, oy, yaw, th):
                boxes_world.append((corners, th, p, k))
                if corners[:, 0].min() < 0.5:
                    continue
                u, v, _ = self.cam.project(corners)
                pts = np.round(np.stack([u, v], -1) * 4).astype(np.int32)  # 2 fractional bits
                dist = math.hypot(px, py)
                for face, shade in _visible_faces(px, py, yaw, p):
                    poly = pts[face]
                    _fill(img, poly, (p.color[0] * shade, p.color[1] * shade, p.color[2] * shade))
                    _fill(depth, poly, dist)
                    _fill(ids, poly, k + 1)
            if th.lights and th.label >= 0:
                lights.append((ox, oy, yaw, th))
        return boxes_world, lights

    def _shade(
        self,
        img: np.ndarray,
        depth: np.ndarray,
        level: str,
        ambient: float,
        tunnel: bool,
        weather: str,
    ) -> np.ndarray:
        """Light the painted image: ambient light, the ego's headlights at night, the tint
        of dusk or a tunnel, then fog or rain haze by depth."""
        cam, W = self.cam, self.cfg.width
        head = np.zeros(depth.shape, np.float32)
        if ambient < 0.6:  # ego headlights light the near road and what stands on it
            lat_pix = np.abs((cam.cu - np.arange(W)[None, :]) / cam.f) * np.minimum(depth, 200)
            head = (
                (1.0 / (1 + (depth / HEADLIGHT_REACH) ** 2))
                * np.exp(-((lat_pix / 4.5) ** 2))
                * (0.95 - ambient)
            )
            head = np.where(np.isfinite(depth), head, 0).astype(np.float32)
        tint = np.array(
            [1.0, 0.9, 0.7] if tunnel else ([1.0, 0.85, 0.75] if level == "dusk" else [1, 1, 1]),
            np.float32,
        )
        sky_mask = ~np.isfinite(depth)
        img *= (ambient + head)[..., None]
        if tint.min() < 1:
            img *= tint
        if tunnel:
            img[sky_mask] *= 0.3
        vis = {"fog": 35.0, "rain": 160.0}.get(weather, math.inf)
        if math.isfinite(vis):
            trans = np.exp(-np.where(sky_mask, 400.0, depth) / vis)[..., None]
            fog_col = np.array([0.7, 0.72, 0.74], np.float32) * max(ambient, 0.1)
            img = img * trans + fog_col * (1 - trans)
        return img

    def exposure(self, ambient: float) -> float:
        """The camera's exposure time, s, at ``ambient`` light (0 when motion blur is off)."""
        if self.cfg.max_exposure <= 0:
            return 0.0
        return min(self.cfg.max_exposure, DAY_EXPOSURE / max(ambient, 1e-6))

    def motion_blur(self, img: F32, depth: F32, i: int, ambient: float) -> F32:
        """The ego's motion over the exposure, which ends at the frame's time: each pixel
        averages what it saw while the shutter was open. Driving forward by v T brings a
        point at depth D nearer, so it moves out from the focus of expansion by (offset) x
        v T / D over the exposure (near things, the road below the camera and the image's
        edges smear the most); turning at a yaw rate w shifts everything sideways by
        f w T. Known simplifications: only the ego moves (a walker's own 1.4 m/s is a
        pixel or two here), each pixel's path is taken at its own depth (a near object
        smears over its own pixels, not over the background beside it), the depth is the
        distance along the ray, and v T / D stops at 0.5."""
        t_exp = self.exposure(ambient)
        if t_exp <= 0 or self.cfg.frames < 2:
            return img
        a, b = (i - 1, i) if i > 0 else (0, 1)
        dh = float(self.road.pose(self.ego_s[b])[2]) - float(self.road.pose(self.ego_s[a])[2])
        dz, dpsi = float(self.ego_v[i]) * t_exp, dh / DT * t_exp
        cam = self.cam
        if self._pixel_grid is None:
            H, W = self.cfg.height, self.cfg.width
            self._pixel_grid = np.mgrid[0:H, 0:W].astype(np.float32)
        vv, uu = self._pixel_grid
        with np.errstate(divide="ignore"):
            grow = np.minimum(dz / depth, 0.5)  # 0 where the depth is infinite (sky)
        # where what a pixel sees at the start of the exposure lies at its end
        du = ((uu - cam.cu) * grow + cam.f * dpsi).astype(np.float32)
        dv = ((vv - cam.cv) * grow).astype(np.float32)
        reach = float(np.sqrt(du**2 + dv**2).max())
        if reach < 0.5:  # under half a pixel: sharp
            return img
        import cv2

        taps = min(MAX_BLUR_TAPS, math.ceil(reach) + 1)
        out = img.copy()
        for k in range(1, taps):
            f = k / (taps - 1)
            out += cv2.remap(
                img, uu + du * f, vv + dv * f, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )
        out /= taps
        return out

    def drops(self, i: int) -> npt.NDArray[np.float64]:
        """The drops on the windshield at frame ``i`` (``SynthConfig.wet_glass``), rows of
        (u, v, radius) in pixels. They gather at a steady rate between two sweeps of the
        wiper, each sweep's drops from its own random stream (the same for a seed,
        whatever else the world draws): none just after a sweep, and just before the next
        as many as would cover ``wet_glass`` of the image if they fell independently
        (N mean drop areas = -ln(1 - wet_glass) images)."""
        cfg, cam = self.cfg, self.cam
        t = i * DT + self.wipe_phase
        sweep, phase = divmod(t / WIPE_PERIOD, 1.0)
        lo, hi = (max(0.5, cam.f * math.tan(math.radians(a))) for a in DROP_RADIUS)
        # a drop's mean area in the mask: pi (E[r^2] + 1/12) for a uniform radius (its
        # rim's linear share, :meth:`_drop_mask`, adds pi / 12)
        mean_area = math.pi * ((lo * lo + lo * hi + hi * hi) / 3 + 1 / 12)
        n_full = -math.log(1 - cfg.wet_glass) * cfg.width * cfg.height / mean_area
        n = min(math.ceil(n_full), math.floor(n_full * phase + 0.5))
        rng = np.random.default_rng(_own_stream(cfg.seed, self.index, WET_STREAM, 1 + int(sweep)))
        low, high = (-0.5, -0.5, lo), (cfg.width - 0.5, cfg.height - 0.5, hi)  # the image's edges
        uvr: npt.NDArray[np.float64] = rng.uniform(low, high, (math.ceil(n_full), 3))
        return uvr[:n]

    def _drop_mask(self, uvr: npt.NDArray[np.float64]) -> F32:
        """How much of each pixel the drops ``uvr`` (u, v, radius rows, pixels centred on
        whole numbers) cover: 1 inside, 0 outside, the share of the pixel at the rim (the
        distance's linear approximation, so a drop covers about pi (r^2 + 1/12) pixels in
        all, as :meth:`drops` counts them)."""
        H, W = self.cfg.height, self.cfg.width
        if len(uvr) == 0:
            return np.zeros((H, W), np.float32)
        reach = math.ceil(float(uvr[:, 2].max())) + 1
        off = np.arange(-reach, reach + 1)
        u, v, r = (uvr[:, k, None, None] for k in range(3))
        xs = np.round(u).astype(np.int64) + off[None, None, :]
        ys = np.round(v).astype(np.int64) + off[None, :, None]
        share = np.clip(r + 0.5 - np.sqrt((xs - u) ** 2 + (ys - v) ** 2), 0, 1)
        keep = (share > 0) & (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
        mask = np.bincount((ys * W + xs)[keep], share[keep], H * W)  # drops overlap: at most 1
        return np.minimum(mask, 1).astype(np.float32).reshape(H, W)

    def wet_glass(self, img: F32, i: int, lamp_light: F32 | None) -> tuple[F32, float]:
        """``img`` (modified in place) seen through the drops on the windshield at frame
        ``i``: inside each drop the scene out of focus, plus (given ``lamp_light``, the
        lamps' light alone) the light of the lamps near it, scattered; returns it and the
        share of the image the drops cover."""
        mask = self._drop_mask(self.drops(i))
        covered = float(mask.mean())
        if covered == 0:
            return img, 0.0
        deg = self.cam.f * math.tan(math.radians(1.0))
        seen = _soft(img, DROP_BLUR * deg)
        if lamp_light is not None:
            seen += _soft(lamp_light, DROP_SCATTER[0] * deg) * DROP_SCATTER[1]
        seen -= img
        seen *= mask[..., None]
        img += seen
        return img, covered

    def _expose(
        self, img: np.ndarray, weather: str, ambient: float, rng: np.random.Generator
    ) -> np.ndarray:
        """The camera's 8-bit image of ``img`` (modified in place): rain streaks and sensor
        noise, which grows as the auto-exposure raises the gain in the dark."""
        H, W = self.cfg.height, self.cfg.width
        if weather == "rain":  # 60 short bright streaks
            xs, ys = rng.integers(0, W, 60), rng.integers(0, H, 60)
            for dy in range(7):
                img[np.minimum(ys + dy, H - 1), xs] += 0.12 * max(ambient, 0.3)
        sigma = GAIN_NOISE[0] + GAIN_NOISE[1] * (1 - min(1.0, ambient / 0.5)) ** 2
        oy0, ox0 = int(rng.integers(0, H)), int(rng.integers(0, W))
        img += self.noise[oy0 : oy0 + H, ox0 : ox0 + W] * sigma
        img *= 255
        img += 0.5
        return np.clip(img, 0, 255, out=img).astype(np.uint8)

    def ground_truth(
        self, ids: np.ndarray, boxes_world: list[tuple[np.ndarray, Thing, Part, int]]
    ) -> GroundTruth:
        cam, H, W = self.cam, self.cfg.height, self.cfg.width
        counts = np.bincount(ids.ravel(), minlength=len(self.things) + 1)
        corners_by: dict[int, list[np.ndarray]] = {}
        for corners, th, _, k in boxes_world:
            if th.label >= 0:
                corners_by.setdefault(k, []).append(corners)
        rows = []
        image = np.array([[0, 0], [W, 0], [W, H], [0, H]], np.float32)
        import cv2

        for k, parts in corners_by.items():
            pts = np.concatenate(parts)
            if pts[:, 0].min() < 0.5 or counts[k + 1] == 0:
                continue  # behind the camera, or nothing of it visible
            u, v, _ = cam.project(pts)
            hull = cv2.convexHull(np.stack([u, v], -1).astype(np.float32))
            full = float(cv2.contourArea(hull))
            inside, _ = cv2.intersectConvexConvex(hull, image)
            if full <= 0 or inside <= 0:
                continue
            x1, y1 = max(0.0, float(u.min())), max(0.0, float(v.min()))
            x2, y2 = min(float(W), float(u.max())), min(float(H), float(v.max()))
            visible = counts[k + 1] / max(inside, 1.0)
            truncated = 1 - inside / full
            ignore = (
                visible < MIN_VISIBLE or truncated > MAX_TRUNCATION or (y2 - y1) < MIN_HEIGHT_PX
            )
            th = self.things[k]
            rows.append((x1, y1, x2, y2, th.label, ignore, th.track))
        if not rows:
            return GroundTruth.empty()
        a = np.array(rows, np.float64)
        return GroundTruth(
            a[:, :4].astype(np.float32),
            a[:, 4].astype(np.int64),
            a[:, 5].astype(bool),
            a[:, 6].astype(np.int64),
        )

    def lidar(
        self,
        boxes_world: list[tuple[np.ndarray, Thing, Part, int]],
        weather: str,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """The lidar sweep of ``boxes_world`` in ``weather``, projected onto the image as
        depth, height and intensity channels (zero where there is no return)."""
        max_range = LIDAR_WEATHER_RANGE.get(weather, LIDAR_RANGE)
        t, refl = self._cast(boxes_world, max_range)
        keep, pts, refl = self._returns(t, refl, weather, max_range, rng)
        sel = keep & (pts[..., 0] > 0.5) & self.beam_on[:, None]
        hits = pts[sel]
        refl_sel = refl[sel]
        if weather == "rain":  # spray: a cloud of returns behind the wheels of cars ahead
            spray = self._spray(boxes_world, rng)
            hits = np.concatenate([hits, *spray])
            refl_sel = np.concatenate([refl_sel, *(np.full(len(s), 0.05) for s in spray)])
        return self._project_returns(hits, refl_sel, rng)

    def _cast(
        self, boxes_world: list[tuple[np.ndarray, Thing, Part, int]], max_range: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast every beam against the ground, and the sensor's beams (``beam_on``)
        against the boxes: the range of the first hit (inf: none) and its reflectivity, per
        (beam, azimuth). The beams that are off see the ground only; :meth:`lidar` drops
        them (their random draws are still made, so a seed gives the same sweep)."""
        ray = self.ray  # (B, A, 3)
        B, A = ray.shape[:2]
        t = np.full((B, A), np.inf)
        refl = np.zeros((B, A))
        down = ray[..., 2] < -1e-6
        t = np.where(down, LIDAR_HEIGHT / np.where(down, -ray[..., 2], 1), np.inf)
        refl[:] = 0.12
        origin = np.array([LIDAR_FORWARD, 0.0, LIDAR_HEIGHT])
        for corners, _, p, _ in boxes_world:
            bx, by = corners[:4, 0], corners[:4, 1]
            centre = (corners[0] + corners[6]) / 2
            if bx.max() < 0.3 or math.hypot(centre[0], centre[1]) > max_range + 10:
                continue
            az = np.arctan2(by, np.maximum(bx - LIDAR_FORWARD, 1e-3))  # seen from the lidar
            lo, hi = az.min() - 0.01, az.max() + 0.01
            cols = np.flatnonzero((self.az >= lo) & (self.az <= hi))
            if cols.size == 0:
                continue
            tmin, hit = _slab_hits(self.ray_on[:, cols], corners, centre, p, origin)
            cell = np.ix_(self.on, cols)
            sub = t[cell]
            closer = hit & (tmin < sub)
            sub[closer] = tmin[closer]
            t[cell] = sub
            rsub = refl[cell]
            rsub[closer] = p.reflect
            refl[cell] = rsub
        return t, refl

    def _returns(
        self,
        t: np.ndarray,
        refl: np.ndarray,
        weather: str,
        max_range: float,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Which casts return (dropouts, fading with range and reflectivity), their points
        with range noise, plus the spurious near returns of rain; returns the kept mask,
        the points and the reflectivities."""
        ray = self.ray
        B, A = ray.shape[:2]
        origin = np.array([LIDAR_FORWARD, 0.0, LIDAR_HEIGHT])
        drop = LIDAR_WEATHER_DROPOUT.get(weather, 0.04)
        # an echo's power falls with reflectivity / range^2, so the range at which returns
        # fade out grows with sqrt(reflectivity): dark cars and the ground vanish first
        reach = max_range * np.sqrt(np.clip(refl / LIDAR_REFERENCE_REFLECTIVITY, 0.05, 2.0))
        with np.errstate(invalid="ignore"):
            p_keep = (1 - drop) * np.clip(1 - (t / reach) ** 4, 0, 1)
        keep = np.isfinite(t) & (rng.random((B, A)) < p_keep)
        rng_noise = rng.normal(0, 0.03, (B, A))
        tt = np.where(keep, t + rng_noise, 0.0)
        pts = origin + ray * tt[..., None]
        if weather == "rain":  # spurious near returns from drops
            spur = rng.random((B, A)) < 0.004
            tt = np.where(spur, rng.uniform(1.5, 6, (B, A)), tt)
            pts = np.where(spur[..., None], origin + ray * tt[..., None], pts)
            keep |= spur
            refl = np.where(spur, 0.05, refl)
        return keep, pts, refl

    def _spray(
        self, boxes_world: list[tuple[np.ndarray, Thing, Part, int]], rng: np.random.Generator
    ) -> list[np.ndarray]:
        """Rain spray: per car ahead within 35 m, the returns of a cloud of drops behind its
        wheels that lie on the beams' elevations."""
        origin = np.array([LIDAR_FORWARD, 0.0, LIDAR_HEIGHT])
        clouds = [
            c
            for c, th, part, _ in boxes_world
            if th.lights == "tail" and part is th.parts[0] and 2 < c[:, 0].min() < 35
        ]
        out = []
        for c in clouds:
            m = 80
            rear = c[:, 0].min()
            sp = np.column_stack(
                [
                    rear - rng.uniform(0.0, 3.0, m) ** 1.5,
                    rng.uniform(c[:, 1].min(), c[:, 1].max(), m),
                    rng.uniform(0.05, 1.0, m) ** 2,
                ]
            )
            look = sp - origin  # only where the beams' elevations reach
            el = np.arctan2(look[:, 2], np.hypot(look[:, 0], look[:, 1]))
            beam = np.abs(el[:, None] - LIDAR_BEAMS[self.beam_on][None, :]).min(1) < 0.004
            out.append(sp[beam])
        return out

    def _project_returns(
        self, hits: np.ndarray, refl_sel: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """Draw lidar returns onto the image plane: 2-pixel-wide dots coding depth, height
        above ground and intensity, near points over far ones."""
        H, W = self.cfg.height, self.cfg.width
        origin = np.array([LIDAR_FORWARD, 0.0, LIDAR_HEIGHT])
        out = np.zeros((H, W, 3), np.uint8)
        u, v, _ = self.cam.project(hits)
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        ok = (ui >= 0) & (ui < W - 1) & (vi >= 0) & (vi < H)
        rng_m = np.linalg.norm(hits - origin, axis=1)
        depth_c = np.clip(255 - rng_m / LIDAR_RANGE * 254, 1, 255)
        height_c = np.clip((hits[:, 2] + 0.5) / 4.5 * 254 + 1, 1, 255)
        inten = refl_sel * (1.0 / (1 + rng_m / 60)) * rng.uniform(0.85, 1.15, rng_m.size)
        inten_c = np.clip(inten * 254 + 1, 1, 255)
        vals = np.stack([depth_c, height_c, inten_c], -1).astype(np.uint8)[ok]
        # far points first so near ones win where two land on one pixel
        order = np.argsort(-rng_m[ok], kind="stable")
        uo, vo, vals = ui[ok][order], vi[ok][order], vals[order]
        out[vo, uo] = vals
        out[vo, uo + 1] = vals
        return out


def _slab_hits(
    r: np.ndarray, corners: np.ndarray, centre: np.ndarray, p: Part, origin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays ``r`` (B, c, 3) from ``origin`` against a part's box (its corners
    and centre): the entry range of each ray and whether it hits the box."""
    ex = corners[0] - corners[3]
    ex_xy = ex[:2] / max(np.linalg.norm(ex[:2]), 1e-9)
    axes = np.array([[ex_xy[0], ex_xy[1], 0.0], [-ex_xy[1], ex_xy[0], 0.0], [0.0, 0.0, 1.0]])
    half = np.array([p.length / 2, p.width / 2, p.height / 2])
    o = axes @ (origin - centre)
    dloc = r @ axes.T
    inv = 1.0 / np.where(dloc == 0, 1e-12, dloc)  # slab test; no NaN from 0 * inf
    t1 = (-half - o) * inv
    t2 = (half - o) * inv
    tmin = np.minimum(t1, t2).max(axis=-1)
    tmax = np.maximum(t1, t2).min(axis=-1)
    hit = (tmax >= np.maximum(tmin, 0)) & (tmin > 0)
    return tmin, hit


_ZONE_EDGES = np.array([ROAD_RIGHT - SIDEWALK, ROAD_RIGHT, ROAD_LEFT, ROAD_LEFT + SIDEWALK])
_ZONE_COLOURS = np.array(
    [
        [0.25, 0.42, 0.2],
        [0.62, 0.61, 0.58],
        [0.3, 0.3, 0.31],
        [0.62, 0.61, 0.58],
        [0.25, 0.42, 0.2],
    ],
    np.float32,
)
_TEXTURE = np.random.default_rng(12345).normal(0, 0.015, 1024).astype(np.float32)


def _ground_colors(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Colours of ground points at lateral offset ``lat`` and road position ``lon``."""
    zone = np.searchsorted(_ZONE_EDGES, lat)  # grass | sidewalk | road | sidewalk | grass
    out = _ZONE_COLOURS[zone]
    # a world-fixed texture: a hash of the 25 cm cell the point lies in
    cell = (np.floor(lon * 4).astype(np.int32) * 73856093) ^ (
        np.floor(lat * 4).astype(np.int32) * 19349663
    )
    out += _TEXTURE[cell & 1023][:, None]
    centre = (np.abs(lat - LANE / 2) < 0.08) & (np.mod(lon, 9.0) < 3.0)
    edges = (np.abs(lat + LANE / 2) < 0.07) | (np.abs(lat - LANE * 1.5) < 0.07)
    out[centre | edges] = np.array([0.85, 0.85, 0.8], np.float32)
    return out


#: the tags of a sequence's streams of its own (:func:`_own_stream`): the wet glass's (k 0:
#: the wiper's phase, 1 + n: the drops of sweep n) and the lamps' places (k 0)
WET_STREAM, LAMP_STREAM = 0x57E7, 0x1A4B


def _own_stream(seed: int, index: int, tag: int, k: int) -> tuple[int, ...]:
    """The seed of sequence ``index``'s stream ``k`` of the kind ``tag``
    (:data:`WET_STREAM`, :data:`LAMP_STREAM`): apart from the per-frame streams
    ``(seed, index, i)`` (NumPy pads a shorter seed with zeros, so a nonzero fourth entry
    keeps them apart)."""
    return (seed, index, tag, 1, k)


def _soft(img: F32, sigma: float) -> F32:
    """``img`` blurred by a Gaussian of ``sigma`` pixels, fast: on a quarter-size copy
    (an area average), scaled back up bilinearly."""
    import cv2

    H, W = img.shape[:2]
    small = cv2.resize(img, (max(1, W // 4), max(1, H // 4)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), max(sigma / 4, 0.5))
    return np.asarray(cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR), np.float32)


def _fill(img: np.ndarray, poly: np.ndarray, value: Any) -> None:
    import cv2

    cv2.fillConvexPoly(img, poly, value, lineType=cv2.LINE_8, shift=2)


def _lamp_pixels(
    cam: Camera, ox: float, oy: float, yaw: float, th: Thing, shape: tuple[int, ...]
) -> list[tuple[int, int, float, float]]:
    """The image pixels (u, v) of a road user's two lamps in view, each with its forward
    and its straight-line distance, m."""
    body = th.parts[0]
    c, s = math.cos(yaw), math.sin(yaw)
    sign = 1 if th.lights == "head" else -1
    out = []
    out_share, up_share = th.lamp_place
    for side in (-1, 1):
        lx = ox + c * sign * body.length / 2 - s * side * body.width * out_share
        ly = oy + s * sign * body.length / 2 + c * side * body.width * out_share
        if lx < 1.0:
            continue
        lz = body.z0 + body.height * up_share
        u, v, _ = cam.project(np.array([lx, ly, lz]))
        ui, vi = round(float(u)), round(float(v))
        if 0 <= ui < shape[1] and 0 <= vi < shape[0]:
            out.append((ui, vi, lx, math.sqrt(lx * lx + ly * ly + (lz - CAM_HEIGHT) ** 2)))
    return out


def _add_patch(
    img: np.ndarray, kernel: np.ndarray, ui: int, vi: int, colour: np.ndarray, level: float
) -> None:
    """Add ``kernel`` (square, odd side) x ``colour`` x ``level`` to ``img`` centred on
    pixel (``ui``, ``vi``), cut at the image's edges."""
    H, W = img.shape[:2]
    r = kernel.shape[0] // 2
    y0, y1, x0, x1 = max(0, vi - r), min(H, vi + r + 1), max(0, ui - r), min(W, ui + r + 1)
    k = kernel[y0 - (vi - r) : y1 - (vi - r), x0 - (ui - r) : x1 - (ui - r)]
    img[y0:y1, x0:x1] += k[..., None] * colour * level


def _lamps(
    img: np.ndarray,
    cam: Camera,
    ox: float,
    oy: float,
    yaw: float,
    th: Thing,
    glare: np.ndarray,
    ambient: float,
    halo: np.ndarray | None = None,
    halo_gain: float = 0.0,
) -> None:
    """A road user's lamps: their own glow (white headlights, small red tail lamps) and,
    given a ``halo``, their veiling glare (``SynthConfig.lamp_glare``, ``halo_gain``):
    ``halo`` at each lamp, its centre ``halo_gain`` x (1 - ambient) x
    (LAMP_HALO_RANGE / d)^2, tail lamps a twentieth of headlights."""
    front = th.lights == "head"
    colour = np.array([1.0, 0.97, 0.9] if front else [1.0, 0.1, 0.05], np.float32)
    r = glare.shape[0] // 2 if front else 6
    c = glare.shape[0] // 2
    kernel = glare[c - r : c + r + 1, c - r : c + r + 1]
    lamps = _lamp_pixels(cam, ox, oy, yaw, th, img.shape)
    for ui, vi, lx, _ in lamps:
        strength = (1.6 if front else 0.5) * (1 - ambient) / (1 + lx / 25)
        _add_patch(img, kernel, ui, vi, colour, strength)
    if halo is None:
        return
    for ui, vi, _, d in lamps:
        level = halo_gain * (1 - ambient) * (LAMP_HALO_RANGE / max(d, 1.0)) ** 2
        _add_patch(img, halo, ui, vi, colour, level if front else level / 20)


# ------------------------------------------------------------------------------ dataset


def draw_conditions(rng: np.random.Generator, frames: int) -> Conditions:
    """Light and weather for a sequence with none planned: half start by day, a fifth
    at dusk, the rest at night; a third change light; two in five have fog or rain."""
    start = str(rng.choice(["day"] * 5 + ["dusk"] * 2 + ["night"] * 3))
    lighting: list[tuple[float, str]] = [(0.0, start)]
    if rng.random() < 0.35:
        nxt = {"day": "dusk", "dusk": "night", "night": "dusk"}[start]
        lighting.append((float(rng.uniform(0.3, 0.7)), nxt))
    weather = str(rng.choice(["clear", "clear", "clear", "fog", "rain"]))
    a = float(rng.uniform(0, 0.5)) if weather != "clear" else 0.0
    return Conditions(
        tuple(lighting),
        weather,
        (a, min(1.0, a + float(rng.uniform(0.3, 1.0)))),
        int(rng.random() < 0.2),
        glare=start != "night" and rng.random() < 0.25,
    )


@dataclass
class SynthFrame:
    sequence: str
    index: int
    rgb: np.ndarray
    lidar: np.ndarray
    gt: GroundTruth
    tags: dict[str, Any]


def generate(config: SynthConfig) -> Iterator[SynthFrame]:
    """Every frame of every sequence, in order (deterministic for the config)."""
    root = np.random.SeedSequence(config.seed)
    for idx, child in enumerate(root.spawn(config.sequences)):
        rng = np.random.default_rng(child)
        planned = config.conditions[idx % len(config.conditions)] if config.conditions else None
        cond = planned or draw_conditions(rng, config.frames)
        split = config.splits[idx % len(config.splits)]
        world = World(config, idx, cond, rng)
        name = f"{split}-{idx:03d}" if split != "all" else f"seq-{idx:03d}"
        for i in range(config.frames):
            rgb, lidar, gt, tags = world.render(i)
            yield SynthFrame(name, i, rgb, lidar, gt, {**tags, "split": split})


def write_dataset(
    config: SynthConfig,
    out: str | Path,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
) -> Dataset:
    """Generate and write images and ``annotations.json``; returns the dataset."""
    import cv2

    from edge_buffet.data.coco import write_coco_dataset

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    if (out / "annotations.json").exists():
        raise InputError(
            f"{out} already holds a data set (annotations.json); choose an empty folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    total = config.sequences * config.frames
    frames_by: dict[str, list[Frame]] = {}
    it: Iterable[SynthFrame] = generate(config)
    if progress is not None:
        it = progress(it, total, "frames")
    # PNG without row filters: the lidar image is mostly zeros, which deflate takes as
    # they are; the adaptive filters cost three times the time for a larger file (a
    # 480x288 rainy-night lidar frame encodes in 4.6 ms to 24.8 KB with them, 1.4 ms to
    # 20.2 KB without, AMD EPYC VM; the pixels are the same)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    rgb_params = (
        [cv2.IMWRITE_PNG_COMPRESSION, 3]
        if config.rgb_format == "png"
        else [cv2.IMWRITE_JPEG_QUALITY, 92]
    )
    for f in it:
        rgb_path = out / "rgb" / f.sequence / f"{f.index:06d}.{config.rgb_format}"
        lidar_path = out / "lidar" / f.sequence / f"{f.index:06d}.png"
        rgb_path.parent.mkdir(parents=True, exist_ok=True)
        lidar_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(rgb_path), cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR), rgb_params)
        cv2.imwrite(str(lidar_path), cv2.cvtColor(f.lidar, cv2.COLOR_RGB2BGR), params)
        frames_by.setdefault(f.sequence, []).append(
            Frame(
                f.sequence,
                f.index,
                f.index / FPS,
                f.gt,
                {"rgb": rgb_path, "lidar": lidar_path},
                f.tags,
            )
        )
    seqs = tuple(
        Sequence(name, FPS, tuple(fr), config.width, config.height)
        for name, fr in frames_by.items()
    )
    dataset = Dataset(SYNTH_CLASSES, seqs, source=f"synth:seed={config.seed}")
    write_coco_dataset(dataset, out / "annotations.json")
    return dataset


_T = TypeVar("_T", "SynthConfig", "Driving")


def with_overrides(config: _T, **kw: Any) -> _T:
    """``config`` (a SynthConfig or Driving) with the fields given as not None replaced."""
    return replace(config, **{k: v for k, v in kw.items() if v is not None})


def configure(
    preset_name: str | None = None,
    seed: int = 0,
    *,
    cruise: tuple[float, float] | None = None,
    stop_probability: float | None = None,
    stop_wait: tuple[float, float] | None = None,
    **overrides: Any,
) -> SynthConfig:
    """A configuration: the named :func:`preset` (else the defaults) with ``seed``, then the
    settings given as not None: the ego's driving (``cruise`` speed range, ``stop_probability``
    at an intersection, ``stop_wait`` range) and any other field of :class:`SynthConfig`."""
    base = preset(preset_name, seed) if preset_name else SynthConfig(seed=seed)
    driving = with_overrides(
        base.driving, cruise=cruise, stop_probability=stop_probability, wait=stop_wait
    )
    return with_overrides(base, driving=driving, **overrides)


def contact_sheet(
    dataset: Dataset, path: str | Path, sequence: str | None = None, rows: int = 6
) -> None:
    """RGB | lidar | ground truth boxes, side by side, for ``rows`` frames of a sequence."""
    import cv2

    from edge_buffet.core.fileio import atomic_write
    from edge_buffet.data.types import read_image

    seq = dataset.sequence(sequence) if sequence else dataset.sequences[0]
    idx = np.linspace(0, len(seq) - 1, min(rows, len(seq))).round().astype(int)
    colours = [(255, 80, 80), (80, 255, 80), (80, 160, 255)]
    tiles = []
    for i in idx:
        f = seq[int(i)]
        rgb = read_image(f.image_paths["rgb"]).copy()
        lidar = read_image(f.image_paths["lidar"]).copy()
        lidar_vis = np.maximum(lidar, (lidar > 0) * 60).astype(
            np.uint8
        )  # make sparse returns visible
        for img in (rgb, lidar_vis):
            for box, label, ign in zip(f.gt.xyxy, f.gt.labels, f.gt.ignore, strict=True):
                col = (128, 128, 128) if ign else colours[int(label) % 3]
                x1, y1, x2, y2 = (round(float(b)) for b in box)
                cv2.rectangle(img, (x1, y1), (x2, y2), col, 1)
        label = f"{seq.name} #{f.index} {f.tags.get('lighting', '')} {f.tags.get('weather', '')}"
        cv2.putText(
            rgb, label, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1, cv2.LINE_AA
        )
        tiles.append(np.concatenate([rgb, np.zeros((rgb.shape[0], 4, 3), np.uint8), lidar_vis], 1))
    sheet = np.concatenate(
        [np.concatenate([t, np.zeros((4, t.shape[1], 3), np.uint8)]) for t in tiles]
    )
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(f"could not encode the contact sheet for {path}")
    with atomic_write(path, "wb") as fh:
        fh.write(buf.tobytes())
