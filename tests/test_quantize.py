"""``export policy --quantize int8`` / ``--precision fp16``: the gate on validation (argmax
agreement recomputed here), the metadata, a failed gate leaving nothing, and ``calibrate``
timing float and int8 side by side."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime.quantization")
onnx = pytest.importorskip("onnx")

from cli_helpers import run as cli  # noqa: E402
from test_learn import PROFILE, switching_run  # noqa: E402

from edge_buffet.core.fileio import temps_of  # noqa: E402
from edge_buffet.lab.env import BuffetEnv, play  # noqa: E402
from edge_buffet.rl import quantize  # noqa: E402
from edge_buffet.stream.policies import OnnxPolicy  # noqa: E402

TRAIN, VAL = ["s0", "s1", "s2", "s3", "s4", "s5"], ["s6", "s7"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A guided policy on the switching world (trained through the command line, as a user
    would) and its float export."""
    return switching_run(tmp_path_factory.mktemp("quantize"), TRAIN, VAL)


def _meta(path):
    return json.loads(
        next(e.value for e in onnx.load(str(path)).metadata_props if e.key == "edge_buffet_policy")
    )


def _val_env(d):
    from edge_buffet.data.table import PredictionTable

    return BuffetEnv(
        PredictionTable.load(d / "w.npz"), PROFILE, observation="raster84", sequences=VAL
    )


