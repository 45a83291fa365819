import time
from pathlib import Path

import numpy as np
import pytest

from edge_buffet import ClassList, Detections, GroundTruth
from edge_buffet.core.errors import InputError
from edge_buffet.core.metrics import frame_ap
from edge_buffet.data import tablefile
from edge_buffet.data.merge import merge
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import (
    Dataset,
    Frame,
    PredictionSet,
    Sequence,
    observation,
    sharpness,
)
from edge_buffet.lab.build import build_from_kitti, parse_prediction_spec

KITTI = Path(__file__).parent / "data" / "kitti-tracking"


@pytest.fixture(scope="module")
def kitti_table():
    return build_from_kitti(KITTI, max_age=4)


def test_kitti_table_contents(kitti_table):
    t = kitti_table
    assert t.num_frames == 591 and [s.name for s in t.sequences] == ["0001", "0003"]
    assert t.detector_names == ("pointrcnn", "rrc")
    assert [d.modality for d in t.detectors] == ["lidar", "rgb"]
    assert t.settings == ("AP@0.7", "AP@0.5", "AP@0.5:0.95")
    assert t.ap_cache.shape == (3, 2, 591, 5)
    # the three frames with images have observations and a mean pixel value
    rows = np.flatnonzero(t.obs_index >= 0)
    assert t.frame_index[rows].tolist() == [10, 15, 20]
    assert np.isnan(t.mean_pixel[0]) and 0 < t.mean_pixel[10] < 255
    obs = t.observation(10)
    assert obs is not None and obs.shape == (3, 84, 84) and obs.dtype == np.uint8
    assert t.observation(0) is None


def test_cache_equals_direct_frame_ap(kitti_table):
    t = kitti_table
    rng = np.random.default_rng(0)
    seq = t.sequence("0003")
    for _ in range(25):
        g = int(rng.integers(seq.start, seq.start + seq.length - 4))
        a = int(rng.integers(0, 5))
        for d in t.detector_names:
            for s, thr in zip(t.settings, (0.7, 0.5, "coco"), strict=True):
                direct = frame_ap(t.gt(g + a), t.prediction(d, g), thr)
                assert t.ap(d, g, g + a, s) == direct
    # ages past the sequence end are NaN; past max_age are computed on demand
    last = seq.start + seq.length - 1
    assert np.isnan(t.ap_cache[0, 0, last, 1])
    old = t.ap("rrc", seq.start, seq.start + 9, "AP@0.5")
    assert old == frame_ap(t.gt(seq.start + 9), t.prediction("rrc", seq.start), 0.5)
    with pytest.raises(InputError, match="different sequences"):
        t.ap("rrc", seq.start - 1, seq.start + 8)
    with pytest.raises(InputError, match="earlier row"):
        t.ap("rrc", 5, 4)


def test_stale_predictions_score_lower(kitti_table):
    # a held prediction gets worse as the scene moves on (what blocked frames cost)
    by_age = np.nanmean(kitti_table.ap_cache[2, 1], axis=0)
    assert np.all(np.diff(by_age) < 0)
    assert by_age[0] > 0.6 and by_age[4] < by_age[0] - 0.2


def test_round_trip(kitti_table, tmp_path):
    path = tmp_path / "t.npz"
    kitti_table.save(path)
    loaded = PredictionTable.load(path)
    assert loaded.sequences == kitti_table.sequences
    assert loaded.detectors == kitti_table.detectors
    assert loaded.classes == kitti_table.classes
    np.testing.assert_array_equal(loaded.ap_cache, kitti_table.ap_cache)
    np.testing.assert_array_equal(loaded.obs, kitti_table.obs)
    for row in (0, 10, 300, 590):
        assert loaded.gt(row) == kitti_table.gt(row)
        assert loaded.prediction("rrc", row) == kitti_table.prediction("rrc", row)
    assert loaded.summary(dataset_level=False) == kitti_table.summary(dataset_level=False)


def test_summary_numbers(kitti_table):
    s = kitti_table.summary()
    rrc = next(d for d in s["detectors"] if d["name"] == "rrc")
    assert rrc["mean_frame_ap"]["AP@0.5"] == pytest.approx(
        np.mean(kitti_table.fresh_ap("rrc", "AP@0.5"))
    )
    assert 0 < rrc["dataset_ap"]["AP@0.5:0.95"] < rrc["dataset_ap"]["AP@0.5"] <= 1
    assert s["frames_without_ground_truth"] == int(
        sum(kitti_table.gt(i).num_evaluated == 0 for i in range(kitti_table.num_frames))
    )


