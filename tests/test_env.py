from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from edge_buffet import ClassList, Detections, GroundTruth  # noqa: E402
from edge_buffet.core.errors import InputError  # noqa: E402
from edge_buffet.core.latency import load_profile, parse_profile  # noqa: E402
from edge_buffet.core.metrics import frame_ap  # noqa: E402
from edge_buffet.data.table import PredictionTable  # noqa: E402
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence  # noqa: E402
from edge_buffet.lab.build import build_from_kitti  # noqa: E402
from edge_buffet.lab.env import BuffetEnv  # noqa: E402

KITTI = Path(__file__).parent / "data" / "kitti-tracking"


def _profile(fast_ms: float = 50.0, slow_ms: float = 250.0):
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {"fast": {"samples_ms": [fast_ms]}, "slow": {"samples_ms": [slow_ms]}},
        }
    )


@pytest.fixture(scope="module")
def toy():
    """6 frames, one moving box; 'fast' is sloppy, 'slow' is exact."""
    frames, fast, slow = [], [], []
    for i in range(6):
        box = np.array([[10 + 8 * i, 10, 40 + 8 * i, 40]], np.float32)
        frames.append(Frame("s", i, i / 10, GroundTruth(box, [0])))
        fast.append(Detections(box + np.array([3, 3, 3, 3], np.float32), [0.9], [0]))
        slow.append(Detections(box, [0.9], [0]))
    ds = Dataset(ClassList(("car",)), (Sequence("s", 10.0, tuple(frames), 64, 48),))
    sets = [
        PredictionSet("fast", "rgb", {"s": tuple(fast)}),
        PredictionSet("slow", "rgb", {"s": tuple(slow)}),
    ]
    return (
        PredictionTable.build(ds, sets, max_age=3, images=False),
        ds,
        {"fast": fast, "slow": slow},
    )


def test_rewards_follow_equation_1_and_streaming(toy):
    table, ds, preds = toy
    gt = [f.gt for f in ds.sequences[0]]
    slow = preds["slow"]

    def ap(pred, f):
        return frame_ap(gt[f], pred, "coco")

    empty = Detections.empty()
    for accounting, expected in [
        (
            "paper",
            [
                ap(slow[0], 0) + ap(empty, 1) + ap(empty, 2),
                ap(slow[3], 3) + ap(slow[0], 4) + ap(slow[0], 5),
            ],
        ),
        (
            "streaming",
            [
                ap(empty, 0) + ap(empty, 1) + ap(slow[0], 2),
                ap(slow[0], 3) + ap(slow[0], 4) + ap(slow[3], 5),
            ],
        ),
    ]:
        env = BuffetEnv(
            table, _profile(), observation="raster84", accounting=accounting, record=True
        )
        env.reset()
        rewards, rows = [], []
        done = False
        while not done:
            _, r, done, _, info = env.step(1)  # always the slow detector: k = ceil(250/100) - 1 = 2
            rewards.append(r)
            rows.append(info["row"])
            assert info["blocked"] == 2
        assert rows == [0, 3]
        assert rewards == pytest.approx(expected, abs=1e-12)
        assert [c.row for c in env.credits] == [0, 1, 2, 3, 4, 5] or accounting == "paper"
        assert sorted(c.row for c in env.credits) == list(range(6))  # each frame credited once


