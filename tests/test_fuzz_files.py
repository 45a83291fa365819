"""Fuzzing every input file format through the loader the CLI uses, with binary garbage,
truncated copies of a valid file, huge numbers and lines, claims of billions and values out
of range: the loader returns a valid object, or raises the one-line InputError that names
the file; never another exception, and memory stays bounded by what the file holds.

FUZZ_EXAMPLES (default 100, as in test_fuzz.py) scales the hypothesis examples; the
byte-level fuzzers run a quarter of it, each example loading a whole file."""

from __future__ import annotations

import contextlib
import json
import os
import struct
import sys
import tracemalloc
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.core.errors import MAX_MESSAGE, InputError
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence

sys.path.insert(0, str(Path(__file__).parent))
from onnx_models import fake_detector, fake_policy

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "100"))
BYTE_FUZZ = settings(
    max_examples=max(5, EXAMPLES // 4),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_RNG = np.random.default_rng(7)
#: binary content no format of ours holds
GARBAGE = {
    "random": _RNG.bytes(4096),
    "nul": b"\x00" * 1024,
    "invalid-utf8": b"\xff\xfe\xfd" + b"\x80\xc3" * 200,
    "png-then-junk": PNG_MAGIC + _RNG.bytes(512),
    "zip-then-junk": b"PK\x03\x04" + _RNG.bytes(512),
    "empty": b"",
}


def _cuts(n: int) -> list[int]:
    """Where to truncate a file of n bytes: at the start, in the middle, near the end."""
    return sorted({1, 7, n // 4, n // 2, (3 * n) // 4, n - 9, n - 1} - {0, n})


def expect(load: Callable[[], Any], path: str | Path) -> Any:
    """``load()``'s value, or None when it raised InputError: one line, naming ``path``'s
    file, at most MAX_MESSAGE characters. Any other exception fails the test."""
    try:
        return load()
    except InputError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "\r" not in msg, msg
        assert len(msg) <= MAX_MESSAGE, len(msg)
        assert Path(path).name in msg, f"{Path(path).name!r} not in {msg!r}"
        return None


def refused(load: Callable[[], Any], path: str | Path, match: str = "") -> str:
    """Like :func:`expect`, but the load must fail; returns the message."""
    with pytest.raises(InputError) as info:
        load()
    expect(lambda: (_ for _ in ()).throw(info.value), path)
    assert match in str(info.value), str(info.value)
    return str(info.value)


@contextlib.contextmanager
def bounded_memory(mib: float) -> Iterator[None]:
    """The block's peak Python/NumPy allocation stays under ``mib`` MiB (tracemalloc)."""
    tracemalloc.start()
    try:
        yield
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < mib * 2**20, f"peak {peak / 2**20:.1f} MiB"


mutations = st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), max_size=8)


def _mutate(data: bytes, changes: list[tuple[float, int]], cut: float | None) -> bytes:
    """``data`` with some bytes overwritten (at fractions of its length), then maybe cut."""
    out = bytearray(data)
    for where, byte in changes:
        out[int(where * len(out))] = byte
    if cut is not None:
        out = out[: int(cut * len(out))]
    return bytes(out)


cuts = st.one_of(st.none(), st.floats(0, 1))


# ------------------------------------------------------------------------- prediction tables


def _small_table() -> PredictionTable:
    frames, fast = [], []
    for i in range(5):
        box = np.array([[10 + 4 * i, 10, 40 + 4 * i, 40], [0, 0, 5, 5]], np.float32)
        gt = GroundTruth(box, [0, -1], [False, True], [3, -1])
        frames.append(Frame("s" if i < 3 else "t", i % 3, i / 10, gt, tags={"lighting": "day"}))
        fast.append(Detections(box[:1] + 2, [0.8], [0]))
    ds = Dataset(
        ClassList(("car", "person")),
        (Sequence("s", 10.0, tuple(frames[:3]), 64, 48), Sequence("t", 10.0, tuple(frames[3:]))),
    )
    sets = [PredictionSet("fast", "rgb", {"s": tuple(fast[:3]), "t": tuple(fast[3:])})]
    return PredictionTable.build(ds, sets, max_age=2, images=False)


@pytest.fixture(scope="module")
def table_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("table") / "good.npz"
    _small_table().save(path)
    return path


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _write_npz(path: Path, arrays: dict[str, Any]) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _load_table(path: Path) -> Any:
    """What `table show` does with a table: load it and summarise every frame."""
    t = PredictionTable.load(path)
    t.summary()
    for row in range(t.num_frames):
        t.gt(row), t.prediction(0, row), t.observation(row)
    return t


def test_table_valid_file_loads(table_file):
    t = _load_table(table_file)
    assert t.num_frames == 5 and t.detector_names == ("fast",)


@pytest.mark.parametrize("kind", sorted(GARBAGE))
def test_table_binary_garbage(tmp_path, kind):
    path = tmp_path / f"{kind}.npz"
    path.write_bytes(GARBAGE[kind])
    msg = refused(lambda: _load_table(path), path, "not a prediction table")
    assert "allow_pickle" not in msg  # no advice to load a hostile file unsafely


def test_table_truncated(tmp_path, table_file):
    data = table_file.read_bytes()
    for cut in _cuts(len(data)):
        path = tmp_path / f"cut{cut}.npz"
        path.write_bytes(data[:cut])
        refused(lambda p=path: _load_table(p), path)


@BYTE_FUZZ
@given(changes=mutations, cut=cuts)
def test_table_byte_fuzz(tmp_path, table_file, changes, cut):
    path = tmp_path / "fuzzed.npz"
    path.write_bytes(_mutate(table_file.read_bytes(), changes, cut))
    expect(lambda: _load_table(path), path)


def test_table_missing_entries(tmp_path, table_file):
    base = _arrays(table_file)
    # conditions and the sharpness (tables written before it) are optional
    for key in [k for k in base if not k.startswith("cond_") and k != "sharpness"]:
        path = tmp_path / f"without-{key}.npz"
        _write_npz(path, {k: v for k, v in base.items() if k != key})
        refused(lambda p=path: _load_table(p), path, key if key != "meta" else "meta")


def _bad_arrays(base: dict[str, np.ndarray]) -> dict[str, dict[str, Any]]:
    n = base["frame_index"].size
    m = base["gt_xyxy"].shape[0]
    obj = np.empty(n, object)
    obj[:] = [{"a": 1}] * n
    return {
        "object-array": {"frame_index": obj},
        "frame-index-2d": {"frame_index": base["frame_index"].reshape(1, -1)},
        "frame-index-text": {"frame_index": np.array(["x"] * n)},
        "frame-index-float": {"frame_index": base["frame_index"] + 0.5},
        "offsets-beyond-boxes": {"gt_offsets": np.arange(n + 1) * 1000},
        "offsets-decreasing": {"gt_offsets": base["gt_offsets"][::-1].copy()},
        "offsets-not-from-0": {"pred0_offsets": base["pred0_offsets"] + 1},
        "boxes-flat": {"gt_xyxy": base["gt_xyxy"].reshape(-1)},
        "boxes-nan": {"gt_xyxy": np.full_like(base["gt_xyxy"], np.nan)},
        "boxes-inf": {"pred0_xyxy": np.full_like(base["pred0_xyxy"], np.inf)},
        "boxes-x2-below-x1": {"gt_xyxy": base["gt_xyxy"][:, [2, 1, 0, 3]].copy()},
        "boxes-beyond-float32": {"pred0_xyxy": base["pred0_xyxy"].astype(np.float64) * 1e300},
        "labels-out-of-range": {"gt_labels": np.full(m, 7, np.int64)},
        "labels-negative": {"pred0_labels": np.full_like(base["pred0_labels"], -3)},
        "labels-uint64-huge": {"gt_labels": np.full(m, 2**64 - 1, np.uint64)},
        "any-class-not-ignored": {"gt_ignore": np.zeros(m, bool)},
        "scores-nan": {"pred0_scores": np.full_like(base["pred0_scores"], np.nan)},
        "ignore-as-text": {"gt_ignore": np.array(["no"] * m)},
        "ap-1d": {"ap": base["ap"].reshape(-1)},
        "ap-text": {"ap": np.full(base["ap"].shape, "x")},
        "ap-above-1": {"ap": np.full_like(base["ap"], 7.0)},
        "ap-inf": {"ap": np.full_like(base["ap"], -np.inf)},
        "ap-no-ages": {"ap": base["ap"][..., :0]},
        "obs-wrong-size": {"obs": np.zeros((1, 3, 10, 10), np.uint8)},
        "obs-float": {"obs": np.zeros((0, 3, 84, 84), np.float32)},
        "obs-index-beyond-obs": {"obs_index": np.full(n, 5, np.int64)},
        "obs-index-negative": {"obs_index": np.full(n, -9, np.int64)},
        "empty-ap-complex": {"empty_ap": np.zeros(n, complex)},
        "condition-numbers": {"cond_lighting": np.zeros(n)},
        "condition-short": {"cond_lighting": np.array(["day"])},
        "mean-pixel-text": {"mean_pixel": np.array(["a"] * n)},
        "sharpness-negative": {"sharpness": np.full(n, -1.0, np.float32)},
        "sharpness-inf": {"sharpness": np.full(n, np.inf, np.float32)},
        "sharpness-short": {"sharpness": np.zeros(1, np.float32)},
        "meta-not-json": {"meta": np.frombuffer(b"\xff{", np.uint8)},
        "meta-list": {"meta": np.frombuffer(b"[1, 2]", np.uint8)},
        "meta-2d": {"meta": np.zeros((2, 2), np.uint8)},
        "meta-deep": {"meta": np.frombuffer(b"[" * 100_000, np.uint8)},
    }


def test_table_bad_arrays(tmp_path, table_file):
    base = _arrays(table_file)
    for name, change in _bad_arrays(base).items():
        path = tmp_path / f"{name}.npz"
        _write_npz(path, {**base, **change})
        refused(lambda p=path: _load_table(p), path)


def _bad_metas(meta: dict[str, Any]) -> dict[str, Any]:
    seq0 = meta["sequences"][0]
    return {
        "format": dict(meta, format="other"),
        "version-text": dict(meta, version="x"),
        "version-future": dict(meta, version=99),
        "version-object": dict(meta, version={}),
        "classes-number": dict(meta, classes=5),
        "classes-bad-id": dict(meta, classes=[{"id": "x", "name": "car"}]),
        "classes-duplicate": dict(meta, classes=[{"id": 1, "name": "a"}, {"id": 2, "name": "a"}]),
        "sequences-lists": dict(meta, sequences=[[1, 2]]),
        "sequence-negative-length": dict(meta, sequences=[dict(seq0, length=-3)]),
        "sequence-huge-length": dict(meta, sequences=[dict(seq0, length=10**30)]),
        "sequence-fps-nan": dict(meta, sequences=[dict(seq0, fps=float("nan"))]),
        "sequence-fps-negative": dict(meta, sequences=[dict(seq0, fps=-10)]),
        "sequence-fps-text": dict(meta, sequences=[dict(seq0, fps="ten")]),
        "sequence-start-gap": dict(meta, sequences=[dict(seq0, start=10**9)]),
        "sequence-name-number": dict(meta, sequences=[dict(seq0, name=5)]),
        "sequence-width-negative": dict(meta, sequences=[dict(seq0, width=-1)]),
        "sequence-unknown-key": dict(meta, sequences=[dict(seq0, frames=[1])]),
        "sequences-same-name": dict(
            meta, sequences=[seq0, dict(meta["sequences"][1], name=seq0["name"])]
        ),
        "detectors-none": dict(meta, detectors=None),
        "detectors-empty": dict(meta, detectors=[]),
        "detectors-texts": dict(meta, detectors=["fast"]),
        "detectors-extra": dict(meta, detectors=[{"name": "fast", "modality": "rgb", "x": 1}]),
        "detectors-more-than-arrays": dict(
            meta, detectors=[*meta["detectors"], {"name": "b", "modality": "rgb"}]
        ),
        "settings-empty": dict(meta, settings=[]),
        "settings-thresholds-text": dict(meta, settings=[{"name": "x", "thresholds": "abc"}]),
        "settings-thresholds-above-1": dict(meta, settings=[{"name": "x", "thresholds": [2.0]}]),
    }


def test_table_bad_meta(tmp_path, table_file):
    base = _arrays(table_file)
    meta = json.loads(base["meta"].tobytes())
    for name, doc in _bad_metas(meta).items():
        path = tmp_path / f"{name}.npz"
        raw = np.frombuffer(json.dumps(doc).encode(), np.uint8)
        _write_npz(path, {**base, "meta": raw})
        refused(lambda p=path: _load_table(p), path)


def _npz_with_raw(path: Path, base: dict[str, np.ndarray], key: str, raw: bytes, **kw: Any) -> Path:
    import io
    import zipfile

    with zipfile.ZipFile(path, "w", **kw) as zf:
        for k, v in base.items():
            if k != key:
                buf = io.BytesIO()
                np.save(buf, v)
                zf.writestr(f"{k}.npy", buf.getvalue())
        zf.writestr(f"{key}.npy", raw)
    return path


def test_table_huge_claims_keep_memory_bounded(tmp_path, table_file, monkeypatch):
    """An entry whose header claims 10**12 elements, one claiming 2**30 float64, and a zip
    bomb (200 MB of deflated zeros in a few hundred KB, here on a machine whose memory
    takes 100 MB) are refused before anything big is allocated; an object array (pickle)
    is refused without unpickling."""
    import io
    import zipfile

    import edge_buffet.data.tablefile as table_module

    monkeypatch.setattr(table_module, "memory_limit", lambda: 10**8)

    from numpy.lib import format as npy

    base = _arrays(table_file)
    cases = {}
    for name, shape in (("trillion", (10**6, 10**6)), ("gigabytes", (2**30,))):
        buf = io.BytesIO()
        npy.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
        cases[name] = _npz_with_raw(
            tmp_path / f"{name}.npz", base, "ap", buf.getvalue() + bytes(64)
        )
    zeros = io.BytesIO()
    np.save(zeros, np.zeros(2 * 10**8, np.uint8))
    cases["bomb"] = _npz_with_raw(
        tmp_path / "bomb.npz", base, "obs", zeros.getvalue(), compression=zipfile.ZIP_DEFLATED
    )
    del zeros
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], object), allow_pickle=True)
    cases["pickle"] = _npz_with_raw(
        tmp_path / "pickle.npz", base, "frame_index", pickled.getvalue()
    )
    for path in cases.values():
        with bounded_memory(16):
            refused(lambda p=path: PredictionTable.load(p), path)


