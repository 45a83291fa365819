"""The live path's seams: :meth:`Runtime.step` and its two clocks, sinks as context
managers, and the runtime settings :func:`run` shares with :class:`Runtime`."""

import dataclasses
import inspect
import itertools
import json

import numpy as np
import pytest

from edge_buffet.core.classes import ClassList
from edge_buffet.core.detections import Detections
from edge_buffet.core.latency import parse_profile
from edge_buffet.stream.config import RunConfig
from edge_buffet.stream.dispatch import DeviceClock, FrameOutput, Sink, WallClock
from edge_buffet.stream.runner import Runtime, RuntimeSettings, make_policy, run
from edge_buffet.stream.sinks import CocoSink, JsonlSink, MotSink
from edge_buffet.stream.sources import Capture


class Box:
    """One box in the top-left quarter of whatever it sees."""

    classes = ClassList(("car",))
    modality = "rgb"

    def __init__(self, name="box"):
        self.name = name

    def detect(self, img):
        h, w = img.shape[:2]
        return Detections(np.array([[1, 1, w / 2, h / 2]], np.float32), [0.9], [0])


def _profile(ms):
    return parse_profile(
        {
            "device": {"name": "toy", "provenance": {"type": "recorded", "source": "test"}},
            "detectors": {n: {"samples_ms": [float(v)]} for n, v in ms.items()},
        }
    )


def _captures(n, fps=10.0):
    img = np.full((48, 64, 3), 80, np.uint8)
    return [Capture(i, i / fps, {"rgb": img}, width=64.0, height=48.0) for i in range(n)]


def _runtime(ms=250.0, fps=10.0, sinks=(), **settings):
    return Runtime(
        [Box()],
        make_policy("single:box", ["box"]).policy,
        _profile({"box": ms}),
        fps,
        RuntimeSettings(**settings),
        observation="none",
        sinks=sinks,
        keep_outputs=True,
    )


def _row(out):
    """What a frame was answered with, by hand: (frame, decision, blocked, pred frame,
    age, ready decision's frame)."""
    return (
        out.frame,
        out.decision_name,
        out.blocked,
        None if out.source is None else out.source.frame,
        out.age,
        None if out.ready is None else out.ready.frame,
    )


def test_step_on_the_device_clock_by_hand():
    # 250 ms at 10 fps blocks k = ceil(2.5) - 1 = 2 frames: dispatched on t, ready on t + 2,
    # the device free again on t + 3
    rt = _runtime(250.0)
    outs = [rt.step(cap) for cap in _captures(7)]
    rt.end()
    assert [_row(o) for o in outs] == [
        (0, "box", 2, None, None, None),
        (1, None, None, None, None, None),
        (2, None, None, 0, 2, 0),
        (3, "box", 2, 0, 3, None),
        (4, None, None, 0, 4, None),
        (5, None, None, 3, 2, 3),
        (6, "box", 2, 3, 3, None),
    ]
    # each output answers one capture, at its deadline, with the carried boxes
    assert [o.emit_time for o in outs] == pytest.approx([i / 10 + 0.1 for i in range(7)])
    assert not any(o.late for o in outs) and all(o.capture.index == o.frame for o in outs)
    assert [o.detector for o in outs] == [None, None, "box", "box", "box", "box", "box"]
    assert [o.dispatched for o in outs if o.dispatched is not None] == list(rt.decisions)
    assert [d.frame for d in rt.decisions] == [0, 3, 6]
    assert [d.used_from for d in rt.decisions] == [2, 5, None]
    assert rt.stats.frames == 7 and rt.stats.decisions == 3


def test_step_and_run_give_the_same_outputs():
    stepped = _runtime(150.0)
    by_step = [_row(stepped.step(cap)) for cap in _captures(12)]
    stepped.end()
    ran = _runtime(150.0)
    ran.run(_captures(12))
    assert [_row(o) for o in ran.outputs] == by_step
    # a second run starts afresh (nothing carried over from the first)
    ran.outputs.clear()
    ran.run(_captures(12))
    assert [_row(o) for o in ran.outputs] == by_step


