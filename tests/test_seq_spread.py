"""examples/synthetic/seq_spread.py: evaluate's schedules replayed per sequence, the policy's
difference to the best single detector and its paired bootstrap over the sequences."""

import json
import runpy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import LatencyProfile, parse_profile, profile_to_doc
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.lab.evaluate import evaluate, write_results

SCRIPT = Path(__file__).parents[1] / "examples" / "synthetic" / "seq_spread.py"
COCO = "AP@0.5:0.95"
SCORE, LABEL = np.array([0.9], np.float32), np.array([0])
#: the table, the schedules (evaluate's and two hand-made), evaluate's results, the folder
World = tuple[PredictionTable, dict[str, Any], dict[str, Any], Path]


def _profile() -> LatencyProfile:
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {"fast": {"samples_ms": [50.0]}, "slow": {"samples_ms": [250.0]}},
        }
    )


def _drives(moving: dict[str, int]) -> PredictionTable:
    """One sequence of 24 frames per entry of ``moving`` (name -> frames the box moves, 8 px
    a frame, before it stands still): 'fast' is 3 px off on every frame (IoU 0.68: AP 0.4
    at AP@0.5:0.95), 'slow' is exact but blocks two frames, its held box stale while the
    box moves (tests/test_regime.py's drive, with a stop that comes sooner or later)."""
    seqs, fast, slow = [], {}, {}
    for name, m in moving.items():
        frames, f_rows, s_rows = [], [], []
        x = 10.0
        for i in range(24):
            x += 8.0 if i < m else 0.0
            box = np.array([[x, 10, x + 30, 40]], np.float32)
            frames.append(Frame(name, i, i / 10, GroundTruth(box, np.array([0]))))
            f_rows.append(Detections(box + np.float32(3), SCORE, LABEL))
            s_rows.append(Detections(box, SCORE, LABEL))
        seqs.append(Sequence(name, 10.0, tuple(frames), 200, 60))
        fast[name], slow[name] = tuple(f_rows), tuple(s_rows)
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet("fast", "rgb", fast), PredictionSet("slow", "rgb", slow)]
    return PredictionTable.build(ds, sets, max_age=3, images=False)


def _always(
    action: int, covers: int, table: PredictionTable, names: list[str]
) -> dict[str, list[list[int]]]:
    """evaluate's schedule rows of one action on every decision, per sequence of ``names``."""
    out = {}
    for q in names:
        n = table.sequence(q).length
        out[q] = [[t, action, min(covers, n - t)] for t in range(0, n, covers)]
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> World:
    """A table (te-a and te-b: the same drive; te-c stops later; tr-d is not evaluated),
    evaluate's results and schedules on the te- sequences, and two hand-made schedules
    (always fast, always slow) added to them."""
    tmp = tmp_path_factory.mktemp("spread")
    table = _drives({"te-a": 6, "te-b": 6, "te-c": 21, "tr-d": 12})
    table.save(tmp / "t.npz")
    test = ["te-a", "te-b", "te-c"]
    res = evaluate(table, _profile(), sequences=test)
    write_results(res, tmp / "res")
    schedules = json.loads((tmp / "res" / "schedules.json").read_text())
    schedules[f"always fast ({COCO})"] = _always(0, 1, table, test)
    schedules[f"always slow ({COCO})"] = _always(1, 3, table, test)
    (tmp / "res" / "schedules.json").write_text(json.dumps(schedules))
    (tmp / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile())))
    return table, schedules, res, tmp


def _spread(world: World, label: str, **kw: Any) -> dict[str, Any]:
    table, schedules, _, _ = world
    mod = runpy.run_path(str(SCRIPT))
    return mod["spread"](table, _profile(), ["fast", "slow"], schedules, label, **kw)


def test_a_schedule_of_one_detector_scores_as_that_detector_per_sequence(world: World) -> None:
    got = _spread(world, f"always slow ({COCO})")
    assert got["sequences"] == ["te-a", "te-b", "te-c"]
    assert got["frames"] == [24.0, 24.0, 24.0]
    assert got["policy"] == got["singles"]["slow"]  # exactly: the same credits
    assert got["singles"]["fast"] == pytest.approx([0.4, 0.4, 0.4])  # 3 px off: 4 of 10 IoUs
    # the slow detector's box is exact on its decision frames and, once the box stands,
    # held: 18 of 24 frames on te-a and te-b, 8 on te-c (a decision every 3 frames while
    # the box moves for 21)
    assert got["singles"]["slow"] == pytest.approx([18 / 24, 18 / 24, 8 / 24])
    fast = _spread(world, f"always fast ({COCO})")
    assert fast["policy"] == fast["singles"]["fast"]
    _, _, res, _ = world
    for name in ("fast", "slow"):  # evaluate's figures, as evaluate scores the singles
        assert got["mean"][f"single {name}"] == pytest.approx(res["rows"][name][COCO], abs=1e-12)
    assert got["mean"]["oracle"] == pytest.approx(res["rows"]["oracle (hindsight bound)"][COCO])


