"""``table build --engine ray`` (the [scale] extra): on a local Ray of 2 CPUs, no network,
the table is the local build's, array for array; a failing shard is retried, then named."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from onnx_models import fake_detector

from edge_buffet.core.errors import InputError

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
ray = pytest.importorskip("ray")
pytest.importorskip("ray.data")

KITTI = Path(__file__).parent / "data" / "kitti-tracking"


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray for the module (starting one takes seconds), shut down after it."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def buffet(tmp_path_factory):
    """The ``tiny`` synthetic preset and a portfolio of two ONNX detectors."""
    from edge_buffet.data.synth import preset, write_dataset

    root = tmp_path_factory.mktemp("buffet")
    write_dataset(preset("tiny", seed=2), root / "data")
    fake_detector(root / "a.onnx", size=(72, 120))
    fake_detector(root / "b.onnx", size=(48, 64), mean=0.3)
    (root / "buffet.yaml").write_text(
        "classes: [car, pedestrian, cyclist]\n"
        "detectors:\n"
        "  - {name: a, modality: rgb, kind: onnx, model: a.onnx, options: {score_threshold: -10}}\n"
        "  - {name: b, modality: rgb, kind: onnx, model: b.onnx, options: {threads: 1}}\n"
    )
    return root


def _same(a, b) -> None:
    from edge_buffet.data.table import differences

    assert differences(a, b) == []


def test_portfolio_table_is_the_local_one(local_ray, buffet, tmp_path):
    from edge_buffet.cli import main
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.build import build_from_portfolio

    local = build_from_portfolio(buffet / "buffet.yaml", buffet / "data", max_age=3)
    out = tmp_path / "t.npz"
    args = ["table", "build", "--portfolio", str(buffet / "buffet.yaml"), "--data"]
    args += [str(buffet / "data"), "--max-age", "3", "--out", str(out), "--quiet"]
    assert main([*args, "--engine", "ray", "--workers", "2"]) == 0
    _same(PredictionTable.load(out), local)
    assert local.num_frames > 12 and len(local.sequences) > 1
    parts = sorted(p.name for p in (tmp_path / "t.npz.parts").iterdir())
    assert parts == sorted(f"{s.name}.npz" for s in local.sequences)  # written by the driver
    local.save(tmp_path / "local.npz")  # and the file too, bit for bit but the build time
    _same(PredictionTable.load(tmp_path / "local.npz"), PredictionTable.load(out))


def test_kitti_recorded_table_is_the_local_one(local_ray):
    from edge_buffet.lab.build import build_from_kitti
    from edge_buffet.lab.scale import RayEngine

    local = build_from_kitti(KITTI)
    with RayEngine() as engine:  # the recorded outputs: shards of ground truth and AP cache
        assert (engine.workers, engine.threads) == (2, 1)
        sharded = build_from_kitti(KITTI, engine=engine)
    assert len(local.sequences) == 2
    _same(sharded, local)
    assert ray.is_initialized()  # a Ray it did not start is left running


def _damage_one_frame(data: Path) -> tuple[str, Path, bytes]:
    """Overwrite one RGB image of the second sequence; returns the sequence, file, bytes."""
    from edge_buffet.data.coco import read_coco_dataset

    seq = read_coco_dataset(data / "annotations.json").sequences[1]
    path = Path(seq.frames[2].image_paths["rgb"])
    good = path.read_bytes()
    path.write_bytes(b"not an image")
    return seq.name, path, good


def test_a_shard_that_fails_once_is_retried(local_ray, buffet):
    from edge_buffet.lab.build import build_from_portfolio
    from edge_buffet.lab.scale import RayEngine

    local = build_from_portfolio(buffet / "buffet.yaml", buffet / "data", max_age=2)
    _, path, good = _damage_one_frame(buffet / "data")
    passes = []

    def progress(it, total, desc):  # repairs the frame before the retry runs
        passes.append((desc, total))
        if "retry" in desc:
            path.write_bytes(good)
        return it

    try:
        with RayEngine(attempts=2) as engine:
            again = build_from_portfolio(
                buffet / "buffet.yaml", buffet / "data", max_age=2, engine=engine, progress=progress
            )
    finally:
        path.write_bytes(good)
    assert ("detectors (retry 1)", 1) in passes  # only the failed frame ran again
    _same(again, local)


def test_a_shard_that_keeps_failing_is_named(local_ray, buffet):
    from edge_buffet.lab.build import build_from_portfolio
    from edge_buffet.lab.scale import RayEngine

    name, path, good = _damage_one_frame(buffet / "data")
    try:
        with pytest.raises(InputError) as err, RayEngine(attempts=2) as engine:
            build_from_portfolio(buffet / "buffet.yaml", buffet / "data", engine=engine)
    finally:
        path.write_bytes(good)
    message = str(err.value)
    assert len(message.splitlines()) == 1
    assert f"shard {name} failed 2 times" in message and "cannot read image" in message


def test_a_shard_task_that_keeps_failing_is_named(local_ray, tmp_path):
    import shutil

    from edge_buffet.lab.build import build_from_kitti
    from edge_buffet.lab.scale import RayEngine

    root = Path(shutil.copytree(KITTI, tmp_path / "kitti"))
    (root / "image_02" / "0001" / "000015.png").write_bytes(b"not an image")  # read by the shard
    with pytest.raises(InputError) as err, RayEngine(attempts=2) as engine:
        build_from_kitti(root, engine=engine)
    message = str(err.value)
    assert len(message.splitlines()) == 1
    assert "shard 0001 failed 2 times: cannot read image" in message and "000015.png" in message


def test_workers_and_threads_fit_the_cpus():
    from edge_buffet.lab.scale import MAX_AUTO_WORKERS, plan

    assert plan(None, 2, 2) == (2, 1) and plan(1, 2, 2) == (1, 2) and plan(4, 2, 2) == (4, 1)
    assert plan(None, 256, 64) == (MAX_AUTO_WORKERS, 8)  # 8 threads an actor: 256 // 32
    assert plan(2, 128, 16) == (2, 16)  # no more threads than a node has


def test_ray_options_need_the_ray_engine(tmp_path, capsys):
    from edge_buffet.cli import main

    out = str(tmp_path / "t.npz")
    base = ["table", "build", "--from", "kitti", "--root", str(KITTI), "--out", out]
    assert main([*base, "--workers", "2"]) == 2
    assert "--address and --workers need --engine ray" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "--engine", "ray", "--workers", "0"])
    assert "--workers must lie in [1, 1024], got '0'" in capsys.readouterr().err