def test_table_partial_results_are_a_cache(tmp_path):
    """`table build --portfolio` keeps finished sequences in FILE.parts/; a damaged one is
    run again, not an error (and not a traceback)."""
    from edge_buffet.lab.build import _load_partial

    for kind, data in GARBAGE.items():
        (tmp_path / f"{kind}.npz").write_bytes(data)
        assert _load_partial(tmp_path, kind, ["a"], 3, "digest") is None
    _write_npz(tmp_path / "odd.npz", {"names": np.frombuffer(b'["a"]', np.uint8)})
    assert _load_partial(tmp_path, "odd", ["a"], 3, "digest") is None


# ------------------------------------------------------------------------ YAML / JSON files

_PROFILE = """schema: edge-buffet-profile/1
device: {name: board, provenance: {type: measured, date: 2026-01-01}}
policy: {summary: {mean: 1.5, std: 0.1}}
detectors:
  fast: {samples_ms: [10.0, 11.5, 12.0], input_size: [288, 480], provider: CPUExecutionProvider}
  slow: {summary: {mean: 250, std: 20, p99: 300}, end_to_end: {mean: 260}, extra: {power_w: 15}}
"""
_PORTFOLIO = """schema: edge-buffet-portfolio/1
classes: [car, pedestrian]
detectors:
  - {name: fast, modality: rgb, kind: recorded}
  - {name: hog, modality: rgb, kind: opencv-hog, options: {score_threshold: 0.5}}
"""


