import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from edge_buffet.cli import main
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import (
    LatencyModel,
    blocked_frames,
    load_profile,
    parse_profile,
    profile_to_doc,
    save_profile,
)
from edge_buffet.detectors.portfolio import parse_portfolio

REPO = Path(__file__).resolve().parents[1]
XAVIER = REPO / "profiles" / "jetson-agx-xavier.yaml"


@pytest.mark.parametrize(
    ("latency", "fps", "k"),
    [
        (0.0, 10, 0),
        (50.0, 10, 0),
        (100.0, 10, 0),  # exactly one period: the result is there for the next frame
        (100.001, 10, 1),
        (200.0, 10, 1),
        (340.0, 10, 3),  # the paper's ResNet-50-FPN on the Xavier
        (400.0, 10, 3),
        (400.01, 10, 4),
        (1000 / 15, 15, 0),  # 1.0000000000000002 periods in floating point
        (1000 / 15 * 2, 15, 1),
        (66.7, 30, 2),
        (340.0, 30, 10),
        (33.0, 30, 0),
        (1000.0, 1, 0),
    ],
)
def test_blocked_frames_golden(latency, fps, k):
    assert blocked_frames(latency, fps) == k


@pytest.mark.parametrize(
    ("latency", "fps"), [(-1.0, 10), (math.nan, 10), (math.inf, 10), (10.0, 0), (10.0, -5)]
)
def test_blocked_frames_rejects_bad_values(latency, fps):
    with pytest.raises(InputError):
        blocked_frames(latency, fps)


def test_xavier_reproduces_paper_table_2():
    p = load_profile("jetson-agx-xavier")
    assert LatencyModel(p, 10).table() == {
        "fbnet-lidar": 0,
        "fbnet-rgb": 0,
        "resnet50-fpn-lidar": 3,
        "resnet50-fpn-rgb": 3,
    }
    assert p.timing("resnet50-fpn-rgb").summary.mean == 340.0
    assert "mean" not in p.timing("resnet50-fpn-rgb").assumed  # the paper's number
    assert "mean" in p.timing("fbnet-rgb").assumed
    # what changes at higher frame rates
    assert LatencyModel(p, 15).table() == {
        "fbnet-lidar": 1,
        "fbnet-rgb": 1,
        "resnet50-fpn-lidar": 5,
        "resnet50-fpn-rgb": 5,
    }
    assert LatencyModel(p, 30).table()["resnet50-fpn-rgb"] == 11
    assert LatencyModel(p, 10, "mean").table() == LatencyModel(p, 10).table()


def test_policy_time_is_counted():
    p = load_profile(XAVIER)
    with_policy = LatencyModel(p, 10, "mean").latency_ms("fbnet-rgb")
    without = LatencyModel(p, 10, "mean", include_policy=False).latency_ms("fbnet-rgb")
    assert with_policy == pytest.approx(without + 2.0)
    assert load_profile("titan-x").blocked_frames("resnet50-fpn-rgb", 10) == 0


