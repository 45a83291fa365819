"""``edge-buffet train --learner guided``: a policy network fitted to exact action values.

The table-aware learner of :mod:`edge_buffet.lab.learn` with a small convolutional network
on the env's observation (any kind, decision-state planes included): DAgger-style rounds
on the hindsight oracle's values (``target="oracle"``, the default) or approximate policy
iteration from the best single detector (``target="rollout"``), the round picked on the
validation sequences. It exports to ONNX with the same interface as a Rainbow policy
(``(1, C, 84, 84)`` uint8 in, one score per action out, argmax = the choice), so
``run --policy`` and ``evaluate --policy`` take it as they take a Rainbow policy.

The network: two strided convolutions (16 and 32 filters; the Nature-DQN's first two,
narrower) over the observation, and beside them the mean of every input channel (which is
exactly each decision-state feature's value), into one hidden layer of 64 and the scores;
optionally an ensemble of such networks whose log-probabilities are averaged.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from edge_buffet.core.errors import InputError
from edge_buffet.lab.learn import Round, policy_iteration, state_weights


@dataclass
class GuidedConfig:
    """Settings of the guided learner."""

    target: str = "oracle"
    """``oracle`` (default): the hindsight Q* with DAgger-style rounds; ``rollout``:
    approximate policy iteration from the best single. On the KITTI validation sequences
    (examples/kitti, AP@0.5:0.95) the oracle's values gave the better first round: 0.615-0.649
    over six variants (seeds, epochs, width, ensemble) against 0.607-0.624 over three"""
    rounds: int = 3
    epochs: int = 12
    """passes over the training states per round"""
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden: int = 64
    members: int = 5
    """networks trained side by side and averaged (an ensemble): on the KITTI validation
    sequences single networks scored 0.615-0.649 by seed, five together 0.639"""
    max_states: int = 60_000
    """states kept for training (a random subset beyond this; observations are held in memory)"""
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.target not in ("rollout", "oracle"):
            raise InputError(f"target must be rollout or oracle, got {self.target!r}")
        for name in (
            "rounds",
            "epochs",
            "batch_size",
            "hidden",
            "members",
            "max_states",
            "threads",
        ):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")


class _Member(nn.Module):
    def __init__(self, channels: int, actions: int, hidden: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(channels, 16, 8, 4),
            nn.ReLU(),
            nn.Conv2d(16, 32, 4, 2),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.head = nn.Sequential(
            nn.Linear(32 * 9 * 9 + channels, hidden), nn.ReLU(), nn.Linear(hidden, actions)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.conv(x), x.mean(dim=(2, 3))], dim=1))


class PolicyNet(nn.Module):
    """(B, C, 84, 84) uint8 -> (B, A) scores: the mean log-probability of each action over
    ``members`` networks trained side by side from different initialisations (an ensemble
    averages out the choices one network makes by chance on little data)."""

    def __init__(self, channels: int, actions: int, hidden: int = 64, members: int = 1) -> None:
        super().__init__()
        self.channels, self.actions, self.hidden = channels, actions, hidden
        self.members = nn.ModuleList(_Member(channels, actions, hidden) for _ in range(members))

    def member_logp(self, obs: torch.Tensor) -> torch.Tensor:
        """(members, B, A) log-probabilities."""
        x = obs.float() / 255.0
        return torch.stack([torch.log_softmax(m(x), dim=1) for m in self.members])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.member_logp(obs).mean(dim=0)


def _observations(env: Any, keys: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
    out = np.empty((len(keys), *env.obs_shape), np.uint8)
    for i, k in enumerate(keys):
        out[i] = env.observe(tuple(int(v) for v in k))
    return out


def _scores(net: PolicyNet, obs: npt.NDArray[np.uint8], batch: int = 1024) -> np.ndarray:
    net.eval()
    with torch.no_grad():
        parts = [
            net(torch.from_numpy(obs[i : i + batch])).numpy() for i in range(0, len(obs), batch)
        ]
    return np.concatenate(parts) if parts else np.zeros((0, net.actions), np.float32)


class NetPolicy:
    """A :class:`PolicyNet` as a policy (``act`` on one observation)."""

    def __init__(self, net: PolicyNet, name: str = "guided") -> None:
        self.net, self.name = net, name

    def act(self, observation: Any, info: dict[str, Any] | None = None) -> int:
        self.net.eval()
        with torch.no_grad():
            return int(
                self.net(torch.from_numpy(np.ascontiguousarray(observation)[None])).argmax(1)
            )

    def reset(self) -> None:
        pass


class _Fitter:
    """What one guided run's rounds share: the env, the settings, the random generator (its
    draws: the state subset, then each epoch's order) and the observations of the latest
    keys (policy iteration asks for the same keys again within a round)."""

    def __init__(self, env: Any, cfg: GuidedConfig) -> None:
        """A run on ``env`` with ``cfg``; its generator is seeded with ``cfg.seed``."""
        self.env, self.cfg = env, cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.channels, self.n_act = env.obs_shape[0], len(env.names)
        self._tag: bytes | None = None
        self._obs: npt.NDArray[np.uint8] = np.zeros((0, *env.obs_shape), np.uint8)

    def obs_of(self, keys: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        """The observations of the states ``keys`` (rendered once for the latest keys)."""
        tag = keys.tobytes()
        if self._tag != tag:
            self._tag, self._obs = tag, _observations(self.env, keys)
        return self._obs

    def _subset(
        self, n: int, regret: np.ndarray, weights: np.ndarray
    ) -> tuple[npt.NDArray[np.int64], torch.Tensor]:
        """The training states (a random ``max_states`` of ``n`` beyond that) and their loss
        weights, normalised to mean 1."""
        idx_all = np.arange(n)
        if len(idx_all) > self.cfg.max_states:
            idx_all = self.rng.choice(idx_all, self.cfg.max_states, replace=False)
        # cost-sensitive classification (learn.weighted_ce): states where the choice matters
        # carry the loss, the rest only dilute it
        w_all = state_weights(regret[idx_all]) * weights[idx_all]
        w_all = w_all / max(float(w_all.mean()), 1e-12)
        return idx_all, torch.from_numpy(w_all.astype(np.float32))

    def fit(self, keys: Any, regret: np.ndarray, weights: np.ndarray, prev: Any) -> PolicyNet:
        """One round's network: warm-started from ``prev``, ``epochs`` passes of the weighted
        cross-entropy to each state's best action."""
        cfg = self.cfg
        net = PolicyNet(self.channels, self.n_act, cfg.hidden, cfg.members)
        if prev is not None:  # warm start from the previous round
            net.load_state_dict(prev.state_dict())
        obs = self.obs_of(keys)
        idx_all, wt = self._subset(len(keys), regret, weights)
        best = torch.from_numpy(regret.argmin(axis=1))
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        net.train()
        for _ in range(cfg.epochs):
            order = self.rng.permutation(len(idx_all))
            for b in range(0, len(order), cfg.batch_size):
                sel = order[b : b + cfg.batch_size]
                rows = idx_all[sel]
                logp = net.member_logp(torch.from_numpy(obs[rows]))  # each member its own loss
                loss = -(logp[:, torch.arange(len(rows)), best[rows]] * wt[sel]).mean(1).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        return net

    def act_keys(self, net: PolicyNet, keys: Any) -> npt.NDArray[np.int64]:
        """``net``'s choice in each of the states ``keys``."""
        return np.argmax(_scores(net, self.obs_of(keys)), axis=1).astype(np.int64)


