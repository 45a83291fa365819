"""Learning from the whole table: exact policy evaluation, policy iteration, the probe,
validation splits and safe deployment (issue 14)."""

import itertools

import numpy as np
import pytest

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import parse_profile
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence
from edge_buffet.lab.env import BuffetEnv, play
from edge_buffet.lab.learn import (
    ProbePolicy,
    action_values,
    fit_probe,
    probe_spec,
    split_sequences,
    weighted_ce,
)
from edge_buffet.lab.oracle import oracle, q_sweep
from edge_buffet.lab.oracle import states as states_of
from edge_buffet.stream.policies import lost_on_validation

PROFILE = parse_profile(
    {
        "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
        "detectors": {"fast": {"samples_ms": [50.0]}, "slow": {"samples_ms": [250.0]}},
    }
)


def _world(n_seqs: int = 10, length: int = 60, seed: int = 0) -> PredictionTable:
    """Drives of easy and busy stretches (10-20 frames each). Easy: one box moving 2 px a
    frame, both detectors exact. Busy: four boxes; 'fast' finds one of them and adds five
    false alarms, 'slow' (blocks 2 frames) finds all four. What a policy can see is the
    latest prediction's box count: six in a busy stretch after 'fast', one in an easy one.
    Always-fast loses the busy stretches, always-slow pays for its held boxes in the easy
    ones: switching on the box count beats both."""
    rng = np.random.default_rng(seed)
    seqs, fast, slow = [], {}, {}
    for s in range(n_seqs):
        frames, fs, ss = [], [], []
        busy, left = bool(rng.integers(2)), int(rng.integers(10, 21))
        for i in range(length):
            if left == 0:
                busy, left = not busy, int(rng.integers(10, 21))
            left -= 1
            x = 10 + 2 * i
            boxes = [[x, 10, x + 30, 40]] + (
                [[x + 40 * j, 60, x + 40 * j + 30, 90] for j in range(3)] if busy else []
            )
            gt = np.array(boxes, np.float32)
            frames.append(Frame(f"s{s}", i, i / 10, GroundTruth(gt, [0] * len(gt))))
            ss.append(Detections(gt, np.full(len(gt), 0.9), [0] * len(gt)))
            if busy:
                junk = np.array(
                    [[200 + 20 * j, 150, 215 + 20 * j, 165] for j in range(5)], np.float32
                )
                fb = np.concatenate([gt[:1], junk])
                fs.append(Detections(fb, np.linspace(0.95, 0.5, len(fb)), [0] * len(fb)))
            else:
                fs.append(Detections(gt, [0.9], [0]))
        seqs.append(Sequence(f"s{s}", 10.0, tuple(frames), 400, 200))
        fast[f"s{s}"], slow[f"s{s}"] = tuple(fs), tuple(ss)
    ds = Dataset(ClassList(("car",)), tuple(seqs))
    sets = [PredictionSet("fast", "rgb", fast), PredictionSet("slow", "rgb", slow)]
    return PredictionTable.build(ds, sets, max_age=3, images=False)


def switching_run(d, train, val):
    """``d`` with the switching world's table (``w.npz``), the toy profile (``toy.yaml``),
    a guided policy trained on it through the command line, as a user would (``g/``),
    and that policy's plain float export (``float.onnx``)."""
    import yaml
    from cli_helpers import run as cli

    from edge_buffet.core.latency import profile_to_doc

    _world().save(d / "w.npz")
    (d / "toy.yaml").write_text(yaml.safe_dump(profile_to_doc(PROFILE)))
    seqs = f"--train-sequences {','.join(train)} --val-sequences {','.join(val)}"
    assert (
        cli(
            f"train --table {d}/w.npz --profile {d}/toy.yaml --observation raster84 {seqs} "
            f"--learner guided --rounds 2 --epochs 8 --members 1 --threads 1 --out {d}/g --quiet"
        )
        == 0
    )
    assert cli(f"export policy --run {d}/g --out {d}/float.onnx") == 0
    return d


@pytest.fixture(scope="module")
def world():
    return _world()