def test_profile_show_cli(capsys):
    assert main(["profile", "show", "jetson-agx-xavier", "--fps", "10"]) == 0
    out = capsys.readouterr().out
    rows = {
        line.split()[0]: line.split()
        for line in out.splitlines()
        if line.startswith(("fbnet", "resnet"))
    }
    header = next(ln for ln in out.splitlines() if ln.startswith("detector"))
    k_col = header.split().index("k@10fps")
    assert {name: int(r[k_col]) for name, r in rows.items()} == {
        "fbnet-lidar": 0,
        "fbnet-rgb": 0,
        "resnet50-fpn-lidar": 3,
        "resnet50-fpn-rgb": 3,
    }
    assert "assumed" in out
    assert main(["profile", "show", str(XAVIER), "--json", "--fps", "10,30"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert {r["detector"]: r["blocked_frames"]["30"] for r in doc["rows"]}["resnet50-fpn-rgb"] == 11
    assert main(["profile", "show", "jetson"]) == 2
    assert "did you mean 'jetson-agx-xavier'" in capsys.readouterr().err


def _doc(**detector):
    return {
        "schema": "edge-buffet-profile/1",
        "device": {"name": "d", "provenance": {"type": "recorded", "source": "test"}},
        "detectors": {"a": detector or {"summary": {"mean": 10.0, "std": 1.0}}},
    }


def test_sampled_mode_reproducible_and_follows_samples():
    samples = [10.0, 10.0, 10.0, 250.0]  # one slow run in four
    p = parse_profile(_doc(samples_ms=samples))
    a = [LatencyModel(p, 10, "sampled", seed=7).latency_ms("a") for _ in range(3)]
    m1, m2 = LatencyModel(p, 10, "sampled", seed=7), LatencyModel(p, 10, "sampled", seed=7)
    draws1 = [m1.latency_ms("a") for _ in range(4000)]
    draws2 = [m2.latency_ms("a") for _ in range(4000)]
    assert draws1 == draws2 and len(set(a)) == 1
    assert set(draws1) <= set(samples)
    assert np.mean(np.array(draws1) == 250.0) == pytest.approx(0.25, abs=0.03)
    ks = [m1.blocked_frames("a") for _ in range(2000)]
    assert set(ks) == {0, 2} and np.mean(np.array(ks) == 2) == pytest.approx(0.25, abs=0.03)


def test_sampled_mode_lognormal_from_summary():
    p = parse_profile(_doc(summary={"mean": 100.0, "std": 20.0}))
    m = LatencyModel(p, 10, "sampled", seed=3)
    draws = np.array([m.latency_ms("a") for _ in range(20000)])
    assert draws.mean() == pytest.approx(100.0, rel=0.02)
    assert draws.std() == pytest.approx(20.0, rel=0.05)
    t = p.timing("a")
    assert np.quantile(draws, 0.99) == pytest.approx(t.summary.p99, rel=0.03)
    assert set(t.assumed) >= {"p99", "min", "max"}  # derived, so marked assumed


def test_quantile_from_samples():
    p = parse_profile(_doc(samples_ms=list(np.arange(1.0, 101.0))))
    assert LatencyModel(p, 10, quantile=0.5).latency_ms("a") == pytest.approx(50.5)
    assert p.timing("a").summary.n == 100 and p.timing("a").summary.max == 100.0


def test_round_trip(tmp_path):
    p = load_profile(XAVIER)
    save_profile(p, tmp_path / "x.yaml")
    q = load_profile(tmp_path / "x.yaml")
    assert q.device == p.device and dict(q.detectors) == dict(p.detectors) and q.policy == p.policy
    assert profile_to_doc(q) == profile_to_doc(p)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (
            lambda d: d["detectors"]["a"].update(sumary={}),
            r"unknown key 'sumary' \(did you mean 'summary'\?\)",
        ),
        (
            lambda d: d["detectors"]["a"]["summary"].update(mean=-3.0),
            r"detectors.a.summary.mean: must be >= 0 ms",
        ),
        (lambda d: d["detectors"]["a"]["summary"].update(mean=float("nan")), r"must be finite"),
        (
            lambda d: d["detectors"]["a"]["summary"].update(p99=float("inf")),
            r"summary.p99: must be finite",
        ),
        (lambda d: d["detectors"]["a"]["summary"].pop("mean"), r"missing key 'mean'"),
        (
            lambda d: d["detectors"]["a"].update(samples_ms=[1.0, -2.0]),
            r"samples_ms\[1\]: must be >= 0",
        ),
        (lambda d: d["detectors"]["a"].update(samples_ms=[]), r"non-empty list"),
        (
            lambda d: d["detectors"]["a"]["summary"].update(p50=50.0, p99=20.0),
            r"min <= p50 <= p90 <= p99 <= max",
        ),
        (
            lambda d: d["detectors"]["a"].update(input_size=[480]),
            r"input_size: must be \[height, width\]",
        ),
        (
            lambda d: d["detectors"]["a"].update(extra={"power_w": "high"}),
            r"extra.power_w: must be a finite number",
        ),
        (lambda d: d["device"].pop("name"), r"device: missing key 'name'"),
        (lambda d: d["device"]["provenance"].update(type="recordd"), r"did you mean 'recorded'"),
        (lambda d: d.update(schema="other/2"), r"schema: expected"),
        (lambda d: d.update(detectors={}), r"non-empty mapping"),
        (lambda d: d.update(devices={}), r"unknown key 'devices' \(did you mean 'device'\?\)"),
        (
            lambda d: d["detectors"].update(b={"provider": "cpu"}),
            r"detectors.b: needs samples_ms or a summary",
        ),
    ],
)
def test_validation_errors(tmp_path, mutate, message):
    doc = _doc()
    mutate(doc)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError, match=message) as exc:
        load_profile(path)
    assert str(exc.value).startswith(str(path)) and "\n" not in str(exc.value)


def test_yaml_errors_and_missing(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("device:\n  name: [unclosed\n")
    with pytest.raises(InputError, match=r"broken.yaml:\d+: not valid YAML"):
        load_profile(path)
    with pytest.raises(InputError, match="profile file not found"):
        load_profile(tmp_path / "none.yaml")
    path.write_text("!!python/object/apply:os.system ['echo hi']\n")
    with pytest.raises(InputError, match="not valid YAML"):
        load_profile(path)  # safe_load refuses to construct Python objects


def test_unknown_mode_and_detector():
    p = load_profile(XAVIER)
    with pytest.raises(
        InputError, match=r"unknown latency mode 'quantil' \(did you mean 'quantile'\?\)"
    ):
        LatencyModel(p, 10, "quantil")
    with pytest.raises(
        InputError, match=r"no timing for detector 'fbnet-rbg' \(did you mean 'fbnet-rgb'\?\)"
    ):
        p.timing("fbnet-rbg")


def test_portfolio_must_match_profile(tmp_path):
    doc = {
        "detectors": [
            {"name": "fbnet-rgb", "modality": "rgb", "kind": "recorded"},
            {"name": "resnet50-rgb", "modality": "rgb", "kind": "recorded"},
        ]
    }
    portfolio = parse_portfolio(doc, tmp_path / "p.yaml")
    with pytest.raises(
        InputError,
        match=r"'resnet50-rgb' has no timing in profile jetson-agx-xavier \(did you mean 'resnet50-fpn-rgb'\?\)",
    ):
        portfolio.check_profile(load_profile(XAVIER))
