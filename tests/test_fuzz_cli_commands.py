"""Fuzzing every other command's arguments (``run`` has tests/test_fuzz_cli.py): each
option and positional argument, one at a time, with hostile values on a tiny valid command.
Whatever the value, the command ends with status 0 (it ran) or 2 (one line
``edge-buffet: error: ...`` or argparse's ``edge-buffet COMMAND: error: ...``), never a
traceback, a hang or another status. The options come from the parser: a new one is fuzzed
without a change here."""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml
from cli_helpers import (
    HOSTILE,
    assert_ends_cleanly,
    fuzz_settings,
    leaf_commands,
    main_status,
    options_of,
    positionals_of,
    sandbox,
    subparser,
    time_limit,
)
from hypothesis import given
from hypothesis import strategies as st

from edge_buffet.cli import main
from edge_buffet.cli_types import output_file as _output_file

KITTI = Path(__file__).parent / "data" / "kitti-tracking"

#: one example may take this long at most (the slowest valid one, a detector export, ~2 s)
LIMIT_S = 30.0

#: options that name a file or folder to write: an absolute value is put under the working
#: folder (the tests may run as root, and "/" as a data set's --out would fill the machine's
#: root); a relative one is written in the fresh working folder anyway
OUTPUTS = {"--out", "--preview", "--plot"}

# (positionals by dest, options): one tiny valid command line; paths are absolute
Base = tuple[dict[str, list[str]], list[str]]


@dataclass(frozen=True)
class Command:
    path: tuple[str, ...]
    #: tiny valid command lines (world, working folder) -> Base; an example picks one
    bases: tuple[Callable[[SimpleNamespace, Path], Base], ...]
    #: hypothesis examples at the default FUZZ_EXAMPLES=60
    examples: int
    needs_torch: bool = False
    #: also fuzz this environment variable (its value is the example's value)
    env: str | None = None

    @property
    def id(self) -> str:
        return "-".join(self.path)

    def targets(self) -> list[str]:
        """What an example fuzzes: every option, every positional (by dest), the env var."""
        return [
            *options_of(*self.path),
            *positionals_of(*self.path),
            *([f"${self.env}"] if self.env else []),
        ]

    def argv(self, base: Base, target: str | None = None, value: str = "") -> list[str]:
        positionals, options = base
        positionals = dict(positionals)
        extra: list[str] = []
        if target in positionals:
            positionals[target] = [value]
        elif target is not None and target.startswith("-"):
            if target in OUTPUTS and value.startswith("/"):
                value = "." + value
            extra = [target, value]
        return [
            *self.path,
            *(v for dest in positionals_of(*self.path) for v in positionals.get(dest, [])),
            *options,
            *extra,
        ]


# ------------------------------------------------------------------ the tiny inputs


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SimpleNamespace:
    """A 3 x 6-frame synthetic data set, a prediction table of two recorded detectors on it
    (``a`` rgb, ``b`` lidar), their latency profile, a one-detector ONNX portfolio, a cheap
    ONNX model and a policy for it."""
    from onnx_models import cheap_image_model, fake_detector, fake_policy

    from edge_buffet.core.latency import parse_profile, profile_to_doc

    d = tmp_path_factory.mktemp("world")
    data = d / "data"
    argv = f"dataset synth --preset tiny --sequences 3 --frames 6 --out {data} --quiet"
    assert main(argv.split()) == 0
    coco = json.loads((data / "annotations.json").read_text())

    def results(shift: float, every: int) -> list[dict]:
        return [
            {
                "image_id": a["image_id"],
                "category_id": a["category_id"],
                "bbox": [a["bbox"][0] + shift, *a["bbox"][1:]],
                "score": 0.9,
            }
            for a in coco["annotations"][::every]
        ]

    (d / "a.json").write_text(json.dumps(results(0.0, 1)))
    (d / "b.json").write_text(json.dumps(results(1.0, 2)))
    table = d / "t.npz"
    argv = (
        f"table build --from coco --gt {data / 'annotations.json'} --pred a={d / 'a.json'} "
        f"--pred b={d / 'b.json'}:lidar --max-age 2 --out {table} --quiet"
    )
    assert main(argv.split()) == 0
    profile = d / "toy.yaml"
    doc = {
        "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
        "detectors": {"a": {"samples_ms": [50.0]}, "b": {"samples_ms": [250.0]}},
    }
    profile.write_text(yaml.safe_dump(profile_to_doc(parse_profile(doc))))
    fake_detector(d / "fake.onnx")
    portfolio = d / "buffet.yaml"
    portfolio.write_text(
        "classes: [car, pedestrian]\n"
        "detectors:\n"
        "  - {name: fake, modality: rgb, kind: onnx, model: fake.onnx}\n"
    )
    return SimpleNamespace(
        dir=d,
        data=data,
        gt=data / "annotations.json",
        table=table,
        profile=profile,
        portfolio=portfolio,
        model=cheap_image_model(d / "cheap.onnx"),
        policy=fake_policy(d / "policy.onnx", ["a", "b"]),
        frames=data / "rgb" / "train-000",
    )


