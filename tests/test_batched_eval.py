"""Lock-step (batched) play of an ONNX policy equals one decision at a time, bit for bit."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from onnx_models import fake_policy
from test_env import _profile

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import load_profile
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.lab.build import build_from_kitti
from edge_buffet.lab.env import BuffetEnv, play, play_batched
from edge_buffet.lab.evaluate import evaluate
from edge_buffet.lab.oracle import run_policy
from edge_buffet.stream.policies import OnnxPolicy

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
KITTI_POLICIES = Path(__file__).parents[1] / "examples" / "kitti"
LENGTHS = (23, 7, 40, 1, 16)
BUFFET = ("slow", "fast")  # the policies' action order


@pytest.fixture(scope="module")
def table():
    """Five sequences of different lengths (one of a single frame), two moving boxes each;
    'fast' is sloppy, its score drifting, 'slow' is exact."""
    rng = np.random.default_rng(3)
    seqs, fast, slow = [], {}, {}
    for q, n in enumerate(LENGTHS):
        name, frames, f_preds, s_preds = f"s{q}", [], [], []
        for i in range(n):
            box = np.array([[5 + 3 * i, 8, 30 + 3 * i, 40], [60, 10 + i, 90, 30 + i]], np.float32)
            frames.append(Frame(name, i, i / 10, GroundTruth(box, [0, 0])))
            noise = rng.normal(0, 4, box.shape).astype(np.float32)
            score = float(np.clip(0.5 + 0.5 * np.sin(i / 3 + q), 0.05, 1.0))
            f_preds.append(Detections(box + noise, [score, 0.4], [0, 0]))
            s_preds.append(Detections(box, [0.9, 0.9], [0, 0]))
        seqs.append(Sequence(name, 10.0, tuple(frames), 128, 64))
        fast[name], slow[name] = tuple(f_preds), tuple(s_preds)
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet("fast", "rgb", fast), PredictionSet("slow", "rgb", slow)]
    return PredictionTable.build(ds, sets, max_age=3, images=False)


@pytest.fixture(scope="module")
def switching(tmp_path_factory):
    """A policy on raster84 (buffet slow, fast) that picks 'fast' while the latest
    prediction's box scores are high (mean of the class plane over 20) and 'slow'
    otherwise; its graph has a batch dimension of 1."""
    path = tmp_path_factory.mktemp("pol") / "switch.onnx"
    return fake_policy(path, list(BUFFET), "raster84", channels=2, threshold=20.0)


def _same(env, policy):
    """Sequential and lock-step play of ``policy`` on ``env``: equal in every output."""
    seq_frames = np.full(env.table.num_frames, np.nan)
    bat_frames = np.full(env.table.num_frames, np.nan)
    seq = play(env, policy.act, policy.reset, seq_frames)
    bat = run_policy(env, policy, bat_frames)
    assert bat[0] == seq[0]  # the same float: summed in the same order
    assert bat[1].tolist() == seq[1].tolist()
    assert bat[2] == seq[2]
    assert np.array_equal(bat_frames, seq_frames, equal_nan=True)
    return seq


@pytest.mark.parametrize(
    ("accounting", "extrapolation"),
    [("paper", "hold"), ("streaming", "hold"), ("paper", "constant-velocity")],
)
def test_lock_step_equals_sequential_on_sequences_of_different_lengths(
    table, switching, accounting, extrapolation
):
    profile = _profile(fast_ms=50.0, slow_ms=250.0)  # slow blocks 2 frames at 10 Hz
    env = BuffetEnv(
        table,
        profile,
        BUFFET,
        observation="raster84",
        accounting=accounting,
        extrapolation=extrapolation,
    )
    pol = OnnxPolicy(switching, env.names)
    calls = []
    batch = pol.act_batch
    pol.act_batch = lambda obs, infos: calls.append(len(obs)) or batch(obs, infos)
    ap, counts, schedules = _same(env, pol)
    assert [len(s) > 0 for s in schedules] == [True] * len(LENGTHS)
    assert counts.min() > 0  # the policy switches: both detectors are used
    assert any(0 in s and 1 in s for s in schedules)
    assert 0.0 < ap < 1.0
    assert calls[0] == len(LENGTHS) and max(calls) == len(LENGTHS)
    assert len(calls) == max(len(s) for s in schedules)  # one call a step, all in lock-step
    assert sum(calls) == sum(len(s) for s in schedules)
    assert pol._batch  # one forward per step (the model's batch dimension was freed)


def _graph_without_a_batch(path, collapse):
    """A policy graph of batch dimension 1 that always values 'slow' above 'fast' and cannot
    run a batch row by row: it collapses the batch (q = const + 0 * mean of everything), or
    reshapes the observation's mean to (1, 1), which fails for a batch of more."""
    x = helper.make_tensor_value_info("observation", TensorProto.UINT8, [1, 2, 84, 84])
    y = helper.make_tensor_value_info("q", TensorProto.FLOAT, [1, 2])
    mean = (
        [helper.make_node("ReduceMean", ["f"], ["m"], keepdims=0)]
        if collapse
        else [
            helper.make_node("ReduceMean", ["f"], ["m1"], keepdims=0, axes=[1, 2, 3]),
            helper.make_node("Reshape", ["m1", "one"], ["m"]),
        ]
    )
    nodes = [
        helper.make_node("Cast", ["observation"], ["f"], to=TensorProto.FLOAT),
        *mean,
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["const", "m0"], ["q"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([[0.0, 1.0]], np.float32), "const"),
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
        numpy_helper.from_array(np.array([1, 1], np.int64), "one"),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "const", [x], [y], initializer=inits),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    model.ir_version = 8
    entry = model.metadata_props.add()
    doc = {"actions": ["fast", "slow"], "observation": "raster84", "channels": 2}
    entry.key, entry.value = "edge_buffet_policy", json.dumps(doc)
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize("collapse", [True, False], ids=["collapses", "fails"])
def test_a_model_without_a_batch_falls_back_to_one_forward_each(table, tmp_path, collapse):
    """Detected on the first batch and played one forward a row: the sequential result."""
    path = _graph_without_a_batch(tmp_path / "const.onnx", collapse)
    env = BuffetEnv(table, _profile(), observation="raster84")
    pol = OnnxPolicy(path, env.names)
    _, counts, schedules = _same(env, pol)
    assert pol._batch is False
    assert counts.tolist() == [0, sum(len(s) for s in schedules)] and len(schedules) == 5


