"""``export policy --margin`` / ``--safe``: a policy deployed behind its fallback, the best
single detector on its validation sequences, with the margin chosen there; the graph
really adds the margin, the record says what was tried, and ``--safe`` writes the
fallback when no margin beats it."""

import numpy as np
import pytest

pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from cli_helpers import run as cli  # noqa: E402
from test_learn import PROFILE, switching_run  # noqa: E402

from edge_buffet.core.errors import InputError  # noqa: E402
from edge_buffet.lab.env import BuffetEnv, play  # noqa: E402
from edge_buffet.rl.margin import margin_grid, parse_margin  # noqa: E402
from edge_buffet.stream.policies import OnnxPolicy  # noqa: E402

TRAIN, VAL = ["s0", "s1", "s2", "s3", "s4", "s5"], ["s6", "s7"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A guided policy on the switching world (it leaves the fallback, the fast detector,
    in the busy stretches) and its plain float export."""
    return switching_run(tmp_path_factory.mktemp("margin"), TRAIN, VAL)


def _meta(path):
    return OnnxPolicy(path).meta.doc


def _val_env(d, sequences=VAL):
    from edge_buffet.data.table import PredictionTable

    table = PredictionTable.load(d / "w.npz")
    return BuffetEnv(table, PROFILE, observation="raster84", sequences=sequences)


def test_auto_margin_is_the_best_of_its_grid_and_the_graph_plays_it(trained, capsys):
    d = trained
    capsys.readouterr()
    assert cli(f"export policy --run {d}/g --margin auto --out {d}/m.onnx") == 0
    out = capsys.readouterr().out
    meta, plain = _meta(d / "m.onnx"), _meta(d / "float.onnx")
    rec = meta["fallback_margin"]
    fallback = max(plain["val_singles"], key=plain["val_singles"].get)
    assert rec["action"] == fallback and rec["val_sequences"] == VAL
    assert f"behind {fallback} with margin" in out
    tried = dict((d_, ap) for d_, ap in rec["tried"])
    assert tried[0.0] == pytest.approx(plain["val_ap"], abs=1e-9)  # no margin: the record
    assert rec["val_ap_without"] == tried[0.0]
    assert rec["val_ap"] == max(tried.values()) and tried[rec["delta"]] == rec["val_ap"]
    assert meta["val_ap"] == rec["val_ap"] >= plain["val_ap"]
    assert rec["val_ap_fallback"] == pytest.approx(plain["val_singles"][fallback], abs=1e-9)
    assert [t[0] for t in rec["tried"]] == sorted(tried) and len(tried) > 2
    # leave one sequence out: each fold's margin is the best on the other sequence, and
    # the estimate is what those margins score on the sequences left out
    folds = rec["leave_one_out_margins"]
    assert len(folds) == len(VAL) and set(folds) <= set(tried)
    env = _val_env(d)
    per_seq = {}
    for delta in set(folds):
        ap_s = []
        for name in VAL:
            e = _val_env(d, [name])
            ap_s.append(play(e, _margined(d, fallback, delta))[0] * len(e.seqs[0].rows))
        per_seq[delta] = ap_s
    frames = sum(len(s.rows) for s in env.seqs)
    loo = sum(per_seq[delta][i] for i, delta in enumerate(folds)) / frames
    assert rec["val_ap_leave_one_out"] == pytest.approx(loo, abs=1e-9)
    assert rec["val_ap_leave_one_out"] <= rec["val_ap"] + 1e-12
    # the file plays what the record says: same validation AP, same usage
    env = _val_env(d)
    ap, counts, _ = play(env, OnnxPolicy(d / "m.onnx").act)
    assert ap == pytest.approx(rec["val_ap"], abs=1e-12)
    assert dict(zip(meta["actions"], counts.tolist(), strict=True)) == rec["usage"]
    # and its values are the network's plus the margin on the fallback's entry, nothing else
    f = meta["actions"].index(fallback)
    obs, _ = env.reset(options={"sequence": "s6"})
    dq = OnnxPolicy(d / "m.onnx").q_values(obs) - OnnxPolicy(d / "float.onnx").q_values(obs)
    want = np.zeros(len(meta["actions"]))
    want[f] = rec["delta"]
    np.testing.assert_allclose(dq, want, atol=1e-5)
    assert "plus" in meta["values"] and fallback in meta["values"]


def _margined(d, fallback, delta):
    """The float policy with ``delta`` added to ``fallback``'s value, computed here."""
    pol = OnnxPolicy(d / "float.onnx")
    f = pol.actions.index(fallback)

    def act(obs, info=None):
        q = pol.q_values(obs).astype(np.float32)
        q[f] += np.float32(delta)
        return int(np.argmax(q))

    return act


def test_a_huge_margin_is_the_fallback_and_safe_then_writes_it(trained, capsys):
    d = trained
    capsys.readouterr()
    assert cli(f"export policy --run {d}/g --margin 1e6 --out {d}/big.onnx") == 0
    rec = _meta(d / "big.onnx")["fallback_margin"]
    assert rec["chosen"] == "given" and rec["delta"] == 1e6
    assert rec["val_ap"] == pytest.approx(rec["val_ap_fallback"], abs=1e-12)
    assert [k for k, v in rec["usage"].items() if v] == [rec["action"]]
    capsys.readouterr()
    assert cli(f"export policy --run {d}/g --margin 1e6 --safe --out {d}/safe.onnx") == 0
    assert f"always chooses {rec['action']}" in capsys.readouterr().out
    safe = _meta(d / "safe.onnx")
    assert safe["learner"] == "single" and safe["single"] == rec["action"]


def test_margin_errors_are_one_line(trained, capsys):
    d = trained
    for bad in ("-1", "abc", "nan", "inf"):
        with pytest.raises(InputError, match=f"--margin '{bad}': use auto, off or a number"):
            parse_margin(bad)
    capsys.readouterr()
    assert cli(f"export policy --run {d}/g --margin -1 --out {d}/x.onnx") != 0
    err = capsys.readouterr().err.strip()
    assert "--margin '-1'" in err and "\n" not in err
    assert cli(f"export policy --run {d}/float.onnx --margin 2 --out {d}/x.onnx") != 0
    assert "--margin needs the run" in capsys.readouterr().err
    assert not (d / "x.onnx").exists()


def test_margin_grid_is_zero_and_percentiles_of_the_positive_gaps():
    assert margin_grid([]) == [0.0]
    grid = margin_grid([0.0, 1.0, 2.0, 3.0, 4.0, -5.0])
    assert grid[0] == 0.0 and grid == sorted(set(grid))
    assert 1.0 < grid[1] < grid[-1] < 4.0  # 5th..95th percentiles of 1, 2, 3, 4
    assert len(grid) == 20


def test_an_int8_policy_keeps_its_margin(trained, capsys):
    pytest.importorskip("onnxruntime.quantization")
    d = trained
    assert (
        cli(
            f"export policy --run {d}/g --margin auto --quantize int8 --calibration-size 32 "
            f"--out {d}/q.onnx"
        )
        == 0
    )
    meta = _meta(d / "q.onnx")
    assert meta["quantization"] == "int8" and "fallback_margin" in meta
    inits = {i.name for i in onnx.load(str(d / "q.onnx")).graph.initializer}
    assert "fallback_margin" in inits
    assert abs(meta["val_ap"] - meta["fallback_margin"]["val_ap"]) <= 0.002  # the gate's bound
    # the float model the gate compared with is the margined one
    assert meta["reduction"]["val_ap_float"] == pytest.approx(meta["fallback_margin"]["val_ap"])