def _toy(n_frames: int, seed: int = 0, image_dir: Path | None = None):
    rng = np.random.default_rng(seed)
    classes = ClassList(("a", "b"))
    frames, preds = [], []
    for i in range(n_frames):
        xy = rng.uniform(0, 200, (3, 2))
        g = GroundTruth(np.concatenate([xy, xy + 20], 1), rng.integers(0, 2, 3))
        paths = {}
        if image_dir is not None:
            import cv2

            p = image_dir / f"{i}.png"
            cv2.imwrite(str(p), np.full((48, 64, 3), 10 * i, np.uint8))
            paths = {"rgb": p}
        frames.append(Frame("s", i, i / 10, g, paths))
        d = g.xyxy + rng.normal(0, 2, (3, 4)).astype(np.float32)
        d[:, 2:] = np.maximum(d[:, 2:], d[:, :2])
        preds.append(Detections(d, rng.random(3), g.labels))
    ds = Dataset(classes, (Sequence("s", 10.0, tuple(frames)),))
    return ds, PredictionSet("toy", "rgb", {"s": tuple(preds)})


def test_build_with_images(tmp_path):
    ds, ps = _toy(6, image_dir=tmp_path)
    t = PredictionTable.build(ds, [ps], max_age=2)
    np.testing.assert_allclose(t.mean_pixel, [0, 10, 20, 30, 40, 50])
    assert (t.obs[3] == 30).all()
    assert observation(np.zeros((375, 1242, 3), np.uint8)).shape == (3, 84, 84)
    np.testing.assert_array_equal(t.sharpness, 0)  # flat frames have no detail


def test_sharpness_of_frames_kept_saved_and_optional(tmp_path, kitti_table):
    """The table keeps each frame's sharpness (the Laplacian's variance: a checkerboard's
    pixels at +-40 give a 3x3 Laplacian of +-320 everywhere, edges reflected, so 320**2), NaN
    without an image; it round-trips, merges, and a file written before it was kept
    loads with NaN throughout (the ``sharp`` feature then says to rebuild)."""
    import cv2

    board = np.where((np.indices((40, 60)).sum(axis=0) % 2) == 0, 140, 60).astype(np.uint8)
    rgb = np.repeat(board[..., None], 3, axis=2)
    v = sharpness(rgb)
    assert v == pytest.approx(320**2) and sharpness(board) == pytest.approx(v)
    assert sharpness(cv2.GaussianBlur(rgb, (0, 0), 1.5)) < 0.05 * v  # out of focus
    # other depths take the float path: a 16-bit frame 256 times brighter, 256**2 the variance
    assert sharpness(rgb.astype(np.uint16) * 256) == pytest.approx(v * 256**2)
    assert sharpness(rgb.astype(np.float32) / 255) == pytest.approx(v / 255**2, rel=1e-5)
    for bad in (np.zeros((0, 5, 3), np.uint8), np.zeros(7, np.uint8)):
        with pytest.raises(InputError, match="sharpness needs an H x W or H x W x C image"):
            sharpness(bad)
    t = kitti_table
    rows = np.flatnonzero(t.obs_index >= 0)
    assert np.isfinite(t.sharpness[rows]).all() and (t.sharpness[rows] > 0).all()
    assert np.isnan(np.delete(t.sharpness, rows)).all()
    t.save(tmp_path / "t.npz")
    np.testing.assert_array_equal(PredictionTable.load(tmp_path / "t.npz").sharpness, t.sharpness)
    m = merge([t, t], ["a-", "b-"])
    np.testing.assert_array_equal(m.sharpness, np.concatenate([t.sharpness, t.sharpness]))
    meta, arrays = t.contents()
    old = {k: v for k, v in arrays.items() if k != "sharpness"}
    tablefile.write(tmp_path / "old.npz", meta, old)
    assert np.isnan(PredictionTable.load(tmp_path / "old.npz").sharpness).all()
    tablefile.write(tmp_path / "neg.npz", meta, {**old, "sharpness": -t.sharpness})
    with pytest.raises(InputError, match=r"neg\.npz: entry 'sharpness' holds values below 0"):
        PredictionTable.load(tmp_path / "neg.npz")


def test_load_10k_frames_quickly(tmp_path):
    ds, ps = _toy(10_000)
    t = PredictionTable.build(ds, [ps], max_age=0)
    t.save(tmp_path / "big.npz")
    start = time.perf_counter()
    loaded = PredictionTable.load(tmp_path / "big.npz")
    elapsed = time.perf_counter() - start
    assert loaded.num_frames == 10_000
    print(f"loaded 10k frames in {elapsed * 1e3:.1f} ms")  # reported, not asserted (bench rule)


def test_build_errors():
    ds, ps = _toy(3)
    with pytest.raises(InputError, match="at least one detector"):
        PredictionTable.build(ds, [])
    with pytest.raises(InputError, match="unique"):
        PredictionTable.build(ds, [ps, ps])
    short = PredictionSet("short", "rgb", {"s": ps.per_sequence["s"][:2]})
    with pytest.raises(InputError, match="2 predictions for the 3 frames"):
        PredictionTable.build(ds, [short])


def test_load_errors(tmp_path, kitti_table):
    with pytest.raises(InputError, match="not found"):
        PredictionTable.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="is not a prediction table"):
        PredictionTable.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(InputError, match="no readable 'meta'"):
        PredictionTable.load(other)
    with pytest.raises(InputError, match=r"no detector 'rcc'.*did you mean 'rrc'"):
        kitti_table.detector("rcc")
    assert kitti_table.setting("coco") == 2 and kitti_table.setting("0.5") == 1


