"""``train --sweep``: a sweep file's trials (grid x list, checked as train's command line),
run here and on a local Ray (Ray Tune), skipped when finished, resumed after a trial is
killed, the best of each setting picked by validation; ``evaluate --sweep``."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from cli_helpers import run as cli
from test_learn import PROFILE, _world

from edge_buffet.core.errors import InputError
from edge_buffet.rl.sweep import _cause, expand
from edge_buffet.stream.policies import OnnxPolicy

ROOT = Path(__file__).resolve().parent.parent
#: a Rainbow schedule for seconds, not hours: a checkpoint every 100 steps
CONFIG = "learning_starts: 100\neval_every: 100\ntarget_every: 100\neps_steps: 300\nbuffer: 4000\nhidden: 64\n"
SHARED = """table: w.npz
profile: toy.yaml
observation: raster84
train_sequences: [s0, s1, s2, s3, s4, s5]
val_sequences: s6,s7
threads: 1
precision: float32
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import yaml

    from edge_buffet.core.latency import profile_to_doc

    d = tmp_path_factory.mktemp("sweep")
    _world().save(d / "w.npz")
    (d / "toy.yaml").write_text(yaml.safe_dump(profile_to_doc(PROFILE)))
    (d / "cfg.yaml").write_text(CONFIG)
    return d


def _sweep(d: Path, name: str, body: str) -> Path:
    path = d / name
    path.write_text(SHARED + body)
    return path


def _result(run: Path) -> dict:
    return json.loads((run / "result.json").read_text())


def test_a_sweep_file_is_a_grid_crossed_with_a_list_of_trials(tmp_path):
    doc = {
        "table": "t.npz",
        "steps": 100,
        "grid": {"iou": [0.5, "coco"], "seed": [0, 1]},
        "trials": [{"name": "rb", "learner": "rainbow"}, {"name": "g", "learner": "guided"}],
    }
    sweep = expand(doc, tmp_path / "s.yaml")
    names = [t.name for t in sweep.trials]
    assert names == [
        "rb_iou=0.5_seed=0",
        "rb_iou=0.5_seed=1",
        "rb_iou=coco_seed=0",
        "rb_iou=coco_seed=1",
        "g_iou=0.5_seed=0",
        "g_iou=0.5_seed=1",
        "g_iou=coco_seed=0",
        "g_iou=coco_seed=1",
    ]
    first = sweep.trials[0]
    assert first.options == {
        "table": "t.npz",
        "steps": 100,
        "learner": "rainbow",
        "iou": 0.5,
        "seed": 0,
    }
    assert first.varied == {"learner": "rainbow", "iou": 0.5, "seed": 0}
    # no labels: the varying options name the folders; a lone value is a list of one
    plain = expand(
        {"observation": ["rgb84", "raster84+state"], "grid": {"seed": 3}}, tmp_path / "p.yaml"
    )
    assert [t.name for t in plain.trials] == ["trial"]
    lst = expand(
        {"trials": [{"observation": "rgb84"}, {"observation": "raster84+state"}]},
        tmp_path / "l.yaml",
    )
    assert [t.name for t in lst.trials] == ["observation=rgb84", "observation=raster84+state"]
    for bad, msg in [
        ({"grid": {"iou": []}}, "grid: 'iou' has no values"),
        ({"out": "x"}, "'out' is set by the sweep itself"),
        ({"trials": [{"seed": 1}, {"seed": 1}]}, "share the folder 'trial'"),
        ({"grid": {"seed": [1, 2]}, "trials": [{"seed": 3}]}, "sets seed, which the grid varies"),
        ({"trials": []}, "trials must be a non-empty list"),
        ({"cpus_per_trial": 0}, "cpus_per_trial must be a whole number"),
        ([1, 2], "a sweep file is a mapping"),
    ]:
        with pytest.raises(InputError, match=msg.replace("(", r"\(")) as err:
            expand(bad, tmp_path / "bad.yaml")
        assert str(err.value).startswith(str(tmp_path / "bad.yaml")) and "\n" not in str(err.value)


