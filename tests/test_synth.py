import hashlib
import math
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run

from edge_buffet.cli import main
from edge_buffet.core.detections import box_iou
from edge_buffet.core.errors import InputError
from edge_buffet.data.coco import read_coco_dataset
from edge_buffet.data.difficulty import baseline_report
from edge_buffet.data.synth import (
    FPS,
    LIDAR_RANGE,
    ROAD_LEFT,
    ROAD_RIGHT,
    SYNTH_CLASSES,
    Conditions,
    Driving,
    Part,
    Road,
    SynthConfig,
    Thing,
    World,
    contact_sheet,
    ego_motion,
    generate,
    make_road,
    populate,
    preset,
    write_dataset,
)
from edge_buffet.data.types import read_image


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    ds = write_dataset(preset("tiny", seed=4), out)
    return out, ds


def test_byte_identical_for_a_seed(tiny, tmp_path):
    out, _ = tiny
    write_dataset(preset("tiny", seed=4), tmp_path / "again")
    assert _digest(out) == _digest(tmp_path / "again")
    write_dataset(preset("tiny", seed=5), tmp_path / "other")
    assert _digest(tmp_path / "other")["annotations.json"] != _digest(out)["annotations.json"]


def test_round_trip_through_the_reader(tiny):
    out, ds = tiny
    back = read_coco_dataset(out / "annotations.json")
    assert back.classes.names == SYNTH_CLASSES.names
    assert [s.name for s in back] == [s.name for s in ds] == ["train-000", "test-001"]
    for a, b in zip(ds.frames(), back.frames(), strict=True):
        assert a.gt == b.gt
        assert {k: v for k, v in b.tags.items() if k != "coco_image_id"} == a.tags
        assert b.image("rgb").shape == (144, 240, 3) and b.image("lidar").shape == (144, 240, 3)
    f = back.sequences[0][0]
    assert set(f.modalities) == {"rgb", "lidar"}
    assert {"lighting", "weather", "tunnel", "split"} <= set(f.tags)
    # the lidar's PNG (unfiltered, fast deflate) keeps every return's three bytes
    for made, read in zip(generate(preset("tiny", seed=4)), back.frames(), strict=True):
        assert made.lidar.any() and np.array_equal(read.image("lidar"), made.lidar)


def test_ground_truth_sanity(tiny):
    _, ds = tiny
    w, h = 240, 144
    n_boxes = 0
    for f in ds.frames():
        g = f.gt
        n_boxes += len(g)
        assert (g.xyxy[:, 0] >= 0).all() and (g.xyxy[:, 1] >= 0).all()
        assert (g.xyxy[:, 2] <= w).all() and (g.xyxy[:, 3] <= h).all()
        assert (g.track_ids > 0).all() and len(set(g.track_ids.tolist())) == len(g)
        assert set(g.labels.tolist()) <= {0, 1, 2}
    assert n_boxes > 50
    # a track keeps its class and moves smoothly between consecutive frames
    ious, jumps = [], []
    for seq in ds:
        for a, b in zip(seq.frames, seq.frames[1:], strict=False):
            common = set(a.gt.track_ids.tolist()) & set(b.gt.track_ids.tolist())
            for t in common:
                ia, ib = (
                    int(np.flatnonzero(a.gt.track_ids == t)[0]),
                    int(np.flatnonzero(b.gt.track_ids == t)[0]),
                )
                assert a.gt.labels[ia] == b.gt.labels[ib]
                if not (a.gt.ignore[ia] or b.gt.ignore[ib]):
                    ious.append(box_iou(a.gt.xyxy[ia], b.gt.xyxy[ib])[0, 0])
                    ca, cb = (
                        a.gt.xyxy[ia].reshape(2, 2).mean(0),
                        b.gt.xyxy[ib].reshape(2, 2).mean(0),
                    )
                    jumps.append(float(np.abs(ca - cb).max()))
    assert len(ious) > 30
    assert np.mean(np.array(ious) > 0.3) > 0.9  # most objects move little in 0.1 s
    assert max(jumps) < 0.5 * w  # nothing teleports


def _world_with(things: list[Thing], frames: int = 1) -> World:
    cfg = SynthConfig(1, frames, 0, 240, 144, conditions=(Conditions(),))
    world = World(cfg, 0, Conditions(), np.random.default_rng(0))
    world.things = things
    world.thing_s = np.stack([t.s for t in things])
    world.thing_d = np.stack([t.d for t in things])
    world.thing_yaw = np.array([t.yaw for t in things])
    return world


def _car(track: int, s: float, d: float = 0.0) -> Thing:
    return Thing(
        0,
        track,
        [Part(0, 0, 0.25, 4.5, 1.8, 1.4, (0.8, 0.1, 0.1), 0.8)],
        np.array([s]),
        np.array([d]),
    )


