"""What a non-editable install gets: the wheel carries the demo buffet and the profiles."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_wheel_ships_the_demo_buffet_and_the_profiles(tmp_path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(ROOT),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    (wheel,) = tmp_path.glob("edge_buffet-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for p in (ROOT / "edge_buffet" / "assets").rglob("*"):
        if p.is_file() and p.suffix in (".onnx", ".yaml", ".md"):
            assert str(p.relative_to(ROOT)) in names
    assert "edge_buffet/assets/profiles/jetson-agx-xavier.yaml" in names
    assert "edge_buffet/assets/demo/portfolio.yaml" in names
    assert (ROOT / "profiles").resolve() == (ROOT / "edge_buffet" / "assets" / "profiles")