def _use_profile(path: Path) -> Any:
    """What `profile show` does: load, then the blocked frames at a few frame rates."""
    from edge_buffet.core.latency import load_profile, profile_rows

    profile = load_profile(path)
    rows = profile_rows(profile, [10.0, 30.0])
    for name in profile.detectors:
        t = profile.timing(name)
        assert np.isfinite(t.quantile(0.99)) and np.isfinite(t.mean())
    return rows


def _use_portfolio(path: Path) -> Any:
    from edge_buffet.detectors.portfolio import load_portfolio

    return load_portfolio(path)


#: hostile text for every YAML loader
_HOSTILE_YAML = {
    "python-object": "!!python/object/apply:os.system ['echo pwned']\n",
    "python-name": "a: !!python/name:os.system\n",
    "nested-deep": "[" * 100_000,
    "mapping-deep": "{a: " * 50_000,
    "tab": "\t",
    "nul": "a: \x00",
    "long-line": "a: " + "x" * 10_000_000,
    "long-key": "x" * 10_000_000 + ": 1\n",
    "top-list": "[1, 2, 3]\n",
    "top-number": "1e309\n",
    "aliases": "a: &a [x, x, x, x, x, x, x, x]\n"
    + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 8)}]\n"
        for p, c in zip("abcdefg", "bcdefgh", strict=True)
    ),
}


@pytest.mark.parametrize("loader", [_use_profile, _use_portfolio])
def test_yaml_files_binary_and_hostile(tmp_path, loader):
    for kind, data in GARBAGE.items():
        path = tmp_path / f"{kind}.yaml"
        path.write_bytes(data)
        expect(lambda p=path: loader(p), path)
    for kind, text in _HOSTILE_YAML.items():
        path = tmp_path / f"{kind}.yaml"
        path.write_text(text)
        with bounded_memory(200):
            refused(lambda p=path: loader(p), path)


@pytest.mark.parametrize(
    ("loader", "good"), [(_use_profile, _PROFILE), (_use_portfolio, _PORTFOLIO)]
)
def test_yaml_files_truncated(tmp_path, loader, good):
    path = tmp_path / "good.yaml"
    path.write_text(good)
    assert loader(path)
    for cut in _cuts(len(good)):
        path = tmp_path / f"cut{cut}.yaml"
        path.write_text(good[:cut])
        expect(lambda p=path: loader(p), path)


@BYTE_FUZZ
@given(changes=mutations, cut=cuts, which=st.sampled_from(["profile", "portfolio"]))
def test_yaml_files_byte_fuzz(tmp_path, changes, cut, which):
    loader, good = {"profile": (_use_profile, _PROFILE), "portfolio": (_use_portfolio, _PORTFOLIO)}[
        which
    ]
    path = tmp_path / f"fuzzed-{which}.yaml"
    path.write_bytes(_mutate(good.encode(), changes, cut))
    expect(lambda: loader(path), path)


def _profile_with(detector: str, policy: str = "") -> str:
    return (
        "schema: edge-buffet-profile/1\ndevice: {name: board}\n"
        + (f"policy: {policy}\n" if policy else "")
        + f"detectors:\n  a: {detector}\n"
    )


_BIG = str(10**400)
_BAD_PROFILES = {
    "latency-1e308": _profile_with("{summary: {mean: 1.0e+308, std: 1.0e+308}}"),
    "latency-huge-integer": _profile_with(f"{{summary: {{mean: {_BIG}}}}}"),
    "latency-10e30": _profile_with(f"{{samples_ms: [{10**30}]}}"),
    "latency-inf": _profile_with("{summary: {mean: .inf}}"),
    "latency-nan": _profile_with("{samples_ms: [.nan]}"),
    "latency-negative": _profile_with("{samples_ms: [-5]}"),
    "latency-text-1e309": _profile_with("{summary: {mean: 1e309}}"),
    "latency-bool": _profile_with("{summary: {mean: true}}"),
    "std-a-trillion-times-the-mean": _profile_with("{summary: {mean: 1.0e-300, std: 1000}}"),
    "samples-and-policy-near-overflow": _profile_with(
        "{samples_ms: [1.0e+308, 1.0e+308]}", "{samples_ms: [1.0e+308]}"
    ),
    "summary-out-of-order": _profile_with("{summary: {mean: 5, p50: 9, p99: 1}}"),
    "summary-n-negative": _profile_with("{summary: {mean: 5, n: -1}}"),
    "summary-n-huge": _profile_with(f"{{summary: {{mean: 5, n: {_BIG}}}}}"),
    "input-size-huge": _profile_with(f"{{summary: {{mean: 5}}, input_size: [{10**20}, 5]}}"),
    "input-size-bool": _profile_with("{summary: {mean: 5}, input_size: [true, true]}"),
    "extra-huge-integer": _profile_with(f"{{summary: {{mean: 5}}, extra: {{w: {_BIG}}}}}"),
    "samples-empty": _profile_with("{samples_ms: []}"),
    "incomplete-not-bool": "schema: edge-buffet-profile/1\ndevice: {name: b, provenance: "
    "{type: measured, incomplete: [1]}}\ndetectors: {a: {samples_ms: [1]}}\n",
    "detectors-empty": "device: {name: b}\ndetectors: {}\n",
    "key-number": "device: {name: b}\ndetectors: {a: {samples_ms: [1], 5: 3}}\n",
}


def test_profile_values_out_of_range(tmp_path):
    for name, text in _BAD_PROFILES.items():
        for suffix in (".yaml", ".json"):
            path = tmp_path / f"{name}{suffix}"
            if suffix == ".json":  # the same document as JSON (YAML reads JSON)
                import yaml

                try:
                    doc = yaml.safe_load(text)
                    text_out = json.dumps(doc)
                except (ValueError, OverflowError, yaml.YAMLError):
                    continue
            else:
                text_out = text
            path.write_text(text_out)
            refused(lambda p=path: _use_profile(p), path)