def test_a_ray_trial_error_is_told_by_its_cause():
    err = RuntimeError(
        "\x1b[36mray::ImplicitFunc.train()\x1b[39m (pid=7, ip=10.0.0.1)\nTraceback (most recent "
        'call last):\n  File "x.py", line 1, in f\n\x1b[31mValueError: boom\x1b[0m\n'
    )
    assert _cause(err) == "ValueError: boom"


def test_bad_trials_are_refused_before_any_training(world, capsys):
    d = world
    cases = [
        ("grid:\n  iou: [0.5, 0.9]\n", "trial iou=0.9: no IoU setting '0.9'"),
        ("learner: guidd\n", "invalid choice: 'guidd'"),
        ("stpes: 10\n", "'stpes' is not a train option (did you mean 'steps'?)"),
        ("steps: -3\n", "--steps"),
    ]
    for i, (body, msg) in enumerate(cases):
        path = _sweep(d, f"bad{i}.yaml", body)
        capsys.readouterr()
        assert cli(f"train --sweep {path} --out {d}/bad-runs{i}") == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"edge-buffet: error: {path}") and msg in err, err
        assert "\n" not in err and not (d / f"bad-runs{i}").exists()
    assert cli(f"train --sweep {d}/bad0.yaml --out {d}/x --steps 5") == 2
    assert "--steps goes in" in capsys.readouterr().err
    assert cli(f"train --out {d}/x --profile toy") == 2
    assert "--table is required (or --sweep" in capsys.readouterr().err
    # --dry-run alone would train for real into a run folder: refused
    assert cli(f"train --table {d}/w.npz --profile {d}/toy.yaml --out {d}/x --dry-run") == 2
    assert "--dry-run are for --sweep" in capsys.readouterr().err and not (d / "x").exists()
    # trials of one setting validated on different sequences do not compare: refused
    folds = _sweep(d, "folds.yaml", "grid:\n  val_sequences: [[s6], [s7]]\n")
    assert cli(f"train --sweep {folds} --out {d}/folds --dry-run") == 2
    assert "the trials at IoU coco are validated differently" in capsys.readouterr().err
    # a run folder that is not this sweep's, or a damaged trial record: refused, untouched
    path = _sweep(d, "one.yaml", "steps: 10\n")
    for name, text in (("log.csv", "step\n"), ("trial.json", '{"pid": 1}')):
        run = d / f"foreign-{name}" / "trial"
        run.mkdir(parents=True)
        (run / name).write_text(text)
        assert cli(f"train --sweep {path} --out {run.parent}") == 2
        err = capsys.readouterr().err
        assert ("not this sweep's" in err or "not a sweep trial's record" in err) and "\n" == err[
            -1
        ]
        assert [p.name for p in run.iterdir()] == [name] and (run / name).read_text() == text


