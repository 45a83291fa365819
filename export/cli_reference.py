"""Write docs/CLI.md from the parser's own --help texts (a test checks it is current).

.venv/bin/python export/cli_reference.py          # rewrite docs/CLI.md
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "CLI.md"


def _walk(parser: argparse.ArgumentParser, prefix: str) -> list[tuple[str, str]]:
    out = [(prefix, parser.format_help())]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _walk(sub, f"{prefix} {name}")
    return out


def render() -> str:
    sys.path.insert(0, str(ROOT))
    os.environ["COLUMNS"] = "100"  # the same wrapping wherever it runs
    from edge_buffet.cli import build_parser

    parser = build_parser()
    parser.prog = "edge-buffet"
    parts = [
        "# Command-line reference\n",
        "Generated from `--help` by `python export/cli_reference.py`; "
        "`tests/test_cli.py` fails when it is out of date.\n",
    ]
    for prog, text in _walk(parser, "edge-buffet"):
        parts.append(f"\n## `{prog}`\n\n```text\n{text.rstrip()}\n```\n")
    return "".join(parts)


if __name__ == "__main__":
    OUT.parent.mkdir(exist_ok=True)
    OUT.write_text(render())
    print(f"wrote {OUT}")
