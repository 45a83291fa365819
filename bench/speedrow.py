"""A row of the README's *Speed* table, printed by a benchmark for ``bench/report.py``
(which takes these lines out of the printout it keeps in ``bench/REPORT.md``)."""

from __future__ import annotations

import json

MARK = "@speed-row "


def row(what: str, figure: str, target: str = "", verdict: str = "") -> None:
    """Print the row: what was measured, the figure, the target and whether it is met
    (with by how much it is missed)."""
    doc = {"what": what, "figure": figure, "target": target, "verdict": verdict}
    print(MARK + json.dumps(doc), flush=True)


def verdict(ok: bool, missed: str = "") -> str:
    """``met``, or ``NOT met`` with by how much."""
    return "met" if ok else f"NOT met{' (' + missed + ')' if missed else ''}"
