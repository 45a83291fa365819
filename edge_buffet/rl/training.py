"""``edge-buffet train``: a detector-choosing policy trained on a prediction table, from its
settings (:class:`PolicyTraining`) to the run folder (:func:`train_policy`).

The training and validation environments come from the table's sequences
(:func:`~edge_buffet.lab.learn.split_sequences`: validation is never trained on), and each
single detector's validation AP is recorded beside the run, so a policy that loses to one
is flagged. The learner is the paper's Rainbow agent (:mod:`edge_buffet.rl.agent`), the
guided learner (:mod:`edge_buffet.rl.guided`) or the linear one (:mod:`edge_buffet.rl.linear`,
the learnability probe as a policy).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from edge_buffet.core.errors import InputError

Progress = Callable[[Iterable[Any], int, str], Iterable[Any]]
#: the learners fitted to the table's exact action values in rounds (minutes a run: never
#: resumed, and no Rainbow step count to report)
TABLE_LEARNERS = ("guided", "linear")


@dataclass
class PolicyTraining:
    """The settings of a policy's training: the options of ``edge-buffet train`` (the same
    names; None: the learner's default)."""

    table: Path
    profile: str
    """profile name or YAML file"""
    out: Path
    """run folder (last.pt, best.pt, log.csv)"""
    iou: str = "coco"
    """reward IoU setting: 0.5, 0.7 or coco"""
    learner: str = "rainbow"
    """rainbow, rainbow-all (every sampled state learns every action's target), guided or
    linear"""
    detectors: Sequence[str] | None = None
    observation: str = "rgb84"
    accounting: str = "paper"
    extrapolate: str = "hold"
    train_sequences: Sequence[str] | None = None
    val_sequences: Sequence[str] | None = None
    resume: bool = False
    seed: int | None = None
    threads: int | str | None = None
    """torch threads or ``auto`` (rainbow's default: probed at the start); guided: a count
    (default 1; ``auto`` is its default)"""
    config: Path | None = None
    """rainbow: YAML of agent settings (:class:`~edge_buffet.rl.agent.RainbowConfig`)"""
    steps: int | None = None
    precision: str | None = None
    discount: str | None = None
    support: str | None = None
    target: str | None = None
    """guided and linear: rollout or oracle"""
    rounds: int | None = None
    epochs: int | None = None
    members: int | None = None


def _given(t: PolicyTraining, names: Sequence[str]) -> dict[str, Any]:
    """The settings of ``t`` of these names that are given (not None)."""
    return {n: getattr(t, n) for n in names if getattr(t, n) is not None}


def rainbow_config(t: PolicyTraining) -> Any:
    """The Rainbow agent's settings: the defaults, ``t.config``'s, then ``t``'s; ``steps``
    without a config file scales the paper's schedule to them
    (:meth:`~edge_buffet.rl.agent.RainbowConfig.scaled`)."""
    from edge_buffet.rl.agent import RainbowConfig

    targets = "all" if t.learner == "rainbow-all" else None
    rainbow = ("steps", "seed", "threads", "precision", "support", "discount")
    cfg = RainbowConfig.from_file(t.config, targets=targets, **_given(t, rainbow))
    return cfg.scaled(t.steps) if t.steps is not None and t.config is None else cfg


def guided_config(t: PolicyTraining) -> Any:
    """The guided learner's settings: its defaults, with those ``t`` gives."""
    from edge_buffet.rl.guided import GuidedConfig

    guided = ("target", "rounds", "epochs", "members", "seed", "threads")
    given = _given(t, guided)
    if given.get("threads") == "auto":  # no probe for the guided learner: its default
        del given["threads"]
    return GuidedConfig(**given)


def linear_config(t: PolicyTraining) -> Any:
    """The linear learner's settings: its defaults, with the target and rounds ``t`` gives
    (the guided learner's other settings are refused: they would be ignored)."""
    from edge_buffet.rl.linear import LinearConfig, check_observation

    check_observation(t.observation)
    for name in ("epochs", "members", "threads", "config", "steps", "precision", "support"):
        if getattr(t, name) is not None:
            raise InputError(
                f"--{name} is not a setting of --learner linear (it takes --target and --rounds)"
            )
    return LinearConfig(**_given(t, ("target", "rounds")))