def test_step_on_the_wall_clock_uses_a_quick_result_on_its_own_frame():
    # a detection of microseconds beats its frame's deadline (200 ms at 5 fps): each
    # frame is a decision answered with its own prediction (blocked 0, age 0)
    rt = _runtime(10.0, fps=5.0, clock="wall")
    outs = [rt.step(cap) for cap in _captures(4, fps=5.0)]
    rt.end()
    assert [_row(o) for o in outs] == [(i, "box", 0, i, 0, i) for i in range(4)]
    assert all(o.ready is o.dispatched for o in outs)
    assert [o.emit_time for o in outs] == sorted(o.emit_time for o in outs)


def test_the_clocks_are_strategies():
    device = _runtime(250.0)
    device.begin()
    assert isinstance(device._timing, DeviceClock)
    assert device._timing.blocked("box") == 2  # from the profile
    cap = _captures(3)[2]
    device._timing.arrive(cap)
    assert device._timing.answer(cap) == (pytest.approx(0.3), False)  # its deadline
    device.end()
    wall = _runtime(250.0, clock="wall")
    wall.begin()
    assert isinstance(wall._timing, WallClock)
    assert wall._timing.blocked("box") == 0  # known when the result comes
    wall.end()
    assert wall._timing is None and wall._worker is None


class Recorder(Sink):
    def __init__(self):
        self.calls = []

    def start(self, runtime):
        self.calls.append("start")

    def write(self, out):
        self.calls.append(out.frame)

    def close(self):
        self.calls.append("close")


def test_a_runtime_calls_every_hook_of_a_sink_in_order():
    rec, bare = Recorder(), Sink()  # the base class: every hook a no-op
    rt = _runtime(250.0, sinks=[rec, bare])
    rt.run(_captures(3))
    assert rec.calls == ["start", 0, 1, 2, "close"] and rec.appended == bare.appended == 3


def _outputs(n=6):
    rt = _runtime(250.0)
    rt.run(_captures(n))
    return rt.outputs


def test_a_sink_is_a_context_manager(tmp_path):
    outs = _outputs()
    with JsonlSink(tmp_path / "f.jsonl", ("car",)) as sink:
        for out in outs:
            sink.append(out)
    lines = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert [x["type"] for x in lines] == ["frame"] * 3 + ["late"] + ["frame"] * 3 + ["late"]
    assert lines[3] == {
        "type": "late",
        "frame": 0,
        "detector": "box",
        "ready_frame": 2,
        "boxes": [[1.0, 1.0, 32.0, 24.0]],
        "scores": [0.9],
        "labels": ["car"],
    }
    assert sink.fh.closed
    with MotSink(tmp_path / "m.txt") as mot, CocoSink(tmp_path / "c.json") as coco:
        for out in outs:
            mot.append(out)
            coco.append(out)
    assert (tmp_path / "m.txt").read_text().splitlines()[0] == (
        "3,-1,1.00,1.00,31.00,23.00,0.9000,-1,-1,-1"
    )
    assert len(json.loads((tmp_path / "c.json").read_text())) == 4  # frames 2..5


def test_a_sink_that_fails_before_its_first_frame_is_discarded(tmp_path):
    with pytest.raises(RuntimeError), JsonlSink(tmp_path / "f.jsonl", None):
        raise RuntimeError("the camera is gone")
    with pytest.raises(RuntimeError), MotSink(tmp_path / "m.txt"):
        raise RuntimeError("the camera is gone")
    assert list(tmp_path.iterdir()) == []  # no file, no temporary file
    # after a frame it is closed as usual: what was written stays
    out = _outputs(1)[0]
    with pytest.raises(RuntimeError), JsonlSink(tmp_path / "f.jsonl", None) as sink:
        sink.append(out)
        raise RuntimeError("the camera is gone")
    lines = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    # the frame, then its decision's result, which no frame was left to use
    assert [
        (x["type"], x["frame"], x["ready_frame"] if "ready_frame" in x else 0) for x in lines
    ] == [
        ("frame", 0, 0),
        ("late", 0, None),
    ]