def test_a_sweep_runs_here_and_on_ray_alike_and_picks_by_validation(world, capsys):
    d = world
    path = _sweep(
        d,
        "s.yaml",
        "grid:\n  iou: [0.5, coco]\n"
        "trials:\n  - {name: rainbow, config: cfg.yaml, steps: 300}\n"
        "  - {name: guided, learner: guided, rounds: 1, epochs: 4, members: 1}\n",
    )
    out = d / "local"
    assert cli(f"train --sweep {path} --out {out} --quiet") == 0
    names = ["rainbow_iou=0.5", "rainbow_iou=coco", "guided_iou=0.5", "guided_iou=coco"]
    manifest = json.loads((out / "sweep.json").read_text())
    assert [t["name"] for t in manifest["trials"]] == names and all(
        t["done"] for t in manifest["trials"]
    )
    for setting, short in (("AP@0.5", "0.5"), ("AP@0.5:0.95", "coco")):
        trials = [t for t in manifest["trials"] if t["setting"] == setting]
        assert len(trials) == 2
        top = max(trials, key=lambda t: t["val_ap"])
        assert manifest["best"][setting]["trial"] == top["name"]
        best = OnnxPolicy(out / "best" / f"policy-{short}.onnx")
        assert best.meta.doc["val_ap"] == pytest.approx(top["val_ap"], abs=1e-12)
        assert best.meta.text("setting", "") == setting
    for n in names:  # each trial is a normal run folder with its settings and its policy
        run = out / n
        assert (run / "best.pt").is_file() and (run / "log.csv").is_file()
        assert json.loads((run / "trial.json").read_text())["settings"]["table"] == str(d / "w.npz")
        assert (out / "policies" / f"{n}.onnx").is_file()
    stamps = {n: (out / n / "result.json").stat().st_mtime_ns for n in names}
    capsys.readouterr()
    assert cli(f"train --sweep {path} --out {out}") == 0  # all finished: nothing is trained again
    assert "4 finished already, 0 to run" in capsys.readouterr().err
    assert stamps == {n: (out / n / "result.json").stat().st_mtime_ns for n in names}
    # a folder of other settings is refused, and nothing in it is touched
    before = (out / "sweep.json").read_text()
    other = _sweep(
        d,
        "s2.yaml",
        "grid:\n  iou: [0.5, coco]\ntrials:\n  - {name: rainbow, config: cfg.yaml, steps: 200}\n"
        "  - {name: guided, learner: guided, rounds: 1, epochs: 4, members: 1}\n",
    )
    assert cli(f"train --sweep {other} --out {out}") == 2
    err = capsys.readouterr().err
    assert "rainbow_iou=0.5: this trial was run with steps 300, the sweep now says 200" in err
    fewer = _sweep(d, "s3.yaml", "trials:\n  - {name: rainbow, config: cfg.yaml, steps: 300}\n")
    assert cli(f"train --sweep {fewer} --out {out}") == 2
    assert (
        "holds another sweep's trials (rainbow_iou=0.5, rainbow_iou=coco, guided_iou=0.5, ... are not in"
        in (capsys.readouterr().err)
    )
    assert stamps == {n: (out / n / "result.json").stat().st_mtime_ns for n in names}
    assert (out / "sweep.json").read_text() == before and not (out / "rainbow").exists()
    # threads say how a trial runs, not what it learns: another count is no other trial
    faster = d / "s4.yaml"
    faster.write_text(path.read_text().replace("threads: 1\n", "threads: 2\n"))
    assert cli(f"train --sweep {faster} --out {out}") == 0
    assert "4 finished already, 0 to run" in capsys.readouterr().err

    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        assert cli(f"train --sweep {path} --out {d}/ray --engine ray --quiet") == 0
        big = _sweep(d, "big.yaml", "cpus_per_trial: 64\nsteps: 10\n")
        capsys.readouterr()
        assert cli(f"train --sweep {big} --out {d}/big --engine ray") == 2
        assert "cpus_per_trial is 64 but the largest Ray node has 2 CPUs" in capsys.readouterr().err
    finally:
        ray.shutdown()
    for n in names:  # float32 with one thread: the same numbers on either engine
        assert _result(d / "ray" / n)["val_ap"] == _result(out / n)["val_ap"]
        a, b = (
            OnnxPolicy(out / "policies" / f"{n}.onnx"),
            OnnxPolicy(d / "ray" / "policies" / f"{n}.onnx"),
        )
        c = a.meta.channels or 1
        for obs in np.random.default_rng(0).integers(0, 256, (4, c, 84, 84), dtype=np.uint8):
            np.testing.assert_array_equal(a.q_values(obs), b.q_values(obs))

    capsys.readouterr()
    assert (
        cli(
            f"evaluate --table {d}/w.npz --profile {d}/toy.yaml --sweep {out} --sequences s8,s9 --no-probe"
        )
        == 0
    )
    text = capsys.readouterr().out
    sweep_part = text[text.index("Sweep trials") :]
    for n in names:
        assert n in sweep_part
    picked = [ln.split()[1] for ln in sweep_part.splitlines() if ln.startswith("* ")]
    assert sorted(picked) == sorted(b["trial"] for b in manifest["best"].values())


