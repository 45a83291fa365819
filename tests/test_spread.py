"""edge_buffet.lab.spread and evaluate --bootstrap: the paired bootstrap over sequences of a
policy's lead over the best single detector."""

from pathlib import Path

import numpy as np
import pytest
from test_seq_spread import _drives, _profile

from edge_buffet.cli import main as cli_main
from edge_buffet.core.errors import InputError
from edge_buffet.lab import spread
from edge_buffet.lab.evaluate import evaluate, format_results, markdown_results

COCO = "AP@0.5:0.95"


def test_the_bootstrap_weighs_sequences_by_their_frames() -> None:
    frames = np.array([10.0, 30.0, 60.0])
    same = spread.bootstrap(0.05 * frames, 0.1 * frames, frames, draws=500, seed=1)
    assert same["diff"] == pytest.approx([0.05, 0.05])  # one per-frame difference: no spread
    assert same["share"] == pytest.approx([0.5, 0.5]) and same["above_zero"] == 1
    varied = spread.bootstrap(np.array([-1.0, 3.0, 6.0]), None, frames, draws=4000, seed=1)
    assert varied["share"] is None and varied["sequences"] == 3
    lo, hi = varied["diff"]
    assert lo < 8 / 100 < hi  # the observed frame-weighted mean
    # the extremes: every draw of the first sequence only (-0.1) or of the last (+0.1)
    assert -0.1 <= lo and hi <= 0.1
    with pytest.raises(ValueError, match="at least one sequence"):
        spread.bootstrap(np.array([]), None, np.array([]))


def test_the_bootstrap_weighs_each_sequence_by_its_frames() -> None:
    """10 frames 0.2 ahead, then two drives of 45 frames 0.1 behind: frame-weighted, a draw
    is ahead only when it takes the short drive three times (1 in 27); a mean of the
    sequences' means would be ahead whenever it takes it twice or more (7 in 27)."""
    frames = np.array([10.0, 45.0, 45.0])
    per_frame = np.array([0.2, -0.1, -0.1])
    got = spread.bootstrap(per_frame * frames, None, frames, draws=20_000, seed=4)
    assert got["above_zero"] == pytest.approx(1 / 27, abs=0.005)
    assert got["diff"][0] == pytest.approx(-0.1)  # the two long drives alone
    info = spread.lead_spread(
        np.repeat(per_frame, [10, 45, 45]), np.zeros(100), None, [(0, 10), (10, 45), (55, 45)]
    )
    assert info["lead"] == pytest.approx((2 - 9) / 100) and info["wins"] == 1