def test_exact_policy_evaluation_equals_playing_the_policy(world):
    env = BuffetEnv(world, PROFILE, observation="raster84", sequences=["s0", "s1"])
    rng = np.random.default_rng(1)
    for i in range(len(env.seqs)):
        n = len(states_of(env, i))
        for follow in (np.zeros(n, int), np.ones(n, int), rng.integers(0, 2, n)):
            av = q_sweep(env, i, follow)
            # play the same state -> action map through the env
            index = {tuple(k): j for j, k in enumerate(av.keys.tolist())}
            env.reset(options={"sequence": env.seqs[i].name})
            total, done = 0.0, False
            while not done:
                _, r, done, _, _ = env.step(int(follow[index[(*env.key()[:3], i)]]))
                total += r
            assert av.value[av.first] == pytest.approx(total, abs=1e-9)
            assert av.value[av.first] <= oracle(env, i)[0] + 1e-9


def test_weighted_ce_gradient_and_weights():
    rng = np.random.default_rng(0)
    scores, regret = rng.normal(size=(6, 3)), np.abs(rng.normal(size=(6, 3)))
    regret[np.arange(6), regret.argmin(1)] = 0.0
    regret[2] = 0.0  # every action as good: the state weighs nothing
    w = rng.uniform(0.5, 2, 6)
    loss, grad = weighted_ce(scores, regret, w)
    eps = 1e-6
    for i, j in [(0, 0), (3, 2), (5, 1)]:
        s2 = scores.copy()
        s2[i, j] += eps
        assert (weighted_ce(s2, regret, w)[0] - loss) / eps == pytest.approx(grad[i, j], abs=1e-5)
    assert np.all(grad[2] == 0)


def test_probe_learns_the_switch_and_beats_every_single_on_held_out_drives(world):
    train = [f"s{i}" for i in range(6)]
    val, test = ["s6", "s7"], ["s8", "s9"]
    kw = dict(observation="raster84")
    env, val_env, test_env = (
        BuffetEnv(world, PROFILE, sequences=s, **kw) for s in (train, val, test)
    )
    assert probe_spec(env) == "none+prev+age+boxes"  # no images: no bright, no motion
    model, history = fit_probe(env, val_env, target="rollout", rounds=3)
    singles = [play(test_env, lambda o, i, a=a: a)[0] for a in range(2)]
    ap, counts, _ = play(test_env, ProbePolicy(model, test_env).act)
    best = sum(oracle(test_env, i)[0] for i in range(2)) / sum(q.length for q in test_env.seqs)
    assert ap > max(singles) + 0.03, (ap, singles)
    assert (ap - max(singles)) / (best - max(singles)) > 0.5  # of the gap to the oracle
    assert counts.min() > 0  # it uses both detectors
    # policy iteration climbs on the training drives, from the best single's value
    best_train = max(play(env, lambda o, i, a=a: a)[0] for a in range(2))
    assert history[0].train_ap > best_train
    assert all(b.train_ap >= a.train_ap - 0.02 for a, b in itertools.pairwise(history))
    oracle_model, _ = fit_probe(env, val_env, target="oracle", rounds=2)
    assert play(test_env, ProbePolicy(oracle_model, test_env).act)[0] > max(singles)


def test_probe_reads_the_frames_sharpness_where_the_table_keeps_it(world):
    """The busy stretches of the switching world, seen in the frame's sharpness (as drops on
    the glass or rain would be): fitted on ``sharp`` (and the previous action) the probe
    switches on the frame itself, so it beats the probe that reads the previous action
    alone, and both singles. By default it reads the image features of ``+state`` where
    the table has images, and not ``sharp``."""
    import dataclasses

    n = world.num_frames
    busy = np.array([world.gt(r).num_evaluated > 1 for r in range(n)])
    seen = dataclasses.replace(
        world,
        mean_pixel=np.full(n, 100, np.float32),
        obs_index=np.arange(n),
        obs=np.zeros((n, 3, 84, 84), np.uint8),
        sharpness=np.where(busy, 2000.0, 50.0).astype(np.float32),
        _extra={},
    )
    train, val, test = [f"s{i}" for i in range(6)], ["s6", "s7"], ["s8", "s9"]
    env, val_env, test_env = (
        BuffetEnv(seen, PROFILE, observation="raster84", sequences=q) for q in (train, val, test)
    )
    assert probe_spec(env) == "none+prev+age+boxes+bright+motion+flow"
    singles = [play(test_env, lambda o, i, a=a: a)[0] for a in range(2)]
    score = {}
    for spec in ("none+prev", "none+prev+sharp"):
        model, _ = fit_probe(env, val_env, rounds=2, spec=spec)
        score[spec] = play(test_env, ProbePolicy(model, test_env).act)[0]
    assert score["none+prev+sharp"] > max(score["none+prev"], *singles) + 0.03, (score, singles)