@pytest.fixture(scope="module")
def trained(world) -> SimpleNamespace:
    """A one-iteration detector checkpoint and a 20-step Rainbow run on the world's table."""
    pytest.importorskip("torch")
    d = world.dir
    assert main([*DETECTOR_TRAIN, "--data", str(world.data), "--out", str(d / "det")]) == 0
    argv = [*AGENT_TRAIN, "--table", str(world.table), "--profile", str(world.profile)]
    assert main([*argv, "--out", str(d / "run")]) == 0
    return SimpleNamespace(checkpoint=d / "det" / "checkpoint.pt", run=d / "run")


DETECTOR_TRAIN = (
    "detector train --arch fbnet-fpn-lite --modality rgb --epochs 1 --batch-size 1 "
    "--max-iters 1 --warmup 0 --threads 1 --quiet"
).split()
AGENT_TRAIN = (
    "train --steps 20 --threads 1 --rounds 1 --epochs 1 --members 1 --observation raster84 --quiet"
).split()


# ---------------------------------------------------------------- the commands


def _s(*parts: object) -> list[str]:
    return [str(p) for p in parts]


COMMANDS = [
    Command(
        ("table", "build"),
        (
            lambda w, o: (
                {},
                _s("--from", "kitti", "--root", KITTI, "--sequences", "0003", "--max-age", 2)
                + _s("--detectors", "rrc,pointrcnn", "--out", o / "t.npz", "--quiet"),
            ),
            lambda w, o: (
                {},
                _s("--from", "coco", "--gt", w.gt, "--pred", f"a={w.dir / 'a.json'}")
                + _s("--pred", f"b={w.dir / 'b.json'}:lidar", "--image-root", w.data)
                + _s("--max-age", 2, "--out", o / "t.npz", "--quiet"),
            ),
            lambda w, o: (
                {},
                _s("--portfolio", w.portfolio, "--data", w.data, "--splits", "test")
                + _s("--max-age", 2, "--out", o / "t.npz", "--quiet"),
            ),
        ),
        examples=60,
    ),
    Command(
        ("table", "merge"),
        (
            lambda w, o: (
                {"tables": _s(w.table, w.table)},
                _s("--prefix", "x-", "--prefix", "y-", "--out", o / "m.npz", "--quiet"),
            ),
        ),
        examples=30,
    ),
    Command(("table", "show"), (lambda w, o: ({"table": _s(w.table)}, []),), examples=20),
    Command(
        ("profile", "show"),
        (
            lambda w, o: ({"profile": ["kitti-buffet"]}, []),
            lambda w, o: ({"profile": _s(w.profile)}, ["--json"]),
        ),
        examples=30,
    ),
    Command(
        ("profile", "list"),
        (lambda w, o: ({}, []),),
        examples=10,
        env="EDGE_BUFFET_PROFILE_PATH",
    ),
    Command(
        ("calibrate",),
        (
            lambda w, o: (
                {},
                _s("--model", f"cheap={w.model}", "--runs", 2, "--warmup", 0)
                + _s("--out", o / "p.yaml", "--quiet"),
            ),
            lambda w, o: (
                {},
                _s("--portfolio", w.portfolio, "--policy", w.policy, "--inputs", w.frames)
                + _s("--runs", 2, "--warmup", 0, "--fps", "10,30", "--out", o / "p.yaml")
                + _s("--device-name", "toy", "--quiet"),
            ),
        ),
        examples=50,
    ),
    Command(
        ("detector", "train"),
        (lambda w, o: ({}, [*DETECTOR_TRAIN[2:], *_s("--data", w.data, "--out", o / "det")]),),
        examples=25,
        needs_torch=True,
    ),
    Command(
        ("detector", "export"),
        (lambda w, o: ({}, _s("--checkpoint", w.checkpoint, "--out", o / "d.onnx")),),
        examples=12,
        needs_torch=True,
    ),
    Command(
        ("train",),
        (
            lambda w, o: (
                {},
                _s(*AGENT_TRAIN[1:], "--table", w.table, "--profile", w.profile)
                + _s("--out", o / "run"),
            ),
            lambda w, o: (
                {},
                _s(*AGENT_TRAIN[1:], "--table", w.table, "--profile", w.profile)
                + _s("--learner", "guided", "--out", o / "run"),
            ),
        ),
        examples=50,
        needs_torch=True,
    ),
    Command(
        ("export", "policy"),
        (lambda w, o: ({}, _s("--run", w.run, "--out", o / "p.onnx")),),
        examples=25,
        needs_torch=True,
    ),
    Command(
        ("evaluate",),
        (
            lambda w, o: (
                {},
                _s("--table", w.table, "--profile", w.profile, "--no-plots"),
            ),
            lambda w, o: (
                {},
                _s("--table", w.table, "--profile", w.profile, "--policy", w.policy)
                + _s("--lighting", "b,a", "--json", "--no-plots"),
            ),
        ),
        examples=50,
    ),
    Command(
        ("dataset", "export"),
        (lambda w, o: ({}, _s("--root", KITTI, "--sequences", "0003", "--out", o / "coco")),),
        examples=25,
    ),
    Command(
        ("dataset", "synth"),
        (
            lambda w, o: (
                {},
                _s("--preset", "tiny", "--sequences", 1, "--frames", 2)
                + _s("--out", o / "syn", "--quiet"),
            ),
        ),
        examples=50,
    ),
    Command(
        ("dataset", "check"),
        (
            lambda w, o: ({"data": _s(w.data)}, []),
            lambda w, o: (
                {"data": _s(w.gt)},
                _s("--table", w.table, "--profile", w.profile, "--lighting", "b,a"),
            ),
        ),
        examples=40,
    ),
]


