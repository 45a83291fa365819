from pathlib import Path

import cv2
import numpy as np
import pytest
from onnx_models import cheap_image_model, costly_image_model, vector_model

from edge_buffet.cli import main
from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import LatencyModel, load_profile
from edge_buffet.detectors.onnxrt import create_session, provider_name
from edge_buffet.lab.calibrate import calibrate, device_fingerprint


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("models")
    broken = d / "broken.onnx"
    broken.write_bytes(b"this is not an onnx file")
    return {
        "cheap": cheap_image_model(d / "cheap.onnx"),
        "costly": costly_image_model(d / "costly.onnx"),
        "vector": vector_model(d / "vector.onnx"),
        "broken": broken,
    }


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(d / f"{i:06d}.png"), rng.integers(0, 256, (90, 120, 3), dtype=np.uint8))
    return d


def test_calibrate_end_to_end(tmp_path, models, frames_dir, capsys):
    out = tmp_path / "this-cpu.yaml"
    argv = [
        "calibrate",
        "--model",
        f"cheap={models['cheap']}",
        "--model",
        f"costly={models['costly']}",
        "--model",
        f"vector={models['vector']}",
        "--model",
        f"broken={models['broken']}",
        "--runs",
        "20",
        "--warmup",
        "2",
        "--inputs",
        str(frames_dir),
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(argv) == 2  # one model failed; the others are calibrated and written
    captured = capsys.readouterr()
    assert "broken: FAILED: cannot load ONNX model" in captured.err
    assert "1 model(s) failed: broken" in captured.err
    assert "k@10fps" in captured.out
    p = load_profile(out)
    assert set(p.detectors) == {"cheap", "costly", "vector"}
    assert p.device.name == "this-cpu" and p.device.provenance.type == "measured"
    fp = p.device.provenance.fingerprint
    for key in (
        "cpu",
        "logical_cores",
        "ram_gib",
        "os",
        "python",
        "onnxruntime",
        "onnxruntime_providers",
    ):
        assert key in fp
    for name in ("cheap", "costly", "vector"):
        t = p.timing(name)
        assert len(t.samples_ms) == 20 and t.summary.n == 20
        assert t.provider == "CPUExecutionProvider"
    # the convolution stack is clearly slower than a mean
    assert p.timing("costly").summary.p50 > 5 * p.timing("cheap").summary.p50
    # image models get end-to-end timings on the real frames (resize included), others not
    assert len(p.timing("costly").end_to_end_samples_ms) == 20
    assert p.timing("cheap").end_to_end.mean >= p.timing("cheap").summary.p50 * 0.5
    assert p.timing("vector").end_to_end is None
    assert p.timing("costly").input_size == (64, 64)
    # a dispatch costs the end-to-end time where it was measured, else the model time
    assert LatencyModel(p, 10, "mean").latency_ms("costly") == p.timing("costly").end_to_end.mean
    assert LatencyModel(p, 10, "mean").latency_ms("vector") == p.timing("vector").summary.mean


def test_calibrate_policy_and_plot(tmp_path, models):
    pytest.importorskip("matplotlib")
    out, plot = tmp_path / "p.yaml", tmp_path / "hist.png"
    assert (
        main(
            [
                "calibrate",
                "--model",
                f"costly={models['costly']}",
                "--policy",
                str(models["cheap"]),
                "--runs",
                "5",
                "--warmup",
                "1",
                "--out",
                str(out),
                "--plot",
                str(plot),
                "--quiet",
            ]
        )
        == 0
    )
    p = load_profile(out)
    assert p.policy is not None and len(p.policy.samples_ms) == 5
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ctrl_c_keeps_what_was_measured(models):
    calls = {"n": 0}

    def progress(it, total, desc):
        for i, x in enumerate(it):
            calls["n"] += 1
            if desc.startswith("costly") and i == 7:
                raise KeyboardInterrupt
            yield x

    result = calibrate(
        {"cheap": models["cheap"], "costly": models["costly"], "vector": models["vector"]},
        "dev",
        runs=10,
        warmup=1,
        progress=progress,
    )
    assert result.incomplete and result.profile is not None
    assert result.profile.device.provenance.incomplete
    assert len(result.profile.timing("cheap").samples_ms) == 10
    assert len(result.profile.timing("costly").samples_ms) == 7  # what was measured before Ctrl-C
    assert "vector" not in result.profile.detectors


def test_all_failed_is_one_line_error(tmp_path, models, capsys):
    out = tmp_path / "p.yaml"
    assert (
        main(["calibrate", "--model", f"broken={models['broken']}", "--out", str(out), "--quiet"])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("edge-buffet: error: no model could be calibrated: broken")
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--model", "cheap"], "must look like NAME=PATH.onnx"),
        (["--model", "a=x.onnx", "--runs", "0"], "--runs must lie in [1, 100000], got '0'"),
        ([], "nothing to calibrate"),
        (
            ["--model", "a=x.onnx", "--providers", "cuda,tensorrtt"],
            "unknown execution provider 'tensorrtt'",
        ),
        (["--model", "a=x.onnx", "--inputs", "nowhere"], "input frames not found: nowhere"),
    ],
)
def test_calibrate_argument_errors(tmp_path, capsys, argv, message):
    from cli_helpers import main_status  # argparse's own refusals (--runs 0) exit

    assert main_status(["calibrate", *argv, "--out", str(tmp_path / "p.yaml"), "--quiet"]) == 2
    assert message in capsys.readouterr().err


def test_missing_provider_is_reported_not_silent(models):
    s = create_session(models["cheap"], ["cuda", "cpu"])
    assert s.requested == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    if "CUDAExecutionProvider" not in s.active:
        assert s.provider == "CPUExecutionProvider"
        assert any("CUDAExecutionProvider is not available" in w for w in s.warnings)
    assert provider_name("TensorRT") == "TensorrtExecutionProvider"
    with pytest.raises(InputError, match="ONNX model not found"):
        create_session(Path("missing.onnx"))


def test_fingerprint_is_plain_data():
    fp = device_fingerprint()
    assert fp["logical_cores"] >= 1 and fp["ram_gib"] > 0
    assert "CPUExecutionProvider" in fp["onnxruntime_providers"]


def test_calibrate_from_portfolio(tmp_path, models, capsys):
    portfolio = tmp_path / "buffet.yaml"
    portfolio.write_text(
        "schema: edge-buffet-portfolio/1\n"
        "detectors:\n"
        f"  - {{name: small, modality: rgb, kind: onnx, model: {models['cheap']}}}\n"
        "  - {name: replay, modality: lidar, kind: recorded}\n"
    )
    out = tmp_path / "p.yaml"
    assert (
        main(
            [
                "calibrate",
                "--portfolio",
                str(portfolio),
                "--runs",
                "3",
                "--warmup",
                "0",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert "replay (recorded) is not an ONNX model" in capsys.readouterr().err
    assert set(load_profile(out).detectors) == {"small"}
