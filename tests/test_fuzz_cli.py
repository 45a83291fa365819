"""Fuzzing `edge-buffet run`'s arguments: every option, one at a time, with hostile values
on a tiny recorded-detector run. Whatever the value, the run ends with status 0 (it ran),
2 (one line `edge-buffet: error: ...`, naming what is wrong) or 3 (a lost live source),
never a traceback, a hang or another status."""

import os
from pathlib import Path

import pytest
from cli_helpers import HOSTILE, assert_ends_cleanly, sandbox
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_buffet.cli import build_parser, main

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def _run_options() -> list[str]:
    """Every option of `run` that takes a value (flags are fuzzed as themselves)."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    run_parser = sub.choices["run"]  # type: ignore[attr-defined]
    out = []
    for action in run_parser._actions:
        if action.option_strings and action.dest not in ("help", "out"):
            out.append(max(action.option_strings, key=len))
    return out


OPTIONS = _run_options()


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / "t.npz"
    cmd = (
        f"table build --from kitti --root {KITTI} --out {path} --sequences 0003 --max-age 2 --quiet"
    )
    assert main(cmd.split()) == 0
    return path


def test_every_run_option_is_fuzzed():
    assert {"--fps", "--policy", "--clock", "--video", "--modality-source"} <= set(OPTIONS)
    assert len(OPTIONS) >= 20


@FUZZ
@given(
    option=st.sampled_from(OPTIONS), value=st.one_of(st.sampled_from(HOSTILE), st.text(max_size=12))
)
def test_run_with_a_hostile_value_ends_cleanly(table, tmp_path, capsys, option, value):
    out = tmp_path / "out"
    base = [
        "run",
        "--table",
        str(table),
        "--profile",
        "kitti-buffet",
        "--frames",
        "3",
        "--no-compare",
        "--quiet",
        "--out",
        str(out),
        "--overwrite",
    ]
    capsys.readouterr()
    # a fresh working folder: a value may be a relative output path (--mot VALUE, ...), and
    # ../../etc/passwd must stay inside it (as root, /tmp/x/../../etc/passwd is the real one)
    with sandbox():
        try:
            rc = main([*base, option, value])
        except SystemExit as exc:  # argparse's own refusals (a value that looks like an option)
            rc = exc.code
    err = capsys.readouterr().err
    # ours ("edge-buffet: error: ...") or argparse's ("edge-buffet run: error: ...")
    assert_ends_cleanly([option, value], rc, err, "run", codes=(0, 2, 3))
