import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run

from edge_buffet.cli import build_parser, main

KITTI = Path(__file__).parent / "data" / "kitti-tracking"
REPO = Path(__file__).resolve().parents[1]


def _subcommands(parser):
    for action in parser._actions:
        if action.__class__.__name__ == "_SubParsersAction":
            for name, sub in action.choices.items():
                yield [name]
                for rest in _subcommands(sub):
                    yield [name, *rest]


def test_every_subcommand_has_help(capsys):
    commands = list(_subcommands(build_parser()))
    assert ["table", "build"] in commands and ["table", "show"] in commands
    assert ["dataset", "export"] in commands
    for cmd in [[], *commands]:
        with pytest.raises(SystemExit) as exc:
            main([*cmd, "--help"])
        assert exc.value.code == 0
        assert "usage: edge-buffet" in capsys.readouterr().out


def test_build_show_and_json(tmp_path, capsys):
    out = tmp_path / "k.npz"
    assert (
        run(
            f"table build --from kitti --root {KITTI} --out {out} --sequences 0003 --max-age 2 --quiet"
        )
        == 0
    )
    assert out.is_file()
    assert main(["table", "show", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 144 and [s["name"] for s in summary["sequences"]] == ["0003"]
    assert {d["name"] for d in summary["detectors"]} == {"rrc", "pointrcnn"}
    assert main(["table", "show", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Mean per-frame AP" in text and "AP@0.5:0.95" in text and "pointrcnn" in text


def test_table_merge_command(tmp_path, capsys):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert (
        run(
            f"table build --from kitti --root {KITTI} --out {a} --sequences 0003 --max-age 2 --quiet"
        )
        == 0
    )
    assert (
        run(
            f"table build --from kitti --root {KITTI} --out {b} --sequences 0001 --max-age 2 --quiet"
        )
        == 0
    )
    out = tmp_path / "ab.npz"
    assert main(["table", "merge", str(a), str(b), "--prefix", "x-", "--out", str(out)]) == 2
    assert "--prefix given 1 times for 2 tables" in capsys.readouterr().err and not out.exists()
    assert (
        main(
            [
                "table",
                "merge",
                str(a),
                str(b),
                str(a),
                "--prefix",
                "",
                "--prefix",
                "",
                "--prefix",
                "again-",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert "3 sequences, 735 frames from 3 tables" in capsys.readouterr().out
    main(["table", "show", str(out), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in summary["sequences"]] == ["0003", "0001", "again-0003"]
    assert main(["table", "merge", str(a), str(a), "--out", str(tmp_path / "aa.npz")]) == 2
    assert "sequence '0003' is in both" in capsys.readouterr().err
    assert not (tmp_path / "aa.npz").exists()


def test_export_then_build_from_coco_gives_same_ap(tmp_path, capsys):
    coco = tmp_path / "coco"
    assert run(f"dataset export --root {KITTI} --out {coco} --sequences 0003") == 0
    assert (
        run(
            f"table build --from kitti --root {KITTI} --sequences 0003 --out {tmp_path / 'a.npz'} --quiet"
        )
        == 0
    )
    assert (
        run(
            f"table build --from coco --gt {coco / 'gt.json'} --out {tmp_path / 'b.npz'} --quiet "
            f"--pred rrc={coco / 'rrc.results.json'} --pred pointrcnn={coco / 'pointrcnn.results.json'}:lidar"
        )
        == 0
    )
    capsys.readouterr()
    main(["table", "show", str(tmp_path / "a.npz"), "--json"])
    a = json.loads(capsys.readouterr().out)
    main(["table", "show", str(tmp_path / "b.npz"), "--json"])
    b = json.loads(capsys.readouterr().out)
    by_name = {d["name"]: d for d in b["detectors"]}
    for d in a["detectors"]:
        assert by_name[d["name"]]["mean_frame_ap"] == d["mean_frame_ap"]
        assert by_name[d["name"]]["dataset_ap"] == d["dataset_ap"]
        assert by_name[d["name"]]["modality"] == d["modality"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["table", "show", "missing.npz"], "prediction table not found: missing.npz"),
        (
            ["table", "build", "--from", "kitti", "--root", str(KITTI), "--out", "no/x.npz"],
            "output directory does not exist: no",
        ),
        (["table", "build", "--from", "kitti", "--out", "x.npz"], "needs --root"),
        (
            ["table", "build", "--from", "kitti", "--root", "nowhere", "--out", "x.npz"],
            "KITTI root not found: nowhere",
        ),
        (
            [
                "table",
                "build",
                "--from",
                "kitti",
                "--root",
                str(KITTI),
                "--detectors",
                "rcc",
                "--out",
                "x.npz",
            ],
            "did you mean 'rrc'",
        ),
        (["table", "build", "--from", "coco", "--gt", "g.json", "--out", "x.npz"], "--pred"),
    ],
)
def test_errors_are_one_line_exit_2(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("edge-buffet: error: ") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.npz").exists()


def test_debug_shows_traceback(tmp_path):
    from edge_buffet.core.errors import InputError

    with pytest.raises(InputError):
        main(["--debug", "table", "show", str(tmp_path / "missing.npz")])


def _run(code: str, **env):
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=REPO,
        env={**os.environ, **env},
        timeout=120,
    )


def test_python_dash_m_and_error_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "edge_buffet", "table", "show", str(tmp_path / "no.npz")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert (
        r.stderr.strip() == f"edge-buffet: error: prediction table not found: {tmp_path / 'no.npz'}"
    )


def test_runtime_modules_import_without_torch():
    # block torch, torchvision and gymnasium (training-only) at import, then import every runtime module
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('torch', 'torchvision', 'gymnasium'):\n"
        "            raise ImportError('torch is blocked in this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import pkgutil, importlib, edge_buffet\n"
        "names = [m.name for m in pkgutil.walk_packages(edge_buffet.__path__, 'edge_buffet.')]\n"
        "runtime = [n for n in names if n != 'edge_buffet.__main__' and not n.startswith(('edge_buffet.rl', 'edge_buffet.zoo', 'edge_buffet.export'))]\n"
        "for n in runtime: importlib.import_module(n)\n"
        "import edge_buffet.cli\n"
        "edge_buffet.Detections.empty()\n"
        "print(len(runtime), 'torch' in sys.modules)\n"
    )
    r = _run(code)
    assert r.returncode == 0, r.stderr
    count, torch_loaded = r.stdout.split()
    assert int(count) >= 8 and torch_loaded == "False"


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="argparse's layout is Python 3.11's")
def test_cli_reference_is_current(monkeypatch):
    import importlib.util

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location(
        "cli_reference", root / "export" / "cli_reference.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    monkeypatch.setenv("COLUMNS", "100")
    assert (root / "docs" / "CLI.md").read_text() == mod.render(), (
        "docs/CLI.md is out of date: run python export/cli_reference.py"
    )