def test_hidden_objects_have_no_box_and_mostly_hidden_are_ignored():
    s0 = 0.0
    bus = Thing(
        0,
        9,
        [Part(0, 0, 0.1, 10.0, 2.5, 3.2, (0.9, 0.8, 0.1), 0.8)],
        np.array([s0 + 14]),
        np.array([0.0]),
    )
    hidden = _car(1, s0 + 30)  # right behind the bus
    world = _world_with([bus, hidden])
    world.ego_s = np.array([s0])
    _, _, gt, _ = world.render(0)
    assert gt.track_ids.tolist() == [9]  # the bus; the car behind it has no box
    # a pedestrian behind a parked car with only the head above it: a box, marked ignore
    car = _car(2, s0 + 12, -3.0)
    ped = Thing(
        1,
        3,
        [Part(0, 0, 0, 0.4, 0.5, 1.8, (0.2, 0.6, 0.2), 0.3)],
        np.array([s0 + 16]),
        np.array([-3.2]),
    )
    visible = _car(4, s0 + 25, 3.5)
    world = _world_with([car, ped, visible])
    world.ego_s = np.array([s0])
    _, _, gt, _ = world.render(0)
    by_track = {int(t): bool(i) for t, i in zip(gt.track_ids, gt.ignore, strict=True)}
    assert by_track == {2: False, 3: True, 4: False}


def test_lidar_sparser_with_range():
    counts = {}
    for dist in (10.0, 40.0):
        world = _world_with([_car(1, dist, 0.0)])
        world.ego_s = np.array([0.0])
        _, lidar, gt, _ = world.render(0)
        x1, y1, x2, y2 = (round(float(v)) for v in gt.xyxy[0])
        counts[dist] = int((lidar[y1:y2, x1:x2].sum(axis=2) > 0).sum())
        assert (lidar.sum(axis=2) > 0).mean() < 0.25  # sparse: most pixels have no return
    # the same car gets about (40 / 10)^2 = 16 times fewer returns at 4 times the range
    assert counts[10.0] > 8 * counts[40.0] > 0


def test_fewer_lidar_beams_thin_the_returns_and_leave_the_camera_alone():
    frames = {}
    for beams in (32, 16, 8):
        cfg = SynthConfig(2, 3, 5, 240, 144, lidar_beams=beams)
        frames[beams] = list(generate(cfg))
    returns = {b: sum(int((f.lidar.sum(axis=2) > 0).sum()) for f in fs) for b, fs in frames.items()}
    # every 2nd / 4th beam: about half / a quarter of the returns (the far beams count less)
    assert 0.35 < returns[16] / returns[32] < 0.65
    assert 0.15 < returns[8] / returns[32] < 0.35
    for a, b in zip(frames[32], frames[8], strict=True):
        assert np.array_equal(a.rgb, b.rgb) and a.gt == b.gt  # same scene and random stream


def test_demo_preset_splits_hold_every_light():
    cfg = preset("demo")
    assert cfg.lidar_beams == 8 and preset("stream").lidar_beams == 8 and cfg.conditions is not None
    # the buffet's RGB models were trained on wet glass (0.4), and the stream shows it
    assert (
        cfg.wet_glass == 0.4 and preset("stream").wet_glass == 0.4 and preset("tiny").wet_glass == 0
    )
    for split, count in (("policy-train", 56), ("test", 16)):
        conds = [c for c, s in zip(cfg.conditions, cfg.splits, strict=True) if s == split]
        assert None not in conds and len(conds) == count
        assert {level for c in conds if c for _, level in c.lighting} == {"day", "dusk", "night"}
        assert {c.weather for c in conds if c} == {"clear", "fog", "rain"}
        assert any(c.glare for c in conds if c) and any(c.tunnels for c in conds if c)
    train = [c for c, s in zip(cfg.conditions, cfg.splits, strict=True) if s == "detector-train"]
    assert train == [None] * 64  # drawn from the seed: 16 first, 48 appended last
    assert cfg.splits[:16] + cfg.splits[88:] == ("detector-train",) * 64
    # the 40 policy-train sequences appended after the test ones hold each planned mix
    # five times, once in every block of 8 (the synthetic example trains on 16-31 and
    # 56-79 and validates on 48-55 and 80-87)
    assert cfg.splits[48:88] == ("policy-train",) * 40 and len(cfg.splits) == 136
    for block in range(48, 88, 8):
        assert cfg.conditions[block : block + 8] == cfg.conditions[16:24]


def test_urban_driving_stops_often_and_traffic_waits_with_the_ego():
    stopped, speed = [], []
    for seed in range(300):
        m = ego_motion(np.random.default_rng(seed), 120)
        stopped.append((m.v < 0.5).mean())
        speed.append(m.v.mean())
        assert (m.v >= 0).all() and m.v.max() <= Driving().cruise[1] + 1e-9
        waiting = m.waiting
        assert (m.v[waiting] == 0).all()  # a stop is a stop
        tau = m.traffic_time
        assert (np.diff(tau)[waiting[:-1]] == 0).all() and (np.diff(tau) >= 0).all()
    # about 30 % of the frames stopped, ~20 km/h on average (Driving's docstring)
    assert 0.22 < np.mean(stopped) < 0.38 and 4.0 < np.mean(speed) < 7.5
    # a highway-like profile never stops
    never = Driving(cruise=(25.0, 30.0), stop_probability=0.0, start_stopped=0.0)
    m = ego_motion(np.random.default_rng(1), 120, never)
    assert not m.stops and m.v.min() > 10
    # oncoming cars stand still while the ego waits at a light
    cfg = SynthConfig(1, 120, 3, 120, 72, conditions=(Conditions(),))
    for seed in range(40):
        world = World(cfg, 0, Conditions(), np.random.default_rng(seed))
        w = world.motion.waiting
        if w.sum() >= 10:
            break
    oncoming = [t for t in world.things if t.lights == "head"]
    assert oncoming and w.sum() >= 10
    i = np.flatnonzero(w)
    assert all(np.ptp(t.s[i]) == 0 for t in oncoming)
    assert all(np.ptp(t.s) > 0 for t in oncoming) or w.all()