class _RoundLog:
    """log.csv (one row a round, flushed as written) and, with ``progress``, a line a round."""

    def __init__(self, path: Path, names: Sequence[str], t0: float, progress: bool) -> None:
        """Open ``path`` and write the header (a column per action of ``names``)."""
        self._fh = path.open("w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self._csv.writerow(
            ["round", "target", "train_ap", "eval_ap", "seconds", *[f"use_{n}" for n in names]]
        )
        self.t0, self.progress = t0, progress

    def __call__(self, rec: Round) -> None:
        """Log one round's record."""
        self._csv.writerow(
            [
                rec.round,
                rec.target,
                round(rec.train_ap, 6),
                round(rec.val_ap, 6),
                round(time.perf_counter() - self.t0, 1),
                *rec.usage,
            ]
        )
        self._fh.flush()
        if self.progress:
            print(
                f"round {rec.round}: training AP {rec.train_ap:.4f} (exact), validation "
                f"{rec.val_ap:.4f}, usage {rec.usage}",
                flush=True,
            )

    def close(self) -> None:
        """Close log.csv."""
        self._fh.close()


def run_meta(
    env: Any, channels: int, best: Round, meta: dict[str, Any] | None, learner: str = "guided"
) -> dict[str, Any]:
    """A table learner's checkpoint metadata: the caller's ``meta``, the env's interface,
    the best round."""
    info = dict(meta or {})
    info.update(
        {
            "learner": learner,
            "actions": list(env.names),
            "observation": env.observation_kind,
            "setting": env.setting_name,
            "accounting": env.accounting,
            "extrapolation": env.extrapolation,
            "channels": channels,
            "age_scale": env.age_scale,
            "val_ap": best.val_ap,
            "best_round": best.round,
        }
    )
    return info