def test_action_values_oracle_regret_is_zero_on_its_own_choices(world):
    env = BuffetEnv(world, PROFILE, observation="raster84", sequences=["s3"])
    st = action_values(env)
    assert st.regret.min() == 0 and np.all(st.regret.min(axis=1) == 0)
    assert st.values[0].value[st.values[0].first] == pytest.approx(oracle(env, 0)[0])


def test_validation_split_never_overlaps_training(world):
    train, val, how = split_sequences(world, None, None)
    assert val == ["s4", "s9"] and set(train) == {f"s{i}" for i in range(10)} - set(val)
    assert "every 5th" in how
    train, val, _ = split_sequences(world, ["s0", "s1"], None)
    assert (train, val) == (["s0"], ["s1"])
    train, val, how = split_sequences(world, None, ["s2"])
    assert val == ["s2"] and len(train) == 9 and "s2" not in train and how == "as given"
    with pytest.raises(InputError, match="validation needs a sequence that training does not use"):
        split_sequences(world, ["s0"], None)
    with pytest.raises(InputError, match="in both training and validation"):
        split_sequences(world, ["s0", "s1"], ["s1"])


def test_lost_on_validation_reads_the_record():
    meta = {"val_ap": 0.5, "val_singles": {"a": 0.4, "b": 0.55}}
    assert lost_on_validation(meta) == "b"
    assert lost_on_validation({**meta, "val_ap": 0.6}) is None
    assert lost_on_validation({"val_ap": 0.5}) is None  # no record: nothing to say
    assert lost_on_validation({**meta, "learner": "single"}) is None