def test_driving_knobs_are_checked():
    with pytest.raises(InputError, match="driving stop_probability must lie in"):
        Driving(stop_probability=1.5)
    with pytest.raises(InputError, match="driving cruise must be a range"):
        Driving(cruise=(12.0, 6.0))


def test_dark_cars_fade_from_the_lidar_first():
    counts = {}
    for name, reflect in (("dark", 0.15), ("bright", 0.85)):
        car = _car(1, 40.0, 0.0)
        car.parts[0].reflect = reflect
        world = _world_with([car])
        world.ego_s = np.array([0.0])
        _, lidar, gt, _ = world.render(0)
        x1, y1, x2, y2 = (round(float(v)) for v in gt.xyxy[0])
        counts[name] = int((lidar[y1:y2, x1:x2].sum(axis=2) > 0).sum())
    # the echo falls with reflectivity / range^2: at 40 m the dark car loses most returns
    assert counts["dark"] < 0.5 * counts["bright"] and counts["bright"] > 0


def test_glare_veils_the_camera_and_leaves_the_lidar_alone():
    cfg = SynthConfig(1, 3, 8, 240, 144)
    ratios = []
    for seed in range(8, 13):  # five scenes: what lies under the veil differs by scene
        out = {}
        for glare in (False, True):
            world = World(cfg, 0, Conditions(glare=glare), np.random.default_rng(seed))
            out[glare] = world.render(2), world.veil
        (rgb0, lidar0, gt0, tags0), _ = out[False]
        (rgb1, lidar1, gt1, tags1), veil = out[True]
        assert tags1["glare"] and not tags0["glare"]
        assert np.array_equal(lidar0, lidar1) and gt0 == gt1  # the same scene
        # stray light lifts the image and flattens the contrast where it is strong
        core = veil[..., 0] > 0.6
        assert core.mean() > 0.05
        ratios.append(rgb1[core].astype(float).std() / rgb0[core].astype(float).std())
        assert rgb1.mean() > rgb0.mean()
    assert np.median(ratios) < 0.65 and max(ratios) < 0.9
    night = World(cfg, 0, Conditions(((0.0, "night"),), glare=True), np.random.default_rng(8))
    assert not night.render(0)[3]["glare"]  # no low sun at night


def test_night_hides_objects_from_rgb_not_from_lidar(tmp_path):
    reports = {}
    for level in ("day", "night"):
        cfg = SynthConfig(4, 20, 21, 240, 144, conditions=(Conditions(((0.0, level),)),))
        reports[level] = baseline_report(write_dataset(cfg, tmp_path / level))
    day, night = reports["day"]["detectability"], reports["night"]["detectability"]
    assert day["objects"] == night["objects"] > 40  # the same scene, only the light differs
    assert night["rgb_sees"] < 0.5 * day["rgb_sees"]
    assert night["lidar_sees"] == day["lidar_sees"]
    assert reports["day"]["lidar_components_ap50"] < 0.6  # a naive detector is far from 1
    size = reports["day"]["by_size"]
    assert size["small (< 20 px high)"]["lidar_sees"] < size["large (>= 20 px high)"]["lidar_sees"]


def test_conditions_change_within_a_sequence():
    cfg = SynthConfig(
        1,
        45,
        2,
        120,
        72,
        conditions=(Conditions(((0.0, "day"), (0.25, "night")), "fog", (0.6, 1.0)),),
    )
    frames = list(generate(cfg))
    assert frames[0].tags["lighting"] == "day" and frames[-1].tags["lighting"] == "night"
    assert frames[0].tags["weather"] == "clear" and frames[-1].tags["weather"] == "fog"
    assert frames[-1].rgb.mean() < frames[0].rgb.mean() * 0.6


def test_contact_sheet_and_cli(tmp_path, capsys):
    out = tmp_path / "data"
    assert (
        run(
            f"dataset synth --preset tiny --frames 4 --out {out} --preview {tmp_path / 'sheet.png'} --quiet"
        )
        == 0
    )
    assert "2 sequences, 8 frames of 240x144" in capsys.readouterr().out
    sheet = read_image(tmp_path / "sheet.png")
    assert sheet.shape[1] == 2 * 240 + 4 and sheet.shape[0] >= 4 * 144
    assert (
        run(
            f"dataset synth --preset tiny --frames 2 --rgb-format jpg --out {tmp_path / 'jpg'} --quiet"
        )
        == 0
    )
    jpg = read_coco_dataset(tmp_path / "jpg" / "annotations.json")
    assert jpg.sequences[0][0].image_paths["rgb"].suffix == ".jpg"
    assert jpg.sequences[0][0].image("rgb").shape == (144, 240, 3)
    # never writes over an existing data set
    assert main(["dataset", "synth", "--preset", "tiny", "--out", str(out), "--quiet"]) == 2
    assert "already holds a data set" in capsys.readouterr().err
    assert main(["dataset", "check", str(out), "--json"]) == 0
    contact_sheet(
        read_coco_dataset(out / "annotations.json"), tmp_path / "s2.png", "test-001", rows=2
    )
    assert read_image(tmp_path / "s2.png").shape[0] >= 2 * 144