_BAD_PORTFOLIOS = {
    "no-detectors": "classes: [car]\n",
    "detector-text": "detectors: [fast]\n",
    "kind-unknown": "detectors: [{name: a, modality: rgb, kind: magic}]\n",
    "name-number": "detectors: [{name: 5, modality: rgb, kind: recorded}]\n",
    "name-duplicate": "detectors: [{name: a, modality: rgb, kind: recorded}, "
    "{name: a, modality: rgb, kind: recorded}]\n",
    "model-number": "detectors: [{name: a, modality: rgb, kind: onnx, model: 5}]\n",
    "model-nul": 'detectors: [{name: a, modality: rgb, kind: onnx, model: "a\\0b.onnx"}]\n',
    "onnx-without-model": "detectors: [{name: a, modality: rgb, kind: onnx}]\n",
    "options-list": "detectors: [{name: a, modality: rgb, kind: recorded, options: [1]}]\n",
    "options-number-keys": "detectors: [{name: a, modality: rgb, kind: recorded, options: {1: 2}}]\n",
    "classes-numbers": "classes: [1, 2]\ndetectors: [{name: a, modality: rgb, kind: recorded}]\n",
    "classes-duplicate": "classes: [a, a]\ndetectors: [{name: a, modality: rgb, kind: recorded}]\n",
    "name-10mb": "detectors: [{name: " + "n" * 10_000_000 + ", modality: rgb, kind: magic}]\n",
}


def test_portfolio_values_out_of_range(tmp_path):
    for name, text in _BAD_PORTFOLIOS.items():
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        refused(lambda p=path: _use_portfolio(p), path)


@pytest.mark.parametrize(
    "options",
    [
        "{score_threshold: .nan}",
        "{score_threshold: abc}",
        f"{{score_threshold: {_BIG}}}",
        "{max_width: -5}",
        "{max_width: 1.0e+30}",
        "{max_width: wide}",
        "{unknown_option: 1}",
    ],
)
def test_portfolio_detector_options_name_the_portfolio(tmp_path, options):
    """Options are the detector's (checked where it is made), the error names the portfolio."""
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.detectors.portfolio import load_portfolio

    path = tmp_path / "buffet.yaml"
    path.write_text(
        f"detectors: [{{name: h, modality: rgb, kind: opencv-hog, options: {options}}}]\n"
    )
    refused(lambda: build_portfolio(load_portfolio(path)), path, "detector 'h'")


# --------------------------------------------------------------------- train --config YAML


_BAD_CONFIGS = {
    "python-object": "!!python/object/apply:os.system ['echo pwned']\n",
    "python-tag-value": "lr: !!python/name:os.system\n",
    "lr-negative": "lr: -0.001\n",
    "lr-text": "lr: fast\n",
    "lr-nan": "lr: .nan\n",
    "lr-huge-integer": f"lr: {_BIG}\n",
    "steps-zero": "steps: 0\n",
    "steps-fraction": "steps: 1.5\n",
    "steps-text-1e309": "steps: 1e309\n",
    "steps-inf": "steps: .inf\n",
    "steps-bool": "steps: true\n",
    "steps-billions-of-billions": f"steps: {10**30}\n",
    "buffer-billions": "buffer: 10000000000\n",
    "gamma-above-1": "gamma: 1.5\n",
    "gamma-1": "gamma: 1\n",
    "gamma-negative": "gamma: -0.1\n",
    "atoms-1": "atoms: 1\n",
    "hidden-huge": f"hidden: {10**12}\n",
    "batch-zero": "batch_size: 0\n",
    "eps-above-1": "eps_start: 2\n",
    "eps-end-above-start": "eps_start: 0.1\neps_end: 0.5\n",
    "threads-zero": "threads: 0\n",
    "seed-negative": "seed: -1\n",
    "precision-number": "precision: 16\n",
    "discount-list": "discount: [frame]\n",
    "unknown-setting": "stepz: 10\n",
    "number-key": "1: 2\n",
    "top-list": "[steps, 10]\n",
    "nested-deep": "[" * 100_000,
    "long-line": "lr: " + "9" * 10_000_000 + "\n",
}


def test_train_config_files(tmp_path):
    pytest.importorskip("torch")
    from edge_buffet.rl.agent import RainbowConfig

    path = tmp_path / "good.yaml"
    path.write_text("steps: 1000\nlr: 0.001\ngamma: 0.9\nbuffer: 5000\n")
    cfg = RainbowConfig.from_file(path, seed=3)
    assert (cfg.steps, cfg.lr, cfg.gamma, cfg.buffer, cfg.seed) == (1000, 0.001, 0.9, 5000, 3)
    for kind, data in GARBAGE.items():
        path = tmp_path / f"{kind}.yaml"
        path.write_bytes(data)
        expect(lambda p=path: RainbowConfig.from_file(p), path)
    for name, text in _BAD_CONFIGS.items():
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        refused(lambda p=path: RainbowConfig.from_file(p), path)
    # a bad command-line value is named as the setting (the file is not to blame)
    (tmp_path / "ok.yaml").write_text("lr: 0.001\n")
    with pytest.raises(InputError, match="steps must be"):
        RainbowConfig.from_file(tmp_path / "ok.yaml", steps=0)


# --------------------------------------------------------------------------------- KITTI


def _png(h: int = 12, w: int = 16) -> bytes:
    import cv2

    return cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))[1].tobytes()


_LABEL = "{f} {t} Car 0 0 -1 10 10 50 40 1 1 1 1 1 1 1\n"


def _kitti_root(root: Path) -> Path:
    """A KITTI tracking root of two short sequences with RRC and PointRCNN detections and
    camera images."""
    for name, n in (("0000", 4), ("0001", 3)):
        (root / "label_02").mkdir(parents=True, exist_ok=True)
        labels = "".join(_LABEL.format(f=f, t=f % 2) for f in range(n))
        labels += "0 -1 DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1 -1 -1 -1\n"
        (root / "label_02" / f"{name}.txt").write_text(labels)
        for det, line in (
            ("rrc", "{f},11,11,49,41,0.9\n"),
            ("pointrcnn", "{f},2,12,12,48,42,1.5,1,1,1,1,1,1,1,1\n"),
        ):
            folder = root / "detections" / det / "Car"
            folder.mkdir(parents=True, exist_ok=True)
            (folder / f"{name}.txt").write_text("".join(line.format(f=f) for f in range(n)))
        images = root / "image_02" / name
        images.mkdir(parents=True, exist_ok=True)
        for f in range(n):
            (images / f"{f:06d}.png").write_bytes(_png())
    (root / "seqmap.txt").write_text("0000 empty 000000 000004\n0001 empty 000000 000003\n")
    return root


def _load_kitti(root: Path) -> Any:
    """`table build --from kitti`: labels, seqmap, every detector, every image."""
    from edge_buffet.lab.build import build_from_kitti

    return build_from_kitti(root, max_age=1)


_KITTI_FILES = (
    "label_02/0000.txt",
    "seqmap.txt",
    "detections/rrc/Car/0000.txt",
    "detections/pointrcnn/Car/0001.txt",
    "image_02/0000/000001.png",
)


@pytest.fixture
def kitti_root(tmp_path) -> Path:
    return _kitti_root(tmp_path / "kitti")


def test_kitti_valid_root_loads(kitti_root):
    t = _load_kitti(kitti_root)
    assert t.num_frames == 7 and int((t.obs_index >= 0).sum()) == 7


def test_kitti_binary_and_truncated_files(kitti_root):
    for rel in _KITTI_FILES:
        path = kitti_root / rel
        good = path.read_bytes()
        for data in GARBAGE.values():
            path.write_bytes(data)
            expect(lambda: _load_kitti(kitti_root), path)
        for cut in _cuts(len(good)):
            path.write_bytes(good[:cut])
            expect(lambda: _load_kitti(kitti_root), path)
        path.write_bytes(good)


