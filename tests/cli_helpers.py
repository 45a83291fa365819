"""Running the command line from tests, and what the command-line fuzz tests share."""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings

from edge_buffet.cli import build_parser, main


def run(command: str, *extra: str) -> int:
    """main() on a command line written as one string (plus arguments that hold spaces)."""
    return main([*command.split(), *extra])


# ------------------------------------------------------------------------ command-line fuzz

#: values that broke parsers elsewhere: empty, signs, non-finite, huge, odd text, paths
HOSTILE = [
    "",
    " ",
    "-1",
    "0",
    "nan",
    "inf",
    "-inf",
    "1e309",
    "1e-300",
    "99999999999999999999",
    "0x10",
    ",",
    "a,,b",
    "=",
    "rgb=",
    "é",
    "\u202e",
    "../../etc/passwd",
    "/dev/null",
    "/",
    "no-such-file.onnx",
    "single:",
    "single:nope",
    "lighting:a",
    "random:-3",
    "best:",
    "device:",
    "wall:x",
    "x" * 300,
]

#: the example count FUZZ_EXAMPLES (default 60) means for a test written for ``n``
_SCALE = int(os.environ.get("FUZZ_EXAMPLES", "60")) / 60


def fuzz_settings(examples: int) -> settings:
    """Hypothesis settings of a fuzz test: ``examples`` at the default FUZZ_EXAMPLES=60,
    scaled by it; no deadline (the first example pays for imports)."""
    return settings(
        max_examples=max(1, round(examples * _SCALE)),
        deadline=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )


def subparser(*path: str) -> Any:
    """The parser of ``edge-buffet PATH...`` (e.g. ``subparser("table", "build")``)."""
    parser: Any = build_parser()
    for name in path:
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        parser = sub.choices[name]
    return parser


def leaf_commands(parser: Any = None, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every runnable command (``("table", "build")``, ..., ``("run",)``)."""
    parser = build_parser() if parser is None else parser
    subs = [a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction"]
    if not subs:
        return [prefix]
    out = []
    for name, sub in subs[0].choices.items():
        out += leaf_commands(sub, (*prefix, name))
    return out


def options_of(*path: str, skip: Sequence[str] = ("help",)) -> list[str]:
    """Every option of a command (its longest spelling), by the parser: a new option is in."""
    return [
        max(a.option_strings, key=len)
        for a in subparser(*path)._actions
        if a.option_strings and a.dest not in skip
    ]


def positionals_of(*path: str) -> list[str]:
    """The positional arguments of a (leaf) command, by their dest."""
    return [
        a.dest
        for a in subparser(*path)._actions
        if not a.option_strings and a.__class__.__name__ != "_SubParsersAction"
    ]


@contextlib.contextmanager
def sandbox() -> Iterator[Path]:
    """A fresh, empty working folder four levels down a new temporary folder: a relative
    value is written there, and ``../../etc/passwd`` stays inside (the tests may run as
    root, and /tmp/x/../../etc/passwd is the real one)."""
    with tempfile.TemporaryDirectory() as top:
        cwd = Path(top, "a", "b", "c", "d")
        cwd.mkdir(parents=True)
        with contextlib.chdir(cwd):
            yield cwd


class TooSlow(BaseException):
    """An example ran past its time limit (a BaseException: main() catches OSError)."""


@contextlib.contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`TooSlow` in the main thread after ``seconds`` (a hang fails, not waits)."""

    def expire(signum: int, frame: Any) -> None:
        raise TooSlow(f"ran past {seconds:g} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def main_status(argv: Sequence[str]) -> int:
    """main()'s exit status, argparse's own refusals (SystemExit) included."""
    try:
        return main(list(argv))
    except SystemExit as exc:  # a value that looks like an option, a bad choice, ...
        return exc.code if isinstance(exc.code, int) else 2


def assert_ends_cleanly(
    argv: Sequence[str], rc: int, err: str, command: str, codes: Sequence[int] = (0, 2)
) -> None:
    """Exit status in ``codes``, no traceback, and a status 2 ends in one error line:
    ours (``edge-buffet: error: ...``) or argparse's (``edge-buffet COMMAND: error: ...``)."""
    assert "Traceback" not in err, (argv, err)
    assert rc in codes, (argv, rc, err)
    if rc == 2:
        last = err.strip().split("\n")[-1]  # not splitlines(): a value may hold \x1e
        prefix = next(
            (
                p
                for p in ("edge-buffet: error: ", f"edge-buffet {command}: error: ")
                if last.startswith(p)
            ),
            None,
        )
        assert prefix is not None, (argv, err)
        assert last[len(prefix) :].strip(), (argv, err)  # it says what is wrong