def test_the_difference_to_the_best_single_and_its_bootstrap(world: World) -> None:
    got = _spread(world, f"always slow ({COCO})", draws=2000, seed=3)
    slow, fast = np.array(got["singles"]["slow"]), np.array(got["singles"]["fast"])
    best = "slow" if slow.mean() > fast.mean() else "fast"
    assert got["best_single"] == best == "slow"  # (0.75 + 0.75 + 0.33) / 3 > 0.4
    assert got["diff"] == 0 and got["wins"] == 0 and got["ties"] == 3
    # always fast against the best single (slow): 0.4 - slow per sequence, which varies
    fast_res = _spread(world, f"always fast ({COCO})", draws=2000, seed=3)
    diff = float(np.mean(fast - slow))
    assert fast_res["diff"] == pytest.approx(diff)
    lo, hi = fast_res["bootstrap"]["diff"]
    assert lo < diff < hi  # the sequences differ: a real interval around the observed
    assert fast_res["wins"] == 1  # te-c, which stops late
    assert 0 < fast_res["bootstrap"]["above_zero"] < 1
    # te-a and te-b are the same drive: every draw is the same difference
    same = _spread(world, f"always fast ({COCO})", sequences=["te-a", "te-b"], seed=3)
    d = float(fast[0] - slow[0])
    assert same["diff"] == pytest.approx(d) and d < 0
    assert same["bootstrap"]["diff"] == pytest.approx([d, d])
    assert same["bootstrap"]["above_zero"] == 0
    # the oracle's own schedule closes the whole gap, in every draw
    orc = _spread(world, f"oracle ({COCO})", draws=500)
    assert orc["share"] == pytest.approx(1) and orc["bootstrap"]["share"] == pytest.approx([1, 1])
    assert orc["policy"] == orc["oracle"] and orc["diff"] > 0


def test_main_prints_the_table_and_checks_it_against_results_json(
    world: World, capsys: pytest.CaptureFixture[str]
) -> None:
    _, _, _, tmp = world
    main = runpy.run_path(str(SCRIPT))["main"]
    args = ["--table", str(tmp / "t.npz"), "--schedules", str(tmp / "res" / "schedules.json")]
    args += ["--profile", str(tmp / "p.yaml"), "--draws", "500"]
    assert main([*args, "--policy", f"always slow ({COCO})", "--policy", "oracle (AP@0.7)"]) == 0
    out = capsys.readouterr().out
    # the hand-made schedule has no row of its own in results.json, the oracle has
    assert "check: 3 means over frames match" in out  # the singles and the oracle
    assert f"results.json has no row for 'always slow ({COCO})'" in out
    assert "check: 4 means over frames match" in out  # also the oracle's own schedule
    assert "the policy beats slow on 0 of 3 sequences (3 tied)" in out
    assert "warning" not in out
    # te-c: frames, policy, fast, slow, oracle, policy - best single (slow), per table
    assert [line.split() for line in out.splitlines() if line.startswith("te-c")] == [
        ["te-c", "24", "0.333", "0.400", "0.333", "0.442", "+0.000"],
        ["te-c", "24", "0.333", "0.000", "0.333", "0.333", "+0.000"],  # AP@0.7: no gap
    ]
    # a subset of the sequences: its own best single, nothing to check against
    assert main([*args, "--policy", f"always fast ({COCO})", "--sequences", "te-a,te-b"]) == 0
    out = capsys.readouterr().out
    assert "no check against" in out and "check: " not in out
    assert "policy - best single 90 % in [-0.3500, -0.3500], above 0 in 0.0 % of draws" in out
    with pytest.raises(InputError, match=r"no policy 'nope \(AP@0.7\)'.*oracle \(AP@0.7\)"):
        main([*args, "--policy", "nope (AP@0.7)"])
    # the buffet the other way round: slow's covers do not fit what fast blocks
    with pytest.raises(InputError, match="does not replay here"):
        main([*args, "--policy", f"always slow ({COCO})", "--detectors", "slow,fast"])


def test_a_sequence_the_table_lacks_is_named(world: World, tmp_path: Path) -> None:
    _, schedules, _, tmp = world
    bad = dict(schedules)
    bad[f"always fast ({COCO})"] = {**schedules[f"always fast ({COCO})"], "zz-9": [[0, 0, 1]]}
    path = tmp_path / "schedules.json"
    path.write_text(json.dumps(bad))
    main = runpy.run_path(str(SCRIPT))["main"]
    args = ["--table", str(tmp / "t.npz"), "--schedules", str(path), "--profile"]
    with pytest.raises(InputError, match=r"schedules.json: .*has sequence 'zz-9', which the table"):
        main([*args, str(tmp / "p.yaml"), "--policy", f"always fast ({COCO})"])