@BYTE_FUZZ
@given(changes=mutations, cut=cuts, rel=st.sampled_from(_KITTI_FILES[:4]))
def test_kitti_byte_fuzz(tmp_path, changes, cut, rel):
    root = tmp_path / "fuzz-kitti"
    if not root.exists():
        _kitti_root(root)
    path = root / rel
    good = path.read_bytes()
    path.write_bytes(_mutate(good, changes, cut))
    try:
        expect(lambda: _load_kitti(root), path)
    finally:
        path.write_bytes(good)


_TEN_MB = "7" * 10_000_000
_BAD_KITTI = {
    "label_02/0000.txt": [
        _LABEL.format(f=0, t=10**30),  # track id beyond int64
        _LABEL.format(f=10**30, t=1),  # frame number of billions
        _LABEL.format(f=-1, t=1),
        _LABEL.format(f=0, t=1).replace("50 40", "1e39 1e39"),  # beyond float32
        _LABEL.format(f=0, t=1).replace("10 10 50", "60 10 50"),  # x2 < x1
        _LABEL.format(f=0, t=1).replace("10 10 50", "nan 10 50"),
        _LABEL.format(f=0, t=1).replace("Car", "C" * 10_000_000),  # a 10 MB type
        _TEN_MB + "\n",
        "0 1 Car 0 0\n",
    ],
    "seqmap.txt": [
        f"0000 empty 000000 {10**9}\n",  # a claimed count of billions
        "0000 empty 000000 -4\n",
        f"0000 empty 000000 {_TEN_MB}\n",
        "0000 empty 000000 4\n0000 empty 000000 4\n",
        "0000 " + "x" * 10_000_000 + "\n",
    ],
    "detections/rrc/Car/0000.txt": [
        "0,1,1,1e39,1e39,0.5\n",
        "0,1,1,2,2,1e39\n",
        "0,5,5,2,2,1\n",
        "0,inf,1,2,2,1\n",
        f"{10**30},1,1,2,2,1\n",
        "-1,1,1,2,2,1\n",
        "0,1,1,2,2," + _TEN_MB + "\n",
        "0,1,1,2,2\n",
    ],
    "detections/pointrcnn/Car/0001.txt": [
        f"0,{10**30},1,1,2,2,1,1,1,1,1,1,1,1,1\n",
        "0,1,1,1,2,2,1,1,1,1,1,1,1,1,1\n",  # a pedestrian in the Car folder
        "0,2,1,1,2,2,nan,1,1,1,1,1,1,1,1\n",
    ],
}


def test_kitti_huge_and_out_of_range_values(kitti_root):
    for rel, contents in _BAD_KITTI.items():
        path = kitti_root / rel
        good = path.read_text()
        for text in contents:
            path.write_text(text)
            with bounded_memory(120):
                refused(lambda: _load_kitti(kitti_root), path)
        path.write_text(good)


def test_kitti_image_claiming_billions_of_pixels(kitti_root):
    """A PNG whose header claims 60000 x 60000 pixels: OpenCV refuses it with an exception
    (cv2.error), which is the one-line error naming the image."""
    path = kitti_root / "image_02" / "0000" / "000002.png"
    path.write_bytes(_png_header(60_000, 60_000))
    with bounded_memory(64):
        refused(lambda: _load_kitti(kitti_root), path)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


def _png_header(w: int, h: int, colour: int = 2, rows: bytes = b"\0" * 64) -> bytes:
    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)
    return (
        PNG_MAGIC
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(rows))
        + _png_chunk(b"IEND", b"")
    )


# ---------------------------------------------------------------------------------- COCO


def _coco_files(folder: Path) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "a.png").write_bytes(_png())
    doc = {
        "categories": [{"id": 3, "name": "car"}, {"id": 7, "name": "person"}],
        "videos": [{"id": 1, "name": "v1", "fps": 10.0, "width": 16, "height": 12}],
        "images": [
            {"id": 10 + i, "video_id": 1, "frame_index": i, "file_name": "a.png" if i else ""}
            for i in range(3)
        ],
        "annotations": [
            {"id": 1, "image_id": 11, "category_id": 3, "bbox": [1, 1, 5, 5], "track_id": 4},
            {"id": 2, "image_id": 12, "category_id": 7, "bbox": [2, 2, 3, 3], "iscrowd": 1},
        ],
    }
    results = [{"image_id": 11, "category_id": 3, "bbox": [1, 1, 5, 5], "score": 0.7}]
    gt, res = folder / "gt.json", folder / "res.json"
    gt.write_text(json.dumps(doc))
    res.write_text(json.dumps(results))
    return gt, res


def _load_coco(gt: Path, res: Path) -> Any:
    """`table build --from coco --gt GT --pred x=RES`."""
    from edge_buffet.lab.build import build_from_coco

    return build_from_coco(gt, [f"x={res}"], max_age=1)


def test_coco_binary_truncated_and_fuzzed(tmp_path):
    gt, res = _coco_files(tmp_path / "coco")
    assert _load_coco(gt, res).num_frames == 3
    for path in (gt, res):
        good = path.read_bytes()
        for data in GARBAGE.values():
            path.write_bytes(data)
            refused(lambda p=path: _load_coco(gt, res), path)
        for cut in _cuts(len(good)):
            path.write_bytes(good[:cut])
            expect(lambda p=path: _load_coco(gt, res), path)
        path.write_bytes(good)
    (tmp_path / "coco" / "a.png").write_bytes(GARBAGE["png-then-junk"])
    refused(lambda: _load_coco(gt, res), tmp_path / "coco" / "a.png")


@BYTE_FUZZ
@given(changes=mutations, cut=cuts, which=st.sampled_from(["gt", "res"]))
def test_coco_byte_fuzz(tmp_path, changes, cut, which):
    gt, res = _coco_files(tmp_path / "fuzz-coco")
    path = gt if which == "gt" else res
    path.write_bytes(_mutate(path.read_bytes(), changes, cut))
    expect(lambda: _load_coco(gt, res), path)


def _coco_edits() -> dict[str, tuple[str, Callable[[Any], None]]]:
    def at(*keys: Any, value: Any) -> Callable[[Any], None]:
        def change(doc: Any) -> None:
            for k in keys[:-1]:
                doc = doc[k]
            doc[keys[-1]] = value

        return change

    big = 10**400
    return {
        "frame-index-huge-integer": ("gt", at("images", 0, "frame_index", value=big)),
        "frame-index-1e30": ("gt", at("images", 0, "frame_index", value=10**30)),
        "frame-index-billions-apart": ("gt", at("images", 0, "frame_index", value=10**9)),
        "track-id-huge": ("gt", at("annotations", 0, "track_id", value=10**30)),
        "image-id-huge": ("gt", at("images", 0, "id", value=big)),
        "category-id-huge": ("gt", at("categories", 0, "id", value=big)),
        "width-huge": ("gt", at("videos", 0, "width", value=big)),
        "width-negative": ("gt", at("videos", 0, "width", value=-16)),
        "fps-negative": ("gt", at("videos", 0, "fps", value=-10)),
        "fps-nan": ("gt", at("videos", 0, "fps", value=float("nan"))),
        "fps-denormal": ("gt", at("videos", 0, "fps", value=5e-324)),
        "bbox-negative-width": ("gt", at("annotations", 0, "bbox", value=[1, 1, -5, 5])),
        "bbox-beyond-float32": ("gt", at("annotations", 0, "bbox", value=[1e39, 1, 5, 5])),
        "bbox-inf": ("gt", at("annotations", 0, "bbox", value=[float("inf"), 1, 5, 5])),
        "bbox-text": ("gt", at("annotations", 0, "bbox", value="1,1,5,5")),
        "category-out-of-range": ("gt", at("annotations", 0, "category_id", value=99)),
        "ego-speed-text": (
            "gt",
            lambda d: [im.update(tags={"ego_speed": "x"}) for im in d["images"]],
        ),
        "timestamp-nan": ("gt", at("images", 0, "timestamp", value=float("nan"))),
        "score-huge": ("res", at(0, "score", value=big)),
        "score-nan": ("res", at(0, "score", value=float("nan"))),
        "result-image-unknown": ("res", at(0, "image_id", value=10**30)),
        "result-bbox-x2-below-x1": ("res", at(0, "bbox", value=[5, 5, -1, 1])),
        "result-category-text": ("res", at(0, "category_id", value="car")),
    }