def test_a_frame_output_carries_what_a_sink_needs():
    out = _outputs(3)[2]
    assert isinstance(out, FrameOutput)
    assert (out.detector, out.decision_name, out.ready.frame) == ("box", None, 0)
    assert out.capture.size == (64.0, 48.0)


def test_run_shares_the_runtime_settings_instead_of_repeating_them():
    fields = {f.name for f in dataclasses.fields(RuntimeSettings)}
    assert fields.isdisjoint(inspect.signature(run).parameters)
    assert fields.isdisjoint(inspect.signature(Runtime).parameters)
    assert "settings" in inspect.signature(run).parameters
    cfg = RunConfig(clock="wall", latency_mode="mean", seed=3, extrapolate="constant-velocity")
    cfg = dataclasses.replace(cfg, timeout_ms=250.0, cooldown=7, realtime=True)
    assert cfg.settings() == RuntimeSettings(
        clock="wall",
        latency_mode="mean",
        seed=3,
        extrapolation="constant-velocity",
        timeout_ms=250.0,
        cooldown=7,
        realtime=True,
    )
    assert RunConfig(clock="device:jetson-nano").settings().clock == "device"
    with pytest.raises(dataclasses.FrozenInstanceError):
        RuntimeSettings().clock = "wall"  # type: ignore[misc]


def _reader_images(values):
    return [np.full((4, 4, 3), v, np.uint8) for v in values]


def test_the_live_reader_flushes_what_was_buffered_before_frame_0():
    """Reads that return at once (a backlog) are skipped and counted as flushed; frame 0 is
    the first read that waits, at capture time 0."""
    import threading
    import time

    from edge_buffet.stream.sources import Capture, Counter, LiveReader

    frames = iter(_reader_images(range(1, 12)))
    calls = {"n": 0}

    def read():
        calls["n"] += 1
        if calls["n"] > 5:
            time.sleep(0.06)  # live: a frame period of 60 ms
        return next(frames, None)

    def make(i, img, t):
        return Capture(i, t, {"rgb": img})

    counter = Counter()
    reader = LiveReader(read, make, counter, threading.Event(), fps=10.0, flush=True)
    caps = list(reader)
    assert counter.flushed == 5 and counter.dropped == 0
    assert [int(c.images["rgb"][0, 0, 0]) for c in caps] == list(range(6, 12))
    assert caps[0].capture_time == 0.0 and [c.index for c in caps] == list(range(6))
    assert all(0.04 < b.capture_time - a.capture_time < 0.2 for a, b in itertools.pairwise(caps))
    assert reader.lost is not None and reader.lost.frames == 6  # then the stream ended


def test_the_live_reader_reconnects_and_counts_what_was_missed():
    """A stream that ends is opened again (``reopen``); the frames after it go on from the
    next index; a reconnect that fails every try ends the stream as lost."""
    import threading
    import time

    from edge_buffet.stream.sources import Capture, Counter, LiveReader

    stream = {"left": 3, "opens": 0}

    def read():
        time.sleep(0.03)
        if stream["left"] == 0:
            return None
        stream["left"] -= 1
        return _reader_images([stream["opens"]])[0]

    def reopen():
        stream["opens"] += 1
        if stream["opens"] > 1:
            return False  # the second loss: the peer never comes back
        stream["left"] = 3
        return True

    counter = Counter()
    reader = LiveReader(
        read, lambda i, img, t: Capture(i, t, {"rgb": img}), counter, threading.Event(),
        fps=10.0, reopen=reopen, tries=2,
    )  # fmt: skip
    caps = list(reader)
    assert [c.index for c in caps] == list(range(6))
    assert [int(c.images["rgb"][0, 0, 0]) for c in caps] == [0, 0, 0, 1, 1, 1]
    (r,) = counter.reconnects
    assert r.frame == 3 and r.tries == 1 and r.error is None
    assert 0.5 <= r.lost_s < 2.0 and r.missed == round(r.lost_s * 10) - 1
    assert reader.lost is not None and reader.lost.frames == 6 and stream["opens"] == 3