def test_constant_velocity_follows_the_moving_box():
    """Streaming, the exact detector at frames 0 and 3: frame 5 gets frame 3's prediction
    two frames late. The box moves 4 px a frame, so constant velocity (estimated from the
    predictions of frames 0 and 3) puts it exactly on the object; holding falls short."""
    frames, exact = [], []
    for i in range(6):
        box = np.array([[10 + 4 * i, 10, 50 + 4 * i, 40]], np.float32)
        frames.append(Frame("s", i, i / 10, GroundTruth(box, [0])))
        exact.append(Detections(box, [0.9], [0]))
    ds = Dataset(ClassList(("car",)), (Sequence("s", 10.0, tuple(frames), 128, 48),))
    table = PredictionTable.build(
        ds,
        [
            PredictionSet("slow", "rgb", {"s": tuple(exact)}),
            PredictionSet("fast", "rgb", {"s": tuple(exact)}),
        ],
        max_age=3,
        images=False,
    )
    rewards = {}
    for method in ("hold", "constant-velocity"):
        env = BuffetEnv(
            table, _profile(), observation="raster84", accounting="streaming", extrapolation=method
        )
        env.reset()
        rewards[method] = [env.step(0)[1] for _ in range(2)]
    hold, cv = rewards["hold"], rewards["constant-velocity"]
    assert cv[0] == pytest.approx(hold[0], abs=1e-12)  # one prediction only: nothing to move
    late = frame_ap(frames[5].gt, exact[3], "coco")  # held two frames: 8 px behind
    assert late < 0.8
    assert hold[1] - cv[1] == pytest.approx(late - 1.0, abs=1e-12)


def test_blocking_is_cut_at_the_end_and_mean_ap(toy):
    table, _, _ = toy
    env = BuffetEnv(table, _profile(slow_ms=450.0), observation="raster84")
    env.reset()
    env.step(0)  # fast at 0 -> next decision at 1
    _, _, done, _, info = env.step(1)  # slow blocks 4, only 4 frames are left after frame 1
    assert info["blocked"] == 4 and done
    from edge_buffet.lab.oracle import run_policy
    from edge_buffet.stream.policies import SinglePolicy

    ap_fast, counts, _ = run_policy(env, SinglePolicy(0, "fast"))
    assert ap_fast == pytest.approx(table.fresh_ap("fast", "AP@0.5:0.95").mean(), abs=1e-12)
    assert counts.tolist() == [6, 0]


def test_raster_observation_shows_the_last_prediction(toy):
    table, _, _ = toy
    env = BuffetEnv(table, _profile(), observation="raster84")
    obs, _ = env.reset()
    assert obs.shape == (2, 84, 84) and obs[0].max() == 0 and (obs[1] == 255).all()  # nothing yet
    obs, *_ = env.step(0)
    assert obs[0].max() == round(0.9 * 255) and (obs[1] == 1).all()  # the box, one frame old
    ys, xs = np.nonzero(obs[0])
    assert xs.min() == int(13 / 64 * 84) and ys.min() == int(13 / 48 * 84)


def test_check_env_on_kitti():
    table = build_from_kitti(KITTI, ["0003"], max_age=4)
    env = BuffetEnv(table, load_profile("kitti-buffet"), observation="raster84")
    check_env(env, skip_render_check=True)
    assert env.fixed_k.tolist() == [0, 3]  # pointrcnn like FBNet, rrc like ResNet-50-FPN
    with pytest.raises(InputError, match="needs an image for every frame"):
        BuffetEnv(table, load_profile("kitti-buffet"), observation="rgb84")
    with pytest.raises(InputError, match="unknown accounting 'papr'"):
        BuffetEnv(table, load_profile("kitti-buffet"), observation="raster84", accounting="papr")
    with pytest.raises(InputError, match="no timing for detector"):
        BuffetEnv(table, load_profile("jetson-agx-xavier"), observation="raster84")


def test_streaming_never_credits_a_result_after_the_sequence(toy):
    table, _, _ = toy
    env = BuffetEnv(table, _profile(), observation="raster84", accounting="streaming", record=True)
    env.reset()
    for _ in range(4):
        env.step(0)  # fast at frames 0..3
    _, _, done, _, info = env.step(1)  # slow at frame 4 would answer at frame 6: after the end
    assert done and info["blocked"] == 1
    last = env.credits[-2:]
    assert [(c.row, c.detector, c.pred_row, c.new) for c in last] == [
        (4, 0, 3, False),
        (5, 0, 3, False),
    ]
