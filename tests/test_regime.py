import json
import re

import numpy as np
import pytest

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.cli import main
from edge_buffet.core.latency import parse_profile
from edge_buffet.data.merge import merge
from edge_buffet.data.table import PredictionTable, frame_conditions
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.lab.evaluate import evaluate, format_results
from edge_buffet.lab.regime import condition_cells, fit_condition_policy, patterns


def _profile():
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {"fast": {"samples_ms": [50.0]}, "slow": {"samples_ms": [250.0]}},
        }
    )


@pytest.fixture(scope="module")
def drive():
    return _drive(("a", "b"))


def _drive(names, modalities=("rgb", "rgb"), max_age=3, with_dataset=False):
    """Sequences of 24 frames (day, night, day, ...): the box moves 8 px a frame for 12
    frames (the ego drives), then stands still (the ego waits). 'fast' is 3 px off on
    every frame, 'slow' is exact but blocks two frames, whose held box is stale while
    moving. ``modalities``: fast's and slow's; ``with_dataset``: (table, data set)."""
    seqs, fast, slow = [], {}, {}
    for k, name in enumerate(names):
        frames, f_rows, s_rows = [], [], []
        x = 10.0
        for i in range(24):
            moving = i < 12
            x += 8.0 if moving else 0.0
            box = np.array([[x, 10, x + 30, 40]], np.float32)
            tags = {
                "lighting": "day" if k % 2 == 0 else "night",
                "weather": "clear",
                "glare": False,
                "ego_speed": 6.0 if moving else 0.0,
                "lidar_lag": 0.05,
            }
            frames.append(Frame(name, i, i / 10, GroundTruth(box, [0]), tags=tags))
            f_rows.append(Detections(box + np.float32(3), [0.9], [0]))
            s_rows.append(Detections(box, [0.9], [0]))
        seqs.append(Sequence(name, 10.0, tuple(frames), 200, 60))
        fast[name], slow[name] = tuple(f_rows), tuple(s_rows)
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet("fast", modalities[0], fast), PredictionSet("slow", modalities[1], slow)]
    table = PredictionTable.build(ds, sets, max_age=max_age, images=False)
    return (table, ds) if with_dataset else table


def test_conditions_from_tags_round_trip_and_merge(drive, tmp_path):
    c = drive.conditions
    assert set(c) == {"lighting", "weather", "glare", "motion"}
    assert (c["motion"][:12] == "moving").all() and (c["motion"][12:24] == "stopped").all()
    assert list(np.unique(c["lighting"])) == ["day", "night"]
    drive.save(tmp_path / "t.npz")
    back = PredictionTable.load(tmp_path / "t.npz")
    assert all(np.array_equal(back.conditions[k], v) for k, v in c.items())
    both = merge([drive, back], prefixes=["x-", "y-"])
    assert both.conditions["motion"].size == 2 * drive.num_frames
    # a group is kept only when every frame has its tag
    assert set(
        frame_conditions([{"lighting": "day"}, {"lighting": "night", "weather": "fog"}])
    ) == {"lighting"}


def test_patterns_are_distinct_cycles():
    p = patterns(2, 3)
    assert p == [(0, 1), (0, 0, 1), (0, 1, 1)]  # (1, 0) is a rotation of (0, 1)
    assert len(patterns(4, 3)) == 6 + 20  # 4*3/2 pairs, (64 - 4) / 3 triples


def test_regime_by_condition(drive):
    res = evaluate(drive, _profile())
    rows = {(r["group"], r["condition"]): r for r in res["regime"]["AP@0.5:0.95"]}
    # blocking counted: the exact but slow detector wins at a stop, the fast one in motion
    assert rows[("motion", "stopped")]["best_single"][0] == "slow"
    assert rows[("motion", "moving")]["best_single"][0] == "fast"
    moving = rows[("motion", "moving")]
    stopped = rows[("motion", "stopped")]
    assert moving["frames"] == stopped["frames"] == 24
    # every frame is in one condition of a group: the means recombine to the overall row
    for s in drive.settings:
        r = {(x["group"], x["condition"]): x for x in res["regime"][s]}
        for name in ("fast", "slow"):
            overall = r[("all", "all")]["singles"][name]
            assert overall == pytest.approx(res["rows"][name][s])
            parts = [r[("motion", m)]["singles"][name] for m in ("moving", "stopped")]
            assert overall == pytest.approx(np.mean(parts))
        assert r[("all", "all")]["policies"]["oracle"] == pytest.approx(
            res["rows"]["oracle (hindsight bound)"][s]
        )
    # the best fixed pattern is the only one there is with two detectors and cycles <= 3
    assert moving["best_pattern"][0] in {"fast,slow", "fast,fast,slow", "fast,slow,slow"}
    assert rows[("all", "all")]["policies"]["oracle"] >= rows[("all", "all")]["best_single"][1]
    text = format_results(res)
    assert "By condition, AP@0.5:0.95 (blocking counted)" in text and "stopped" in text


def test_the_condition_policy_learns_each_cells_detector_on_other_sequences():
    from edge_buffet.lab.env import BuffetEnv

    table = _drive(("a", "b", "c", "d", "e"))
    cells = condition_cells(table.conditions)
    assert cells is not None and cells[0] == "day / clear / no glare / moving"
    assert cells[24 + 12] == "night / clear / no glare / stopped"
    assert condition_cells({"speed": cells}) is None  # no condition group: no cells
    two = condition_cells(table.conditions, ("lighting", "motion"))
    assert two is not None and two[24 + 12] == "night / stopped"
    train = BuffetEnv(table, _profile(), observation="none+prev", sequences=["a", "b", "c"])
    pol, train_ap = fit_condition_policy(train, cells)
    # blocking counted, the fast detector in motion, the exact slow one at a stop, by night
    # and by day; the best single (slow: its stops outweigh its stale boxes) is the default
    assert {c.replace(" / clear / no glare", ""): a for c, a in pol.choice.items()} == {
        "day / moving": 0,
        "day / stopped": 1,
        "night / moving": 0,
        "night / stopped": 1,
    }
    assert pol.default == 1
    res = evaluate(table, _profile(), sequences=["d", "e"], probe_train=["a", "b", "c"])
    groups = "lighting x weather x glare x motion"
    label = f"known conditions (privileged: true {groups}, fitted on 3 other sequences)"
    rows = res["rows"]
    s = "AP@0.5:0.95"
    assert rows[label][s] > max(rows["fast"][s], rows["slow"][s]) + 0.05
    assert rows[label][s] <= rows["oracle (hindsight bound)"][s] + 1e-9
    assert res["conditions"][s]["choice"]["night / clear / no glare / stopped"] == "slow"
    # the fast detector's boxes (3 px off a 30 px box) always match at IoU 0.5, never at
    # 0.7: one detector everywhere, and the policy scores what it scores
    for s, only in (("AP@0.5", "fast"), ("AP@0.7", "slow")):
        assert set(res["conditions"][s]["choice"].values()) == {only}
        assert rows[label][s] == rows[only][s]
    by = {(r["group"], r["condition"]): r for r in res["regime"]["AP@0.5:0.95"]}
    # per condition it scores at least what the cell's detector alone scores there (at a
    # stop more: it enters the stop with fresh boxes of the fast one, not stale ones)
    for m, det in (("moving", "fast"), ("stopped", "slow")):
        r = by[("motion", m)]
        assert r["policies"]["conditions"] >= r["singles"][det] - 1e-9
        assert r["policies"]["conditions"] == max(
            r["policies"]["conditions"], *r["singles"].values()
        )
    # on its training sequences it scores what it was fitted to, above both singles
    from edge_buffet.lab.env import play

    assert play(train, pol.act, pol.reset)[0] == pytest.approx(train_ap)
    assert train_ap > max(play(train, lambda o, i, a=a: a)[0] for a in (0, 1)) + 0.05
    from edge_buffet.lab.evaluate import conditions_line

    closed = res["conditions"]["AP@0.5:0.95"]["gap_closed"]
    oracle, best = rows["oracle (hindsight bound)"]["AP@0.5:0.95"], rows["slow"]["AP@0.5:0.95"]
    assert closed == pytest.approx((rows[label]["AP@0.5:0.95"] - best) / (oracle - best))
    line = conditions_line(res)
    assert line.startswith("known conditions, share of the best-single-to-oracle gap: ")
    assert f"AP@0.7 no gap, AP@0.5 no gap, AP@0.5:0.95 {100 * closed:.0f} % (" in line
    assert conditions_line(res) in format_results(res)
    # without training sequences there is no such row
    assert not any(k.startswith("known") for k in evaluate(table, _profile())["rows"])


