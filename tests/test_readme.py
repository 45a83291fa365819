"""The README's fault table lists exactly what is tested: every row names the tests that
check it, every test it names exists, and every test of the fault and fuzz suites is
named by a row."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
#: the suites whose every test is a row (or part of one) of the fault table
FAULT_SUITES = ("test_run_outputs.py", "test_run_stop.py", "test_run_faults.py", "test_fuzz*.py")


def _fault_table() -> list[tuple[str, list[str]]]:
    """(fault, test names) per row of the README table headed ``| fault |``."""
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| fault |"))
    header = [c.strip() for c in lines[start].strip("|").split("|")]
    assert header == ["fault", "what the runtime does", "tested by"], header
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        assert len(cells) == 3, line
        rows.append((cells[0], re.findall(r"`(test_\w+)`", cells[2])))
    return rows


def _tests(paths) -> dict[str, Path]:
    """Test function name -> file, for the test modules ``paths``."""
    out: dict[str, Path] = {}
    for path in paths:
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test_"):
                out[node.name] = path
    return out


def test_every_row_of_the_fault_table_names_tests_that_exist():
    rows = _fault_table()
    assert len(rows) >= 25
    known = _tests(TESTS.glob("test_*.py"))
    for fault, names in rows:
        assert names, f"the fault table's row {fault!r} names no test"
        missing = [n for n in names if n not in known]
        assert not missing, f"row {fault!r} names tests that do not exist: {missing}"


def test_every_fault_and_fuzz_test_is_in_the_fault_table():
    named = {n for _, names in _fault_table() for n in names}
    suites = _tests(p for pattern in FAULT_SUITES for p in TESTS.glob(pattern))
    assert len(suites) >= 50
    left = sorted(f"{p.name}::{n}" for n, p in suites.items() if n not in named)
    assert not left, f"tests of the fault suites that the README's fault table leaves out: {left}"