def test_near_ties_are_decided_by_the_one_row_forward(switching):
    """Rows whose two best values are within TIE_TOL are decided by act() itself."""
    pol = OnnxPolicy(switching, BUFFET)
    tie = np.zeros((2, 84, 84), np.uint8)
    tie[0, :42] = 40  # channel-0 mean 20.0 == the threshold: Q = [20, 20], a tie
    dark, bright = np.zeros_like(tie), np.full_like(tie, 200)
    asked = []
    act = pol.act
    pol.act = lambda o, info=None: asked.append(o) or act(o, info)
    assert pol.act_batch([dark, tie, bright, tie]) == [0, act(tie), 1, act(tie)]
    assert len(asked) == 2 and all(a is tie for a in asked)
    np.testing.assert_array_equal(pol.q_batch([dark, tie]), [[40.0, 0.0], [20.0, 20.0]])


def test_sampled_latencies_play_sequentially(table, switching):
    """Sampled latencies draw from the env's generator in play()'s order: run_policy keeps
    them sequential (same seed, same result) and play_batched refuses them."""
    profile = _profile()
    results = []
    for _ in range(2):
        env = BuffetEnv(table, profile, BUFFET, observation="raster84", latency_mode="sampled")
        env.reset(seed=5)
        results.append(run_policy(env, OnnxPolicy(switching, env.names)))
    assert results[0][0] == results[1][0] and results[0][2] == results[1][2]
    with pytest.raises(InputError, match="lock-step play needs fixed latencies"):
        play_batched(env, OnnxPolicy(switching, env.names).act_batch)


@pytest.fixture(scope="module")
def kitti():
    return build_from_kitti(KITTI, max_age=4)  # sequences 0001 (447 frames) and 0003 (144)


@pytest.mark.parametrize("name", ["policy-coco.onnx", "policy-0.5.onnx"])
def test_shipped_kitti_policies_lock_step_equals_sequential(kitti, name):
    """The shipped Q-networks (batch dimension 1 in the file) on the bundled KITTI subset:
    the batched forward is used and every decision, credit and total is play()'s."""
    pol = OnnxPolicy(KITTI_POLICIES / name, kitti.detector_names)
    env = BuffetEnv(
        kitti,
        load_profile("kitti-buffet"),
        setting=pol.meta.text("setting", ""),
        observation=pol.observation,
    )
    ap, counts, schedules = _same(env, pol)
    assert pol._batch and pol._batch is not pol.session  # a second, batch-free session
    assert len(schedules) == 2 and sum(len(s) for s in schedules) == counts.sum() > 200
    assert 0.3 < ap < 1.0 and counts.min() > 0  # both detectors are picked


def test_evaluate_with_lock_step_equals_evaluate_one_decision_at_a_time(kitti, monkeypatch):
    """`evaluate` of the shipped policies: the same document either way."""
    policies = [KITTI_POLICIES / "policy-coco.onnx", KITTI_POLICIES / "policy-0.5.onnx"]
    profile = load_profile("kitti-buffet")
    batched = evaluate(kitti, profile, policies=policies)
    monkeypatch.delattr(OnnxPolicy, "act_batch")
    sequential = evaluate(kitti, profile, policies=policies)
    assert json.dumps(batched, sort_keys=True) == json.dumps(sequential, sort_keys=True)
    assert len(batched["learned"]) == 2
    for row in batched["learned"].values():
        assert 0.3 < row["ap"] < 1.0 and min(row["usage"].values()) > 0
