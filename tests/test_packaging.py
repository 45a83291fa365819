"""What a non-editable install gets: the wheel carries the demo buffet and the profiles."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def package_wheel(tmp_path_factory) -> Path:
    """The package's wheel, built once for this module (as a non-editable install gets it)."""
    folder = tmp_path_factory.mktemp("wheel")
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "-q", "-w", str(folder)],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    (wheel,) = folder.glob("edge_buffet-*.whl")
    return wheel


def test_wheel_ships_the_demo_buffet_and_the_profiles(package_wheel):
    names = set(zipfile.ZipFile(package_wheel).namelist())
    for p in (ROOT / "edge_buffet" / "assets").rglob("*"):
        if p.is_file() and p.suffix in (".onnx", ".yaml", ".md"):
            assert str(p.relative_to(ROOT)) in names
    assert "edge_buffet/assets/profiles/jetson-agx-xavier.yaml" in names
    assert "edge_buffet/assets/demo/portfolio.yaml" in names
    metadata = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(package_wheel).read(metadata).decode()
    # Ray comes only with the [scale] extra (the runtime set never pulls it in)
    assert "Provides-Extra: scale" in text
    ray_lines = [ln for ln in text.splitlines() if ln.startswith("Requires-Dist: ray")]
    assert ray_lines and all('extra == "scale"' in ln for ln in ray_lines)
    assert (ROOT / "profiles").resolve() == (ROOT / "edge_buffet" / "assets" / "profiles")


def _standin_wheel(folder: Path, name: str, version: str) -> Path:
    """An empty wheel of distribution ``name``: what pip needs to resolve and install it."""
    dist = name.replace("-", "_")
    info = f"{dist}-{version}.dist-info"
    files = {
        f"{dist}_standin/__init__.py": "",
        f"{info}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
        f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
        "Tag: py3-none-any\n",
    }
    files[f"{info}/RECORD"] = "".join(f"{n},,\n" for n in files) + f"{info}/RECORD,,\n"
    path = folder / f"{dist}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as zf:
        for n, text in files.items():
            zf.writestr(n, text)
    return path


def _pip(python: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """This environment's pip, working on the environment of ``python`` (pip --python)."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(python),
            "--disable-pip-version-check",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_onnx_runtime_comes_from_an_extra_so_a_gpu_build_is_kept(tmp_path, package_wheel):
    """The Jetson image installs NVIDIA's ``onnxruntime-gpu`` and then the package with its
    [gpu] extra; pip must then not select PyPI's CPU ``onnxruntime`` (the same module, a
    different distribution), which would take the CUDA and TensorRT providers away. Checked
    in a fresh venv, offline, with stand-in wheels of every dependency: the real package
    wheel, resolved with ``pip install --dry-run --report`` as the image does it."""
    import json

    wheels = tmp_path / "wheels"
    wheels.mkdir()
    package = Path(shutil.copy(package_wheel, wheels))
    for name, version in (
        ("numpy", "2.0.0"),
        ("onnx", "1.17.0"),
        ("opencv-python-headless", "4.10.0"),
        ("PyYAML", "6.0.2"),
        ("psutil", "6.0.0"),
        ("tqdm", "4.66.0"),
        ("onnxruntime", "1.20.0"),  # PyPI's CPU build: offered, so a resolver that wants it gets it
    ):
        _standin_wheel(wheels, name, version)
    gpu = _standin_wheel(tmp_path, "onnxruntime-gpu", "1.20.0")  # NVIDIA's, from its index

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    installed = _pip(python, "install", "--no-index", "--no-deps", str(gpu))
    assert installed.returncode == 0, installed.stderr

    def selected(requirement: str) -> set[str]:
        report = tmp_path / "report.json"
        res = _pip(
            python,
            "install",
            "--dry-run",
            "--no-index",
            "--find-links",
            str(wheels),
            "--report",
            str(report),
            requirement,
        )
        assert res.returncode == 0, res.stderr
        return {i["metadata"]["name"].lower() for i in json.loads(report.read_text())["install"]}

    base = {"edge-buffet", "numpy", "onnx", "opencv-python-headless", "pyyaml", "psutil", "tqdm"}
    assert selected(f"{package}[gpu]") == base  # the installed GPU build satisfies the extra
    assert selected(str(package)) == base  # no ONNX Runtime at all without an extra
    assert selected(f"{package}[cpu]") == base | {"onnxruntime"}  # the CPU build, when asked


def test_without_onnx_runtime_the_error_says_how_to_install_it(monkeypatch):
    from edge_buffet.core.errors import InputError
    from edge_buffet.detectors.onnxrt import create_session

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if absent
    with pytest.raises(InputError, match=r"not installed.*pip install 'edge-buffet\[cpu\]'"):
        create_session(ROOT / "edge_buffet" / "assets" / "demo" / "policy.onnx")


def test_without_ray_the_ray_engine_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    from edge_buffet.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import fails as if absent
    kitti = ROOT / "tests" / "data" / "kitti-tracking"
    out = tmp_path / "t.npz"
    args = ["table", "build", "--from", "kitti", "--root", str(kitti), "--out", str(out)]
    assert main([*args, "--engine", "ray", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'edge-buffet[scale]'" in err
    assert not out.exists()