def test_regime_in_evaluate_cli_outputs(drive, tmp_path, capsys):
    import yaml

    from edge_buffet.core.latency import profile_to_doc

    drive.save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile())))
    args = ["--table", str(tmp_path / "t.npz"), "--profile", str(tmp_path / "p.yaml")]
    assert main(["evaluate", *args, "--out", str(tmp_path / "res")]) == 0
    assert "By condition" in capsys.readouterr().out
    md = (tmp_path / "res" / "results.md").read_text()
    assert "By condition, AP@0.7 (blocking counted)" in md and "| motion | stopped | 24 |" in md
    assert json.loads((tmp_path / "res" / "results.json").read_text())["regime"]


def test_dataset_check_shows_the_regime(tmp_path, capsys):
    import yaml

    from edge_buffet.core.latency import profile_to_doc
    from edge_buffet.data.synth import preset, write_dataset

    ds = write_dataset(preset("tiny", seed=3), tmp_path / "data")
    exact = {
        s.name: tuple(Detections(f.gt.xyxy, [0.9] * len(f.gt), f.gt.labels) for f in s) for s in ds
    }
    sloppy = {
        s.name: tuple(
            Detections(f.gt.xyxy + np.float32(4), [0.9] * len(f.gt), f.gt.labels) for f in s
        )
        for s in ds
    }
    sets = [PredictionSet("slow", "rgb", exact), PredictionSet("fast", "lidar", sloppy)]
    table = PredictionTable.build(ds, sets, max_age=3)
    assert set(table.conditions) == {"lighting", "weather", "glare", "motion"}
    table.save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile())))
    base = ["dataset", "check", str(tmp_path / "data"), "--table", str(tmp_path / "t.npz")]
    assert main([*base, "--profile", str(tmp_path / "p.yaml"), "--lighting", "fast,slow"]) == 0
    text = capsys.readouterr().out
    assert "The buffet's regime on" in text and "lighting" in text and "oracle" in text
    assert main([*base, "--profile", str(tmp_path / "p.yaml"), "--json"]) == 0
    regime = json.loads(capsys.readouterr().out)["regime"]["regime"]["AP@0.5"]
    lights = {r["condition"] for r in regime if r["group"] == "lighting"}
    assert lights == set(table.conditions["lighting"].tolist())
    # a table without conditions is refused in one line
    old = PredictionTable.load(tmp_path / "t.npz")
    old.conditions = {}
    old.save(tmp_path / "old.npz")
    assert (
        main(["dataset", "check", str(tmp_path / "data"), "--table", str(tmp_path / "old.npz")])
        == 2
    )
    assert "carry no conditions" in capsys.readouterr().err


def test_gap_split_orders_the_choices_by_hindsight(tmp_path, capsys):
    """examples/synthetic/gap_split.py: on the hand-made drive the known-conditions choice
    (fitted on the other sequences) takes all the gap there is at AP@0.5:0.95, and no
    choice of more hindsight takes more than the oracle."""
    import runpy
    from pathlib import Path

    table = _drive(("tr-a", "tr-b", "tr-c", "te-d", "te-e"))
    table.save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml_profile())
    script = Path(__file__).parents[1] / "examples" / "synthetic" / "gap_split.py"
    main_fn = runpy.run_path(str(script))["main"]
    args = [str(tmp_path / "t.npz"), "--test", "te-", "--profile", str(tmp_path / "p.yaml")]
    assert main_fn(args) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{tmp_path / 't.npz'}: 2 test sequences, fitted on 3 others")
    assert main_fn([*args, "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["test"] == ["te-d", "te-e"]
    shares = {k: v["share"] for k, v in res["settings"]["AP@0.5:0.95"].items()}
    aps = {k: v["ap"] for k, v in res["settings"]["AP@0.5:0.95"].items()}
    # the fast detector in motion, the slow one at a stop: a detector per cell takes most
    # of the oracle's lead (the oracle also times the switch into a stop); every sequence
    # is the same drive, so hindsight per sequence adds nothing, and one detector for a
    # whole sequence nothing either
    known = "known conditions (lighting x weather x glare x motion, fitted on the others)"
    assert 0.5 < shares[known] < 1
    for k in (
        "per-sequence cells (lighting x motion, hindsight)",
        "known conditions (lighting x motion, fitted on the others)",
    ):
        assert shares[k] == pytest.approx(shares[known])
    assert shares["per-sequence best single (hindsight)"] == pytest.approx(0, abs=1e-9)
    assert shares["best single"] == 0 and shares["oracle (hindsight)"] == 1
    # the smoothed table's oracle, played on this one, times the switch into a stop by
    # 3-frame means: it takes what the cells take, not the oracle's last frame of hindsight
    assert shares["steady oracle (3-frame means, hindsight)"] == pytest.approx(shares[known])
    assert aps["best single"] < aps[known] < aps["oracle (hindsight)"]
    assert all(v["share"] is None for v in res["settings"]["AP@0.5"].values())  # no gap


def yaml_profile() -> str:
    import yaml

    from edge_buffet.core.latency import profile_to_doc

    return yaml.safe_dump(profile_to_doc(_profile()))


def test_the_lighting_heuristic_is_tuned_on_other_sequences_when_there_are_some():
    """Two cameras, one exact by night and one by day. The training drives' nights are
    darker (mean pixel 50 against 200 by day) than the evaluated ones' (120 against 220):
    the threshold tuned on the training drives (the lowest that splits them) sends the
    evaluated nights to the day camera, and the row says where it was tuned; tuned on the
    evaluated drives themselves (no others given), it splits them and says so."""
    from edge_buffet.lab.evaluate import LIGHTING_ROW

    names = ("a", "b", "c", "d")  # a, c by day; b, d by night
    seqs, night_cam, day_cam = [], {}, {}
    for k, name in enumerate(names):
        frames, n_rows, d_rows = [], [], []
        night = k % 2 == 1
        for i in range(20):
            box = np.array([[10 + 4 * i, 10, 40 + 4 * i, 40]], np.float32)
            tags = {"lighting": "night" if night else "day", "ego_speed": 5.0}
            frames.append(Frame(name, i, i / 10, GroundTruth(box, [0]), tags=tags))
            off = box + np.float32(12)
            n_rows.append(Detections(box if night else off, [0.9], [0]))
            d_rows.append(Detections(off if night else box, [0.9], [0]))
        seqs.append(Sequence(name, 10.0, tuple(frames), 200, 60))
        night_cam[name], day_cam[name] = tuple(n_rows), tuple(d_rows)
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet("night", "rgb", night_cam), PredictionSet("day", "rgb", day_cam)]
    table = PredictionTable.build(ds, sets, max_age=3, images=False)
    pixel = {"a": 200.0, "b": 50.0, "c": 220.0, "d": 120.0}
    for s in table.sequences:
        table.mean_pixel[list(s.rows)] = pixel[s.name]
    profile = parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {"night": {"samples_ms": [50.0]}, "day": {"samples_ms": [50.0]}},
        }
    )
    kw = dict(lighting=("night", "day"), sequences=["c", "d"], probe_train=None)
    other = evaluate(table, profile, lighting_train=["a", "b"], **kw)
    label = "lighting heuristic (tuned on 2 other sequences)"
    assert LIGHTING_ROW not in other["rows"] and label in other["rows"]
    th = other["lighting_threshold"]["AP@0.5"]
    assert 50 < th <= 120  # splits the training drives, not the evaluated ones
    row = other["rows"][label]["AP@0.5"]
    assert row == pytest.approx(other["rows"]["day"]["AP@0.5"])  # every frame to the day camera
    own = evaluate(table, profile, **kw)  # no other sequences: tuned on c and d
    assert label not in own["rows"]
    assert 120 < own["lighting_threshold"]["AP@0.5"] <= 220
    assert own["rows"][LIGHTING_ROW]["AP@0.5"] == pytest.approx(1.0)
    assert row < 0.6