def test_save_never_leaves_partial_file(tmp_path, kitti_table, monkeypatch):
    path = tmp_path / "t.npz"
    kitti_table.save(path)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        kitti_table.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["t.npz"]
    with pytest.raises(InputError, match="output directory does not exist"):
        kitti_table.save(tmp_path / "nope" / "t.npz")


def test_prediction_spec():
    assert parse_prediction_spec("rrc=a/b.json") == ("rrc", Path("a/b.json"), "rgb")
    assert parse_prediction_spec("p=x.json:lidar") == ("p", Path("x.json"), "lidar")
    with pytest.raises(InputError, match="NAME=FILE"):
        parse_prediction_spec("x.json")


def test_merge_keeps_every_row_of_every_table(kitti_table, tmp_path):
    part = build_from_kitti(KITTI, ["0003"], max_age=4)
    m = merge([kitti_table, part], ["", "b-"])
    assert [s.name for s in m.sequences] == ["0001", "0003", "b-0003"]
    assert [s.start for s in m.sequences] == [0, 447, 591] and m.num_frames == 735
    m.save(tmp_path / "m.npz")
    m = PredictionTable.load(tmp_path / "m.npz")
    assert m.meta["source"].startswith("merged: ") and m.max_age == 4
    # the second table's rows are the merged table's rows 591.., with everything they hold
    for i in range(part.num_frames):
        j = 591 + i
        assert m.frame_index[j] == part.frame_index[i] and m.timestamp[j] == part.timestamp[i]
        np.testing.assert_array_equal(m.gt(j).xyxy, part.gt(i).xyxy)
        np.testing.assert_array_equal(m.gt(j).track_ids, part.gt(i).track_ids)
        for d in ("rrc", "pointrcnn"):
            np.testing.assert_array_equal(m.prediction(d, j).scores, part.prediction(d, i).scores)
    np.testing.assert_array_equal(m.ap_cache[:, :, 591:], part.ap_cache)
    np.testing.assert_array_equal(m.ap_cache[:, :, :591], kitti_table.ap_cache)
    np.testing.assert_array_equal(m.empty_ap[591:], part.empty_ap)
    # observations: the first table's three frames with images, then none from 0003
    assert (m.obs_index >= 0).sum() == 3 and m.obs.shape[0] == 3
    merged_obs = m.observation(10)
    assert merged_obs is not None and (merged_obs == kitti_table.observation(10)).all()
    # a second copy of the first table: its observations point at its own images
    m2 = merge([kitti_table, kitti_table], ["a-", "b-"])
    assert m2.obs.shape[0] == 6 and m2.obs_index[591 + 10] == 3
    # stale predictions are scored within their own sequence, past the cache too
    row = m.sequence("b-0003").start
    assert m.ap("rrc", row, row + 9) == pytest.approx(part.ap("rrc", 0, 9))


def test_merge_errors(kitti_table):
    with pytest.raises(InputError, match=r"sequence '0001' is in both a\.npz and b\.npz.*--prefix"):
        merge([kitti_table, kitti_table], labels=["a.npz", "b.npz"])
    with pytest.raises(InputError, match=r"cannot merge b\.npz into a\.npz: detectors differ"):
        merge(
            [kitti_table, build_from_kitti(KITTI, detectors=["rrc"], max_age=4)],
            ["", "x"],
            ["a.npz", "b.npz"],
        )
    with pytest.raises(InputError, match="max_age differ"):
        merge([kitti_table, build_from_kitti(KITTI, max_age=2)], ["", "x"])
    with pytest.raises(InputError, match="2 tables but 1 prefixes"):
        merge([kitti_table, kitti_table], ["a"])
    with pytest.raises(InputError, match="at least one"):
        merge([])


def test_differences_compares_every_array_and_the_metadata(kitti_table, tmp_path):
    """The helper `table build --engine ray` is checked with: the table against its own
    file is no difference (NaN past a sequence's end included), a changed value, dtype or
    name is one; the build time is not."""
    import dataclasses

    from edge_buffet.data.table import differences

    kitti_table.save(tmp_path / "t.npz")
    again = PredictionTable.load(tmp_path / "t.npz")
    assert np.isnan(kitti_table.ap_cache).any() and differences(again, kitti_table) == []
    again.meta = {**again.meta, "built": "another time"}
    assert differences(again, kitti_table) == []
    ap = again.ap_cache.copy()
    ap[0, 0, 0, 0] += 1e-12
    assert differences(dataclasses.replace(again, ap_cache=ap), kitti_table) == [
        "array ap: values differ"
    ]
    wide = dataclasses.replace(again, timestamp=again.timestamp.astype(np.float32))
    assert differences(wide, kitti_table)[0].startswith("array timestamp: float32")
    renamed = dataclasses.replace(
        again, sequences=(dataclasses.replace(again.sequences[0], name="x"), *again.sequences[1:])
    )
    assert [d.split(":")[0] for d in differences(renamed, kitti_table)] == ["metadata sequences"]
