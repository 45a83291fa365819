"""``make bench``'s report: a benchmark's speed rows are read from its printout and
written, with the machine, between the README's speed-table markers (nothing else of the
README changes)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _report():
    spec = importlib.util.spec_from_file_location("bench_report", ROOT / "bench" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_benchmark_prints_its_speed_rows_and_the_report_writes_them(tmp_path):
    report = _report()
    out = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "bench_table.py"), "--frames", "300"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout.splitlines()
    rows = [json.loads(ln[len(report.MARK) :]) for ln in out if ln.startswith(report.MARK)]
    assert len(rows) == 1
    r = rows[0]
    assert r["what"].startswith("prediction table of 300 frames, 4 detectors")
    assert r["figure"].startswith("save ") and " ms (best of 5)" in r["figure"]
    assert r["verdict"] == "met" or r["verdict"].startswith("NOT met (")
    rows[0]["bench"] = "bench_table.py"
    rows.append(
        {
            "what": "a | b",
            "figure": "1.0x",
            "target": ">= 2x",
            "verdict": "NOT met (1.0x)",
            "bench": "x.py",
        }
    )
    readme = tmp_path / "README.md"
    readme.write_text(f"# T\n\nbefore\n\n{report.BEGIN}\nold table\n{report.END}\n\nafter\n")
    report.write_readme(["- CPU: test CPU, 2 cores", "- date: today"], rows, readme)
    text = readme.read_text()
    assert text.startswith("# T\n\nbefore\n\n") and text.endswith(f"{report.END}\n\nafter\n")
    assert (
        "old table" not in text
        and "One `make bench` run (CPU: test CPU, 2 cores; date: today)" in text
    )
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    assert lines[0] == "| what | figure | target | met | bench |"
    assert lines[1].startswith(f"| {r['what']} | {r['figure']} |") and lines[1].endswith(
        "| `bench_table.py` |"
    )
    assert lines[2] == "| a \\| b | 1.0x | >= 2x | NOT met (1.0x) | `x.py` |"
    report.write_readme(["- CPU: other"], rows[:1], readme)  # a second run replaces the first
    again = readme.read_text()
    assert again.count(report.BEGIN) == 1 and "(CPU: other)" in again and "a \\| b" not in again
    # rows read back from a report's summary write the same tables (make bench's README
    # part alone), and the scale-out rows also go between the Scaling out markers
    scale = {
        "what": "ray | sweep",
        "figure": "local 9 s, Ray 5 s (1.80x)",
        "target": "same",
        "verdict": "met",
        "bench": "bench_sweep.py",
    }
    report_md = tmp_path / "REPORT.md"
    report_md.write_text(
        "# Benchmark report\n\n## Machine\n\n- CPU: test CPU\n- date: today\n\n## Summary\n\n"
        + report.speed_table([*rows, scale])
        + "\n## bench_table.py\n\ntext\n"
    )
    machine, back = report.rows_of(report_md)
    assert machine == ["- CPU: test CPU", "- date: today"] and back == [*rows, scale]
    readme.write_text(
        f"a\n{report.BEGIN}\n{report.END}\nb\n{report.SCALE_BEGIN}\nold\n{report.SCALE_END}\nc\n"
    )
    done = subprocess.run(  # the command line's way: make bench's README part alone
        [
            sys.executable,
            str(ROOT / "bench" / "report.py"),
            "--readme-from",
            str(report_md),
            "--readme",
            str(readme),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert f"wrote the speed tables of {readme}" in done.stdout
    text = readme.read_text()
    part = text.split(report.SCALE_BEGIN, 1)[1].split(report.SCALE_END, 1)[0]
    assert part == (
        "\nMeasured by the same `make bench` run as *Speed* (CPU: test CPU; date: today):\n\n"
        "- ray | sweep: local 9 s, Ray 5 s (1.80x).\n"
    )
    assert text.endswith(f"{report.SCALE_END}\nc\n") and "old" not in text