def _world_for(command: Command, request: pytest.FixtureRequest) -> SimpleNamespace:
    w: SimpleNamespace = request.getfixturevalue("world")
    if command.needs_torch:
        t = request.getfixturevalue("trained")
        w = SimpleNamespace(**vars(w), **vars(t))
    return w


class _AnyPath:
    """A stand-in world: every attribute is a path."""

    def __getattr__(self, name: str) -> Path:
        return Path(name)


def test_every_command_is_fuzzed():
    fuzzed = {c.path for c in COMMANDS}
    assert len(fuzzed) == len(COMMANDS)
    assert fuzzed | {("run",)} == set(leaf_commands())  # run: tests/test_fuzz_cli.py


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c.id)
def test_every_option_is_fuzzed(command):
    """Each option and positional of the parser is a target, and so is each the bases use."""
    targets = command.targets()
    assert "--help" not in targets and len(set(targets)) == len(targets)
    parser_args = set(options_of(*command.path)) | set(positionals_of(*command.path))
    assert parser_args <= set(targets)
    w = _AnyPath()
    for make in command.bases:
        positionals, options = make(w, Path("o"))
        assert set(positionals) <= set(positionals_of(*command.path))
        used = {o for o in options if o.startswith("--")}
        assert used <= set(targets), used - set(targets)


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c.id)
def test_every_base_command_runs(command, request, capsys):
    """The fuzz starts from command lines that work: status 0, quickly."""
    w = _world_for(command, request)
    for make in command.bases:
        with sandbox() as cwd, time_limit(LIMIT_S):
            argv = command.argv(make(w, cwd))
            assert main(argv) == 0, (argv, capsys.readouterr().err)


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: c.id)
def test_a_hostile_value_ends_cleanly(command, request, capsys, monkeypatch):
    """One option, positional or environment variable at a time, a hostile value or short
    random text: status 0 or 2 with one error line, no traceback, within LIMIT_S."""
    w = _world_for(command, request)
    targets = command.targets()

    @fuzz_settings(command.examples)
    @given(
        target=st.sampled_from(targets),
        value=st.one_of(st.sampled_from(HOSTILE), st.text(max_size=12)),
        which=st.integers(0, len(command.bases) - 1),
    )
    def check(target: str, value: str, which: int) -> None:
        capsys.readouterr()
        with sandbox() as cwd, monkeypatch.context() as m:
            argv = command.argv(command.bases[which](w, cwd), target, value)
            if target.startswith("$"):
                if "\x00" in value:  # no environment can hold one
                    return
                m.setenv(target[1:], value)
            with time_limit(LIMIT_S):
                rc = main_status(argv)
        err = capsys.readouterr().err
        assert_ends_cleanly(argv, rc, err, " ".join(command.path))

    check()