def save_best(out: Path, state: dict[str, Any]) -> None:
    """Write a table learner's ``state`` to ``out``/best.pt through a temporary file beside
    it (:func:`~edge_buffet.core.fileio.replacing`), so a crash leaves no half-written one."""
    from edge_buffet.core.fileio import replacing

    with replacing(out / "best.pt", ".pt") as tmp:
        torch.save(state, tmp)


def _save_best(out: Path, net: PolicyNet, cfg: GuidedConfig, info: dict[str, Any]) -> None:
    """Write ``out``/best.pt (:func:`save_best`)."""
    state = {
        "kind": "guided",
        "net": net.state_dict(),
        "config": asdict(cfg),
        "meta": json.dumps(info),
        "hidden": cfg.hidden,
        "members": cfg.members,
    }
    save_best(out, state)


def train_guided(
    env: Any,
    val_env: Any,
    cfg: GuidedConfig,
    out: str | Path,
    meta: dict[str, Any] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Fit the guided learner on ``env``'s sequences, pick the round on ``val_env``'s;
    write ``out``/best.pt and log.csv. Returns the best round's record."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    fitter = _Fitter(env, cfg)
    t0 = time.perf_counter()
    log = _RoundLog(out / "log.csv", env.names, t0, progress)
    try:
        net, history = policy_iteration(
            env,
            val_env,
            fitter.fit,
            fitter.act_keys,
            NetPolicy,
            target=cfg.target,
            rounds=cfg.rounds,
            log=log,
        )
    finally:
        log.close()
    best = max(history, key=lambda r: r.val_ap)
    _save_best(out, net, cfg, run_meta(env, fitter.channels, best, meta))
    return run_record(history, t0)


def run_record(history: Sequence[Round], t0: float) -> dict[str, Any]:
    """What a table learner's run returns: its best round by validation, every round."""
    best = max(history, key=lambda r: r.val_ap)
    return {
        "round": best.round,
        "eval_ap": best.val_ap,
        "best": best.val_ap,
        "usage": best.usage,
        "seconds": time.perf_counter() - t0,
        "rounds": [asdict(r) for r in history],
    }


def load_guided(
    state: dict[str, Any], path: str | Path = "checkpoint"
) -> tuple[PolicyNet, dict[str, Any]]:
    """The guided learner's network and metadata from a checkpoint's state; a state that is
    not one (a corrupt or foreign file) is a one-line InputError naming ``path``."""
    from edge_buffet.rl.agent import _count, _first

    try:
        meta = json.loads(state["meta"])
        net = PolicyNet(
            _count(meta["channels"]),
            len(meta["actions"]),
            _count(state["hidden"]),
            _count(state["members"], 1_000),
        )
        net.load_state_dict(state["net"])
    except (KeyError, TypeError, ValueError, RuntimeError, RecursionError) as exc:
        raise InputError(
            f"{path}: not a valid edge-buffet guided-learner checkpoint ({_first(exc)})"
        ) from None
    net.eval()
    return net, meta
