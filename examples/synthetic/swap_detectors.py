"""Replace some of a table's detectors with those of another table of the same frames.

A buffet that changes one or two detectors (retrained on more frames, say) needs only
those detectors' table: build it over the same sequences with a portfolio that holds
just them, under the names they replace, then swap their columns into the full table:

    edge-buffet table build --portfolio build/det-assets/portfolio.yaml \\
        --data build/det-data --splits policy-train,test --out build/det-table-small.npz
    python examples/synthetic/swap_detectors.py build/demo-table.npz \\
        build/det-table-small.npz --out build/det-table.npz

Both tables must hold the same sequences, frames, ground truth, IoU settings and max
age (checked); each detector of the second replaces the first's of the same name, and
the rest stay as they are; the table's source says which came from where. Built in
halves this way, the demo buffet of 64 detector-training drives (README, *A buffet
trained on four times the frames*) gave the same table as one build with its whole
portfolio, array for array.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any


def swap(base: Any, new: Any) -> Any:
    """``base`` (a PredictionTable) with each of ``new``'s detectors in place of its own
    detector of that name."""
    import numpy as np

    from edge_buffet.core.errors import InputError

    def same(what: str, a: Any, b: Any) -> None:
        if not a == b:
            raise InputError(f"the tables differ in {what}; they must hold the same frames")

    same("sequences", [s.name for s in base.sequences], [s.name for s in new.sequences])
    same("classes", list(base.classes.names), list(new.classes.names))
    same(
        "IoU settings",
        [(n, t.tolist()) for n, t in zip(base.settings, base.thresholds, strict=True)],
        [(n, t.tolist()) for n, t in zip(new.settings, new.thresholds, strict=True)],
    )
    same("max age", base.max_age, new.max_age)
    same("frame indices", base.frame_index.tolist(), new.frame_index.tolist())
    same("ground-truth rows", base.gt_rows.offsets.tolist(), new.gt_rows.offsets.tolist())
    same("ground-truth fields", sorted(base.gt_rows.fields), sorted(new.gt_rows.fields))
    for k, a in base.gt_rows.fields.items():
        b = new.gt_rows.fields[k]
        if a.shape != b.shape or not np.array_equal(a, b):
            raise InputError("the tables differ in ground truth; they must hold the same frames")
    names = base.detector_names
    detectors, preds = list(base.detectors), list(base.pred_rows)
    ap = base.ap_cache.copy()
    for j, info in enumerate(new.detectors):
        if info.name not in names:
            raise InputError(
                f"detector {info.name!r} of the second table is not in the first "
                f"({', '.join(names)})"
            )
        i = names.index(info.name)
        if info.modality != base.detectors[i].modality:
            raise InputError(
                f"detector {info.name!r} is {info.modality} in the second table, "
                f"{base.detectors[i].modality} in the first"
            )
        detectors[i], preds[i] = info, new.pred_rows[j]
        ap[:, i] = new.ap_cache[:, j]
    swapped = ", ".join(d.name for d in new.detectors)
    source = f"{base.meta.get('source', '?')}; {swapped} from {new.meta.get('source', '?')}"
    return replace(
        base,
        detectors=tuple(detectors),
        pred_rows=tuple(preds),
        ap_cache=ap,
        meta={**base.meta, "source": source},
        _extra={},
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base", help="the full table (.npz)")
    ap.add_argument("new", help="a table of some of its detectors, rebuilt on the same frames")
    ap.add_argument("--out", required=True, help="table file to write (.npz)")
    args = ap.parse_args(argv)

    from edge_buffet.data.table import PredictionTable

    base, new = PredictionTable.load(args.base), PredictionTable.load(args.new)
    swapped = swap(base, new)
    swapped.save(args.out)
    print(f"wrote {args.out}: {', '.join(d.name for d in new.detectors)} from {args.new}")
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "swap_detectors.py"))