def test_int8_export_agrees_with_float_and_records_it(trained, capsys):
    d = trained
    capsys.readouterr()
    assert (
        cli(f"export policy --run {d}/g --quantize int8 --calibration-size 64 --out {d}/q.onnx")
        == 0
    )
    out = capsys.readouterr().out
    assert "int8, calibrated on 64 observations of s0, s1, s2, s3, s4, s5" in out
    meta = _meta(d / "q.onnx")
    red = meta["reduction"]
    assert meta["quantization"] == "int8" and meta["precision"] == "fp32"
    assert meta["provider"] == "any" and "QDQ" in red["format"]
    cal = red["calibration"]
    assert cal["observations"] == 64 and cal["sequences"] == TRAIN and cal["seed"] == 0
    assert not set(cal["sequences"]) & set(meta["val_sequences"])  # never the validation ones
    assert red["argmax_agreement"] >= 0.99 and abs(red["val_ap"] - red["val_ap_float"]) <= 0.002
    graph_ops = {n.op_type for n in onnx.load(str(d / "q.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= graph_ops
    # recompute the agreement: the float policy played over the validation sequences, and
    # on every observation it met, the int8 model's argmax
    env = _val_env(d)
    flt, small = (
        OnnxPolicy(d / "float.onnx", ["fast", "slow"]),
        OnnxPolicy(d / "q.onnx", ["fast", "slow"]),
    )
    keys = []

    def act(obs, info):
        keys.append(env.key())
        return flt.act(obs)

    ap_float = play(env, act)[0]
    same = [flt.act(env.observe(k)) == small.act(env.observe(k)) for k in keys]
    assert len(keys) == red["validation_observations"]
    assert np.mean(same) == pytest.approx(red["argmax_agreement"]) and np.mean(same) >= 0.99
    # the quantized model loads in the runtime's policy and plays: its AP is the recorded one
    assert ap_float == pytest.approx(red["val_ap_float"])
    assert play(env, small.act)[0] == pytest.approx(meta["val_ap"])
    assert meta["val_ap"] == pytest.approx(red["val_ap"])
    # an exported float policy can be reduced too, given the table and profile it lacks
    assert cli(f"export policy --run {d}/float.onnx --quantize int8 --out {d}/q2.onnx") == 2
    assert "give --table and --profile" in capsys.readouterr().err
    assert (
        cli(
            f"export policy --run {d}/float.onnx --quantize int8 --calibration-size 64 "
            f"--table {d}/w.npz --profile {d}/toy.yaml --out {d}/q2.onnx"
        )
        == 0
    )
    assert _meta(d / "q2.onnx")["reduction"]["argmax_agreement"] == red["argmax_agreement"]
    assert cli(f"export policy --run {d}/q2.onnx --quantize int8 --out {d}/q3.onnx") == 2
    assert "int8/fp32 policy already" in capsys.readouterr().err


def test_a_failed_gate_leaves_no_file(trained, capsys, monkeypatch):
    """A reduced model that disagrees (here: its Q values negated) is refused in one line
    with both figures, and neither --out nor a temporary file is left."""
    from onnx import helper

    d = trained

    def flipped(src, dst, observations):
        m = onnx.load(str(src))
        name = m.graph.output[0].name
        for node in m.graph.node:
            node.output[:] = ["q_raw" if o == name else o for o in node.output]
        m.graph.node.append(helper.make_node("Neg", ["q_raw"], [name]))
        onnx.save(m, str(dst))

    monkeypatch.setattr(quantize, "quantize_int8", flipped)
    capsys.readouterr()
    assert cli(f"export policy --run {d}/g --quantize int8 --out {d}/bad.onnx") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fails the gate: argmax agrees with float on" in err
    assert "validation AP" in err and "vs float" in err and "bad.onnx was not written" in err
    assert not (d / "bad.onnx").exists() and temps_of(d / "bad.onnx") == []
    # the thresholds are options: a gate that asks nothing passes the same model
    assert (
        cli(
            f"export policy --run {d}/g --quantize int8 --min-agreement 0 --max-ap-change 1 "
            f"--out {d}/bad.onnx"
        )
        == 0
    )
    assert _meta(d / "bad.onnx")["reduction"]["argmax_agreement"] < 0.99


def test_fp16_export_records_its_provider(trained):
    d = trained
    pytest.importorskip("onnxruntime.transformers.float16")
    assert cli(f"export policy --run {d}/g --precision fp16 --out {d}/h.onnx") == 0
    meta = _meta(d / "h.onnx")
    assert meta["precision"] == "fp16" and meta["quantization"] == "none"
    assert meta["provider"] == "gpu" and "GPU" in meta["reduction"]["format"]
    assert meta["reduction"]["calibration"] is None
    assert meta["reduction"]["argmax_agreement"] >= 0.99
    weights = onnx.load(str(d / "h.onnx")).graph.initializer
    assert any(w.data_type == onnx.TensorProto.FLOAT16 for w in weights)
    policy = OnnxPolicy(d / "h.onnx", ["fast", "slow"])
    obs, _ = _val_env(d).reset()
    assert policy.q_values(obs).shape == (2,)
    # run by `edge-buffet run` on the CPU, it says it was made for a GPU; an fp32 one does not
    from edge_buffet.stream.runner import make_policy

    note = make_policy(str(d / "h.onnx"), ["fast", "slow"], providers=("cpu",)).note
    assert note is not None and "for GPU providers and runs on the CPU" in note
    assert "GPU" not in (make_policy(str(d / "float.onnx"), ["fast", "slow"]).note or "")


def test_quantize_and_fp16_together_are_refused(trained, capsys):
    d = trained
    capsys.readouterr()
    assert (
        cli(f"export policy --run {d}/g --quantize int8 --precision fp16 --out {d}/both.onnx") == 2
    )
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "exclude each other" in err
    assert not (d / "both.onnx").exists()
    assert cli(f"export policy --run {d}/float.onnx --out {d}/again.onnx") == 2
    assert "is an exported policy already" in capsys.readouterr().err


def test_calibrate_times_float_and_int8_side_by_side(trained, capsys):
    from onnx_models import cheap_image_model

    d = trained
    if not (d / "q.onnx").exists():
        assert (
            cli(f"export policy --run {d}/g --quantize int8 --calibration-size 64 --out {d}/q.onnx")
            == 0
        )
    model = cheap_image_model(d / "cheap.onnx")
    capsys.readouterr()
    code = cli(
        f"calibrate --model cheap={model} --policy {d}/float.onnx --policy {d}/q.onnx "
        f"--runs 5 --warmup 1 --out {d}/p.yaml --quiet"
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "side by side (same observations, interleaved" in out
    rows = [line.split() for line in out.splitlines() if line.startswith(("float.onnx", "q.onnx"))]
    assert [r[0] for r in rows] == ["float.onnx", "q.onnx"] and float(rows[0][5]) == 1.0
    assert all(r[4] == "5" for r in rows)
    from edge_buffet.core.latency import load_profile

    assert load_profile(d / "p.yaml").policy is not None  # the first is the profile's policy