def test_coco_huge_and_out_of_range_values(tmp_path):
    gt, res = _coco_files(tmp_path / "coco")
    good = {"gt": json.loads(gt.read_text()), "res": json.loads(res.read_text())}
    for name, (which, change) in _coco_edits().items():
        doc = json.loads(json.dumps(good[which]))
        change(doc)
        path = gt if which == "gt" else res
        path.write_text(json.dumps(doc))
        with bounded_memory(64):
            table = expect(lambda: _load_coco(gt, res), path)
        if name == "frame-index-billions-apart":  # valid: frames only for listed images
            assert table is not None and table.num_frames == 3
        else:  # (ego_speed is a free-form tag, read where the table needs it)
            assert table is None, name
        path.write_text(json.dumps(good[which]))


def test_coco_ten_megabyte_line(tmp_path):
    gt, res = _coco_files(tmp_path / "coco")
    doc = json.loads(gt.read_text())
    doc["videos"][0]["name"] = "v" * 10_000_000
    doc["images"][0]["video_id"] = "v" * 10_000_000  # an error quoting it must stay short
    gt.write_text(json.dumps(doc))
    with bounded_memory(200):
        refused(lambda: _load_coco(gt, res), gt)


# ------------------------------------------------------------------------- ONNX detectors


def _build_detector(model: Path, options: str = "") -> Any:
    """`run --portfolio`: the portfolio's detectors are made (and warmed up) before the
    first frame; then one frame of a size the model does not take."""
    from edge_buffet.detectors import build_portfolio
    from edge_buffet.detectors.portfolio import load_portfolio

    buffet = model.with_suffix(".yaml")
    buffet.write_text(
        f"detectors: [{{name: d, modality: rgb, kind: onnx, model: {model.name}{options}}}]\n"
    )
    (det,) = build_portfolio(load_portfolio(buffet))
    return det.detect(np.zeros((50, 70, 3), np.uint8))


def _with_metadata(src: Path, dst: Path, edit: Callable[[dict[str, Any]], Any] | str) -> Path:
    import onnx

    model = onnx.load(str(src))
    for prop in model.metadata_props:
        if prop.key == "edge_buffet":
            if isinstance(edit, str):
                prop.value = edit
            else:
                doc = json.loads(prop.value)
                edit(doc)
                prop.value = json.dumps(doc)
    onnx.save(model, str(dst))
    return dst


@pytest.fixture(scope="module")
def detector_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fake_detector(tmp_path_factory.mktemp("det") / "good.onnx")


def test_detector_model_valid(detector_file, tmp_path):
    import shutil

    model = Path(shutil.copy(detector_file, tmp_path / "good.onnx"))
    assert len(_build_detector(model)) == 1  # the other box's score is below the threshold


def _garbage_and_cuts_are_refused(tmp_path, good_file, load):
    """``load`` of each GARBAGE model and of ``good_file`` cut short is one line naming it."""
    for kind, data in GARBAGE.items():
        path = tmp_path / f"{kind}.onnx"
        path.write_bytes(data)
        refused(lambda p=path: load(p), path)
    good = good_file.read_bytes()
    for cut in _cuts(len(good)):
        path = tmp_path / f"cut{cut}.onnx"
        path.write_bytes(good[:cut])
        refused(lambda p=path: load(p), path)


def test_detector_model_garbage_and_truncated(tmp_path, detector_file):
    _garbage_and_cuts_are_refused(tmp_path, detector_file, _build_detector)


@BYTE_FUZZ
@given(changes=mutations, cut=cuts)
def test_detector_model_byte_fuzz(tmp_path, detector_file, changes, cut):
    path = tmp_path / "fuzzed.onnx"
    path.write_bytes(_mutate(detector_file.read_bytes(), changes, cut))
    expect(lambda: _build_detector(path), path)


def _set(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def change(doc: dict[str, Any]) -> None:
        target, name = (doc["input"], key[3:]) if key.startswith("in_") else (doc, key)
        target[name] = value

    return change


_BAD_DETECTOR_METADATA: dict[str, Any] = {
    "not-json": "garbage",
    "nested-deep": "[" * 100_000,
    "a-list": "[1, 2]",
    "ten-megabytes": json.dumps({"format": "x" * 10_000_000}),
    "size-not-the-model's": _set("in_size", [32, 32]),
    "size-null-for-a-fixed-model": _set("in_size", None),
    "size-billions": _set("in_size", [100_000, 100_000]),
    "size-bools": _set("in_size", [True, True]),
    "size-negative": _set("in_size", [-64, 96]),
    "mean-huge-integer": _set("in_mean", [10**400, 0, 0]),
    "mean-nan": _set("in_mean", [float("nan"), 0, 0]),
    "std-zero": _set("in_std", [0, 1, 1]),
    "scale-huge-integer": _set("in_scale", 10**400),
    "scale-negative": _set("in_scale", -1),
    "channels-bool": _set("in_channels", True),
    "channels-1-for-a-3-channel-model": lambda d: d["input"].update(channels=1, mean=[0], std=[1]),
    "dtype-not-the-model's": _set("in_dtype", "uint8"),
    "layout-not-the-model's": _set("in_layout", "nhwc"),
    "input-name-wrong": _set("in_name", "pixels"),
    "label-offset-huge": _set("label_offset", 10**30),
    "label-offset-negative": _set("label_offset", -1),
    "outputs-swapped": _set("outputs", {"boxes": "scores", "scores": "boxes", "labels": "labels"}),
    "outputs-missing": _set("outputs", {"boxes": "boxes"}),
    "outputs-numbers": _set("outputs", {"boxes": 1, "scores": 2, "labels": 3}),
    "classes-empty": _set("classes", []),
    "classes-duplicate": _set("classes", ["car", "car"]),
    "format-other": _set("format", "other/9"),
}


def test_detector_metadata_missing_or_garbage(tmp_path, detector_file):
    import onnx

    model = onnx.load(str(detector_file))
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "no-metadata.onnx"))
    refused(lambda: _build_detector(tmp_path / "no-metadata.onnx"), "no-metadata.onnx")
    for name, edit in _BAD_DETECTOR_METADATA.items():
        path = _with_metadata(detector_file, tmp_path / f"{name}.onnx", edit)
        with bounded_memory(100):
            refused(lambda p=path: _build_detector(p), path)


