"""Run every benchmark in bench/ and write bench/REPORT.md: the machine, then each
benchmark's own printout (ratios in each are measured side by side in one run).

    .venv/bin/python bench/report.py [--kitti DIR] [--out bench/REPORT.md]
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCHES = [
    "bench_ap.py",
    "bench_table.py",
    "bench_synth.py",
    "bench_rl.py",
    "bench_learners.py",
    "bench_runtime.py",
    "bench_latency.py",
]


def fingerprint() -> list[str]:
    import numpy
    import onnxruntime
    import psutil

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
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
    args = ap.parse_args()
    parts = ["# Benchmark report\n", "Written by `make bench` (`python bench/report.py`).\n"]
    parts += ["\n## Machine\n\n", "\n".join(fingerprint()) + "\n"]
    for name in BENCHES:
        cmd = [sys.executable, str(ROOT / "bench" / name)]
        if name in ("bench_ap.py", "bench_rl.py", "bench_runtime.py", "bench_learners.py"):
            cmd += ["--kitti", str(args.kitti)]
        print(f"running {name} ...", flush=True)
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        took = time.perf_counter() - t0
        out = res.stdout.strip() or "(no output)"
        status = "" if res.returncode == 0 else f" (FAILED, exit {res.returncode})"
        parts.append(
            f"\n## {name}{status}\n\n`{' '.join(['python', 'bench/' + name, *cmd[2:]])}`, "
            f"{took:.0f} s\n\n```text\n{out}\n```\n"
        )
        if res.returncode:
            parts.append(f"\n```text\n{res.stderr.strip()[-2000:]}\n```\n")
        print(out)
    args.out.write_text("".join(parts))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
