"""Rainbow math (hand-computed), the update, training with resume, and policy export."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("gymnasium")

from test_env import _profile, toy  # noqa: E402, F401  (fixture)

from edge_buffet.core.errors import InputError  # noqa: E402
from edge_buffet.lab.env import BuffetEnv, play  # noqa: E402
from edge_buffet.rl.agent import (  # noqa: E402
    QNetwork,
    RainbowConfig,
    Replay,
    make_optimizer,
    probe_job,
    read_checkpoint,
    train,
    update,
    value_support,
)
from edge_buffet.rl.export import export_policy  # noqa: E402
from edge_buffet.rl.math import nstep, project, support  # noqa: E402
from edge_buffet.rl.probe import Settings, candidates, choose, settle  # noqa: E402
from edge_buffet.stream.policies import OnnxPolicy  # noqa: E402


def test_projection_hand_computed():
    z = support(0, 4, 5)  # atoms 0, 1, 2, 3, 4
    at1 = torch.tensor([[0.0, 1, 0, 0, 0]])
    # 0.5 + 1 * z: mass at 1.5 splits evenly between atoms 1 and 2
    torch.testing.assert_close(
        project(at1, torch.tensor([0.5]), torch.tensor([1.0]), z),
        torch.tensor([[0, 0.5, 0.5, 0, 0]]),
    )
    # landing exactly on an atom keeps all the mass there
    torch.testing.assert_close(
        project(at1, torch.tensor([1.0]), torch.tensor([1.0]), z), torch.tensor([[0.0, 0, 1, 0, 0]])
    )
    # beyond v_max is clamped to the last atom
    at4 = torch.tensor([[0.0, 0, 0, 0, 1]])
    torch.testing.assert_close(
        project(at4, torch.tensor([3.0]), torch.tensor([1.0]), z), torch.tensor([[0.0, 0, 0, 0, 1]])
    )
    # uniform, halved: atoms 0, .5, 1, 1.5, 2 -> 0.3, 0.4, 0.3
    uni = torch.full((1, 5), 0.2)
    torch.testing.assert_close(
        project(uni, torch.tensor([0.0]), torch.tensor([0.5]), z),
        torch.tensor([[0.3, 0.4, 0.3, 0, 0]]),
    )
    # terminal: discount 0 puts everything at the reward
    torch.testing.assert_close(
        project(uni, torch.tensor([2.0]), torch.tensor([0.0]), z), torch.tensor([[0.0, 0, 1, 0, 0]])
    )


def test_nstep_hand_computed():
    assert nstep(np.array([1.0, 2, 3]), np.array([False, False, False]), 0.5) == (
        1 + 1 + 0.75,
        0.125,
        3,
    )
    assert nstep(np.array([1.0, 2, 3]), np.array([False, True, False]), 0.5) == (2.0, 0.0, 2)
    assert nstep(np.array([4.0]), np.array([True]), 0.9) == (4.0, 0.0, 1)
    # semi-MDP discount: the second decision spans 4 frames (it blocked 3)
    assert nstep(np.array([1.0, 2, 3]), np.zeros(3, bool), 0.5, frames=np.array([1, 4, 1])) == (
        1 + 0.5 * 2 + 0.5**5 * 3,
        0.5**6,
        3,
    )


@pytest.mark.parametrize("precision", ["float32", "bf16"])
def test_network_shapes_and_update_learns_a_fixed_target(precision):
    torch.manual_seed(0)
    net, target = QNetwork(3, 2, 11), QNetwork(3, 2, 11)
    target.load_state_dict(net.state_dict())
    obs = torch.randint(0, 256, (8, 3, 84, 84), dtype=torch.uint8)
    logp = net(obs)
    assert logp.shape == (8, 2, 11)
    torch.testing.assert_close(logp.exp().sum(-1), torch.ones(8, 2))
    z = support(0, 10, 11)
    opt = make_optimizer(net, RainbowConfig(lr=1e-3, precision=precision))
    args = (obs, torch.zeros(8, dtype=torch.long), torch.full((8,), 3.0), torch.zeros(8), obs)
    losses = [update(net, target, opt, z, *args, bf16=precision == "bf16") for _ in range(30)]
    assert losses[-1] < 0.3 * losses[0]  # learns that action 0 returns exactly 3
    q = (net(obs).exp() * z).sum(-1)[:, 0]
    assert float((q - 3).abs().max()) < 0.5


def test_replay_nstep_sampling():
    rb = Replay(10)
    for i in range(6):
        rb.add((i, -1, -1, 0), 0, float(i), i == 3, (i + 1, 0, i, 0))
    idx, rets, discs, boot = rb.sample(np.random.default_rng(0), 64, 3, 0.5)
    for i, r, d, b in zip(idx, rets, discs, boot, strict=True):
        expect = nstep(rb.rewards[i : i + 3], rb.dones[i : i + 3], 0.5)
        assert (r, d) == pytest.approx(expect[:2])
        assert b[0] == i + expect[2]  # the key after the last step used


def test_value_support_from_reward_scale(toy):  # noqa: F811
    table, _, _ = toy
    env = BuffetEnv(table, _profile(), observation="raster84")  # slow blocks 2 frames: rewards <= 3
    z = value_support(env, RainbowConfig(discount="decision"))
    assert float(z[0]) == 0.0 and float(z[-1]) == pytest.approx(3 / 0.01)
    # capped at the longest sequence: no return exceeds one AP of 1 per frame
    longest = max(s.length for s in env.seqs)
    assert longest < 300
    z = value_support(env, RainbowConfig(support="frames", discount="decision"))
    assert float(z[-1]) == pytest.approx(longest) and z.numel() == 51
    with pytest.raises(InputError, match="support must be reward or frames"):
        RainbowConfig(support="episode")
    # per-frame discount: a frame f is discounted at least gamma ** (f - k_max)
    z = value_support(env, RainbowConfig(discount="frame"))
    assert float(z[-1]) == pytest.approx(0.99**-2 / 0.01)
    with pytest.raises(InputError, match="discount must be decision or frame"):
        RainbowConfig(discount="time")


def _input_dims(path):
    import onnx

    return onnx.load(str(path)).graph.input[0].type.tensor_type.shape.dim


def test_train_resume_and_export(toy, tmp_path):  # noqa: F811
    table, _, _ = toy
    env = BuffetEnv(table, _profile(), observation="raster84", shuffle=True)
    val = BuffetEnv(table, _profile(), observation="raster84")
    cfg = RainbowConfig(
        steps=300,
        learning_starts=50,
        eps_steps=300,
        target_every=50,
        eval_every=100,
        buffer=1000,
        update_every=2,
        batch_size=8,
        hidden=32,
    )
    told: list[str] = []
    rec = train(env, val, cfg, tmp_path / "run", report=told.append)
    assert rec["step"] == 300
    log = (tmp_path / "run" / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,episode,epsilon,loss,eval_ap") and len(log) == 4
    used = _recorded_settings(tmp_path / "run", told)
    assert cfg.threads == "auto" and used["how"] == "probed"
    cfg.steps = 400
    rec2 = train(env, val, cfg, tmp_path / "run", resume=True)
    # a resume goes on with what the run began with (no new probe)
    assert _recorded_settings(tmp_path / "run") == {**used, "how": "resumed", "ms": {}}
    assert rec2["step"] == 400 and len((tmp_path / "run" / "log.csv").read_text().splitlines()) == 5
    assert rec2["new_steps"] == 100
    # resuming a finished run trains nothing and reports its last evaluation (not an empty record)
    rec3 = train(env, val, cfg, tmp_path / "run", resume=True)
    assert rec3["new_steps"] == 0 and rec3["step"] == 400 and rec3["best"] == rec2["best"]
    assert rec3["eval_ap"] == pytest.approx(rec2["eval_ap"], abs=1e-6)
    assert rec3["usage"] == rec2["usage"]
    assert len((tmp_path / "run" / "log.csv").read_text().splitlines()) == 5
    res = export_policy(tmp_path / "run" / "best.pt", tmp_path / "policy.onnx")
    assert (
        res["argmax_equal"] and res["relative_diff"] <= 1e-5 and res["actions"] == ["fast", "slow"]
    )
    # an export that fails its check leaves the earlier policy as it was, and no temp file
    import edge_buffet.rl.export as rl_export
    from edge_buffet.core.fileio import temps_of

    before = (tmp_path / "policy.onnx").read_bytes()
    bad = {"max_q_diff": 1.0, "max_q": 1.0, "relative_diff": 1.0, "argmax_equal": False}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rl_export, "_match_torch", lambda *a: bad)
        with pytest.raises(InputError, match=r"does not match torch.*was not written"):
            export_policy(tmp_path / "run" / "best.pt", tmp_path / "policy.onnx")
    assert (tmp_path / "policy.onnx").read_bytes() == before
    assert temps_of(tmp_path / "policy.onnx") == [] and sorted(tmp_path.iterdir()) == [
        tmp_path / "policy.onnx",
        tmp_path / "run",
    ]
    policy = OnnxPolicy(tmp_path / "policy.onnx", ["fast", "slow"])
    obs, _ = val.reset()
    assert policy.act(obs) in (0, 1) and policy.q_values(obs).shape == (2,)
    # the batch dimension is free: one forward for a batch, the one-row forwards' decisions
    assert [d.dim_param for d in _input_dims(tmp_path / "policy.onnx")] == ["batch", "", "", ""]
    batch = [obs, np.zeros_like(obs), np.full_like(obs, 200)]
    assert policy.act_batch(batch) == [policy.act(o) for o in batch]
    assert policy._batch is policy.session
    from edge_buffet.lab.evaluate import evaluate

    res = evaluate(table, _profile(), policies=[tmp_path / "policy.onnx"])
    label = next(iter(res["learned"]))
    info = res["learned"][label]
    assert info["setting"] == "AP@0.5:0.95" and sum(info["usage"].values()) == pytest.approx(1.0)
    oracle_ap = res["rows"]["oracle (hindsight bound)"]["AP@0.5:0.95"]
    assert info["ap"] <= oracle_ap + 1e-12
    assert info["gap_closed"] == pytest.approx(
        (info["ap"] - res["best_single"]["AP@0.5:0.95"])
        / (oracle_ap - res["best_single"]["AP@0.5:0.95"])
    )
    from edge_buffet.lab.evaluate import write_results

    write_results(res, tmp_path / "eval")
    md = (tmp_path / "eval" / "results.md").read_text().splitlines()
    assert "Detectors: fast, slow" in md and "| policy | fast | slow | gap closed |" in md
    # the policy's second row is in the usage table
    row = [line for line in md if line.startswith(f"| {label} |")][-1].split(" | ")
    assert float(row[1].rstrip(" %")) == pytest.approx(100 * info["usage"]["fast"], abs=0.05)
    assert float(row[3].rstrip(" %|")) == pytest.approx(100 * info["gap_closed"], abs=0.5)
    with pytest.raises(InputError, match="the policy chooses among"):
        OnnxPolicy(tmp_path / "policy.onnx", ["slow", "fast"])
    with pytest.raises(InputError, match="no checkpoint"):
        train(env, val, cfg, tmp_path / "other", resume=True)
    with pytest.raises(InputError, match=r"trained with the value support \[0, 102.03\]"):
        train(env, val, dataclasses.replace(cfg, support="frames"), tmp_path / "run", resume=True)
    with pytest.raises(InputError, match="trained with discount 'frame'"):
        train(
            env, val, dataclasses.replace(cfg, discount="decision"), tmp_path / "run", resume=True
        )


def _recorded_settings(run: Path, told: list[str] | None = None) -> dict:
    """The threads and precision a run's last checkpoint says its updates used (threads
    and precision auto: what the probe chose, also said at the start)."""
    st = read_checkpoint(run / "last.pt")
    used = json.loads(st["meta"])["updates"]
    assert used["precision"] in ("float32", "bf16") and used["threads"] in candidate_threads()
    assert (st["config"]["threads"], st["config"]["precision"]) == (
        used["threads"],
        used["precision"],
    )
    if used["how"] == "probed":
        assert f"{used['threads']}/{used['precision']}" in used["ms"]
        assert told and told[0].startswith(f"updates: {used['threads']} torch thread")
    return used


def test_config_file_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("steps: 1000\nlr: 0.001\n")
    cfg = RainbowConfig.from_file(path, steps=500)
    assert cfg.steps == 500 and cfg.lr == 0.001 and cfg.atoms == 51 and cfg.n_step == 3
    path.write_text("stepz: 10\n")
    with pytest.raises(
        InputError, match=r"c.yaml: agent settings: unknown key 'stepz' \(did you mean 'steps'\?\)"
    ):
        RainbowConfig.from_file(path)
    path.write_text("precision: fp16\n")
    with pytest.raises(InputError, match="precision must be auto, float32 or bf16, got 'fp16'"):
        RainbowConfig.from_file(path)
    path.write_text("threads: auto\nprecision: auto\n")
    assert (RainbowConfig.from_file(path).threads, RainbowConfig.from_file(path).precision) == (
        "auto",
        "auto",
    )
    assert RainbowConfig.from_file(path, threads=3).threads == 3
    for bad in ("many", 0, 2.5, True):
        path.write_text(f"threads: {json.dumps(bad)}\n")
        with pytest.raises(
            InputError, match=r"c.yaml: threads must be auto or a whole number in \[1, 1024\], got "
        ):
            RainbowConfig.from_file(path)


def test_the_probe_picks_a_valid_setting_and_keeps_given_ones():
    """``auto`` threads and precision: a probe of the run's shape settles them (which one
    depends on the machine: no timings are asserted); given values are not probed."""
    shape = (1, 2, 5, 8, 2)  # channels, actions, atoms, hidden, batch
    before = torch.get_num_threads()
    state = torch.random.get_rng_state()
    got = settle("auto", "auto", lambda: probe_job(shape), rounds=1)
    assert got.how == "probed" and got.precision in ("float32", "bf16")
    assert got.threads in candidate_threads()
    assert set(got.ms) == {f"{t}/{p}" for t, p in candidates("auto", "auto")}
    assert torch.get_num_threads() == before and torch.equal(torch.random.get_rng_state(), state)
    assert (
        settle("auto", "float32", lambda: probe_job(shape, True), rounds=1).precision == "float32"
    )
    assert settle(1, "bf16", lambda: probe_job(shape)) == Settings(1, "bf16", "given")
    assert candidates(3, "auto") == [(3, "float32"), (3, "bf16")]
    # bf16 only when >= 1.3x faster than float32; more threads only when >= 1.1x faster
    assert choose({(1, "float32"): 1.0, (1, "bf16"): 0.8}) == (1, "float32")
    assert choose({(1, "float32"): 1.0, (1, "bf16"): 0.7}) == (1, "bf16")
    assert choose({(1, "float32"): 1.0, (2, "float32"): 0.95}) == (1, "float32")
    assert choose({(1, "float32"): 1.0, (2, "float32"): 0.8, (4, "float32"): 0.75}) == (
        2,
        "float32",
    )


def candidate_threads() -> set[int]:
    return {t for t, _ in candidates("auto", "float32")}


def test_rgb84_training_bootstraps_terminal_states_safely(toy, tmp_path):  # noqa: F811
    # the last sequence ends at the last table row: a terminal transition must not ask
    # for the observation of the row after it
    import copy

    table, _, _ = toy
    with_images = copy.copy(table)
    with_images.obs = np.random.default_rng(0).integers(
        0, 256, (table.num_frames, 3, 84, 84), dtype=np.uint8
    )
    with_images.obs_index = np.arange(table.num_frames)
    env = BuffetEnv(with_images, _profile(), observation="rgb84", shuffle=True)
    cfg = RainbowConfig(
        steps=200,
        learning_starts=20,
        eps_steps=200,
        target_every=50,
        eval_every=100,
        buffer=500,
        update_every=1,
        batch_size=16,
        hidden=16,
        discount="frame",
    )
    assert (
        train(env, BuffetEnv(with_images, _profile(), observation="rgb84"), cfg, tmp_path / "r")[
            "step"
        ]
        == 200
    )


def test_replay_discounts_by_the_frames_a_decision_spans():
    rb = Replay(10)
    for i in range(6):
        rb.add((i, -1, -1, 0), 0, 1.0, False, (i + 1, 0, i, 0), frames=2)
    _, rets, discs, _ = rb.sample(np.random.default_rng(0), 8, 3, 0.5, per_frame=True)
    np.testing.assert_allclose(rets, 1 + 0.25 + 0.0625)
    np.testing.assert_allclose(discs, 0.5**6)
    _, rets, discs, _ = rb.sample(np.random.default_rng(0), 8, 3, 0.5)  # per decision
    np.testing.assert_allclose(rets, 1.75)
    np.testing.assert_allclose(discs, 0.125)
    other = Replay(10)
    other.load(rb.state())
    assert other.frames[:6].tolist() == [2] * 6


def test_replay_cut_at_a_resume():
    rb = Replay(10)
    for i in range(5):
        rb.add((i, -1, -1, 0), 0, 1.0, False, (i + 1, 0, i, 0))
    other = Replay(10)
    other.load(rb.state())
    assert other.truncated.tolist() == [False] * 4 + [True] + [False] * 5
    other.add((9, -1, -1, 0), 0, 5.0, False, (10, 0, 9, 0))  # a new episode after the resume
    _, rets, _, _ = other.sample(np.random.default_rng(0), 200, 3, 0.5)
    assert rets.max() < 5.0 + 1e-9 and not np.any(
        (rets > 2.5) & (rets < 5.0)
    )  # never sums across the cut


def _discounted_single_returns(steps: int = 400, gamma: float = 0.99) -> dict[str, list[float]]:
    """(undiscounted, frame-discounted, decision-discounted) return of always-fast and
    always-slow on a hand-made table: one box drifting 1 px a frame, both detectors exact
    on their own frame, 'slow' blocking 2 frames (its held boxes lag 1-2 px)."""
    from edge_buffet import ClassList, Detections, GroundTruth
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

    frames, exact = [], []
    for i in range(steps):
        box = np.array([[10 + i * 0.5, 10, 30 + i * 0.5, 30]], np.float32)
        frames.append(Frame("s", i, i / 10, GroundTruth(box, [0])))
        exact.append(Detections(box, [0.9], [0]))
    ds = Dataset(ClassList(("car",)), (Sequence("s", 10.0, tuple(frames), 400, 48),))
    sets = [PredictionSet(n, "rgb", {"s": tuple(exact)}) for n in ("fast", "slow")]
    table = PredictionTable.build(ds, sets, max_age=3, images=False)
    env = BuffetEnv(table, _profile(), observation="raster84")
    out = {}
    for action, name in enumerate(env.names):
        env.reset()
        rewards, spans, done = [], [], False
        while not done:
            _, r, done, _, info = env.step(action)
            rewards.append(r)
            spans.append(info["frames"])
        r_, d_ = np.array(rewards), np.zeros(len(rewards), bool)
        out[name] = [
            float(r_.sum()),
            nstep(r_, d_, gamma, frames=np.array(spans))[0],
            nstep(r_, d_, gamma)[0],
        ]
    return out


def test_frame_discount_ranks_slow_and_fast_as_the_undiscounted_return_does():
    """The paper's goal is the undiscounted sum of per-frame AP. Discounting once per
    decision pays a detector that blocks k frames a bonus (gamma - gamma ** (k + 1)) * V and
    ranks it first although it earns less; gamma ** frames (the default) does not."""
    ret = _discounted_single_returns()
    fast, slow = ret["fast"], ret["slow"]
    assert fast[0] > slow[0] + 10  # the slow detector's held boxes lag: it earns less
    assert fast[1] > slow[1]  # frame discount: same order
    assert slow[2] > fast[2] * 1.5  # decision discount: the opposite order, by far
    assert RainbowConfig().discount == "frame"


def test_transition_reads_what_step_does(toy):  # noqa: F811
    """BuffetEnv.transition (what all-action targets use) equals stepping the env."""
    table, _, _ = toy
    for accounting in ("paper", "streaming"):
        env = BuffetEnv(table, _profile(), observation="raster84", accounting=accounting)
        rng = np.random.default_rng(0)
        for _ in range(5):
            env.reset()
            done = False
            while not done:
                key, a = env.key(), int(rng.integers(2))
                want = [env.transition(key, b) for b in range(2)]
                _, r, done, _, info = env.step(a)
                got_r, got_key, got_done, frames = want[a]
                assert got_r == pytest.approx(r, abs=1e-12) and got_done == done
                assert frames == info["frames"] and (done or got_key == env.key())


def test_all_action_targets_learn_without_exploration(toy, tmp_path):  # noqa: F811
    """With no exploration at all (epsilon 0), the all-action targets still learn what the
    other action gives, from the table: the greedy policy ends on the better detector."""
    table, _, _ = toy
    env = BuffetEnv(table, _profile(slow_ms=50.0), observation="raster84", shuffle=True)
    val = BuffetEnv(table, _profile(slow_ms=50.0), observation="raster84")
    singles = [play(val, lambda o, i, a=a: a)[0] for a in range(2)]
    assert singles[1] > singles[0] + 0.3  # 'slow' (exact, here as fast as 'fast') is better
    for seed in (0, 1):
        cfg = RainbowConfig(
            steps=600,
            learning_starts=40,
            eps_start=0.0,
            eps_end=0.0,
            target_every=40,
            eval_every=600,
            buffer=1000,
            update_every=1,
            batch_size=16,
            hidden=32,
            targets="all",
            lr=1e-3,
            seed=seed,
            threads=2,  # what this was tuned with: not the probe's pick, which may be bf16
            precision="float32",
        )
        rec = train(env, val, cfg, tmp_path / f"run{seed}")
        assert rec["eval_ap"] == pytest.approx(singles[1], abs=1e-9)
        assert rec["usage"][0] == 0
    with pytest.raises(InputError, match="targets must be taken or all"):
        RainbowConfig(targets="some")
