"""Fuzzing the parsers: any input gives a valid object or the one-line InputError that
names the file, never another exception, and never a half-written output file.
(tests/test_fuzz_files.py feeds every file format binary, truncated, huge and out-of-range
content through the loaders the CLI uses.)"""

import json
import os
import string
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge_buffet.core.errors import InputError
from edge_buffet.core.latency import parse_profile
from edge_buffet.data.coco import read_coco_dataset, read_coco_results
from edge_buffet.data.kitti import read_kitti_detections, read_kitti_tracking
from edge_buffet.detectors.metadata import parse_metadata
from edge_buffet.detectors.portfolio import parse_portfolio

FUZZ = settings(
    max_examples=int(os.environ.get("FUZZ_EXAMPLES", "100")),
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

# JSON-like values, nested a little
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 2000),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(string.printable, max_size=12),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=20,
)


def _one_line(exc: InputError, name: str) -> None:
    """One line that names the file ``name`` (and is not a quoted 10 MB value)."""
    from edge_buffet.core.errors import MAX_MESSAGE

    msg = str(exc)
    assert msg and "\n" not in msg and "\r" not in msg, msg
    assert name in msg, f"{name!r} not in {msg!r}"
    assert len(msg) <= MAX_MESSAGE


def _keys(*names):
    """Mappings built from the schema's own keys, so the parser gets past the first check."""
    return st.dictionaries(st.sampled_from(names), values, max_size=len(names))


@FUZZ
@given(
    lines=st.lists(
        st.one_of(
            st.text(string.printable, max_size=60),
            st.lists(
                st.one_of(
                    st.integers(-3, 30).map(str),
                    st.sampled_from(["Car", "Pedestrian", "Cyclist", "DontCare", "Van", "x"]),
                    st.floats(-50, 2000, allow_nan=False).map(lambda v: f"{v:.2f}"),
                ),
                min_size=10,
                max_size=18,
            ).map(" ".join),
        ),
        max_size=6,
    )
)
def test_kitti_labels_and_detections(tmp_path, lines):
    import tempfile

    root = Path(tempfile.mkdtemp(dir=tmp_path))
    (root / "label_02").mkdir(parents=True)
    (root / "label_02" / "0000.txt").write_text("\n".join(lines))
    det = root / "detections" / "rrc" / "Car"
    det.mkdir(parents=True)
    (det / "0000.txt").write_text("\n".join(s.replace(" ", ",") for s in lines))
    try:
        ds = read_kitti_tracking(root)
        read_kitti_detections(root, "rrc", ds)
    except InputError as exc:
        _one_line(exc, "0000.txt")  # the label file or the detections file


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.fixed_dictionaries(
            {
                "categories": st.one_of(values, st.lists(_keys("id", "name"), max_size=3)),
                "videos": st.one_of(values, st.lists(_keys("id", "name", "fps"), max_size=3)),
                "images": st.one_of(
                    values,
                    st.lists(
                        _keys("id", "video_id", "frame_index", "file_name", "width", "height"),
                        max_size=3,
                    ),
                ),
                "annotations": st.one_of(
                    values,
                    st.lists(_keys("id", "image_id", "category_id", "bbox", "iscrowd"), max_size=3),
                ),
            }
        ),
    ),
    results=values,
)
def test_coco_dataset_and_results(tmp_path, doc, results):
    gt, res = tmp_path / "gt.json", tmp_path / "res.json"
    gt.write_text(json.dumps(doc, allow_nan=True))
    res.write_text(json.dumps(results, allow_nan=True))
    try:
        ds = read_coco_dataset(gt)
    except InputError as exc:
        _one_line(exc, "gt.json")
        return
    try:
        read_coco_results(res, ds, "pred")
    except InputError as exc:
        _one_line(exc, "res.json")


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.fixed_dictionaries(
            {
                "device": st.one_of(values, _keys("name", "provenance", "fingerprint")),
                "detectors": st.one_of(
                    values,
                    st.dictionaries(
                        st.sampled_from(["a", "b"]),
                        st.one_of(values, _keys("samples_ms", "summary", "end_to_end")),
                        max_size=2,
                    ),
                ),
            }
        ),
    )
)
def test_profile_documents(doc):
    try:
        prof = parse_profile(doc, "board.yaml")
    except InputError as exc:
        _one_line(exc, "board.yaml")
        return
    for name in prof.detectors:
        assert prof.timing(name).quantile(0.99) >= 0


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.fixed_dictionaries(
            {
                "classes": values,
                "detectors": st.one_of(
                    values,
                    st.lists(
                        _keys("name", "modality", "kind", "model", "classes", "options"),
                        max_size=3,
                    ),
                ),
            }
        ),
    )
)
def test_portfolio_documents(tmp_path, doc):
    try:
        parse_portfolio(doc, tmp_path / "buffet.yaml")
    except InputError as exc:
        _one_line(exc, "buffet.yaml")


@FUZZ
@given(
    text=st.one_of(
        st.text(max_size=40),
        values.map(json.dumps),
        _keys("format", "classes", "modality", "input", "output", "label_offset").map(json.dumps),
    )
)
def test_onnx_metadata(text):
    try:
        parse_metadata(text, "model.onnx")
    except InputError as exc:
        _one_line(exc, "model.onnx")