def test_bad_config():
    with pytest.raises(InputError, match="at least 1 sequence"):
        SynthConfig(0, 10)
    with pytest.raises(InputError, match="image size"):
        SynthConfig(1, 10, width=10)
    with pytest.raises(InputError, match="unknown preset"):
        preset("huge")
    with pytest.raises(InputError, match="lidar beams must be 8, 16 or 32, got 12"):
        SynthConfig(1, 10, lidar_beams=12)


def test_driving_knobs_on_the_command_line(tmp_path, capsys):
    out = tmp_path / "fast"
    args = f"dataset synth --preset tiny --frames 20 --cruise 20,25 --stop-probability 0 --out {out} --quiet"
    assert run(args) == 0
    speeds = [f.tags["ego_speed"] for f in read_coco_dataset(out / "annotations.json").frames()]
    assert min(speeds) > 10  # never stops, cruises at highway speed
    assert (
        main(
            [
                "dataset",
                "synth",
                "--preset",
                "tiny",
                "--stop-probability",
                "2",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 2
    )
    assert "driving stop_probability must lie in [0, 1], got 2.0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["dataset", "synth", "--cruise", "5", "--out", str(tmp_path / "y")])
    assert "expected MIN,MAX" in capsys.readouterr().err


def test_lidar_scan_lags_the_image_only_when_the_scene_moves():
    """The paired scan is the most recent one, up to lidar_lag s older than the image: a
    car that approaches 10 m a frame (0.1 s) is seen by the lagged scan 100 m/s x lag
    further away than by a synchronous one."""

    def car_range(lag_max: float) -> tuple[float, float]:
        cfg = SynthConfig(1, 3, 0, 240, 144, conditions=(Conditions(),), lidar_lag=lag_max)
        world = World(cfg, 0, Conditions(), np.random.default_rng(0))
        car = _car(1, 0.0)
        car.s = np.array([30.0, 30.0, 20.0])
        world.things = [car]
        world.thing_s, world.thing_d = car.s[None], np.zeros((1, 3))
        world.thing_yaw = np.zeros(1)
        world.ego_s = np.zeros(3)
        assert world.render(0)[3]["lidar_lag"] == 0.0  # no earlier scene for frame 0
        _, lidar, gt, tags = world.render(2)
        x1, y1, x2, y2 = (round(float(v)) for v in gt.xyxy[0])
        patch = lidar[y1:y2, x1:x2].reshape(-1, 3)
        hits = patch[(patch[:, 1] > 0.6 / 4.5 * 254 + 1)]  # above the ground: the car
        ranges = (255 - hits[:, 0].astype(float)) / 254 * LIDAR_RANGE
        return float(np.median(ranges)), float(tags["lidar_lag"])

    sync, lag0 = car_range(0.0)
    lagged, lag = car_range(0.1)
    assert lag0 == 0.0 and 0 < lag <= 0.1
    assert 18.0 < sync < 22.0  # the car's rear, seen now
    assert lagged - sync == pytest.approx(100.0 * lag, abs=1.0)
    with pytest.raises(InputError, match="lidar lag must lie in"):
        SynthConfig(1, 3, lidar_lag=2.0)


def test_people_on_the_sidewalks_stand_or_walk_and_few_cross_at_a_stop():
    standing = walking = crossers = stops = 0
    speeds: list[float] = []
    for seed in range(60):
        rng = np.random.default_rng(seed)
        m = ego_motion(rng, 120)
        road = make_road(rng, float(m.s[-1]) + 400)
        for th in populate(rng, road, m):
            if th.label != SYNTH_CLASSES.label("pedestrian"):
                continue
            if np.ptp(th.d) > 0:  # crossing the road: at a stop's crosswalk, 6 m ahead of it?
                crossers += any(abs(th.s[0] - at - 6.0) <= 1.5 for at, _, _ in m.stops)
            elif th.d[0] < ROAD_RIGHT or th.d[0] > ROAD_LEFT:  # on a sidewalk
                v = abs(float(th.s[1] - th.s[0])) * FPS
                standing, walking = standing + (v == 0), walking + (v > 0)
                if v > 0:
                    speeds.append(v)
        stops += len(m.stops)
    # about half of them stand (SIDEWALK_STANDING), the others walk at 0.7-1.7 m/s
    assert 0.4 < standing / (standing + walking) < 0.6
    assert 0.7 - 1e-9 <= min(speeds) and max(speeds) <= 1.7 + 1e-9
    # 0-1 walkers (CROSSING), a half on average, cross at each stop
    assert stops > 30 and 0.3 < crossers / stops < 0.7


def test_traffic_scales_the_road_users_beside_the_ego_lane_not_the_cars_ahead(tmp_path, capsys):
    """``traffic`` multiplies the densities of the road users beside the ego lane; the
    cars ahead in the ego lane keep their count, the scenery its draws' meaning."""
    counts: dict[float, dict[str, int]] = {}
    for traffic in (0.0, 1.0, 2.0):
        c = counts.setdefault(traffic, {"ahead": 0, "beside": 0, "people": 0})
        for seed in range(40):
            rng = np.random.default_rng(seed)
            m = ego_motion(rng, 120)
            road = make_road(rng, float(m.s[-1]) + 400)
            for th in populate(rng, road, m, traffic):
                if th.label < 0:
                    continue
                ahead = th.label == SYNTH_CLASSES.label("car") and np.all(th.d == 0)
                c["ahead" if ahead else "beside"] += 1
                c["people"] += th.label == SYNTH_CLASSES.label("pedestrian")
    # the cars ahead are 0-2 per sequence (about one on average) at any traffic
    assert all(30 <= c["ahead"] <= 50 for c in counts.values())
    # nothing beside the lane at 0 but the few crossers away from the stops; about twice
    # as many at 2 as at 1 (parked cars saturate at full kerbs, so a little less)
    assert counts[0.0]["beside"] < 0.05 * counts[1.0]["beside"]
    assert 1.6 < counts[2.0]["beside"] / counts[1.0]["beside"] < 2.1
    assert 1.7 < counts[2.0]["people"] / counts[1.0]["people"] < 2.2
    with pytest.raises(InputError, match="traffic must lie in"):
        SynthConfig(1, 3, traffic=-1.0)
    with pytest.raises(InputError, match="traffic must lie in"):
        SynthConfig(1, 3, traffic=float("nan"))
    with pytest.raises(SystemExit):
        main(["dataset", "synth", "--traffic", "nan", "--out", str(tmp_path / "z")])
    assert "--traffic must lie in [0, 10], got 'nan'" in capsys.readouterr().err
    out = tmp_path / "dense"
    assert run(f"dataset synth --preset tiny --traffic 3 --out {out} --quiet") == 0
    dense = read_coco_dataset(out / "annotations.json")
    n_dense = sum(len(f.gt.labels) for f in dense.frames())
    plain = tmp_path / "plain"
    assert run(f"dataset synth --preset tiny --out {plain} --quiet") == 0
    n_plain = sum(len(f.gt.labels) for f in read_coco_dataset(plain / "annotations.json").frames())
    assert n_dense > 1.25 * n_plain  # fewer than 3x in view: more of them hide each other


def _blur_world(max_exposure: float, lighting: str = "night") -> World:
    cfg = SynthConfig(1, 3, 0, 240, 144, max_exposure=max_exposure)
    world = World(cfg, 0, Conditions(((0.0, lighting),)), np.random.default_rng(0))
    # a straight road, the ego at 10 m/s
    n = 200
    world.road = Road(0.5, np.arange(n) * 0.5, np.zeros(n), np.zeros(n), np.ones(n, bool))
    world.ego_s, world.ego_v = np.array([0.0, 1.0, 2.0]), np.full(3, 10.0)
    return world


def test_a_long_exposure_smears_a_point_toward_where_it_was_when_the_shutter_opened():
    """Driving forward by v T = 0.5 m (10 m/s, 50 ms) brings a point at 10 m nearer, so it
    moves out from the focus of expansion by offset x 0.5 / 10 over the exposure: one 60 px
    right of the image centre smears over the 3 px towards the centre, none further out."""
    world = _blur_world(0.05)
    cam = world.cam
    assert world.exposure(0.01) == 0.05 and world.exposure(1.0) == pytest.approx(0.002)
    img = np.zeros((144, 240, 3), np.float32)
    row, col = round(cam.cv), round(cam.cu + 60)
    img[row, col] = 1.0
    depth = np.full((144, 240), 10.0, np.float32)
    out = world.motion_blur(img, depth, 1, 0.01)
    line = out[row, :, 0]
    lit = np.flatnonzero(line > 0.01)
    assert lit.min() in (col - 3, col - 4) and lit.max() == col  # from its start to its end
    assert line.sum() == pytest.approx(1.0, rel=0.1)  # the light is spread, not lost
    assert out[row - 1 : row + 2, :, 0].sum() == pytest.approx(line.sum(), rel=1e-3)  # in its row
    # twice as far: half the smear; at the focus of expansion none; in the sky none
    far = world.motion_blur(img, depth * 2, 1, 0.01)[row, :, 0]
    assert np.flatnonzero(far > 0.01).min() >= col - 2
    assert world.motion_blur(img, np.full_like(depth, np.inf), 1, 0.01)[row, col, 0] == 1.0
    # turning: everything shifts sideways by f x yaw rate x T, here with the ego standing
    world.ego_v[:] = 0.0
    world.road.heading = np.arange(200) * 0.5 * 0.04  # 0.04 rad per frame (0.4 rad/s), left
    turn = world.motion_blur(img, depth, 1, 0.01)[row, :, 0]
    shift = cam.f * 0.4 * 0.05  # f x 0.4 rad/s x 50 ms, about 2.9 px
    assert np.flatnonzero(turn > 0.01).min() == col - math.ceil(shift)  # over 2.9 px left
    assert turn[col + 1 :].sum() == 0  # the scene moves right while turning left


def test_a_long_exposure_blurs_the_camera_in_the_dark_and_leaves_the_lidar_alone():
    night = {t: _blur_world(t).render(1) for t in (0.0, 0.05)}
    (rgb0, lidar0, gt0, tags0), (rgb1, lidar1, gt1, tags1) = night[0.0], night[0.05]
    assert "exposure" not in tags0 and tags1["exposure"] == 0.05
    assert np.array_equal(lidar0, lidar1) and gt0 == gt1  # the same scene and lidar scan
    night_change = np.abs(rgb1.astype(float) - rgb0).mean()
    assert night_change > 0.5
    # by day the exposure is 2 ms: a 25th of the night's smear
    day = {t: _blur_world(t, "day").render(1)[0].astype(float) for t in (0.0, 0.05)}
    day_change = np.abs(day[0.05] - day[0.0]).mean()
    assert 0 < day_change < 0.5 * night_change
    # standing still, nothing moves in the image: the long exposure changes nothing
    still = {}
    for t in (0.0, 0.05):
        world = _blur_world(t)
        world.ego_v[:] = 0.0
        world.ego_s[:] = 1.0
        still[t] = world.render(1)[0]
    assert np.array_equal(still[0.0], still[0.05])
    with pytest.raises(InputError, match=r"max exposure must lie in \[0, 0.1\] s"):
        SynthConfig(1, 3, max_exposure=0.2)


def test_max_exposure_on_the_command_line(tmp_path):
    (out,) = _synth_with(tmp_path, "max-exposure", (0.04,))
    frames = list(read_coco_dataset(out / "annotations.json").frames())
    exposures = {f.tags["lighting"]: f.tags["exposure"] for f in frames}
    assert (
        exposures["dusk"] == pytest.approx(0.002 / 0.35, abs=1e-4)
        and max(exposures.values()) <= 0.04
    )


def _lamp_world(lamp_glare: float, lighting: str, lights: str, ped_d: float) -> World:
    """A car 15 m ahead, 3 m to the side (oncoming, headlights on, or ahead, tail lamps
    on), and a pedestrian standing ``ped_d`` m to the side of the ego lane beside it."""
    cfg = SynthConfig(1, 1, 0, 240, 144, lamp_glare=lamp_glare)
    world = World(cfg, 0, Conditions(((0.0, lighting),)), np.random.default_rng(0))
    car = _car(1, 15.0, 3.0)
    car.yaw, car.lights = (math.pi, "head") if lights == "head" else (0.0, "tail")
    car.parts[0] = Part(0, 0, 0.25, 4.5, 1.8, 1.4, (0.2, 0.2, 0.25), 0.6)
    ped = Thing(
        1,
        2,
        [Part(0, 0, 0, 0.4, 0.5, 1.8, (0.5, 0.5, 0.45), 0.3)],
        np.array([13.0]),
        np.array([ped_d]),
    )
    world.things = [car, ped]
    world.thing_s = np.stack([t.s for t in world.things])
    world.thing_d = np.stack([t.d for t in world.things])
    world.thing_yaw = np.array([t.yaw for t in world.things])
    world.ego_s = np.array([0.0])
    return world


def test_oncoming_headlights_whiten_the_camera_around_them_at_night_and_leave_the_lidar_alone():
    """At night a near oncoming car's headlights saturate the camera around them: most of
    the pedestrian standing in front of the car turns white; the lidar and the ground
    truth stay."""
    frames = {g: _lamp_world(g, "night", "head", 2.0).render(0) for g in (0.0, 16.0)}
    (rgb0, lidar0, gt0, _), (rgb1, lidar1, gt1, _) = frames[0.0], frames[16.0]
    assert np.array_equal(lidar0, lidar1) and gt0 == gt1
    x0, y0, x1, y1 = gt1.xyxy[gt1.track_ids.tolist().index(2)].round().astype(int)

    def white(rgb: np.ndarray) -> float:
        return float((rgb[y0:y1, x0:x1] == 255).all(-1).mean())

    assert white(rgb0) < 0.2 and white(rgb1) > 0.7  # the lamps' own glow, then the glare
    # a tail lamp glares a twentieth as much: the same pedestrian by a car ahead stays
    assert white(_lamp_world(16.0, "night", "tail", 2.0).render(0)[0]) < 0.05
    # by day the lamps are off: nothing changes
    day = [_lamp_world(g, "day", "head", 2.0).render(0)[0] for g in (0.0, 16.0)]
    assert np.array_equal(day[0], day[1])


def test_lamp_glare_halo_shape_and_bounds():
    from edge_buffet.data.synth import LAMP_HALO_ANGLES, LAMP_HALO_RANGE, _lamps

    world = _lamp_world(1.0, "night", "head", 5.0)
    halo = world.halo
    core, radius = (world.cam.f * math.tan(math.radians(a)) for a in LAMP_HALO_ANGLES)
    assert halo is not None and halo.shape == (2 * math.ceil(radius) + 1,) * 2
    c = math.ceil(radius)
    r = np.arange(c + 1)
    expected = np.clip(1 - r**2 / radius**2, 0, 1) ** 2 / (1 + r**2 / core**2)
    np.testing.assert_allclose(halo[c, c:], expected, rtol=1e-6, atol=1e-7)
    assert halo[c, c] == 1.0 and 0.4 < halo[c, c + round(core)] < 0.6  # half at the core
    assert halo[c, c + 12] / halo[c, c + 6] < 0.3  # then as 1 / r^2, and the taper
    assert halo[c, 0] == 0 and halo[0, 0] == 0  # tapered to nothing at the cut
    assert np.all(np.diff(halo[c, c:]) <= 0)  # falls all the way out
    assert _lamp_world(0.0, "night", "head", 5.0).halo is None
    # its centre: gain x (1 - ambient) x (25 m / d)^2, for a lamp d m away
    car = _car(1, 0.0)
    car.lights = "head"
    img, glow = np.zeros((2, 144, 240, 3), np.float32)
    _lamps(img, world.cam, 20.0, 3.0, math.pi, car, world.glare, 0.01, halo, 16.0)
    _lamps(glow, world.cam, 20.0, 3.0, math.pi, car, world.glare, 0.01)  # the glow alone
    img -= glow
    d = math.hypot(20.0 - 4.5 / 2, 3.0 - 0.35 * 1.8, 0.25 + 0.6 * 1.4 - 1.65)  # the near lamp
    # (the other lamp's halo adds under 1 % there)
    assert img[..., 0].max() == pytest.approx(16 * 0.99 * (LAMP_HALO_RANGE / d) ** 2, rel=0.01)
    with pytest.raises(InputError, match=r"lamp glare must lie in \[0, 100\], got 120"):
        SynthConfig(1, 3, lamp_glare=120)


def _synth_with(tmp_path: Path, flag: str, values: tuple[float, ...]) -> list[Path]:
    """The tiny preset's first 4 frames written by ``dataset synth`` with ``flag`` at each
    of ``values``: their folders."""
    out = []
    for x in values:
        out.append(tmp_path / f"{flag}-{x}")
        cmd = f"dataset synth --preset tiny --frames 4 --{flag} {x} --out {out[-1]} --quiet"
        assert run(cmd) == 0
    return out


@pytest.mark.parametrize(
    ("flag", "value", "bounds"),
    [
        ("max-exposure", "0.5", "[0, 0.1]"),
        ("lamp-glare", "200", "[0, 100]"),
        ("wet-glass", "1", "[0, 0.9]"),
        ("lamp-layout", "1.5", "[0, 1]"),
    ],
)
def test_camera_flags_out_of_bounds_on_the_command_line(tmp_path, capsys, flag, value, bounds):
    with pytest.raises(SystemExit):
        main(["dataset", "synth", f"--{flag}", value, "--out", str(tmp_path / "x")])
    assert f"--{flag} must lie in {bounds}, got '{value}'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_lamp_glare_on_the_command_line(tmp_path):
    off, on = _synth_with(tmp_path, "lamp-glare", (0, 8))
    assert _digest(off / "lidar") == _digest(on / "lidar")
    assert (off / "annotations.json").read_bytes() == (on / "annotations.json").read_bytes()
    assert _digest(off / "rgb") != _digest(on / "rgb")


def test_lamp_layout_moves_each_cars_lamps_and_nothing_else(tmp_path):
    """--lamp-layout 1 puts each car's lamps somewhere of their own, within the bounds
    SynthConfig names (0.25-0.45 of the width out, 0.3-1.1 of the body's height up): at
    night the camera changes, the lidar, the ground truth and the tags stay, and the rest
    of the world draws as before."""
    cond = Conditions(((0.0, "night"),))
    worlds = [
        World(
            SynthConfig(1, 20, 3, 240, 144, traffic=4.0, lamp_layout=x),
            0,
            cond,
            np.random.default_rng(3),
        )
        for x in (0.0, 1.0)
    ]
    lit = [th for th in worlds[1].things if th.lights]
    assert len(lit) >= 5 and all(th.lamp_place == (0.35, 0.6) for th in worlds[0].things)
    out, up = np.array([th.lamp_place for th in lit]).T
    assert 0.25 <= out.min() < out.max() <= 0.45 and 0.3 <= up.min() < up.max() <= 1.1
    assert out.std() > 0.03 and up.std() > 0.1  # spread, not one shared layout
    for a, b in zip(worlds[0].things, worlds[1].things, strict=True):
        assert np.array_equal(a.s, b.s) and np.array_equal(a.d, b.d) and a.parts == b.parts
    changed = 0
    for i in (0, 10, 19):
        (rgb0, lidar0, gt0, tags0), (rgb1, lidar1, gt1, tags1) = (w.render(i) for w in worlds)
        assert np.array_equal(lidar0, lidar1) and gt0 == gt1 and tags0 == tags1
        changed += int(not np.array_equal(rgb0, rgb1))
    assert changed >= 2
    # by day the lamps are off: the same image
    day = Conditions(((0.0, "day"),))
    rgb = [
        World(
            SynthConfig(1, 5, 3, 240, 144, lamp_layout=x), 0, day, np.random.default_rng(3)
        ).render(2)[0]
        for x in (0.0, 1.0)
    ]
    assert np.array_equal(rgb[0], rgb[1])
    off, on = _synth_with(tmp_path, "lamp-layout", (0, 1))
    assert _digest(off / "lidar") == _digest(on / "lidar")
    assert (off / "annotations.json").read_bytes() == (on / "annotations.json").read_bytes()


def _wet_world(wet_glass: float, lighting: str = "night", weather: str = "rain") -> World:
    cfg = SynthConfig(1, 40, 2, 240, 144, wet_glass=wet_glass)
    return World(cfg, 0, Conditions(((0.0, lighting),), weather), np.random.default_rng(2))


def test_drops_gather_on_the_windshield_between_two_sweeps_of_the_wiper():
    from edge_buffet.data.synth import WIPE_PERIOD

    world = _wet_world(0.4)
    covered = [world.render(i)[3]["wet_glass"] for i in range(40)]
    # the wiper sweeps every 1.5 s (15 frames): the glass is clear just after a sweep and
    # about 0.4 covered just before the next (independent drops: 1 - exp(-N a / image))
    sweeps = [i for i in range(1, 40) if covered[i] < covered[i - 1]]
    assert len(sweeps) in (2, 3) and np.all(np.diff(sweeps) == round(WIPE_PERIOD * FPS))
    assert min(covered[s] for s in sweeps) < 0.05
    assert 0.33 < max(covered) < 0.42
    for a, b in zip([0, *sweeps], [*sweeps, 40], strict=True):  # they only gather between
        assert np.all(np.diff(covered[a:b]) >= 0)
    # the same drops for a seed; the lidar and the ground truth never change
    again = _wet_world(0.4)
    dry = _wet_world(0.0)
    i = int(np.argmax(covered))
    (rgb, lidar, gt, _), (rgb_d, lidar_d, gt_d, tags_d) = world.render(i), dry.render(i)
    assert np.array_equal(again.render(i)[0], rgb) and "wet_glass" not in tags_d
    assert np.array_equal(lidar, lidar_d) and gt == gt_d
    assert np.abs(rgb.astype(float) - rgb_d).mean() > 0.5
    # only rain wets the glass
    clear = [_wet_world(g, weather="clear").render(i) for g in (0.0, 0.4)]
    assert np.array_equal(clear[0][0], clear[1][0]) and clear[1][3]["wet_glass"] == 0.0


def test_a_drop_shows_the_scene_out_of_focus_and_scatters_the_lamps_near_it():
    world = _wet_world(0.4)
    i = int(np.argmax([world.render(k)[3]["wet_glass"] for k in range(16)]))
    mask = world._drop_mask(world.drops(i))
    yy, xx = np.mgrid[0:144, 0:240]
    checks = (((yy // 2 + xx // 2) % 2)[..., None] * np.ones(3)).astype(np.float32)
    seen, covered = world.wet_glass(checks.copy(), i, None)
    assert covered == pytest.approx(float(mask.mean()))
    dry, wet = mask == 0, mask == 1
    assert wet.sum() > 2000 and np.array_equal(seen[dry], checks[dry])  # untouched outside
    # inside a drop the 2-pixel checks blur to their mean
    assert np.abs(seen[wet] - 0.5).max() < 0.1 and np.abs(checks[wet] - 0.5).min() == 0.5
    # a lamp lights the drops near it (3 degrees of blur, 15 px here), not those far off
    lamp = np.zeros((144, 240, 3), np.float32)
    lamp[70:74, 118:122] = 20.0
    lit, _ = world.wet_glass(np.zeros_like(lamp), i, lamp)
    r = np.hypot(yy - 72, xx - 120)
    near, far = wet & (r < 10), wet & (r > 60)
    assert near.any() and far.any()
    assert lit[near].min() > 0.1 and lit[far].max() < 1e-3
    assert lit[dry].max() == 0  # the lamp itself is added outside wet_glass


def test_wet_glass_bounds_and_command_line(tmp_path):
    with pytest.raises(InputError, match=r"wet glass must lie in \[0, 0.9\], got 1.0"):
        SynthConfig(1, 3, wet_glass=1.0)
    # the tiny preset has no rain: the flag reaches every frame's tags, and no drop falls
    off, on = _synth_with(tmp_path, "wet-glass", (0, 0.5))
    assert _digest(off / "lidar") == _digest(on / "lidar")
    assert _digest(off / "rgb") == _digest(on / "rgb")

    def tags(root: Path) -> list[float | None]:
        return [
            f.tags.get("wet_glass") for f in read_coco_dataset(root / "annotations.json").frames()
        ]

    assert tags(off) == [None] * 8 and tags(on) == [0.0] * 8
    # in rain the frames change, and so do their tags
    rain = Conditions(((0.0, "dusk"),), "rain")
    out = {g: tmp_path / f"rain{g}" for g in (0.0, 0.5)}
    for g, root in out.items():
        write_dataset(SynthConfig(1, 12, 0, 96, 64, conditions=(rain,), wet_glass=g), root)
    assert _digest(out[0.0] / "rgb") != _digest(out[0.5] / "rgb")
    assert _digest(out[0.0] / "lidar") == _digest(out[0.5] / "lidar")
    assert tags(out[0.0]) == [None] * 12 and 0.3 < max(tags(out[0.5])) <= 0.5  # type: ignore[type-var]