def test_recall_by_size_counts_each_box_in_its_bin_and_light(tmp_path, capsys):
    """examples/synthetic/recall_by_size.py on hand-made drives (a clear day, a rainy
    night), each frame holding square boxes 10, 16, 31, 32, 64 and 100 px tall and one
    ignored box: 'exact' returns every box (the ignored one too) and finds all that count;
    'off' sits 6 px off, which leaves a square box its twin's IoU >= 0.5 only from 64 px
    up ((h - 6)^2 / (2 h^2 - (h - 6)^2): 0.49 at 32 px, 0.70 at 64); 'nocturnal' returns
    the boxes by night only."""
    import runpy
    from pathlib import Path

    from edge_buffet.cli_types import run_script
    from edge_buffet.core.errors import InputError

    sizes = (10, 16, 31, 32, 64, 100)
    gt_boxes = np.array(
        [[20.0 * k, 10, 20.0 * k + h, 10 + h] for k, h in enumerate(sizes)], np.float32
    )
    crowd = np.array([[300, 10, 340, 50]], np.float32)
    seqs, preds = [], {"exact": {}, "off": {}, "nocturnal": {}}
    for name, light, weather in (("d", "day", "clear"), ("n", "night", "rain")):
        frames, rows = [], {k: [] for k in preds}
        for i in range(5):
            every = np.concatenate([gt_boxes, crowd])
            gt = GroundTruth(every, [0] * len(every), np.array([False] * len(sizes) + [True]))
            speed = 0.0 if i < 2 else 5.0  # stopped, then moving
            tags = {"lighting": light, "weather": weather, "glare": False, "ego_speed": speed}
            frames.append(Frame(name, i, i / 10, gt, tags=tags))
            rows["exact"].append(Detections(every, [0.9] * len(every), [0] * len(every)))
            rows["off"].append(
                Detections(gt_boxes + np.float32(6), [0.2] * len(sizes), [0] * len(sizes))
            )
            night = light == "night"
            rows["nocturnal"].append(
                Detections(
                    gt_boxes[: len(sizes) * night],
                    [0.9] * (len(sizes) * night),
                    [0] * (len(sizes) * night),
                )
            )
        seqs.append(Sequence(name, 10.0, tuple(frames), 480, 288))
        for k in preds:
            preds[k][name] = tuple(rows[k])
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet(k, "rgb", v) for k, v in preds.items()]
    PredictionTable.build(ds, sets, max_age=1, images=False).save(tmp_path / "t.npz")
    script = Path(__file__).parents[1] / "examples" / "synthetic" / "recall_by_size.py"
    main_fn = runpy.run_path(str(script))["main"]
    table = str(tmp_path / "t.npz")
    assert main_fn([table, "--weather", "", "--score", "0.1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["bins"] == ["<16", "16-32", "32-64", ">=64"] and res["classes"] == ["car"]
    by = res["lighting"]
    assert set(by) == {"day", "night"} and by["day"]["frames"] == 5
    # 16 px falls in 16-32 with 31, 32 in 32-64; the ignored box is in no bin
    assert by["day"]["boxes"] == by["night"]["boxes"] == [[5, 10, 5, 10]]
    for light in ("day", "night"):
        rec = by[light]["recall"]
        assert rec["exact"] == [[1.0, 1.0, 1.0, 1.0]] and rec["off"] == [[0.0, 0.0, 0.0, 1.0]]
        assert rec["nocturnal"] == [[float(light == "night")] * 4]
        fap = by[light]["frame_ap"]
        assert list(fap) == ["AP@0.7", "AP@0.5", "AP@0.5:0.95"]
        for setting in fap.values():
            assert setting["exact"] == 1.0 and setting["nocturnal"] == float(light == "night")
            assert 0 < setting["off"] < 1  # the 64 and 100 px boxes only
    # --motion keeps the frames with the ego stopped (the first two of each drive)
    assert main_fn([table, "--weather", "", "--motion", "stopped", "--json"]) == 0
    stopped = json.loads(capsys.readouterr().out)
    assert stopped["motion"] == "stopped"
    assert {k: v["frames"] for k, v in stopped["lighting"].items()} == {"day": 2, "night": 2}
    assert stopped["lighting"]["day"]["boxes"] == [[2, 4, 2, 4]]
    # the default score floor (0.3) is above 'off''s 0.2; --weather keeps the clear day only
    assert main_fn([table, "--json"]) == 0
    by = json.loads(capsys.readouterr().out)["lighting"]
    assert set(by) == {"day"} and by["day"]["recall"]["off"] == [[0.0] * 4]
    assert main_fn([table, "--weather", ""]) == 0
    text = capsys.readouterr().out
    assert "night: 5 frames" in text and "car 16-32" in text and "(boxes)" in text
    with pytest.raises(InputError, match="no frame in weather 'fog' \\(it has: clear, rain\\)"):
        main_fn([table, "--weather", "fog"])
    # as a script, bad input is one line on stderr and status 2
    assert run_script(lambda: main_fn([table, "--sequences", "nope"]), "recall_by_size.py") == 2
    err = capsys.readouterr().err
    assert err == f"recall_by_size.py: error: {table}: no sequence starts with 'nope'\n"


def test_ap_by_tag_splits_the_frames_by_a_numeric_tag_of_the_data_set(tmp_path, capsys):
    """examples/synthetic/ap_by_tag.py on a hand-made rainy drive whose glass grows wetter
    (``wet_glass`` 0, 0.1, ..., 0.5): 'camera' finds every box while under 0.2 of it is
    wet and nothing after, 'lidar' sits 3 px off always (IoU 0.83 with the 64 px box, 0.49
    with the 16 px one)."""
    import runpy
    from pathlib import Path

    from edge_buffet.cli_types import run_script
    from edge_buffet.core.errors import InputError
    from edge_buffet.data.coco import write_coco_dataset

    boxes = np.array([[10, 10, 26, 26], [40, 10, 104, 74]], np.float32)
    frames, camera, lidar = [], [], []
    for i in range(6):
        wet = round(0.1 * i, 1)
        tags = {"lighting": "night", "weather": "rain", "glare": False, "ego_speed": 5.0}
        tags |= {"wet_glass": wet} if i != 5 else {}  # the last frame lacks the tag
        frames.append(Frame("r", i, i / 10, GroundTruth(boxes, [0, 0]), tags=tags))
        n = 2 * (wet < 0.2)
        camera.append(Detections(boxes[:n], [0.9] * n, [0] * n))
        lidar.append(Detections(boxes + np.float32(3), [0.9, 0.9], [0, 0]))
    ds = Dataset(ClassList(("car",)), (Sequence("r", 10.0, tuple(frames), 480, 288),))
    (tmp_path / "data").mkdir()
    write_coco_dataset(ds, tmp_path / "data" / "annotations.json")
    sets = [PredictionSet("camera", "rgb", {"r": tuple(camera)})]
    sets.append(PredictionSet("lidar", "lidar", {"r": tuple(lidar)}))
    table = str(tmp_path / "t.npz")
    PredictionTable.build(ds, sets, max_age=1, images=False).save(table)
    script = Path(__file__).parents[1] / "examples" / "synthetic" / "ap_by_tag.py"
    main_fn = runpy.run_path(str(script))["main"]
    args = [table, str(tmp_path / "data"), "--tag", "wet_glass", "--edges", "0.1,0.2"]
    assert main_fn([*args, "--weather", "rain", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["below_first_edge"] == 1  # the dry frame; the untagged one is out too
    for setting in ("AP@0.7", "AP@0.5", "AP@0.5:0.95"):
        bins = res["settings"][setting]
        assert {k: v["frames"] for k, v in bins.items()} == {"0.1-0.2": 1, ">=0.2": 3}
        assert bins["0.1-0.2"]["frame_ap"]["camera"] == 1.0 and bins["0.1-0.2"]["best"] == "camera"
        assert bins[">=0.2"]["frame_ap"]["camera"] == 0.0 and bins[">=0.2"]["best"] == "lidar"
        assert 0 < bins[">=0.2"]["frame_ap"]["lidar"] < 1
    assert main_fn([*args, "--motion", "moving"]) == 0
    text = capsys.readouterr().out
    assert "(5 frames, moving; 1 below the first edge left out)" in text and ">=0.2" in text
    with pytest.raises(InputError, match="no frame chosen has the tag 'wet_glass'"):
        main_fn([*args, "--weather", "fog"])
    with pytest.raises(InputError, match=r"--edges must rise, got '0.2,0.1'"):
        main_fn([table, str(tmp_path / "data"), "--tag", "wet_glass", "--edges", "0.2,0.1"])
    assert run_script(lambda: main_fn([*args[:3], "lighting", *args[4:]]), "ap_by_tag.py") == 2
    err = capsys.readouterr().err
    assert err.startswith("ap_by_tag.py: error: ") and "is not a number: 'night'" in err


def _contrast_pilot():
    import runpy
    from pathlib import Path

    script = Path(__file__).parents[1] / "examples" / "synthetic" / "contrast_pilot.py"
    return runpy.run_path(str(script))


def test_contrast_pilot_scales_one_modality_in_one_condition_and_refuses_bad_scenarios():
    """examples/synthetic/contrast_pilot.py: a scenario scales the AP cache (every age) of
    the named modality's detectors on the frames of the named condition, and nothing else;
    a bad scenario is one line naming it."""
    from edge_buffet.core.errors import InputError

    mod = _contrast_pilot()
    table = _drive(("a", "b"), modalities=("rgb", "lidar"), max_age=0)
    modality_of = {d.name: d.modality for d in table.detectors}
    before = table.ap_cache.copy()
    parsed = mod["parse_scenario"]("rgb:night=0.25", table.conditions, {"rgb", "lidar"})
    assert parsed == [("rgb", "night", 0.25)]
    out = mod["scaled"](table, parsed, modality_of)
    night = table.conditions["lighting"] == "night"
    assert night.sum() == 24 and (~night).sum() == 24  # sequence b drives at night
    assert np.array_equal(table.ap_cache, before, equal_nan=True)  # the input is untouched
    fast, slow = table.detector("fast"), table.detector("slow")
    np.testing.assert_allclose(out.ap_cache[:, fast, night], 0.25 * before[:, fast, night])
    np.testing.assert_array_equal(out.ap_cache[:, fast, ~night], before[:, fast, ~night])
    np.testing.assert_array_equal(out.ap_cache[:, slow], before[:, slow])  # lidar: kept
    assert np.nanmax(before[:, fast, night]) > 0  # so the scaling changed something
    # ages past the cache (max_age 0 here) are scored on demand, and scaled the same way
    b, a = table.sequence("b").start, table.sequence("a").start
    old = table.ap("fast", b + 14, b + 17, "AP@0.5")  # at the stop: 3 frames old, still a hit
    assert old == pytest.approx(1)
    assert out.ap("fast", b + 14, b + 17, "AP@0.5") == pytest.approx(0.25)
    assert out.ap("slow", b + 14, b + 17, "AP@0.5") == table.ap("slow", b + 14, b + 17, "AP@0.5")
    assert out.ap("fast", a + 14, a + 17, "AP@0.5") == table.ap("fast", a + 14, a + 17, "AP@0.5")
    assert mod["parse_scenario"]("none", table.conditions, {"rgb"}) == []
    for bad, said in (
        ("lidar:night=0.5", "no 'lidar' detector"),
        ("rgb:fog=0.5", "no condition 'fog'"),
        ("rgb:night=1.5", "must lie in [0, 1]"),
        ("rgb:night=nan", "must lie in [0, 1]"),
        ("rgb-night", "use MODALITY:CONDITION=SCALE"),
    ):
        with pytest.raises(InputError, match=re.escape(said)) as e:
            mod["parse_scenario"](bad, table.conditions, {"rgb"})
        assert bad in str(e.value) and "\n" not in str(e.value)


def test_contrast_pilot_smooth_averages_each_frame_with_its_neighbours_in_its_sequence():
    """--smooth K: every age's per-frame AP becomes the mean over the prediction frames
    within K in the same sequence that are scored at that age; a sequence's edges take
    the frames they have, ages past the sequence stay unscored, ages past the cache are
    averaged the same way on demand, and the input is untouched."""
    from edge_buffet.core.errors import InputError

    mod = _contrast_pilot()
    table = _drive(("a", "b"), max_age=2)
    before = table.ap_cache.copy()
    assert mod["smoothed"](table, 0) is table
    out = mod["smoothed"](table, 2)
    assert np.array_equal(table.ap_cache, before, equal_nan=True)
    s, fast, b = table.setting("AP@0.5"), table.detector("fast"), table.sequence("b").start
    raw = before[s, fast, :, 2]  # two frames old, the fast box misses while the ego drives
    assert list(raw[b + 8 : b + 13]) == pytest.approx([0, 0, 1, 1, 1])
    assert out.ap_cache[s, fast, b + 10, 2] == pytest.approx(0.6)
    assert out.ap_cache[s, fast, b + 1, 2] == pytest.approx(0)  # b, b+1, b+2, b+3: misses
    # b's first frame never borrows a's last ones (a+21 is a hit at age 2)
    assert raw[b - 3] == pytest.approx(1) and mod["smoothed"](table, 3).ap_cache[
        s, fast, b, 2
    ] == pytest.approx(0)
    last = b + 23  # an age past the end of the sequence stays unscored
    assert np.isnan(out.ap_cache[s, fast, last, 2]) and np.isnan(before[s, fast, last, 2])
    assert out.ap_cache[s, fast, b + 21, 2] == pytest.approx(1)  # b+19..b+21 are scored
    # age 4 is past the cache: scored on demand for each neighbour, then averaged
    want = [table.ap("fast", r, r + 4, "AP@0.5") for r in range(b + 8, b + 13)]
    assert want == pytest.approx([0, 0, 1, 1, 1])
    assert out.ap("fast", b + 10, b + 14, "AP@0.5") == pytest.approx(0.6)
    assert out.ap("fast", b + 18, b + 22, "AP@0.5") == pytest.approx(1)  # b+16..b+19 only
    with pytest.raises(InputError, match="different sequences"):  # as the table says it
        out.ap("fast", b - 1, b + 3, "AP@0.5")
    # the env reads the smoothed AP, from the cache and on demand
    from edge_buffet.lab.env import BuffetEnv

    env = BuffetEnv(out, _profile(), None, "AP@0.5", sequences=["b"], observation="none+prev")
    assert env.credit_ap(fast, b + 10, -1, -1, b + 12) == pytest.approx(0.6)
    assert env.credit_ap(fast, b + 10, -1, -1, b + 14) == pytest.approx(0.6)


def _pilot_on_five_drives(tmp_path):
    """Five hand-made drives saved with a profile: (table, contrast_pilot's main, the
    arguments that fit on three and score on two)."""
    table = _drive(("tr-a", "tr-b", "tr-c", "va-d", "va-e"), max_age=0)
    table.save(tmp_path / "t.npz")
    (tmp_path / "p.yaml").write_text(yaml_profile())
    args = [
        "--table", str(tmp_path / "t.npz"), "--profile", str(tmp_path / "p.yaml"),
        "--train", "tr-a,tr-b,tr-c", "--val", "va-d,va-e",
    ]  # fmt: skip
    return table, _contrast_pilot()["main"], args


def test_contrast_pilot_reports_validation_shares_that_follow_the_scaling(tmp_path, capsys):
    """On the hand-made drive (the fast detector in motion, the slow one at a stop), fitted
    on three drives and scored on two: known conditions take the gap they take in
    gap_split; a scenario that takes every detector's AP at night to 0 halves the best
    single and the oracle of the validation drives (one of the two is at night), blocked
    and held frames too."""
    from edge_buffet.core.errors import InputError

    table, main_fn, args = _pilot_on_five_drives(tmp_path)
    args = [*args, "--json"]
    assert main_fn([*args, "--scenario", "none", "--scenario", "rgb:night=0"]) == 0
    res = json.loads(capsys.readouterr().out)["scenarios"]
    plain, dark = res["none"]["AP@0.5:0.95"], res["rgb:night=0"]["AP@0.5:0.95"]
    assert plain["lighting"] is None  # no images, so no lighting heuristic
    assert plain["best single"] < plain["conditions"] <= plain["oracle"]
    assert plain["best single"] <= plain["linear"] <= plain["oracle"]
    # va-d is the night drive (the same drive as va-e): what is left is the day drive's half
    for k in ("best single", "oracle"):
        assert dark[k] == pytest.approx(plain[k] / 2)
    with pytest.raises(InputError, match=r"sequences in both training and validation: \['va-d'\]"):
        main_fn([*args[:-3], "--train", "tr-a,va-d", "--val", "va-d,va-e"])
    with pytest.raises(InputError, match="the linear learner reads features only"):
        main_fn([*args, "--observation", "rgb84+state"])
    with pytest.raises(InputError, match=r"--smooth must be >= 0 frames, got -1"):
        main_fn([*args, "--smooth", "-1"])
    assert main_fn([*args[:-1]]) == 0  # the text table
    assert "fitted on 3 training sequences, scored on 2 validation ones" in capsys.readouterr().out
    # known conditions by chosen groups: motion alone is what tells these drives apart
    assert main_fn([*args, "--groups", "motion", "--groups", "lighting"]) == 0
    got = json.loads(capsys.readouterr().out)["scenarios"]["none"]["AP@0.5:0.95"]
    assert "conditions" not in got
    assert got["conditions: motion"] == pytest.approx(plain["conditions"])
    assert got["conditions: lighting"] == pytest.approx(plain["best single"])
    with pytest.raises(InputError, match=r"--groups 'motion,sky': the table has no condition "
                       r"group 'sky'; it has glare, lighting, motion, weather"):  # fmt: skip
        main_fn([*args, "--groups", "motion,sky"])
    with pytest.raises(InputError, match=r"--groups 'motion': given twice"):
        main_fn([*args, "--groups", "motion", "--groups", "motion"])
    del table.conditions["glare"]  # a table without a group: the default uses what it has
    table.save(tmp_path / "t.npz")
    assert main_fn(args) == 0
    assert json.loads(capsys.readouterr().out)["scenarios"]["none"]["AP@0.5:0.95"][
        "conditions"
    ] == pytest.approx(plain["conditions"])
    table.conditions.clear()  # no condition tags at all
    table.save(tmp_path / "t.npz")
    with pytest.raises(InputError, match=r"t\.npz: its frames carry no condition tags"):
        main_fn(args)


def _feature_pilot():
    import runpy
    from pathlib import Path

    script = Path(__file__).parents[1] / "examples" / "synthetic" / "feature_pilot.py"
    return runpy.run_path(str(script))


def test_feature_pilot_candidates_read_the_held_boxes_and_the_frame_tags(tmp_path):
    """examples/synthetic/feature_pilot.py: the held-prediction candidates come from the
    boxes of the prediction a key holds (none held: 0), the tag candidates from the data
    set's annotations.json, row by row; a missing tag is one line naming the frame."""
    from edge_buffet.core.errors import InputError

    mod = _feature_pilot()
    scores = np.array([0.9, 0.4, 0.6])
    xyxy = np.array([[0, 0, 10, 20], [0, 0, 10, 30], [0, 0, 10, 100]], np.float32)
    bv = mod["box_value"]
    assert bv("conf", scores, xyxy) == pytest.approx(255 * 0.6333333)
    assert bv("top", scores, xyxy) == pytest.approx(255 * 0.9)
    assert bv("small", scores, xyxy) == pytest.approx(255 / 3)  # only the 20 px box
    assert bv("height", scores, xyxy) == pytest.approx(40 * np.log2(31))
    assert bv("lowconf", scores, xyxy) == 16
    assert bv("conf", scores[:0], xyxy[:0]) == 0
    table = _drive(("a", "b"))
    held = mod["candidate_values"]("top", table, None)  # needs no data set
    fast = table.detector("fast")
    assert held((5, fast, 3, 0)) == pytest.approx(255 * 0.9)  # every box scores 0.9
    assert held((5, -1, -1, 0)) == 0
    with pytest.raises(InputError, match="pass --data"):
        mod["candidate_values"]("speed", table, None)
    from edge_buffet.data.coco import write_coco_dataset

    table, ds = _drive(("a", "b"), with_dataset=True)
    write_coco_dataset(ds, tmp_path / "annotations.json")
    speed = mod["candidate_values"]("speed", table, tmp_path)
    accel = mod["candidate_values"]("accel", table, tmp_path)
    lag = mod["candidate_values"]("lag", table, tmp_path)
    b = table.sequence("b").start
    assert speed((b + 3, -1, -1, 1)) == pytest.approx(255 * 6 / 15)
    assert speed((b + 13, -1, -1, 1)) == 0
    assert accel((b, -1, -1, 1)) == 128  # a sequence's first frame has no frame before
    assert accel((b + 12, -1, -1, 1)) == 0  # -6 m/s in a frame: clipped
    assert lag((b + 7, -1, -1, 1)) == pytest.approx(127.5)
    doc = json.loads((tmp_path / "annotations.json").read_text())
    del doc["images"][30]["tags"]["lidar_lag"]  # frame 6 of b
    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="frame 6 of 'b' has no numeric 'lidar_lag' tag"):
        mod["candidate_values"]("lag", table, tmp_path)
    with pytest.raises(InputError, match=r"unknown candidate 'spede'.*speed"):
        mod["main"](["spede", "--table", str(tmp_path / "none.npz")])


def test_feature_pilot_true_condition_yardsticks_read_the_tables_tags():
    """true-night and the like: 255 on the rows in that condition, 0 elsewhere, whatever
    is held and with no data set; a table without that group is one line naming it."""
    from edge_buffet.core.errors import InputError

    mod = _feature_pilot()
    table = _drive(("a", "b"))  # b drives at night
    night = mod["candidate_values"]("true-night", table, None)
    a, b = table.sequence("a").start, table.sequence("b").start
    assert night((b + 3, 0, b + 1, 1)) == 255 and night((b + 3, -1, -1, 1)) == 255
    assert night((a + 3, 0, a + 1, 0)) == 0
    assert {mod["candidate_values"]("true-glare", table, None)((r, -1, -1, 0))
            for r in range(table.num_frames)} == {0.0}  # fmt: skip
    del table.conditions["weather"]
    with pytest.raises(InputError, match="'true-rain': the table's frames carry no 'weather'"):
        mod["candidate_values"]("true-rain", table, None)


def test_feature_pilot_puts_the_candidate_in_the_sharp_slot():
    """The pilot's env draws the candidate as the ``sharp`` plane's value (rounded), on a
    table kept without sharpness too; ``None`` leaves the env's own decision state."""
    from edge_buffet.stream.observe import parse_observation, state_values

    mod = _feature_pilot()
    table = _drive(("a", "b"))
    # the hand-made drive has no images: give every frame one grey 84x84 observation
    table.obs = np.full((1, 3, 84, 84), 128, np.uint8)
    table.obs_index = np.zeros(table.num_frames, np.int64)
    assert not np.isfinite(table.sharpness).any()  # kept without sharpness
    slot = mod["without_sharpness"](table)
    assert not np.isfinite(table.sharpness).any()  # the input is untouched
    spec = parse_observation("none+prev+sharp")
    for v in (0.0, 7.0, 100.4, 254.6):
        env = mod["candidate_env"](
            slot, _profile(), "AP@0.5:0.95", ["a", "b"], spec.name, lambda k, v=v: v
        )
        got = state_values(spec, env.decision_state((5, 0, 3, 0)))
        assert got[-1] == round(v)
    own = mod["candidate_env"](slot, _profile(), "AP@0.5:0.95", ["a"], spec.name, None)
    assert state_values(spec, own.decision_state((5, 0, 3, 0)))[-1] == 0  # the zeros


def test_feature_pilot_image_candidates_read_each_frames_rgb_image(tmp_path):
    """The image candidates come from each row's full-size RGB image in the data set:
    the grey levels' spread, red minus blue, the share under grey 16; rows outside the
    sequences asked for stay 0, and a frame without an RGB image is one line naming it."""
    from dataclasses import replace

    import cv2

    from edge_buffet.core.errors import InputError
    from edge_buffet.data.coco import write_coco_dataset

    mod = _feature_pilot()
    table, ds = _drive(("a", "b"), with_dataset=True)
    seqs = []
    for q in ds.sequences:
        frames = []
        for f in q.frames:
            img = np.full((60, 200, 3), 100, np.uint8)  # RGB
            if q.name == "a" and f.index == 4:
                img[:, :50] = 0  # a quarter black: grey 0 and 100
            if q.name == "a" and f.index == 5:
                img[..., 0], img[..., 2] = 110, 90  # red 20 over blue: 128 + 4 x 20
            path = tmp_path / "rgb" / q.name / f"{f.index:06d}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            frames.append(replace(f, image_paths={"rgb": path}))
        seqs.append(Sequence(q.name, q.fps, tuple(frames), q.width, q.height))
    write_coco_dataset(Dataset(ds.classes, tuple(seqs)), tmp_path / "annotations.json")
    stats = mod["image_stats"](tmp_path, table, ["a"])
    a, b = table.sequence("a").start, table.sequence("b").start
    assert stats["contrast"][a + 4] == pytest.approx(4 * np.std([0] * 50 + [100] * 150), abs=0.1)
    assert stats["contrast"][a + 3] == 0 and stats["dark"][a + 3] == 0
    assert stats["dark"][a + 4] == pytest.approx(255 * 0.25)
    assert stats["warm"][a + 5] == pytest.approx(128 + 4 * 20) and stats["warm"][a + 3] == 128
    assert not stats["warm"][b:].any()  # b was not asked for
    warm = mod["candidate_values"]("warm", table, tmp_path, stats)
    assert warm((a + 5, -1, -1, 0)) == pytest.approx(208)  # the row's, whatever is held
    with pytest.raises(InputError, match="images were not read"):
        mod["candidate_values"]("dark", table, tmp_path, {})
    doc = json.loads((tmp_path / "annotations.json").read_text())
    doc["images"][3]["file_name"] = "rgb/a/missing.png"
    (tmp_path / "annotations.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"missing\.png"):
        mod["image_stats"](tmp_path, table, ["a"])


def test_contrast_pilot_ignore_under_rescores_the_small_boxes_as_ignore_regions():
    """--ignore-under PX: every ground-truth box under PX tall becomes an ignore region and
    the AP is rescored at every age, those past the cache on demand (never an old score of
    the input's); PX at or under every box changes nothing, and the input is untouched."""
    mod = _contrast_pilot()
    table = _drive(("a", "b"), max_age=0)  # every box is 30 px tall
    before, ignore = table.ap_cache.copy(), table.gt_rows.fields["ignore"].copy()
    assert mod["ignoring_small"](table, 0) is table
    same = mod["ignoring_small"](table, 30)
    assert np.array_equal(same.ap_cache, before, equal_nan=True)
    out = mod["ignoring_small"](table, 31)
    assert np.array_equal(table.ap_cache, before, equal_nan=True)
    assert np.array_equal(table.gt_rows.fields["ignore"], ignore) and not ignore.any()
    assert all(out.gt(r).num_evaluated == 0 for r in range(out.num_frames))
    assert (out.empty_ap == 1).all() and (table.empty_ap == 0).all()
    # fast is 3 px off (IoU 0.68): a false positive at 0.7; on an ignore region (crowd IoU
    # 0.81) it is neither, and a frame with nothing left to find and no false one scores 1
    s, fast = table.setting("AP@0.7"), table.detector("fast")
    assert (before[s, fast, :, 0] == 0).all() and (out.ap_cache[s, fast, :, 0] == 1).all()
    a = table.sequence("a").start
    assert table.ap("fast", a + 14, a + 17, "AP@0.7") == 0  # scored and kept by the input
    assert out.ap("fast", a + 14, a + 17, "AP@0.7") == 1


def test_contrast_pilot_l2_is_the_linear_learners_penalty(tmp_path, capsys, monkeypatch):
    """--l2 X: every fit of the linear learner (each round, each setting) gets penalty X."""
    import edge_buffet.lab.learn as learn

    seen = []
    inner = learn.fit_linear

    def spy(*a, **kw):
        seen.append(kw["l2"])
        return inner(*a, **kw)

    monkeypatch.setattr(learn, "fit_linear", spy)
    _, main_fn, args = _pilot_on_five_drives(tmp_path)
    assert main_fn([*args, "--l2", "0.25", "--json"]) == 0
    assert len(seen) >= 3 and set(seen) == {0.25}  # three settings, a fit or more each
    seen.clear()
    assert main_fn([*args, "--json"]) == 0
    assert set(seen) == {1e-3}  # train --learner linear's


def test_contrast_pilot_steady_oracle_plays_the_smoothed_oracles_schedule(tmp_path, capsys):
    """--steady K: the oracle's schedule on the K-smoothed table, played on the table
    itself, lies between the best single and the oracle; the linear learner's share of
    its gap is reported beside; a bad K or PX is one line."""
    from edge_buffet.core.errors import InputError

    _, main_fn, args = _pilot_on_five_drives(tmp_path)
    assert main_fn([*args, "--steady", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["steady"] == 2 and doc["ignore_under"] == 0
    got = doc["scenarios"]["none"]["AP@0.5:0.95"]  # the only setting with a gap here
    assert got["best single"] < got["steady oracle"] < got["oracle"]
    assert got["steady oracle"] == pytest.approx(0.6)  # 5 frames blur the stop's start
    assert main_fn([*args, "--steady", "1", "--json"]) == 0
    near = json.loads(capsys.readouterr().out)["scenarios"]["none"]["AP@0.5:0.95"]
    assert got["steady oracle"] < near["steady oracle"] <= near["oracle"]
    assert main_fn([*args, "--steady", "1"]) == 0
    text = capsys.readouterr().out
    assert "last column: of the gap to the steady oracle" in text and "steady oracle (1)" in text
    assert main_fn([*args, "--ignore-under", "31", "--json"]) == 0
    small = json.loads(capsys.readouterr().out)
    assert small["ignore_under"] == 31
    at7 = small["scenarios"]["none"]["AP@0.7"]
    assert at7["best single"] == pytest.approx(1) and at7["oracle"] == pytest.approx(1)
    for bad, said in (
        (["--l2", "-1"], "--l2 must be a finite penalty >= 0, got -1.0"),
        (["--steady", "0"], "--steady must be >= 1 frame, got 0"),
        (["--ignore-under", "-2"], "--ignore-under must be a finite height >= 0 pixels, got -2.0"),
        (["--ignore-under", "nan"], "--ignore-under must be a finite height >= 0 pixels, got nan"),
        (["--ignore-under", "inf"], "--ignore-under must be a finite height >= 0 pixels, got inf"),
    ):
        with pytest.raises(InputError, match=re.escape(said)):
            main_fn([*args, *bad])


def test_feature_pilot_gap_yardsticks_read_the_pairs_ap_before_and_over_the_decision():
    """recent-gap: A's fresh AP minus B's over the frames before (128 at a sequence's
    start); hindsight-gap: A's prediction held over the frames a decision of A covers,
    minus B's fresh AP there, clipped to 0..255 around 128."""
    mod = _feature_pilot()
    table = _drive(("a", "b"))
    a = table.sequence("a").start
    # AP@0.7: slow is exact (1), fast is 3 px off (0): +1 a frame, clipped to 255
    recent = mod["gap_plane"]("recent-gap", table, "AP@0.7", ("slow", "fast"), 3)
    assert recent[a] == 128 and recent[a + 5] == 255 and recent[table.sequence("b").start] == 128
    assert (mod["gap_plane"]("recent-gap", table, "AP@0.5", ("slow", "fast"), 3) == 128).all()
    # AP@0.5, slow held over 3 frames while the box moves 8 px a frame: hit, hit, miss
    held = mod["gap_plane"]("hindsight-gap", table, "AP@0.5", ("slow", "fast"), 3)
    assert held[a + 2] == pytest.approx(128 - 255 / 3)
    assert held[a + 14] == 128  # at the stop the held box stays exact
    # the frame before the last covers itself and the last only: its held box misses on
    # the last frame here (set so), so A's mean over the two is 0.5 and B's is 1
    table.ap_cache[table.setting("AP@0.5"), table.detector("slow"), a + 22, 1] = 0.0
    held = mod["gap_plane"]("hindsight-gap", table, "AP@0.5", ("slow", "fast"), 3)
    assert held[a + 22] == pytest.approx(128 - 255 / 2)
    # --recent N: the frames before that recent-gap averages (a sequence's start bounds it)
    table.ap_cache[table.setting("AP@0.5"), table.detector("slow"), a + 3, 0] = 0.0
    plane = mod["gap_plane"]
    assert plane("recent-gap", table, "AP@0.5", ("slow", "fast"), 3, 1)[a + 4] == 0  # -1
    assert plane("recent-gap", table, "AP@0.5", ("slow", "fast"), 3, 2)[a + 4] == pytest.approx(0.5)
    assert plane("recent-gap", table, "AP@0.5", ("slow", "fast"), 3)[a + 4] == pytest.approx(
        128 - 255 / 4
    )


def _flicker():
    import runpy
    from pathlib import Path

    script = Path(__file__).parents[1] / "examples" / "synthetic" / "flicker.py"
    return runpy.run_path(str(script))


def test_flicker_is_each_frames_ap_minus_its_neighbours_mean_by_motion(tmp_path, capsys):
    """examples/synthetic/flicker.py: the window mean stays in its sequence; on the
    hand-made drive every fresh box is exact (slow) or 3 px off (fast), so the fresh AP
    does not flicker, and a frame whose AP alone differs flickers by what it differs from
    its neighbours' mean, as do they."""
    from edge_buffet.core.errors import InputError
    from edge_buffet.data.coco import write_coco_dataset

    mod = _flicker()
    table, ds = _drive(("a", "b"), with_dataset=True)
    b = table.sequence("b").start
    values = np.zeros(table.num_frames)
    values[b] = 3.0  # b's first frame: a's last frames never see it
    got = mod["window_mean"](values, table, 1)
    assert got[b - 1] == 0 and got[b] == pytest.approx(1.5) and got[b + 1] == pytest.approx(1)
    rows = np.arange(table.num_frames)
    res = mod["flicker"](table, rows, 1)
    slow = res["AP@0.7"]["slow"]
    assert slow["moving"]["frames"] == 24 and slow["stopped"]["frames"] == 24
    assert slow["moving"]["mean"] == pytest.approx(1)
    assert slow["moving"]["flicker sd"] == pytest.approx(0, abs=1e-12)
    table.ap_cache[table.setting("AP@0.7"), table.detector("slow"), b + 14, 0] = 0.0
    stopped = mod["flicker"](table, rows, 1)["AP@0.7"]["slow"]["stopped"]
    # b+14's flicker is 0 - 2/3; its neighbours' +1/3 each; the other 21 stopped frames 0
    want = np.sqrt(((2 / 3) ** 2 + 2 * (1 / 3) ** 2) / 24 - ((2 / 3 - 2 / 3) / 24) ** 2)
    assert stopped["flicker sd"] == pytest.approx(want)
    write_coco_dataset(ds, tmp_path / "annotations.json")
    table.save(tmp_path / "t.npz")
    args = [str(tmp_path / "t.npz"), "--data", str(tmp_path), "--tag", "lidar_lag", "--json"]
    assert mod["main"](args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["flicker"]["AP@0.7"]["slow"]["stopped"]["corr"] is None  # the lag is constant
    # a tag that moves with slow's AP@0.7 correlates +1 with its flicker, and a frame
    # without the tag (NaN) drops out of its own window only: b's figures stay whole
    fresh = table.ap_cache[table.setting("AP@0.7"), table.detector("slow"), :, 0]
    tag = 0.05 + 0.01 * fresh
    tag[0] = np.nan  # a's first frame
    got = mod["flicker"](table, rows, 1, tag)["AP@0.7"]["slow"]["stopped"]
    assert got["corr"] == pytest.approx(1)
    assert mod["window_mean"](tag, table, 1)[0] == pytest.approx(tag[1])
    assert np.isfinite(mod["window_mean"](tag, table, 1)[1:]).all()
    assert mod["main"](args[:1]) == 0 and "flicker sd" in capsys.readouterr().out
    with pytest.raises(InputError, match="--data and --tag go together"):
        mod["main"]([*args[:1], "--tag", "lidar_lag"])
    with pytest.raises(InputError, match="--smooth must be >= 1 frame, got 0"):
        mod["main"]([*args[:1], "--smooth", "0"])
    with pytest.raises(InputError, match="no sequence starts with 'zz'"):
        mod["main"]([*args[:1], "--sequences", "zz"])


def test_more_drives_appends_policy_training_drives_after_the_demo_presets():
    """examples/synthetic/more_drives.py: N more cycles of the planned mixes, as
    policy-train sequences after the preset's 136; the preset's own sequences keep their
    splits and mixes, and each sequence's first frame renders as the preset renders it."""
    import runpy
    from dataclasses import replace
    from pathlib import Path

    from edge_buffet.core.errors import InputError
    from edge_buffet.data import synth

    script = Path(__file__).parents[1] / "examples" / "synthetic" / "more_drives.py"
    more = runpy.run_path(str(script))["more_drives"]
    base, cfg = synth.preset("demo"), more(2)
    n = len(synth.DEMO_PLAN)
    assert cfg.sequences == base.sequences + 2 * n == 152
    assert cfg.splits[: base.sequences] == base.splits
    assert cfg.splits[base.sequences :] == ("policy-train",) * 2 * n
    assert cfg.conditions[: base.sequences] == base.conditions
    assert cfg.conditions[base.sequences :] == synth.DEMO_PLAN * 2
    small = {"frames": 2, "width": 96, "height": 64}  # a cheap render of the same worlds
    old = [f for f in synth.generate(replace(base, **small)) if f.index == 0]
    new = [f for f in synth.generate(replace(cfg, **small)) if f.index == 0]
    assert [f.sequence for f in new[: len(old)]] == [f.sequence for f in old]
    assert new[140].sequence == "policy-train-140"
    for a, b in zip(old[::29], new[::29], strict=False):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.lidar, b.lidar)
    with pytest.raises(InputError, match="--cycles must be >= 1, got 0"):
        more(0)
    det = more(1, split="detector-train")  # drives whose conditions the seed draws
    assert det.splits[base.sequences :] == ("detector-train",) * n
    assert det.conditions[: base.sequences] == base.conditions
    assert det.conditions[base.sequences :] == (None,) * n
    with pytest.raises(InputError, match="--split must be one of policy-train, detector-train"):
        more(1, split="test")


def test_swap_detectors_replaces_one_detectors_columns_and_checks_the_frames():
    """examples/synthetic/swap_detectors.py: a table of one detector, rebuilt on the same
    frames, replaces that detector's predictions and AP in the full table; the other
    detector stays as it was, and tables of other frames or names are refused."""
    import runpy
    from dataclasses import replace
    from pathlib import Path

    from edge_buffet.core.errors import InputError

    script = Path(__file__).parents[1] / "examples" / "synthetic" / "swap_detectors.py"
    swap = runpy.run_path(str(script))["swap"]
    base, ds = _drive(("a", "b"), with_dataset=True)
    exact = {
        s.name: tuple(Detections(f.gt.xyxy, [0.9], [0]) for f in s.frames) for s in ds.sequences
    }
    new = PredictionTable.build(ds, [PredictionSet("fast", "rgb", exact)], max_age=3, images=False)
    base.meta["source"], new.meta["source"] = "portfolio:all.yaml", "portfolio:fast.yaml"
    got = swap(base, new)
    fast, slow = base.detector("fast"), base.detector("slow")
    assert got.detector_names == base.detector_names
    assert got.meta["source"] == "portfolio:all.yaml; fast from portfolio:fast.yaml"
    assert base.meta["source"] == "portfolio:all.yaml"  # the first table is left as it was
    assert got.ap_cache[:, fast, :, 0] == pytest.approx(1)  # now exact on every fresh frame
    assert base.ap_cache[:, fast, :, 0].max() < 1  # it was 3 px off
    assert np.array_equal(got.ap_cache[:, slow], base.ap_cache[:, slow], equal_nan=True)
    assert np.array_equal(got.pred_rows[fast].fields["xyxy"], new.pred_rows[0].fields["xyxy"])
    # past the cached ages, from the swapped predictions (a stop's frames: the box stands)
    assert base.ap("fast", 14, 20, "AP@0.7") == 0.0  # 3 px off a 30 px box: IoU 0.68
    assert got.ap("fast", 14, 20, "AP@0.7") == pytest.approx(1)
    with pytest.raises(InputError, match="the tables differ in sequences"):
        swap(base, _drive(("a", "c")))
    looser = replace(new, thresholds=tuple(t - 0.05 for t in new.thresholds))
    with pytest.raises(InputError, match="the tables differ in IoU settings"):
        swap(base, looser)  # the same names, other thresholds
    other = PredictionTable.build(ds, [PredictionSet("mid", "rgb", exact)], max_age=3, images=False)
    with pytest.raises(InputError, match="detector 'mid' of the second table is not in the first"):
        swap(base, other)
    lidar = PredictionTable.build(
        ds, [PredictionSet("fast", "lidar", exact)], max_age=3, images=False
    )
    with pytest.raises(InputError, match="detector 'fast' is lidar in the second table"):
        swap(base, lidar)


def test_feature_pilot_own_values_hold_each_detectors_prediction_over_its_decision():
    """own_values: each detector's prediction of a frame held over the frames a decision of
    it covers (cut to the sequence); hindsight-all is 255 x that, recent-all its mean over
    the recent frames whose whole decision ended before the row (the training rows' mean
    where there is none, also on the table's first rows)."""
    mod = _feature_pilot()
    table = _drive(("a", "b"))
    fast, slow = table.detector("fast"), table.detector("slow")
    covered = [0, 0]
    covered[fast], covered[slow] = 1, 3  # fast blocks nothing, slow two frames
    a, b = table.sequence("a").start, table.sequence("b").start
    assert a == 0
    own = mod["own_values"](table, "AP@0.5", covered)
    # AP@0.5: fast (3 px off) hits on every frame; slow's held box, moving 8 px a frame,
    # hits, hits, misses; at the stop it stays exact; the last frame covers itself only
    assert own[a + 2, fast] == pytest.approx(1) and own[a + 2, slow] == pytest.approx(2 / 3)
    assert own[a + 14, slow] == pytest.approx(1) and own[b + 23, slow] == pytest.approx(1)
    table.ap_cache[table.setting("AP@0.5"), slow, a + 22, 1] = 0.0  # its held box misses
    own = mod["own_values"](table, "AP@0.5", covered)
    assert own[a + 22, slow] == pytest.approx(0.5)  # over the last two frames
    hind = mod["own_plane"]("hindsight-all", table, "AP@0.5", covered, np.arange(24))
    assert np.allclose(hind, 255 * own)
    fill_rows = np.arange(a, a + 24)
    fill = own[fill_rows].mean(axis=0)
    rec = mod["own_plane"]("recent-all", table, "AP@0.5", covered, fill_rows, 5)
    # row a + 10: slow's decisions on a+5..a+7 ended before it (moving: 2/3 each), fast's
    # on a+5..a+9
    assert rec[a + 10, slow] == pytest.approx(255 * 2 / 3)
    assert rec[a + 10, fast] == pytest.approx(255)
    assert rec[a + 1, fast] == pytest.approx(255)  # the decision on a ended before a + 1
    for r in (a, a + 1, a + 2, b, b + 1, b + 2):  # slow: none ended yet in its sequence
        assert rec[r, slow] == pytest.approx(255 * fill[slow])
    assert rec[b, fast] == pytest.approx(255 * fill[fast])
    assert rec[a + 20, slow] == pytest.approx(255 * np.mean(own[a + 15 : a + 18, slow]))


def test_fit_probe_extra_columns_reach_the_fit_and_the_policy(tmp_path):
    """fit_probe's ``extra``: columns appended to the features at each key, in the fit and
    in the ProbePolicy it scores validation with; a column that carries each frame's
    outcome (feature_pilot's hindsight-all) lets a probe that sees only the previous
    action choose by it."""
    from edge_buffet.lab.env import BuffetEnv, play
    from edge_buffet.lab.learn import ProbePolicy, design_rows, fit_probe

    mod = _feature_pilot()
    table = _drive(("tr-a", "tr-b", "tr-c", "va-d", "va-e"), max_age=0)
    prof, spec, s = _profile(), "none+prev", "AP@0.5:0.95"

    def env_of(seqs):
        return BuffetEnv(table, prof, None, s, sequences=seqs, observation=spec)

    tr, va = env_of(["tr-a", "tr-b", "tr-c"]), env_of(["va-d", "va-e"])
    covered = [1 + tr.blocked(tr.names.index(n)) for n in table.detector_names]
    cols = mod["own_plane"]("hindsight-all", table, s, covered, np.arange(72))
    seen: list[int] = []

    def extra(keys):
        seen.extend(int(k) for k in keys[:, 0])
        return cols[keys[:, 0]]

    plain, hist0 = fit_probe(tr, va, spec=spec, rounds=2)
    model, hist = fit_probe(tr, va, spec=spec, rounds=2, extra=extra)
    n = len(tr.names)
    assert plain.w.shape[0] == design_rows(spec, n)
    assert model.w.shape[0] == design_rows(spec, n) + (n + 1) * n  # a weight per column
    assert min(seen) < 72 <= max(seen)  # training rows and validation rows
    with_extra = play(va, ProbePolicy(model, va, extra=extra).act)[0]
    assert with_extra == pytest.approx(max(r.val_ap for r in hist))
    assert with_extra > max(r.val_ap for r in hist0) + 0.05


def test_feature_pilot_true_sizes_counts_the_boxes_that_count_by_height():
    """true-sizes: each frame's ground-truth boxes that are not ignore regions, by height
    bin (under 12, 12-24, 24-48, over 48 px) and in all, 16 x the count clipped to 255."""
    from edge_buffet.data.ragged import Ragged

    mod = _feature_pilot()
    table = _drive(("a", "b"))
    sizes = mod["size_counts"](table)
    assert sizes.shape == (48, 5)
    assert (sizes == [0, 0, 16, 0, 16]).all()  # one 30 px box a frame
    gt = table.gt_rows
    xyxy = np.array([[0, 0, 5, 10], [0, 0, 5, 20], [0, 0, 5, 40], [0, 0, 5, 90], [0, 0, 5, 30]])
    fields = {
        "xyxy": np.concatenate([xyxy, gt.fields["xyxy"][1:]]).astype(np.float32),
        "labels": np.zeros(len(gt.fields["labels"]) + 4, np.int64),
        "ignore": np.r_[[False, False, False, False, True], gt.fields["ignore"][1:]],
        "track": np.zeros(len(gt.fields["track"]) + 4, np.int64),
    }
    table.gt_rows = Ragged(np.r_[0, gt.offsets[1:] + 4], fields)
    sizes = mod["size_counts"](table)
    assert (sizes[0] == [16, 16, 16, 16, 64]).all()  # the fifth box is an ignore region
    assert (sizes[1] == [0, 0, 16, 0, 16]).all()