#: numeric options whose range the library checks, with a one-line error naming the value
#: (every other int or float option has a range-checked type in the CLI)
CHECKED_BY_THE_LIBRARY = {
    ("profile", "show", "--quantile"),
    ("detector", "train", "--roi-samples"),
    ("detector", "train", "--input-scale"),
    ("dataset", "synth", "--width"),
    ("dataset", "synth", "--height"),
    ("dataset", "synth", "--lidar-beams"),  # choices
    ("dataset", "synth", "--lidar-lag"),
    ("dataset", "synth", "--stop-probability"),
}


def test_numeric_options_are_range_checked():
    """A bare int or float type takes 99999999999999999999, nan or -1: a new numeric option
    gets a bounded type (cli_types.bounded), or a line here if the library checks its range."""
    bare = {
        (*path, max(a.option_strings, key=len))
        for path in leaf_commands()
        for a in subparser(*path)._actions
        if a.type in (int, float)
    }
    assert bare == CHECKED_BY_THE_LIBRARY


def _file_outputs() -> list[tuple[tuple[str, ...], str]]:
    return [
        (path, max(a.option_strings, key=len))
        for path in leaf_commands()
        for a in subparser(*path)._actions
        if a.type is _output_file
    ]


def test_file_outputs_are_all_known():
    outputs = set(_file_outputs())
    assert {(("table", "build"), "--out"), (("run",), "--mot"), (("run",), "--video")} <= outputs
    assert len(outputs) >= 10


#: run's tiny command line (it is fuzzed in tests/test_fuzz_cli.py; here for its outputs)
RUN = Command(
    ("run",),
    (
        lambda w, o: (
            {},
            _s("--table", w.table, "--profile", w.profile, "--frames", 3, "--no-compare")
            + _s("--quiet", "--out", o / "out"),
        ),
    ),
    examples=0,
)


@pytest.mark.parametrize(
    ("path", "option"), _file_outputs(), ids=[f"{'-'.join(p)}{o}" for p, o in _file_outputs()]
)
def test_a_pipe_or_device_is_no_output_file(path, option, request, capsys):
    """/dev/null, /dev/stdout or a pipe as an output: refused before any work (a writer
    renames its finished temporary file over the target, which would replace the device)."""
    command = next((c for c in [*COMMANDS, RUN] if c.path == path), None)
    assert command is not None, path
    w = _world_for(command, request)
    with sandbox() as cwd:
        fifo = cwd / "pipe"
        os.mkfifo(fifo)
        argv = command.argv(command.bases[0](w, cwd), option, fifo.name)  # relative: kept
        capsys.readouterr()
        with time_limit(LIMIT_S):
            rc = main_status(argv)
        err = capsys.readouterr().err
        assert (
            rc == 2
            and f"argument {option}: " in err
            and "is a device, pipe or socket, not a file" in err
        ), err
        assert stat.S_ISFIFO(fifo.stat().st_mode)


