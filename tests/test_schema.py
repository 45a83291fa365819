"""The one reader every YAML/JSON input goes through (`edge_buffet.core.schema.Reader`):
each check returns the value or raises a one-line InputError naming the file, the place and
the value; and every input format's loader is built on it."""

import math

import pytest

from edge_buffet.core.errors import InputError
from edge_buffet.core.schema import Reader, finite_number, json_object, whole_number


def _message(call) -> str:
    with pytest.raises(InputError) as info:
        call()
    return str(info.value)


def test_messages_name_file_context_place_and_value():
    r = Reader("p.yaml")
    assert str(r.fail("a.b", "bad")) == "p.yaml: a.b: bad"
    assert str(r.fail("", "bad")) == "p.yaml: bad"
    ctx = Reader("t.npz", "prediction table meta", json=True)
    assert str(ctx.fail("sequences[0]", "fps must be")) == (
        "t.npz: prediction table meta: sequences[0]: fps must be"
    )
    assert (
        _message(lambda: r.number("fast", "d.mean"))
        == "p.yaml: d.mean: must be a number, got 'fast'"
    )
    assert _message(lambda: ctx.number(None, "x", "fps")) == (
        "t.npz: prediction table meta: x: fps must be a number, got null"
    )


def test_mapping_keys():
    r = Reader("f.yaml")
    assert r.mapping({"a": 1}, "top", ("a", "b")) == {"a": 1}
    assert _message(lambda: r.mapping([1], "top")) == "f.yaml: top: must be a mapping, got [1]"
    assert _message(lambda: Reader("f.json", json=True).mapping([1], "top")) == (
        "f.json: top: must be a JSON object, got [1]"
    )
    assert _message(lambda: r.mapping({"sumary": 1}, "d", ("summary", "samples_ms"))) == (
        "f.yaml: d: unknown key 'sumary' (did you mean 'summary'?)"
    )
    assert _message(lambda: r.mapping({}, "device", None, ("name",))) == (
        "f.yaml: device: missing key 'name'"
    )
    assert r.key({"fps": 10}, "fps", "videos[0]") == 10
    assert _message(lambda: r.key({"fsp": 10}, "fps", "videos[0]")) == (
        "f.yaml: videos[0]: missing key 'fps' (did you mean 'fsp'?)"
    )


def test_numbers():
    r = Reader("f.json", json=True)
    assert r.number(3, "x") == 3.0 and isinstance(r.number(3, "x"), float)
    assert r.number(0.5, "x", lo=0, hi=1) == 0.5
    assert _message(lambda: r.number(True, "x")) == "f.json: x: must be a number, got true"
    assert _message(lambda: r.number(10**400, "x")).startswith("f.json: x: is out of range: 1000")
    assert _message(lambda: r.number(math.nan, "x")) == "f.json: x: must be finite, got nan"
    assert _message(lambda: r.number(0, "x", "fps", positive=True)) == (
        "f.json: x: fps must be a positive number, got 0"
    )
    assert _message(lambda: r.number(2, "x", hi=1)) == "f.json: x: must be in [-inf, 1], got 2"
    assert r.integer(7, "id") == 7
    assert (
        _message(lambda: r.integer(1.0, "a", "id")) == "f.json: a: id must be an integer, got 1.0"
    )
    assert _message(lambda: r.integer(2**63, "a", "id")) == (
        f"f.json: a: id is out of the int64 range: {2**63}"
    )
    assert _message(lambda: r.integer(0, "channels", lo=1, hi=4096)) == (
        "f.json: channels: must be in [1, 4096], got 0"
    )
    assert finite_number(10**400) is False and finite_number(True) is False
    assert finite_number(1e308) and not finite_number(math.inf)
    assert whole_number(3, 1, 3) and not whole_number(True, 0, 1) and not whole_number(4, 1, 3)


def test_text_names_lists_flags_choices():
    r = Reader("f.json", json=True)
    assert r.text("a", "x") == "a" and r.text("", "x", empty_ok=True) == ""
    assert _message(lambda: r.text("", "x", "name")) == "f.json: x: name is empty"
    assert _message(lambda: r.text(3, "x")) == "f.json: x: must be a string, got 3"
    assert r.names(["a", "b"], "classes") == ("a", "b")
    assert _message(lambda: r.names(["a", "a"], "classes", "class names")) == (
        "f.json: classes: has duplicate class names"
    )
    assert _message(lambda: r.names([], "actions")) == (
        "f.json: actions: must be a non-empty list of names, got []"
    )
    assert r.names([], "classes", nonempty=False) == ()
    assert _message(lambda: r.array({}, "x", nonempty=True)) == (
        "f.json: x: must be a non-empty JSON list, got {}"
    )
    assert _message(lambda: Reader("f.yaml").array([], "detectors", nonempty=True)) == (
        "f.yaml: detectors: must be a non-empty list, got []"
    )
    assert r.records([{"a": 1}], "x") == [{"a": 1}]
    assert _message(lambda: r.records([1], "x")) == "f.json: x: must be a list of objects, got [1]"
    assert r.flag(1, "x") is True and r.flag(None, "x") is False
    assert _message(lambda: r.flag(2, "a", "iscrowd")) == "f.json: a: iscrowd must be 0 or 1, got 2"
    assert r.choice("nhwc", "input.layout", ("nchw", "nhwc")) == "nhwc"
    assert _message(lambda: r.choice("nchv", "input.layout", ("nchw", "nhwc"))) == (
        "f.json: input.layout: must be nchw or nhwc (did you mean 'nchw'?), got \"nchv\""
    )


def test_json_object():
    def fail(what):
        return InputError(f"m: {what}")

    assert json_object('{"a": 1}', fail) == {"a": 1}
    assert _message(lambda: json_object("[1]", fail)) == "m: must be a JSON object"
    assert _message(lambda: json_object("[" * 100_000, fail)).startswith("m: not JSON")


def test_every_input_format_reads_through_it():
    """The loaders of profiles, portfolios, agent settings, COCO JSON, table meta and the
    detector's and policy's ONNX metadata are built on the Reader (a class that derives
    from it, or a Reader they make)."""
    import inspect

    from edge_buffet.core import latency
    from edge_buffet.data import coco, tablefile
    from edge_buffet.detectors import metadata, portfolio
    from edge_buffet.rl import agent
    from edge_buffet.stream import policies

    assert issubclass(latency._Reader, Reader) and issubclass(coco._Check, Reader)
    for module in (tablefile, metadata, portfolio, agent, policies):
        assert "Reader(" in inspect.getsource(module), module.__name__