@FUZZ
@given(text=st.text(max_size=80))
def test_yaml_files_through_the_loaders(tmp_path, text):
    """Raw text (often not YAML at all) given as a profile or a portfolio file."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.detectors.portfolio import load_portfolio

    path = tmp_path / "x.yaml"
    path.write_text(text)
    for load in (load_profile, load_portfolio):
        try:
            load(path)
        except InputError as exc:
            _one_line(exc, "x.yaml")


# the numbers a file can hold beyond the usual: huge integers, denormals, 1e308
numbers = st.one_of(
    st.integers(-3, 10),
    st.sampled_from([0, -1, 2**31, 2**63, 10**30, 10**400, 5e-324, 1e308, -1e308]),
    st.floats(allow_nan=True, allow_infinity=True),
)
hostile = st.one_of(values, numbers)


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.dictionaries(
            st.sampled_from(
                [
                    "steps",
                    "lr",
                    "gamma",
                    "buffer",
                    "batch_size",
                    "atoms",
                    "hidden",
                    "n_step",
                    "eps_start",
                    "eps_end",
                    "threads",
                    "seed",
                    "precision",
                    "discount",
                ]
            ),
            hostile,
            max_size=5,
        ),
    )
)
def test_train_config_documents(tmp_path, doc):
    """`train --config FILE`: a valid config or one line naming the file."""
    pytest.importorskip("torch")
    from edge_buffet.rl.agent import RainbowConfig

    path = tmp_path / "agent.yaml"
    path.write_text(
        json.dumps(doc, allow_nan=True).replace("NaN", ".nan").replace("Infinity", ".inf")
    )
    try:
        cfg = RainbowConfig.from_file(path)
    except InputError as exc:
        _one_line(exc, "agent.yaml")
        return
    assert 0 <= cfg.gamma < 1 and cfg.steps >= 1 and 0 < cfg.lr and 1 <= cfg.buffer <= 10**7


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.fixed_dictionaries(
            {"format": st.just("edge-buffet-table")},
            optional={
                "version": hostile,
                "classes": st.one_of(values, st.lists(_keys("id", "name"), max_size=3)),
                "sequences": st.one_of(
                    values,
                    st.lists(
                        st.dictionaries(
                            st.sampled_from(["name", "fps", "start", "length", "width"]),
                            hostile,
                            max_size=5,
                        ),
                        max_size=2,
                    ),
                ),
                "detectors": st.one_of(values, st.lists(_keys("name", "modality"), max_size=2)),
                "settings": st.one_of(values, st.lists(_keys("name", "thresholds"), max_size=2)),
            },
        ),
    )
)
def test_table_meta_documents(doc):
    """A prediction table's ``meta`` entry: checked key by key, one line naming the file."""
    import numpy as np

    from edge_buffet.data.tablefile import parse_meta

    raw = np.frombuffer(json.dumps(doc, allow_nan=True).encode(), np.uint8)
    try:
        parse_meta(Path("t.npz"), raw)
    except InputError as exc:
        _one_line(exc, "t.npz")


@FUZZ
@given(
    doc=st.one_of(
        values,
        st.fixed_dictionaries(
            {
                "actions": st.one_of(values, st.just(["a", "b"])),
                "observation": st.one_of(values, st.just("rgb84")),
            },
            optional={
                "channels": hostile,
                "age_scale": hostile,
                "val_ap": hostile,
                "val_singles": st.one_of(values, st.dictionaries(st.just("a"), hostile)),
                "val_sequences": values,
            },
        ),
    )
)
def test_policy_metadata_documents(doc):
    """An exported policy's ``edge_buffet_policy`` metadata, then what `--policy best:`
    and the lost-on-validation warning read from it."""
    from edge_buffet.stream.policies import _policy_meta, lost_on_validation

    try:
        meta = _policy_meta(json.dumps(doc, allow_nan=True), "policy.onnx")
    except InputError as exc:
        _one_line(exc, "policy.onnx")
        return
    lost_on_validation(meta)


def test_a_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    """Outputs go through atomic_write: an error midway leaves the old file untouched."""
    from edge_buffet.core.fileio import atomic_write

    target = tmp_path / "out.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(target) as fh:
        fh.write("half")
        raise RuntimeError("disk full")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
    assert yaml.safe_load(Path(target).read_text()) == "old"


def test_a_device_or_pipe_is_never_replaced_by_an_output(tmp_path):
    """Every writer renames a finished temporary file onto its target: a pipe (or
    /dev/null) there is refused in one line, and stays what it was."""
    from edge_buffet.core.fileio import atomic_write, check_writable, replacing

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)

    def via_atomic_write():
        with atomic_write(fifo) as fh:
            fh.write("x")

    def via_replacing():
        with replacing(fifo) as tmp:
            tmp.write_text("x")

    for write in (lambda: check_writable(fifo), via_atomic_write, via_replacing):
        with pytest.raises(InputError, match="is a device, pipe or socket, not a file") as exc:
            write()
        _one_line(exc.value, fifo.name)
        assert fifo.is_fifo() and sorted(tmp_path.iterdir()) == [fifo]