def _model_with_outputs(path: Path, boxes: Any, scores: Any, labels: Any) -> Path:
    """A detector with constant outputs (any shapes and types) and valid metadata."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from edge_buffet.detectors.metadata import DetectorMetadata, InputSpec, attach_metadata

    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 64, 96])
    consts, nodes, outs = [], [], []
    for name, value in (("boxes", boxes), ("scores", scores), ("labels", labels)):
        consts.append(numpy_helper.from_array(np.asarray(value), f"c_{name}"))
        nodes.append(helper.make_node("Identity", [f"c_{name}"], [name]))
        outs.append(helper.make_tensor_value_info(name, consts[-1].data_type, None))
    graph = helper.make_graph(nodes, "outs", [x], outs, initializer=consts)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = DetectorMetadata(("car", "pedestrian"), "rgb", InputSpec("images", size=(64, 96)))
    attach_metadata(model, meta)
    onnx.save(model, str(path))
    return path


def test_detector_outputs_disagree_at_run_time(tmp_path):
    box = [[1, 1, 5, 5]]
    cases = {
        "three-boxes-two-scores": (np.ones((3, 4), np.float32), np.ones(2, np.float32), [0, 1]),
        "boxes-of-five-values": (np.ones(5, np.float32), np.ones(1, np.float32), [0]),
        "labels-missing-one": (np.ones((2, 4), np.float32), np.ones(2, np.float32), [0]),
        "scores-as-text": (np.ones((1, 4), np.float32), np.array(["high"]), [0]),
    }
    for name, (boxes, scores, labels) in cases.items():
        path = _model_with_outputs(tmp_path / f"{name}.onnx", boxes, scores, np.array(labels))
        refused(lambda p=path: _build_detector(p), path)
    # odd but readable outputs are filtered, not errors: NaN boxes, NaN / huge float labels
    odd = _model_with_outputs(
        tmp_path / "odd.onnx",
        np.array([box[0], [np.nan] * 4, box[0]], np.float32),
        np.array([0.9, 0.9, 0.9], np.float32),
        np.array([0.0, 1.0, np.nan], np.float32),
    )
    dets = _build_detector(odd)
    assert len(dets) == 1 and dets.labels.tolist() == [0]
    huge = _model_with_outputs(
        tmp_path / "huge-labels.onnx", np.ones((1, 4), np.float32), [0.9], np.array([1e30])
    )
    assert len(_build_detector(huge)) == 0


@pytest.mark.parametrize(
    "options",
    [
        ", options: {warmup: 1000000000}",
        ", options: {threads: 100000}",
        ", options: {max_detections: 0}",
        ", options: {score_threshold: .nan}",
        ", options: {score_threshold: high}",
    ],
)
def test_detector_options_out_of_range(tmp_path, detector_file, options):
    import shutil

    model = Path(shutil.copy(detector_file, tmp_path / "m.onnx"))
    refused(lambda: _build_detector(model, options), model.with_suffix(".yaml"), "option")


# --------------------------------------------------------------------------- ONNX policies


def _make_policy(path: Path, names: tuple[str, ...] = ("a", "b")) -> Any:
    """`run --policy FILE`: loaded, checked against the buffet and warmed up."""
    from edge_buffet.stream.runner import make_policy

    choice = make_policy(str(path), list(names))
    return choice


@pytest.fixture(scope="module")
def policy_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fake_policy(tmp_path_factory.mktemp("pol") / "good.onnx", ["a", "b"])


def _policy_metadata(src: Path, dst: Path, text: str) -> Path:
    import onnx

    model = onnx.load(str(src))
    for prop in model.metadata_props:
        if prop.key == "edge_buffet_policy":
            prop.value = text
    onnx.save(model, str(dst))
    return dst


def test_policy_model_valid(policy_file):
    assert _make_policy(policy_file) is not None


def test_policy_model_garbage_truncated_and_fuzzed(tmp_path, policy_file):
    _garbage_and_cuts_are_refused(tmp_path, policy_file, _make_policy)


@BYTE_FUZZ
@given(changes=mutations, cut=cuts)
def test_policy_model_byte_fuzz(tmp_path, policy_file, changes, cut):
    path = tmp_path / "fuzzed.onnx"
    path.write_bytes(_mutate(policy_file.read_bytes(), changes, cut))
    expect(lambda: _make_policy(path), path)


def test_policy_metadata_and_shapes(tmp_path, policy_file):
    import onnx

    good = json.loads(
        next(
            p.value
            for p in onnx.load(str(policy_file)).metadata_props
            if p.key == "edge_buffet_policy"
        )
    )
    bad = {
        "not-json": "garbage",
        "nested-deep": "[" * 100_000,
        "a-list": "[1]",
        "actions-text": json.dumps(dict(good, actions="ab")),
        "actions-duplicate": json.dumps(dict(good, actions=["a", "a"])),
        "actions-numbers": json.dumps(dict(good, actions=[1, 2])),
        "observation-number": json.dumps(dict(good, observation=5)),
        "observation-unknown": json.dumps(dict(good, observation="x-ray")),
        "channels-text": json.dumps(dict(good, channels="three")),
        "channels-huge": json.dumps(dict(good, channels=10**12)),
        "age-scale-negative": json.dumps(dict(good, age_scale=-3)),
        "val-ap-text": json.dumps(dict(good, val_ap="x", val_singles={"a": 0.1})),
        "val-singles-lists": json.dumps(dict(good, val_ap=0.1, val_singles={"a": [1]})),
        "val-ap-huge-integer": '{"val_ap": 1' + "0" * 400 + "," + json.dumps(good)[1:],
    }
    for name, text in bad.items():
        path = _policy_metadata(policy_file, tmp_path / f"{name}.onnx", text)
        refused(lambda p=path: _make_policy(p), path)
    # a Q-network returning 3 values for 2 actions, or taking 1-channel observations
    three = fake_policy(tmp_path / "three.onnx", ["a", "b", "c"])
    path = _policy_metadata(three, tmp_path / "three-values.onnx", json.dumps(good))
    refused(lambda: _make_policy(path), path, "3 values")
    grey = fake_policy(tmp_path / "grey.onnx", ["a", "b"], channels=1)
    path = _policy_metadata(grey, tmp_path / "grey-input.onnx", json.dumps(good))
    refused(lambda: _make_policy(path), path, "observation")
    refused(lambda: _make_policy(policy_file, ("b", "a")), policy_file, "chooses among")


# ------------------------------------------------------------------- images and videos


def _read_source(spec: Path) -> tuple[int, int, list[str]]:
    """`run --source SPEC`: (frames read, frames skipped as unreadable, their messages)."""
    from edge_buffet.stream.sources import open_source

    source = open_source(str(spec))
    try:
        n = sum(1 for _ in source)
    finally:
        source.close()
    return n, source.counter.unreadable, list(source.counter.errors)


def test_image_folder_skips_and_counts_unreadable_frames(tmp_path, capsys):
    """The README's fault table: an unreadable frame is skipped with a line on stderr and
    counted as unreadable; the message names the file."""
    folder = tmp_path / "frames"
    folder.mkdir()
    good = _png()
    bad = {
        "01-random.png": GARBAGE["random"],
        "02-truncated.png": good[: len(good) // 2],
        "03-header-only.png": good[:33],
        "04-billions-of-pixels.png": _png_header(60_000, 60_000),
        "05-empty.png": b"",
        "06-zip.png": GARBAGE["zip-then-junk"],
    }
    (folder / "00-good.png").write_bytes(good)
    for name, data in bad.items():
        (folder / name).write_bytes(data)
    (folder / "07-grey-alpha.png").write_bytes(_png_header(4, 3, colour=4, rows=b"\0" * 27))
    (folder / "08-good.png").write_bytes(good)
    with bounded_memory(64):
        n, unreadable, errors = _read_source(folder)
    assert (n, unreadable) == (3, len(bad))
    for name, message in zip(sorted(bad), errors, strict=True):
        assert name in message and "\n" not in message
    assert capsys.readouterr().err.count("edge-buffet: skipped frame:") == len(bad)


def test_video_files_of_random_bytes_and_truncated(tmp_path):
    import cv2

    for kind, data in GARBAGE.items():  # not opened (an error naming it), or no frames
        path = tmp_path / f"{kind}.mp4"
        path.write_bytes(data)
        assert expect(lambda p=path: _read_source(p), path) in (None, (0, 0, []))
    path = tmp_path / "good.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    for i in range(6):
        writer.write(np.full((24, 32, 3), 30 * i, np.uint8))
    writer.release()
    good = path.read_bytes()
    assert _read_source(path)[:2] == (6, 0)
    for cut in _cuts(len(good)):
        part = tmp_path / f"cut{cut}.avi"
        part.write_bytes(good[:cut])
        got = expect(lambda p=part: _read_source(p), part)
        assert got is None or got[0] <= 6


def test_calibrate_inputs_and_models(tmp_path, detector_file):
    """`calibrate --inputs FRAMES`: an unreadable frame is an error naming it; a model that
    cannot be loaded or run is reported by name, the others are still calibrated."""
    from edge_buffet.lab.calibrate import calibrate

    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "a.png").write_bytes(_png(64, 96))
    (frames / "b.png").write_bytes(GARBAGE["png-then-junk"])
    models = {"good": str(detector_file)}
    refused(lambda: calibrate(models, "dev", runs=1, warmup=0, inputs=frames), "b.png")
    (frames / "b.png").unlink()
    (tmp_path / "video.mp4").write_bytes(GARBAGE["random"])
    refused(
        lambda: calibrate(models, "dev", runs=1, warmup=0, inputs=tmp_path / "video.mp4"),
        "video.mp4",
    )
    bad = _model_with_outputs(tmp_path / "bad-run.onnx", np.ones((1, 4), np.float32), [1.0], [0])
    huge = tmp_path / "huge-input.onnx"
    _huge_input_model(huge)
    (tmp_path / "random.onnx").write_bytes(GARBAGE["random"])
    models = {"good": str(detector_file), "r": str(tmp_path / "random.onnx"), "h": str(huge)}
    result = calibrate({**models, "b": str(bad)}, "dev", runs=2, warmup=0, inputs=frames)
    assert result.profile is not None and list(result.profile.detectors) == ["good", "b"]
    assert set(result.failures) == {"r", "h"}
    assert "random.onnx" in result.failures["r"] and "huge-input.onnx" in result.failures["h"]


def _huge_input_model(path: Path) -> None:
    """A valid model whose fixed input has 10**12 elements (feeding it would take 4 TB)."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1_000_000, 1_000_000])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1_000_000, 1_000_000])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "huge", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


