import itertools
import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from test_env import _profile, toy  # noqa: F401  (fixture)

from edge_buffet.cli import main
from edge_buffet.lab.env import BuffetEnv
from edge_buffet.lab.evaluate import evaluate
from edge_buffet.lab.oracle import oracle, run_policy
from edge_buffet.stream.policies import (
    AlternatingPolicy,
    LightingPolicy,
    RandomPolicy,
    SinglePolicy,
)


def _play(env, actions):
    env.reset()
    total, i, done = 0.0, 0, False
    while not done:
        _, r, done, _, _ = env.step(actions[i])
        total += r
        i += 1
    return total, i


@pytest.mark.parametrize("extrapolation", ["hold", "constant-velocity"])
@pytest.mark.parametrize("accounting", ["paper", "streaming"])
def test_oracle_equals_brute_force(toy, accounting, extrapolation):  # noqa: F811
    table, _, _ = toy
    env = BuffetEnv(
        table,
        _profile(),
        accounting=accounting,
        observation="raster84",
        extrapolation=extrapolation,
    )
    best = -1.0
    for actions in itertools.product([0, 1], repeat=6):
        total, _ = _play(env, list(actions))
        best = max(best, total)
    value, schedule, frames = oracle(env, 0)
    assert frames == 6
    assert value == pytest.approx(best, abs=1e-12)
    assert _play(env, schedule + [0] * 6)[0] == pytest.approx(value, abs=1e-12)


def test_baselines_and_oracle_bound(toy):  # noqa: F811
    table, _, _ = toy
    env = BuffetEnv(table, _profile(), observation="raster84")
    alt = AlternatingPolicy([0, 1])
    assert [alt.act(None) for _ in range(4)] == [0, 1, 0, 1]
    rnd = RandomPolicy([1], seed=3)
    assert {rnd.act(None) for _ in range(10)} == {1}
    light = LightingPolicy(dark=0, bright=1, threshold=100)
    assert (
        light.act(None, {"mean_pixel": 20.0}) == 0 and light.act(None, {"mean_pixel": 180.0}) == 1
    )
    _, counts, _ = run_policy(env, SinglePolicy(0, "fast"))
    assert counts.tolist() == [6, 0]
    value, _, frames = oracle(env, 0)
    for p in (
        SinglePolicy(0, "f"),
        SinglePolicy(1, "s"),
        AlternatingPolicy([0, 1]),
        RandomPolicy([0, 1], 1),
    ):
        assert run_policy(env, p)[0] <= value / frames + 1e-12


def test_evaluate_table_and_cli(toy, tmp_path, capsys):  # noqa: F811
    table, _, _ = toy
    import yaml

    from edge_buffet.core.latency import profile_to_doc

    res = evaluate(table, _profile())
    assert set(res["rows"]) >= {"fast", "slow", "random", "alternating", "oracle (hindsight bound)"}
    for s in table.settings:
        assert res["rows"]["oracle (hindsight bound)"][s] >= res["best_single"][s] - 1e-12
    tpath, ppath = tmp_path / "t.npz", tmp_path / "p.yaml"
    table.save(tpath)
    ppath.write_text(yaml.safe_dump(profile_to_doc(_profile())))
    assert (
        main(
            [
                "evaluate",
                "--table",
                str(tpath),
                "--profile",
                str(ppath),
                "--out",
                str(tmp_path / "res"),
            ]
        )
        == 0
    )
    assert "oracle" in capsys.readouterr().out
    assert (
        (tmp_path / "res" / "results.md")
        .read_text()
        .startswith("Mean per-frame AP (paper accounting, hold extrapolation)")
    )
    assert np.isfinite(
        float((tmp_path / "res" / "results.csv").read_text().splitlines()[1].split(",")[1])
    )
    # the oracle's decisions, each with the frames it covers, tile the sequence exactly
    schedules = json.loads((tmp_path / "res" / "schedules.json").read_text())
    plan = schedules["oracle (AP@0.5:0.95)"]["s"]
    assert [frame for frame, _, _ in plan] == list(np.cumsum([0] + [c for *_, c in plan])[:-1])
    assert sum(c for *_, c in plan) == 6
    assert "schedules" not in json.loads((tmp_path / "res" / "results.json").read_text())
    for name in ("ap.png", "timeline.png"):
        data = (tmp_path / "res" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    assert not (tmp_path / "res" / "usage.png").exists()  # no learned policy, no usage plot


def test_policy_metadata_is_read_into_typed_fields():
    """An exported policy's metadata: checked, then typed (what `run`, `--policy best:` and
    the lost-on-validation warning read)."""
    import json

    import pytest

    from edge_buffet.core.errors import InputError
    from edge_buffet.stream.policies import PolicyMeta, _policy_meta, lost_on_validation

    doc = {
        "actions": ["fast", "slow"],
        "observation": "rgb84",
        "channels": 3,
        "age_scale": 3,
        "val_ap": 0.25,
        "val_singles": {"fast": 0.2, "slow": 0.3},
        "val_sequences": ["s6"],
        "learner": "guided",
        "setting": "AP@0.5",
    }
    meta = _policy_meta(json.dumps(doc), "p.onnx")
    assert meta == PolicyMeta(
        ("fast", "slow"), "rgb84", 3, 3.0, 0.25, {"fast": 0.2, "slow": 0.3}, ("s6",), doc
    )
    assert meta.text("setting", "") == "AP@0.5" and meta.text("accounting", "paper") == "paper"
    assert lost_on_validation(meta) == "slow" == lost_on_validation(doc)
    assert lost_on_validation(_policy_meta(json.dumps({**doc, "val_ap": 0.4}), "p")) is None
    with pytest.raises(
        InputError,
        match=r"p.onnx: malformed edge_buffet_policy metadata: "
        r"val_singles.slow: must be a number, got \"x\"",
    ):
        _policy_meta(json.dumps({**doc, "val_singles": {"slow": "x"}}), "p.onnx")