def learner_config(t: PolicyTraining) -> Any:
    """The settings of ``t``'s learner, checked."""
    if t.learner == "guided":
        return guided_config(t)
    if t.learner == "linear":
        return linear_config(t)
    return rainbow_config(t)


def make_envs(
    t: PolicyTraining, report: Callable[[str], None] | None = None
) -> tuple[Any, Any, dict[str, Any]]:
    """The training environment (shuffled), the validation one, and the run's metadata
    (table, profile, sequences, each single detector's validation AP); ``report`` is told
    the split."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.env import BuffetEnv, play
    from edge_buffet.lab.learn import split_sequences

    table = PredictionTable.load(t.table)
    profile = load_profile(t.profile)
    train_seqs, val_seqs, how = split_sequences(table, t.train_sequences, t.val_sequences)
    if report is not None:
        report(
            f"training on {len(train_seqs)} sequences, validating on {', '.join(val_seqs)} ({how})"
        )
    kw: dict[str, Any] = dict(
        detectors=t.detectors,
        setting=t.iou,
        accounting=t.accounting,
        observation=t.observation,
        extrapolation=t.extrapolate,
    )
    env = BuffetEnv(table, profile, sequences=train_seqs, shuffle=True, **kw)
    val_env = BuffetEnv(table, profile, sequences=val_seqs, **kw)
    singles = {n: play(val_env, lambda o, i, a=a: a)[0] for a, n in enumerate(val_env.names)}
    meta = {
        "table": str(t.table),
        "profile": profile.name,
        "profile_file": str(profile.path) if profile.path is not None else None,
        "train_sequences": train_seqs,
        "val_sequences": val_seqs,
        "val_split": how,
        "val_singles": singles,
    }
    return env, val_env, meta


def check_training(t: PolicyTraining, tables: dict[str, Any] | None = None) -> None:
    """Everything about ``t`` that can be wrong before training starts (the table, the
    profile, the IoU setting, the sequences, the buffet and observation, the learner's
    settings), as one-line InputErrors; ``tables``: loaded tables by path, to share."""
    from edge_buffet.core.latency import load_profile
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.lab.env import BuffetEnv
    from edge_buffet.lab.learn import split_sequences

    cache = tables if tables is not None else {}
    key = str(t.table)
    if key not in cache:
        cache[key] = PredictionTable.load(t.table)
    table = cache[key]
    profile = load_profile(t.profile)
    _, val_seqs, _ = split_sequences(table, t.train_sequences, t.val_sequences)
    BuffetEnv(
        table,
        profile,
        detectors=t.detectors,
        setting=t.iou,
        accounting=t.accounting,
        observation=t.observation,
        extrapolation=t.extrapolate,
        sequences=val_seqs,
    )
    learner_config(t)


def train_policy(
    t: PolicyTraining,
    progress: Progress | None = None,
    report: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], dict[str, float]]:
    """Train as ``t`` says into ``t.out``: the learner's last record and each single
    detector's validation AP (``progress``: a progress bar hook, None for none)."""
    if t.learner in TABLE_LEARNERS and t.resume:
        raise InputError(
            f"--resume is for --learner rainbow (a {t.learner} run takes minutes: rerun it)"
        )
    cfg = learner_config(t)  # before the envs: a wrong setting fails at once
    env, val_env, meta = make_envs(t, report)
    if t.learner == "guided":
        from edge_buffet.rl.guided import train_guided

        record = train_guided(env, val_env, cfg, t.out, meta=meta, progress=progress is not None)
    elif t.learner == "linear":
        from edge_buffet.rl.linear import train_linear

        record = train_linear(env, val_env, cfg, t.out, meta=meta, progress=progress is not None)
    else:
        from edge_buffet.rl.agent import train

        record = train(
            env,
            val_env,
            cfg,
            t.out,
            resume=t.resume,
            progress=progress,
            meta=meta,
            report=report,
        )
    return record, meta["val_singles"]
