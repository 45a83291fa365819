"""What the code never does with what it reads: unsafe YAML, eval/exec, pickles."""

import re
from pathlib import Path

import pytest

from edge_buffet.core.errors import InputError
from edge_buffet.stream.sources import VideoSource, redact

SOURCES = sorted((Path(__file__).resolve().parent.parent / "edge_buffet").rglob("*.py"))


def _code(path: Path) -> str:
    # drop comments and docstring-ish lines that mention the calls
    return "\n".join(
        line for line in path.read_text().splitlines() if not line.strip().startswith("#")
    )


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: p.name)
def test_no_unsafe_loading(path):
    code = _code(path)
    assert not re.search(r"yaml\.(load|unsafe_load|full_load)\(", code), "use yaml.safe_load"
    assert not re.search(r"(?<![.\w])(eval|exec)\(", code)
    assert "allow_pickle=True" not in code and "pickle.load" not in code
    lines = code.splitlines()
    for i, line in enumerate(lines):  # the call and its next lines (arguments may wrap)
        near = " ".join(lines[i : i + 3])
        if "torch.load(" in line:
            assert "weights_only=True" in near, line
        if "np.load(" in line:
            assert "allow_pickle=False" in near, line


def test_stream_credentials_are_redacted():
    assert (
        redact("rtsp://admin:hunter2@10.0.0.5:554/stream") == "rtsp://admin:***@10.0.0.5:554/stream"
    )
    assert redact("http://cam.local/mjpeg") == "http://cam.local/mjpeg"
    cases = {
        "rtsp://admin:p@ss@host/1": "rtsp://admin:***@host/1",  # '@' in the password
        "rtsp://user:pa/ss@host:554/s": "rtsp://user:***@host:554/s",  # '/' in the password
        "rtsp://:onlypass@host/s": "rtsp://***@host/s",  # no user name
        "rtsp://tokenonly@host/s": "rtsp://***@host/s",
        "http://cam/x.mjpg?token=abc123&fps=10": "http://cam/x.mjpg?token=***&fps=10",
        "https://h/s?a=1&API_KEY=zz;Signature=q#f": "https://h/s?a=1&API_KEY=***;Signature=***#f",
        "http://u:pw@h/p?password=x": "http://u:***@h/p?password=***",
        "/data/video.mp4": "/data/video.mp4",
        "0": "0",
    }
    for raw, shown in cases.items():
        assert redact(raw) == shown, raw
    for secret in ("p@ss", "pa/ss", "onlypass", "abc123", "zz", "tokenonly"):
        assert all(secret not in redact(raw) for raw in cases)
    with pytest.raises(InputError) as exc:
        VideoSource("rtsp://admin:hunter2@127.0.0.1:9/none")  # nothing listens: cannot open
    assert "hunter2" not in str(exc.value) and "admin:***@" in str(exc.value)
