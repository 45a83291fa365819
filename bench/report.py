"""Run every benchmark in bench/ and write bench/REPORT.md: the machine, then each
benchmark's own printout (ratios in each are measured side by side in one run).

    .venv/bin/python bench/report.py [--kitti DIR] [--out bench/REPORT.md]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
from speedrow import MARK  # noqa: E402

BENCHES = [
    "bench_ap.py",
    "bench_table.py",
    "bench_synth.py",
    "bench_rl.py",
    "bench_learners.py",
    "bench_runtime.py",
    "bench_latency.py",
    "bench_evaluate.py",
    "bench_ray.py",
    "bench_sweep.py",
]
#: extra arguments per benchmark (besides --kitti where it takes one)
ARGS = {"bench_ray.py": ["--frames", "50"], "bench_sweep.py": ["--trials", "2"]}
KITTI = (
    "bench_ap.py",
    "bench_rl.py",
    "bench_runtime.py",
    "bench_learners.py",
    "bench_evaluate.py",
    "bench_sweep.py",
)
README = ROOT / "README.md"
BEGIN = "<!-- speed table: written by make bench (bench/report.py); edit there, not here -->"
END = "<!-- end of speed table -->"
SCALE_BEGIN = "<!-- scale-out figures: written by make bench (bench/report.py) -->"
SCALE_END = "<!-- end of scale-out figures -->"
SCALE_BENCHES = ("bench_ray.py", "bench_sweep.py")


def fingerprint() -> list[str]:
    import numpy
    import onnxruntime
    import psutil

    cpu = platform.processor() or platform.machine()
    flags: list[str] = []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu == (
                platform.processor() or platform.machine()
            ):
                cpu = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                have = set(line.split(":", 1)[1].split())
                flags = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in have]
    except OSError:
        pass
    if flags:  # what decides bf16's speed (AMX) and the kernels oneDNN picks
        cpu += f" ({', '.join(flags)})"
    lines = [
        f"- date: {dt.datetime.now(dt.timezone.utc).isoformat(timespec='seconds')}",
        f"- CPU: {cpu}, {os.cpu_count()} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB",
        f"- OS: {platform.platform()}",
        f"- Python {platform.python_version()}, numpy {numpy.__version__}, "
        f"onnxruntime {onnxruntime.__version__}",
    ]
    try:
        import torch

        lines.append(f"- torch {torch.__version__} (CPU)")
    except ImportError:
        pass
    load = os.getloadavg()
    lines.append(f"- load average before the run: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", type=Path, default=ROOT / "tests" / "data" / "kitti-tracking")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "REPORT.md")
    ap.add_argument(
        "--only", nargs="*", help="run only these benchmarks (the README is left as it is)"
    )
    ap.add_argument(
        "--no-readme", action="store_true", help="leave the README's speed table as it is"
    )
    ap.add_argument(
        "--readme-from",
        type=Path,
        metavar="REPORT.md",
        help="run nothing: write the README's tables from a report this script wrote",
    )
    ap.add_argument("--readme", type=Path, default=README, help="the README to write")
    args = ap.parse_args()
    if args.readme_from is not None:
        write_readme(*rows_of(args.readme_from), args.readme)
        print(f"wrote the speed tables of {args.readme} from {args.readme_from}")
        return
    parts = ["# Benchmark report\n", "Written by `make bench` (`python bench/report.py`).\n"]
    machine = fingerprint()
    rows: list[dict[str, str]] = []
    body: list[str] = []
    for name in args.only or BENCHES:
        cmd = [sys.executable, str(ROOT / "bench" / name), *ARGS.get(name, [])]
        if name in KITTI:
            cmd += ["--kitti", str(args.kitti)]
        print(f"running {name} ...", flush=True)
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        took = time.perf_counter() - t0
        lines = res.stdout.strip().splitlines()
        mine = [json.loads(ln[len(MARK) :]) for ln in lines if ln.startswith(MARK)]
        rows += [{**r, "bench": name} for r in mine]
        out = "\n".join(ln for ln in lines if not ln.startswith(MARK)) or "(no output)"
        status = "" if res.returncode == 0 else f" (FAILED, exit {res.returncode})"
        if res.returncode:
            rows.append(
                {"what": name, "figure": "FAILED", "target": "", "verdict": "", "bench": name}
            )
        body.append(
            f"\n## {name}{status}\n\n`{' '.join(['python', 'bench/' + name, *cmd[2:]])}`, "
            f"{took:.0f} s\n\n```text\n{out}\n```\n"
        )
        if res.returncode:
            body.append(f"\n```text\n{res.stderr.strip()[-2000:]}\n```\n")
        print(out)
    parts += ["\n## Machine\n\n", "\n".join(machine) + "\n"]
    parts += ["\n## Summary\n\n", speed_table(rows), *body]
    args.out.write_text("".join(parts))
    print(f"wrote {args.out}")
    if not args.only and not args.no_readme:
        write_readme(machine, rows, args.readme)
        print(f"wrote the speed tables of {args.readme}")


def speed_table(rows: list[dict[str, str]]) -> str:
    """The rows the benchmarks printed as one markdown table: what, figure, target, met."""
    out = "| what | figure | target | met | bench |\n|---|---|---|---|---|\n"
    for r in rows:
        cells = [r["what"], r["figure"], r["target"] or "", r["verdict"] or "", f"`{r['bench']}`"]
        out += "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |\n"
    return out


def _between(text: str, begin: str, end: str, content: str, where: Path) -> str:
    if begin not in text or end not in text:
        raise SystemExit(f"{where}: no markers {begin!r} ... {end!r}")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + begin + "\n" + content + end + tail


def write_readme(machine: list[str], rows: list[dict[str, str]], readme: Path = README) -> None:
    """The README's speed table (between its markers) from this run, with the machine, and
    the rows of the scale-out benchmarks again in *Scaling out* (between its markers)."""
    text = readme.read_text()
    facts = "; ".join(m.removeprefix("- ") for m in machine)
    table = f"\nOne `make bench` run ({facts}):\n\n" + speed_table(rows)
    text = _between(text, BEGIN, END, table, readme)
    if SCALE_BEGIN in text:
        scale = [r for r in rows if r["bench"] in SCALE_BENCHES]
        lines = "".join(f"- {r['what']}: {r['figure']}.\n" for r in scale)
        note = f"Measured by the same `make bench` run as *Speed* ({facts}):\n\n{lines}"
        text = _between(text, SCALE_BEGIN, SCALE_END, note, readme)
    readme.write_text(text)


def rows_of(report: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The machine lines and the summary rows of a REPORT.md this script wrote."""
    text = report.read_text()
    machine = text.split("## Machine\n\n", 1)[1].split("\n\n", 1)[0].splitlines()
    table = text.split("## Summary\n\n", 1)[1].split("\n\n", 1)[0].splitlines()[2:]
    rows = []
    for line in table:
        cells = [c.replace("\\|", "|").strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]
        what, figure, target, verdict, bench = cells
        rows.append(
            {
                "what": what,
                "figure": figure,
                "target": target,
                "verdict": verdict,
                "bench": bench.strip("`"),
            }
        )
    return machine, rows


if __name__ == "__main__":
    main()