# ------------------------------------------------------------------ training checkpoints


def test_agent_checkpoints(tmp_path):
    """`export policy --run` and `train --resume` read .pt checkpoints (weights only)."""
    torch = pytest.importorskip("torch")
    from edge_buffet.rl.export import _load_exportable

    for kind, data in GARBAGE.items():
        path = tmp_path / f"{kind}.pt"
        path.write_bytes(data)
        refused(lambda p=path: _load_exportable(p), path)
    meta = json.dumps({"channels": 3, "actions": ["a", "b"], "observation": "rgb84"})
    states = {
        "not-a-mapping": torch.zeros(3),
        "no-net": {"meta": meta},
        "meta-garbage": {"net": {}, "meta": "garbage", "config": {}},
        "meta-deep": {"net": {}, "meta": "[" * 100_000, "config": {}},
        "hidden-billions": {"net": {}, "meta": meta, "config": {"atoms": 51, "hidden": 10**10}},
        "weights-missing": {"net": {}, "meta": meta, "config": {"atoms": 51, "hidden": 8}},
        "guided-garbage": {"kind": "guided", "meta": meta, "net": {}, "hidden": 8, "members": 1},
        "guided-members-text": {"kind": "guided", "meta": meta, "hidden": 8, "members": "x"},
    }
    for name, state in states.items():
        path = tmp_path / f"{name}.pt"
        torch.save(state, path)
        refused(lambda p=path: _load_exportable(p), path)
    good = tmp_path / "tensor.pt"
    torch.save({"net": {}, "meta": meta}, good)
    data = good.read_bytes()
    for cut in _cuts(len(data)):
        path = tmp_path / f"cut{cut}.pt"
        path.write_bytes(data[:cut])
        refused(lambda p=path: _load_exportable(p), path)


def test_train_resume_from_a_damaged_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("gymnasium")
    from edge_buffet.core.latency import parse_profile
    from edge_buffet.lab.env import BuffetEnv
    from edge_buffet.rl.agent import RainbowConfig, train

    table = _small_table()
    profile = parse_profile({"device": {"name": "d"}, "detectors": {"fast": {"samples_ms": [5]}}})
    env = BuffetEnv(table, profile, observation="raster84")
    cfg = RainbowConfig(steps=10, learning_starts=5, buffer=100, batch_size=4, hidden=8)
    run = tmp_path / "run"
    run.mkdir()
    last = run / "last.pt"
    for data in GARBAGE.values():
        last.write_bytes(data)
        refused(lambda: train(env, env, cfg, run, resume=True), last)
    for state in {
        "empty": {},
        "z-text": {"z": "x", "config": {}},
        "net-garbage": {"z": torch.zeros(51), "config": {}, "net": {"w": torch.zeros(1)}},
    }.values():
        torch.save(state, last)
        refused(lambda: train(env, env, cfg, run, resume=True), last)


def test_detector_checkpoints(tmp_path):
    """`detector export --checkpoint FILE`."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchvision")
    from edge_buffet.zoo.train import load_checkpoint

    for kind, data in GARBAGE.items():
        path = tmp_path / f"{kind}.pt"
        path.write_bytes(data)
        refused(lambda p=path: load_checkpoint(p), path)
    base = {"model": {}, "args": {"arch": "fbnet-fpn-lite", "modality": "rgb"}}
    states = {
        "a-list": [1, 2],
        "args-text": {**base, "args": "x", "classes": ["car"], "image_size": [64, 96]},
        "size-billions": {**base, "classes": ["car"], "image_size": [10**9, 10**9]},
        "size-text": {**base, "classes": ["car"], "image_size": "big"},
        "classes-empty": {**base, "classes": [], "image_size": [64, 96]},
        "arch-unknown": {
            **base,
            "args": {"arch": "x", "modality": "rgb"},
            "classes": ["car"],
            "image_size": [64, 96],
        },
        "weights-missing": {**base, "classes": ["car"], "image_size": [64, 96]},
    }
    for name, state in states.items():
        path = tmp_path / f"{name}.pt"
        torch.save(state, path)
        refused(lambda p=path: load_checkpoint(p), path)


def test_a_search_for_images_under_a_huge_tree_is_refused(tmp_path, monkeypatch):
    """`calibrate --inputs /` or `detector export --frames /` would walk the whole disk:
    past MAX_SCAN entries the search stops with one line naming the folder."""
    import edge_buffet.data.images as images

    for i in range(6):
        (tmp_path / "deep" / str(i)).mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "deep" / "0" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    assert len(images.load_frames(tmp_path)) == 1
    monkeypatch.setattr(images, "MAX_SCAN", 5)
    with pytest.raises(InputError, match="more than 5 files and folders under") as exc:
        images.load_frames(tmp_path)
    assert str(tmp_path) in str(exc.value) and "\n" not in str(exc.value)