def test_the_draws_do_not_depend_on_how_they_are_chunked(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(5)
    diff, gap, frames = rng.normal(size=7), rng.uniform(1, 2, 7), rng.integers(50, 150, 7)
    whole = spread.bootstrap(diff, gap, frames.astype(float), draws=3001, seed=2)
    monkeypatch.setattr(spread, "_CHUNK", 7 * 100)  # 31 chunks of 100 draws (the last 1)
    chunked = spread.bootstrap(diff, gap, frames.astype(float), draws=3001, seed=2)
    assert chunked == whole


def test_the_lead_on_known_per_frame_ap_and_evaluate_with_nothing_to_bootstrap() -> None:
    """Three test drives: te-a and te-b the same (the box stops after 6 frames), te-c stops
    after 21; the exact but blocking 'slow' detector is best on the first two, the 3 px off
    'fast' one on the third."""
    table = _drives({"te-a": 6, "te-b": 6, "te-c": 21, "tr-d": 12})
    test = ["te-a", "te-b", "te-c"]
    # the lighting heuristic (slow when dark, fast when bright), tuned on these drives:
    # slow on every frame, the best single, so it leads by exactly 0 on each drive
    table.mean_pixel[:] = 200.0
    table.mean_pixel[list(table.sequence("te-b").rows)] = 30.0
    res = evaluate(table, _profile(), sequences=test, lighting=("slow", "fast"), bootstrap=500)
    heur = res["spread"][f"lighting heuristic ({COCO})"]
    assert heur["best_single"] == "slow" and heur["lead"] == 0 and heur["ties"] == 3
    assert heur["diff"] == [0, 0] and heur["share"] == [0, 0] and heur["draws"] == 500
    assert set(res["spread"]) == {f"lighting heuristic ({s})" for s in table.settings}
    off = evaluate(table, _profile(), sequences=test, lighting=("slow", "fast"), bootstrap=0)
    assert "spread" not in off and off["rows"] == res["rows"]
    with pytest.raises(InputError, match="--bootstrap must be >= 0 draws, got -1"):
        evaluate(table, _profile(), sequences=test, bootstrap=-1)

    # a policy's per-frame AP against the singles', as _spread takes them
    fast = np.full(table.num_frames, np.nan)
    slow = np.full(table.num_frames, np.nan)
    spans = [(table.sequence(q).start, table.sequence(q).length) for q in test]
    for (a, n), f, s in zip(spans, (0.4, 0.4, 0.4), (18 / 24, 18 / 24, 8 / 24), strict=True):
        fast[a : a + n], slow[a : a + n] = f, s
    info = spread.lead_spread(fast, slow, None, spans, draws=2000, seed=0)
    d = (3 * 0.4 - (18 + 18 + 8) / 24) / 3
    assert info["lead"] == pytest.approx(d) and info["wins"] == 1 and info["ties"] == 0
    lo, hi = info["diff"]
    assert lo < d < hi and lo >= 0.4 - 18 / 24 and hi <= 0.4 - 8 / 24
    text = spread.spread_text({**info, "share": [0.1, 0.5]})
    assert text.startswith(f"lead {d:+.3f} over the best single, 90 % over 3 sequences")
    assert "(share of the gap 10 to 50 %), ahead on 1" in text


@pytest.fixture(scope="module")
def learned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The drive table (three te- drives to evaluate on, tr- and va- ones to fit on), the
    toy profile and a linear policy fitted on it and exported, as a user would."""
    import yaml
    from cli_helpers import run as cli

    from edge_buffet.core.latency import profile_to_doc

    d = tmp_path_factory.mktemp("spread")
    table = _drives({"te-a": 6, "te-b": 6, "te-c": 21, "tr-d": 12, "tr-e": 3, "va-f": 9})
    table.save(d / "t.npz")
    (d / "p.yaml").write_text(yaml.safe_dump(profile_to_doc(_profile())))
    fit = "--train-sequences tr-d,tr-e --val-sequences va-f --out"
    obs = "--observation none+prev+age+boxes --learner linear"
    assert cli(f"train --table {d}/t.npz --profile {d}/p.yaml {obs} {fit} {d}/lin --quiet") == 0
    assert cli(f"export policy --run {d}/lin --out {d}/lin.onnx") == 0
    return d


def test_evaluate_bootstraps_a_learned_policy(learned: Path) -> None:
    """Its lead over the best single is its row minus the best single's, inside its
    interval, and in the printed report and results.md."""
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.evaluate import write_results

    table = PredictionTable.load(learned / "t.npz")
    test = ["te-a", "te-b", "te-c"]
    res = evaluate(
        table, _profile(), sequences=test, policies=[learned / "lin.onnx"], bootstrap=3000
    )
    (label,) = res["learned"]
    info = res["spread"][label]
    assert info["setting"] == COCO and info["sequences"] == 3 and info["draws"] == 3000
    best = max(("fast", "slow"), key=lambda n: res["rows"][n][COCO])
    assert info["best_single"] == best
    assert info["lead"] == pytest.approx(res["rows"][label][COCO] - res["best_single"][COCO])
    lo, hi = info["diff"]
    assert lo - 1e-12 <= info["lead"] <= hi + 1e-12
    gap = res["rows"]["oracle (hindsight bound)"][COCO] - res["best_single"][COCO]
    assert gap > 0 and info["share"] is not None  # the oracle's per-frame AP was kept
    a, b = info["share"]
    assert a - 1e-9 <= res["learned"][label]["gap_closed"] <= b + 1e-9
    assert f"{label}: lead {info['lead']:+.3f} over the best single" in format_results(res)
    md = markdown_results(res)
    assert "paired bootstrap over the 3 evaluated sequences (3,000 draws" in md
    row = next(r for r in md.splitlines() if r.startswith(f"| {label} | {best} |"))
    assert f"{info['lead']:+.3f}" in row and "of 3" in row
    write_results(res, learned / "eval")
    assert '"spread"' in (learned / "eval" / "results.json").read_text()
    off = evaluate(table, _profile(), sequences=test, policies=[learned / "lin.onnx"])
    assert "spread" not in off and "over the best single, 90 %" not in format_results(off)


def test_a_policy_named_as_evaluates_own_columns_gets_its_own(learned: Path) -> None:
    """A policy saved as oracle.onnx neither takes the oracle's per-frame AP (the share of
    the gap of every policy after it) nor another policy's of the same name."""
    import shutil

    from edge_buffet.data.table import PredictionTable

    table = PredictionTable.load(learned / "t.npz")
    (learned / "b").mkdir(exist_ok=True)
    shutil.copy(learned / "lin.onnx", learned / "oracle.onnx")
    shutil.copy(learned / "lin.onnx", learned / "b" / "lin.onnx")
    pols = [learned / "oracle.onnx", learned / "lin.onnx", learned / "b" / "lin.onnx"]
    res = evaluate(
        table, _profile(), sequences=["te-a", "te-b", "te-c"], policies=pols, bootstrap=1000
    )
    want = [f"learned {n} ({COCO})" for n in ("oracle #2", "lin", "lin #2")]
    assert list(res["learned"]) == want
    one, *rest = (res["spread"][k] for k in want)
    assert all(r == one for r in rest)  # the same policy: the same lead, interval, share
    assert len({res["rows"][k][COCO] for k in want}) == 1
    assert res["rows"]["oracle (hindsight bound)"][COCO] > res["rows"][want[0]][COCO]


def test_cli_evaluate_bootstraps_by_default(
    learned: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["evaluate", "--table", str(learned / "t.npz"), "--profile", str(learned / "p.yaml")]
    args += ["--sequences", "te-*", "--policy", str(learned / "lin.onnx"), "--no-probe"]
    assert cli_main(args) == 0
    assert "over the best single, 90 % over 3 sequences" in capsys.readouterr().out
    assert cli_main([*args, "--bootstrap", "0"]) == 0
    assert "over the best single, 90 %" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as stop:  # argparse's range check, one line
        cli_main([*args, "--bootstrap", "-3"])
    assert stop.value.code == 2
    assert "--bootstrap must lie in [0, 1e+06], got '-3'" in capsys.readouterr().err
