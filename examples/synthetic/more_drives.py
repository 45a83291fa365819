"""Would more training drives help the policies? The demo data with more of them.

Writes the demo preset's data set (``dataset synth --preset demo``) with N more cycles of
its 8 planned condition mixes appended as ``policy-train`` sequences (136 onwards): every
sequence before them is byte for byte as the preset writes it (each sequence draws from
its own seed), so the committed buffet's detectors, trained on ``detector-train``, still
apply, and the table of the new sequences merges with the demo table:

    python examples/synthetic/more_drives.py --cycles 5 --out build/more-data   # ~7 min
    SEQS=$(printf 'policy-train-%03d,' $(seq 136 175)); SEQS=${SEQS%,}
    edge-buffet table build --portfolio edge_buffet/assets/demo/portfolio.yaml \\
        --data build/more-data --sequences "$SEQS" --out build/more-table.npz   # ~10 min
    edge-buffet table merge build/demo-table.npz build/more-table.npz \\
        --out build/demo-table-more.npz
    python examples/synthetic/contrast_pilot.py --table build/demo-table-more.npz \\
        --train "$(printf 'policy-train-%03d,' $(seq 16 31) $(seq 56 79) $(seq 136 175))"

(the validation sequences stay ``run.sh``'s: 48-55 and 80-87; no test sequence changes).

``--split detector-train`` appends detector-training drives instead (conditions drawn
from the seed, as the preset's 64), for detectors trained on more frames:

    python examples/synthetic/more_drives.py --split detector-train --cycles 6 \\
        --out build/det-data   # 48 more, 112 in all
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

SPLITS = ("policy-train", "detector-train")


def more_drives(cycles: int, seed: int = 0, split: str = "policy-train") -> Any:
    """The demo preset's :class:`~edge_buffet.data.synth.SynthConfig` with ``cycles`` x 8
    more sequences appended: for ``policy-train`` cycles of its planned mixes, for
    ``detector-train`` drives whose conditions the seed draws (as the preset's first 16)."""
    from edge_buffet.core.errors import InputError
    from edge_buffet.data import synth

    if cycles < 1:
        raise InputError(f"--cycles must be >= 1, got {cycles}")
    if split not in SPLITS:
        raise InputError(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    cfg = synth.preset("demo", seed)
    n = cycles * len(synth.DEMO_PLAN)
    assert cfg.conditions is not None  # the demo preset plans its mixes
    added = synth.DEMO_PLAN * cycles if split == "policy-train" else (None,) * n
    return replace(
        cfg,
        sequences=cfg.sequences + n,
        splits=cfg.splits + (split,) * n,
        conditions=cfg.conditions + added,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=5, help="cycles of 8 drives (default 5)")
    ap.add_argument("--seed", type=int, default=0, help="the preset's seed (default 0)")
    ap.add_argument(
        "--split", default="policy-train", help="the added drives' split (default policy-train)"
    )
    ap.add_argument("--out", required=True, help="an empty folder for the data set")
    args = ap.parse_args(argv)

    from edge_buffet.data import synth

    cfg = more_drives(args.cycles, args.seed, args.split)
    synth.write_dataset(cfg, args.out)
    print(f"wrote {args.out}: {cfg.sequences} sequences of {cfg.frames} frames")
    return 0


if __name__ == "__main__":
    from edge_buffet.cli_types import run_script

    raise SystemExit(run_script(main, "more_drives.py"))