#: what the fuzz found (each was a traceback, a hang or an empty error), as regressions:
#: (command, which base, option or positional, value, in the error line)
FOUND = [
    ("table-build", 0, "--max-age", "2147483648", "--max-age must lie in [0, 1000]"),
    ("calibrate", 0, "--runs", "99999999999999999999", "--runs must lie in [1, 100000]"),
    ("calibrate", 0, "--warmup", "2147483648", "--warmup must lie in [0, 10000]"),
    ("profile-show", 0, "--fps", "1e300", "frame rates must lie in [0.01, 1000]"),
    ("evaluate", 0, "--lighting", "1,2", "--lighting '1': not a detector of the buffet (a, b)"),
    ("evaluate", 1, "--detectors", "a", "--lighting 'b': not a detector of the buffet (a)"),
    ("dataset-check", 0, "--max-frames", "-1", "--max-frames must lie in [1, 1e+09]"),
    ("dataset-check", 1, "--lighting", "b,c", "--lighting 'c': not a detector of the buffet"),
    ("dataset-check", 0, "data", "\x85", "\\x85: file not found"),
    ("dataset-synth", 0, "--sequences", "2147483648", "--sequences must lie in [1, 10000]"),
    ("dataset-synth", 0, "--frames", "99999999999999999999", "--frames must lie in [1, 100000]"),
    ("dataset-synth", 0, "--cruise", "1,inf", "expected MIN,MAX (two finite numbers)"),
    ("dataset-synth", 0, "--stop-wait", "inf,inf", "expected MIN,MAX (two finite numbers)"),
    ("detector-train", 0, "--batch-size", "0", "--batch-size must lie in [1, 65536]"),
    ("detector-train", 0, "--lr", "nan", "--lr must lie in [0, 10]"),
    ("detector-train", 0, "--threads", "0", "--threads must lie in [1, 1024]"),
    ("detector-train", 0, "--threads", "2147483648", "--threads must lie in [1, 1024]"),
    ("detector-train", 0, "--epochs", "-1", "--epochs must lie in [1, 1e+06]"),
    ("detector-train", 0, "--warmup", "-1", "--warmup must lie in [0, 1e+09]"),
    ("detector-train", 0, "--max-iters", "-1", "--max-iters must lie in [0, 1e+12]"),
    ("detector-train", 0, "--folds", "-1", "--folds must lie in [0, 1000]"),
    ("detector-export", 0, "--height", "64", "--height and --width go together"),
    ("detector-export", 0, "--width", "99999999999999999999", "--width must lie in [16, 8192]"),
    ("train", 0, "--steps", "2147483648", "--steps must lie in [1, 1e+08]"),
    ("train", 1, "--members", "2147483648", "--members must lie in [1, 100]"),
    ("train", 1, "--rounds", "0", "--rounds must lie in [1, 1000]"),
    ("run", 0, "--policy", "random:-3", "random:SEED takes a seed in [0, 2**63 - 1], got '-3'"),
]


@pytest.mark.parametrize(
    ("command_id", "which", "target", "value", "message"),
    FOUND,
    ids=[f"{c}{t if t.startswith('-') else '-' + t}={v!r}" for c, _, t, v, _ in FOUND],
)
def test_what_the_fuzz_found(command_id, which, target, value, message, request, capsys):
    command = next(c for c in [*COMMANDS, RUN] if c.id == command_id)
    w = _world_for(command, request)
    with sandbox() as cwd:
        argv = command.argv(command.bases[which](w, cwd), target, value)
        capsys.readouterr()
        with time_limit(LIMIT_S):
            rc = main_status(argv)
    err = capsys.readouterr().err
    assert_ends_cleanly(argv, rc, err, " ".join(command.path))
    assert rc == 2 and message in err.strip().split("\n")[-1], err