def _launch(cmd: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "edge_buffet", *cmd],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _wait_for(check, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not check():
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended first: {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out")
        time.sleep(0.02)


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_a_killed_trial_resumes_from_its_checkpoint(world, engine):
    """local: the whole sweep is killed while its second trial runs; the next run skips the
    first and resumes the second. ray: the second trial's process is killed; Tune runs it
    again, resuming, within the same sweep."""
    d = world
    if engine == "ray":
        pytest.importorskip("ray")
    path = _sweep(
        d,
        f"k-{engine}.yaml",
        "config: cfg.yaml\ncpus_per_trial: 1\ntrials:\n  - {name: short, steps: 200}\n"
        "  - {name: long, steps: 2500}\n",
    )
    out = d / f"killed-{engine}"
    if engine == "ray":  # both run at once on 2 CPUs: wait for the long one's checkpoint
        proc = _launch(["train", "--sweep", str(path), "--out", str(out), "--engine", "ray"])
    else:
        proc = _launch(["train", "--sweep", str(path), "--out", str(out)])
    ckpt = out / "long" / "last.pt"
    _wait_for(lambda: ckpt.is_file() and (out / "short" / "result.json").is_file(), proc)
    if engine == "local":
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        assert not (out / "long" / "result.json").exists()
        short = (out / "short" / "result.json").read_text()
        rerun = _launch(["train", "--sweep", str(path), "--out", str(out)])
        _, err = rerun.communicate(timeout=300)
        assert rerun.returncode == 0, err
        assert "1 finished already, 1 to run" in err
        assert (out / "short" / "result.json").read_text() == short  # not trained again
    else:
        pid = json.loads((out / "long" / "trial.json").read_text())["pid"]
        assert pid != proc.pid
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    res = _result(out / "long")
    assert 100 <= res["resumed_from"] < 2500 and res["step"] == 2500, res
    assert f"long: validation AP {res['val_ap']:.4f}" in err and "resumed at step" in err
    manifest = json.loads((out / "sweep.json").read_text())
    assert [t["done"] for t in manifest["trials"]] == [True, True]


def test_the_kitti_example_sweep_is_run_sh_as_one_file(tmp_path, capsys):
    """examples/kitti/sweep.yaml on the bundled KITTI subset (its two sequences standing in
    for the split): 15 trials, every one checked; a dry run lists them and trains none."""
    import shutil

    src = (ROOT / "examples" / "kitti" / "sweep.yaml").read_text()
    assert (
        cli(
            f"table build --from kitti --root {ROOT}/tests/data/kitti-tracking --out {tmp_path}/k.npz --quiet"
        )
        == 0
    )
    text = src.replace("table: ../../build/kitti-table.npz", "table: k.npz")
    lines = text.splitlines()
    for i, ln in enumerate(lines):
        if ln.startswith("train_sequences:"):
            lines[i] = 'train_sequences: ["0001"]'
        elif ln.startswith("val_sequences:"):
            lines[i] = 'val_sequences: ["0003"]'
    (tmp_path / "sweep.yaml").write_text("\n".join(lines) + "\n")
    shutil.copy(ROOT / "examples" / "kitti" / "config.yaml", tmp_path / "config.yaml")
    capsys.readouterr()
    assert cli(f"train --sweep {tmp_path}/sweep.yaml --out {tmp_path}/runs --dry-run") == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"sweep {tmp_path}/sweep.yaml: 15 trials, checked"
    listed = [ln.split(" (new): ") for ln in out[1:]]
    assert len(listed) == 15 and all(len(x) == 2 for x in listed)
    learners = [
        "rainbow-decision",
        "rainbow-frame",
        "rainbowall",
        "guided-rollout",
        "guided-oracle",
    ]
    assert [n for n, _ in listed] == [
        f"{a}_iou={s}" for a in learners for s in ("coco", "0.5", "0.7")
    ]
    oracle = dict(listed)["guided-oracle_iou=0.7"]
    for part in (
        "--learner guided",
        "--target oracle",
        "--iou 0.7",
        "--observation raster84+state-noimage",
    ):
        assert part in oracle
    assert f"--config {tmp_path}/config.yaml" in dict(listed)["rainbow-frame_iou=coco"]
    assert not (tmp_path / "runs").exists()