def test_guided_learner_trains_exports_and_runs_with_safe_deployment(world, tmp_path, capsys):
    """train --learner guided -> export policy (with the validation record) -> evaluate and
    run take it; --safe ships the single that won on validation; best: picks by record."""
    pytest.importorskip("torch")
    import json

    import onnx
    import yaml
    from cli_helpers import run as cli

    from edge_buffet.core.latency import profile_to_doc

    world.save(tmp_path / "w.npz")
    (tmp_path / "toy.yaml").write_text(yaml.safe_dump(profile_to_doc(PROFILE)))
    common = f"--table {tmp_path}/w.npz --profile {tmp_path}/toy.yaml --observation raster84+state-noimage"
    seqs = "--train-sequences s0,s1,s2,s3,s4,s5 --val-sequences s6,s7"
    assert (
        cli(
            f"train {common} {seqs} --learner guided --rounds 2 --epochs 8 --members 2 --out {tmp_path}/g --quiet"
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "validation mean per-frame AP" in out and "the best single detector there, fast" in out
    assert cli(f"export policy --run {tmp_path}/g --out {tmp_path}/g.onnx") == 0
    meta = json.loads(onnx.load(str(tmp_path / "g.onnx")).metadata_props[0].value)
    assert meta["learner"] == "guided" and meta["observation"] == "raster84+prev+age+boxes"
    assert meta["channels"] == 2 + 2 + 1 + 1 and meta["age_scale"] == 3.0
    assert meta["val_sequences"] == ["s6", "s7"] and set(meta["val_singles"]) == {"fast", "slow"}
    assert meta["val_ap"] > max(meta["val_singles"].values())  # it learned the switch
    capsys.readouterr()
    assert (
        cli(
            f"evaluate --table {tmp_path}/w.npz --profile {tmp_path}/toy.yaml --sequences s8,s9 "
            f"--policy {tmp_path}/g.onnx --policy best:{tmp_path}/g.onnx --no-plots --json"
        )
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    learned = res["rows"]["learned g (AP@0.5:0.95)"]["AP@0.5:0.95"]
    assert learned > max(res["rows"][n]["AP@0.5:0.95"] for n in ("fast", "slow"))
    assert any("--policy best: g.onnx (guided)" in n for n in res["notes"])
    probe = res["rows"]["probe (features, fitted on 8 other sequences)"]["AP@0.5:0.95"]
    assert probe > res["rows"]["fast"]["AP@0.5:0.95"]
    assert res["probe"]["AP@0.5:0.95"]["squares"] is False
    args = f"evaluate --table {tmp_path}/w.npz --profile {tmp_path}/toy.yaml --sequences s8,s9"
    assert cli(f"{args} --probe-squares --no-plots --json") == 0
    sq = json.loads(capsys.readouterr().out)
    row = sq["rows"]["probe (features and their squares, fitted on 8 other sequences)"]
    assert row["AP@0.5:0.95"] > sq["rows"]["fast"]["AP@0.5:0.95"]
    assert sq["probe"]["AP@0.5:0.95"]["squares"] is True
    # a record that lost on validation: --safe writes the winning single instead
    ckpt = tmp_path / "g" / "best.pt"
    import torch

    st = torch.load(ckpt, weights_only=True)
    m = json.loads(st["meta"])
    m["val_ap"] = 0.0
    st["meta"] = json.dumps(m)
    torch.save(st, tmp_path / "lost.pt")
    assert cli(f"export policy --run {tmp_path}/lost.pt --out {tmp_path}/lost.onnx") == 0
    assert "lost to fast alone on its validation sequences" in capsys.readouterr().err
    safe_cmd = f"export policy --run {tmp_path}/lost.pt --out {tmp_path}/safe.onnx --safe"
    assert cli(f"{safe_cmd} --margin off") == 0  # the record alone decides
    assert "always chooses fast" in capsys.readouterr().out
    safe = json.loads(onnx.load(str(tmp_path / "safe.onnx")).metadata_props[0].value)
    assert safe["learner"] == "single" and safe["single"] == "fast"
    code = cli(
        f"run --table {tmp_path}/w.npz --sequence s8 --profile {tmp_path}/toy.yaml "
        f"--policy {tmp_path}/lost.onnx --out {tmp_path}/run-lost --quiet"
    )
    assert code == 0 and "lost.onnx lost to fast alone" in capsys.readouterr().err
    for name in ("safe", "best"):
        spec = f"{tmp_path}/safe.onnx" if name == "safe" else f"best:{tmp_path}/lost.onnx"
        assert (
            cli(
                f"run --table {tmp_path}/w.npz --sequence s8 --profile {tmp_path}/toy.yaml "
                f"--policy {spec} --out {tmp_path}/run-{name} --quiet"
            )
            == 0
        )
        summary = json.loads((tmp_path / f"run-{name}" / "summary.json").read_text())
        assert summary["usage"] == {"fast": 1.0, "slow": 0.0}, name


def _with_record(path, **record):
    import json

    import onnx

    model = onnx.load(str(path))
    doc = json.loads(model.metadata_props[0].value)
    doc.update(record)
    model.metadata_props[0].value = json.dumps(doc)
    onnx.save(model, str(path))
    return path


def test_policy_best_picks_by_the_recorded_validation(tmp_path):
    from onnx_models import fake_policy

    from edge_buffet.stream.policies import pick_best

    names = ["fast", "slow"]
    a = _with_record(
        fake_policy(tmp_path / "a.onnx", names),
        val_ap=0.61,
        val_singles={"fast": 0.60, "slow": 0.40},
        val_sequences=["v1"],
    )
    b = _with_record(
        fake_policy(tmp_path / "b.onnx", names),
        val_ap=0.55,
        val_singles={"fast": 0.60, "slow": 0.40},
        val_sequences=["v1"],
    )
    spec, val, line = pick_best([str(a), str(b)], names)
    assert (spec, val) == (str(a), 0.61) and "a.onnx" in line and "fast alone 0.6000" in line
    spec, val, _ = pick_best([str(b)], names)
    assert (spec, val) == ("single:fast", 0.60)  # b lost to fast on its validation
    c = _with_record(
        fake_policy(tmp_path / "c.onnx", names),
        val_ap=0.7,
        val_singles={"fast": 0.1},
        val_sequences=["v2"],
    )
    with pytest.raises(InputError, match="validated on different sequences"):
        pick_best([str(a), str(c)], names)
    with pytest.raises(InputError, match="no validation record"):
        pick_best([str(fake_policy(tmp_path / "d.onnx", names))], names)


def test_the_probe_with_squares_sends_both_ends_of_a_feature_to_one_detector():
    """A feature whose both ends want detector 1 (the darkest frames and the glare-bright
    ones want lidar) and whose middle wants detector 0: no rule linear in it gets both
    ends right, one with its square does."""
    from edge_buffet.lab.learn import fit_linear

    x = np.linspace(0, 255, 256)
    raw = x[:, None]  # one feature, no previous-action one-hot ("none+bright")
    ends = (x < 64) | (x > 192)
    regret = np.where(ends[:, None], [[1.0, 0.0]], [[0.0, 1.0]])  # regret per action
    weights = np.ones(len(x))
    hits = {}
    for squares in (False, True):
        model = fit_linear(raw, regret, weights, "none+bright", 2, steps=600, squares=squares)
        assert model.squares is squares
        choice = model.scores(raw).argmax(axis=1)
        hits[squares] = float(np.mean(choice == np.where(ends, 1, 0)))
    assert hits[True] > 0.97
    assert hits[False] < 0.8  # a threshold in x gets one end and the middle at most


def test_linear_learner_ships_the_probe_as_an_onnx_policy(world, tmp_path, capsys):
    """train --learner linear -> export policy: the ONNX graph scores every state as the
    NumPy probe does, evaluate and run take it, and it learned the switch (beats both
    singles on held-out drives); a wrong observation or setting is one line."""
    pytest.importorskip("torch")
    import json

    import onnx
    import yaml
    from cli_helpers import run as cli

    from edge_buffet.core.latency import profile_to_doc
    from edge_buffet.detectors.onnxrt import create_session
    from edge_buffet.lab.learn import features
    from edge_buffet.rl.agent import read_checkpoint
    from edge_buffet.rl.linear import load_linear

    world.save(tmp_path / "w.npz")
    (tmp_path / "toy.yaml").write_text(yaml.safe_dump(profile_to_doc(PROFILE)))
    common = f"--table {tmp_path}/w.npz --profile {tmp_path}/toy.yaml"
    seqs = "--train-sequences s0,s1,s2,s3,s4,s5 --val-sequences s6,s7"
    run = f"train {common} {seqs} --learner linear --out {tmp_path}/lin --quiet"
    assert cli(f"{run} --observation none+state-noimage --rounds 2") == 0
    assert "validation mean per-frame AP" in capsys.readouterr().out
    assert cli(f"export policy --run {tmp_path}/lin --out {tmp_path}/lin.onnx") == 0
    meta = json.loads(onnx.load(str(tmp_path / "lin.onnx")).metadata_props[0].value)
    assert meta["learner"] == "linear" and meta["observation"] == "none+prev+age+boxes"
    assert meta["channels"] == 2 + 1 + 1 and meta["values"] == "scores"
    assert meta["val_ap"] > max(meta["val_singles"].values())
    # the graph against the NumPy model, on every training state's planes
    net, _ = load_linear(read_checkpoint(tmp_path / "lin" / "best.pt"))
    model = net.model()
    assert model.squares is True
    env = BuffetEnv(world, PROFILE, observation="none+state-noimage", sequences=["s8", "s9"])
    keys = action_values(env).keys
    obs = np.stack([env.observe(tuple(int(v) for v in k)) for k in keys])
    q = create_session(tmp_path / "lin.onnx", threads=1).run({"observation": obs})[0]
    want = model.scores(features(env, model.spec, keys))
    assert q.shape == (len(keys), 2)
    np.testing.assert_allclose(q, want, rtol=1e-5, atol=1e-5)
    assert (q.argmax(1) == want.argmax(1)).all()
    capsys.readouterr()
    assert (
        cli(f"evaluate {common} --sequences s8,s9 --policy {tmp_path}/lin.onnx --no-plots --json")
        == 0
    )
    res = json.loads(capsys.readouterr().out)
    learned = res["rows"]["learned lin (AP@0.5:0.95)"]["AP@0.5:0.95"]
    assert learned > max(res["rows"][n]["AP@0.5:0.95"] for n in ("fast", "slow")) + 0.01
    assert (
        cli(f"run {common} --sequence s8 --policy {tmp_path}/lin.onnx --out {tmp_path}/r --quiet")
        == 0
    )
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert 0 < summary["usage"]["slow"] < 1  # it switches on the stream too
    capsys.readouterr()
    assert cli(f"{run} --observation raster84+state") == 2
    assert "reads the decision-state features only" in capsys.readouterr().err
    assert cli(f"{run} --observation none+state-noimage --epochs 3") == 2
    assert "--epochs is not a setting of --learner linear" in capsys.readouterr().err
