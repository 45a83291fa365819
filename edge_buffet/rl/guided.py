"""``edge-buffet train --learner guided``: a policy network fitted to exact action values.

The table-aware learner of :mod:`edge_buffet.learn` with a small convolutional network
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from edge_buffet.errors import InputError
from edge_buffet.learn import Round, policy_iteration, state_weights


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
    rng = np.random.default_rng(cfg.seed)
    channels, n_act = env.obs_shape[0], len(env.names)
    cache: dict[str, Any] = {}
    t0 = time.perf_counter()

    def obs_of(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.uint8]:
        tag = keys.tobytes()
        if cache.get("tag") != tag:
            cache["tag"], cache["obs"] = tag, _observations(env, keys)
        return cache["obs"]

    def fit(keys: Any, regret: np.ndarray, weights: np.ndarray, prev: Any) -> PolicyNet:
        net = PolicyNet(channels, n_act, cfg.hidden, cfg.members)
        if prev is not None:  # warm start from the previous round
            net.load_state_dict(prev.state_dict())
        obs = obs_of(keys)
        idx_all = np.arange(len(keys))
        if len(idx_all) > cfg.max_states:
            idx_all = rng.choice(idx_all, cfg.max_states, replace=False)
        # cost-sensitive classification (learn.weighted_ce): states where the choice matters
        # carry the loss, the rest only dilute it
        w_all = state_weights(regret[idx_all]) * weights[idx_all]
        w_all = w_all / max(float(w_all.mean()), 1e-12)
        best = torch.from_numpy(regret.argmin(axis=1))
        opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        wt = torch.from_numpy(w_all.astype(np.float32))
        net.train()
        for _ in range(cfg.epochs):
            order = rng.permutation(len(idx_all))
            for b in range(0, len(order), cfg.batch_size):
                sel = order[b : b + cfg.batch_size]
                rows = idx_all[sel]
                logp = net.member_logp(torch.from_numpy(obs[rows]))  # each member its own loss
                loss = -(logp[:, torch.arange(len(rows)), best[rows]] * wt[sel]).mean(1).sum()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        return net

    def act_keys(net: PolicyNet, keys: Any) -> npt.NDArray[np.int64]:
        return np.argmax(_scores(net, obs_of(keys)), axis=1).astype(np.int64)

    log_path = out / "log.csv"
    log_fh = log_path.open("w", newline="", encoding="utf-8")
    log = csv.writer(log_fh)
    log.writerow(
        ["round", "target", "train_ap", "eval_ap", "seconds", *[f"use_{n}" for n in env.names]]
    )

    def on_round(rec: Round) -> None:
        log.writerow(
            [
                rec.round,
                rec.target,
                round(rec.train_ap, 6),
                round(rec.val_ap, 6),
                round(time.perf_counter() - t0, 1),
                *rec.usage,
            ]
        )
        log_fh.flush()
        if progress:
            print(
                f"round {rec.round}: training AP {rec.train_ap:.4f} (exact), validation "
                f"{rec.val_ap:.4f}, usage {rec.usage}",
                flush=True,
            )

    try:
        net, history = policy_iteration(
            env,
            val_env,
            fit,
            act_keys,
            NetPolicy,
            target=cfg.target,
            rounds=cfg.rounds,
            log=on_round,
        )
    finally:
        log_fh.close()
    best = max(history, key=lambda r: r.val_ap)
    info = dict(meta or {})
    info.update(
        {
            "learner": "guided",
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
    state = {
        "kind": "guided",
        "net": net.state_dict(),
        "config": asdict(cfg),
        "meta": json.dumps(info),
        "hidden": cfg.hidden,
        "members": cfg.members,
    }
    tmp = out / "best.tmp"
    torch.save(state, tmp)
    tmp.replace(out / "best.pt")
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
