"""The Dockerfile, checked without a Docker engine: targets, pinned bases, COPY sources,
runtime dependencies only, a non-root user, the entrypoint."""

import re
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+
ROOT = Path(__file__).resolve().parent.parent


def _parse():
    text = (ROOT / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)  # line continuations
    args, stages, current = {}, {}, None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        op, _, rest = line.partition(" ")
        op = op.upper()
        if op == "ARG" and current is None:
            name, _, value = rest.partition("=")
            args[name.strip()] = value.strip()
        elif op == "FROM":
            m = re.match(r"(\S+)\s+AS\s+(\S+)", rest, re.I)
            assert m, f"FROM without a stage name: {line}"
            image = re.sub(r"\$\{(\w+)\}", lambda g: args[g.group(1)], m.group(1))
            current = stages[m.group(2)] = {"image": image, "ops": []}
        elif current is not None:
            current["ops"].append((op, rest))
    return args, stages


def test_targets_and_pinned_base_images():
    _, stages = _parse()
    assert set(stages) == {"cpu", "jetson"}
    for name, st in stages.items():
        repo, _, tag = st["image"].rpartition(":")
        assert repo and tag and tag != "latest" and re.search(r"\d", tag), (name, st["image"])
    assert stages["jetson"]["image"].startswith("nvcr.io/nvidia/l4t-")


@pytest.mark.parametrize("stage", ["cpu", "jetson"])
def test_copy_sources_exist_and_are_not_ignored(stage):
    _, stages = _parse()
    ignore = (ROOT / ".dockerignore").read_text().split()
    allowed = {p[1:].rstrip("/") for p in ignore if p.startswith("!")}
    copies = [rest.split()[:-1] for op, rest in stages[stage]["ops"] if op == "COPY"]
    assert copies
    for sources in copies:
        for src in sources:
            assert (ROOT / src).exists(), src
            assert src.rstrip("/") in allowed, f"{src} is excluded by .dockerignore"


@pytest.mark.parametrize("stage", ["cpu", "jetson"])
def test_runtime_dependencies_only_non_root_and_the_entrypoint(stage):
    _, stages = _parse()
    ops = stages[stage]["ops"]
    runs = " ".join(rest for op, rest in ops if op == "RUN")
    installs = re.findall(r"pip install [^&]*", runs)
    # the package with the ONNX Runtime of the target, nothing of training
    extra = {"cpu": "cpu", "jetson": "gpu"}[stage]
    assert any(f'".[{extra}]"' in i for i in installs), installs
    assert not re.search(r"torch|\[train\]|\[dev\]", runs)
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not any(d.startswith("torch") for d in deps)
    users = [rest for op, rest in ops if op == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert [rest for op, rest in ops if op == "ENTRYPOINT"][-1] == '["edge-buffet"]'
    cmd = [rest for op, rest in ops if op == "CMD"][-1]
    assert cmd.startswith('["run"')  # docker run IMAGE: the bundled demo


def test_jetson_lists_the_gpu_providers_first():
    _, stages = _parse()
    ops = stages["jetson"]["ops"]
    cmd = [rest for op, rest in ops if op == "CMD"][-1]
    assert '"tensorrt,cuda,cpu"' in cmd
    runs = " ".join(rest for op, rest in ops if op == "RUN")
    assert "CUDAExecutionProvider" in runs  # the build fails without the GPU build of ORT
