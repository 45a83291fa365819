"""``edge-buffet train``: Rainbow without prioritized replay, epsilon-greedy (paper §III-B).

Read top to bottom: the config (paper values: 300k steps, epsilon 1.0 -> 0.01 linearly over
them, target update every 8,000 steps, learning after 20,000 transitions; the rest as in
Rainbow: C51 with 51 atoms, dueling, double Q, 3-step returns, Adam lr 6.25e-5 eps 1.5e-4,
batch 32, gamma 0.99, an update every 4 steps), the network (3 conv layers and one hidden
fully connected layer of 512 in each dueling stream), the replay buffer (observation keys,
not images), and the loop with evaluation, CSV log, best and last checkpoints and resume.

Rewards are not clipped: clipping would change which detector is best. The value support
is [0, (1 + k_max) / (1 - gamma)]: a reward is at most the k_max + 1 frames it covers
(per-frame AP <= 1), and a discounted sum of those is at most that over 1 - gamma.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from edge_buffet.core.errors import InputError, shown, suggest
from edge_buffet.core.fileio import load_torch_state
from edge_buffet.core.schema import Reader
from edge_buffet.rl.math import nstep, project, support
from edge_buffet.rl.probe import Settings, settle


@dataclass
class RainbowConfig:
    """Agent and training settings (defaults: the paper's, else Rainbow's)."""

    steps: int = 300_000
    """environment steps in total"""
    learning_starts: int = 20_000
    """transitions in the buffer before the first update"""
    eps_start: float = 1.0
    eps_end: float = 0.01
    eps_steps: int = 300_000
    """linear epsilon decay over this many steps"""
    target_every: int = 8_000
    update_every: int = 4
    batch_size: int = 32
    gamma: float = 0.99
    n_step: int = 3
    atoms: int = 51
    lr: float = 6.25e-5
    adam_eps: float = 1.5e-4
    buffer: int = 300_000
    hidden: int = 512
    eval_every: int = 25_000
    """steps between evaluations on the validation sequences"""
    seed: int = 0
    threads: int | str = "auto"
    """torch threads for the updates, or ``auto`` (default): a short probe at the start
    times a few updates with 1, 2 and all usable CPUs and takes the fewest threads not beaten
    by 1.1x (:mod:`edge_buffet.rl.probe`); 2 were 1.5x faster than 1 on the idle 2-core
    development VM, slower on a busy one"""
    discount: str = "frame"
    """``frame`` (default): gamma to the power of the frames a decision spans (1 + its
    blocked frames), the semi-MDP discount: every frame is discounted once, so as gamma -> 1
    the objective is the paper's goal, the undiscounted sum of per-frame AP, and a detector
    that blocks k frames does not skip k discount steps; ``decision``: gamma once per
    decision, the literal Rainbow of the paper, which pays a slow detector a continuation
    bonus of (gamma - gamma ** (k + 1)) * V and so biases the agent toward it"""
    support: str = "reward"
    """upper end of the C51 value support: ``reward`` = (1 + k_max) / (1 - gamma), the most a
    discounted run of decisions can earn when every covered frame scores AP 1; ``frames``
    = that, capped at the longest training sequence's frame count (each frame's AP counts
    once, so no return is larger): a finer support where sequences are short"""
    targets: str = "taken"
    """``taken``: learn from the action the agent took (n-step returns, the paper's
    Rainbow); ``all``: beyond the paper, every sampled state also learns every other
    action's one-step target, read from the lookup table (its reward, blocked frames and
    successor), so no exploration is needed to learn what an untried action would give
    (hold extrapolation)"""
    precision: str = "auto"
    """network passes of the updates: float32 (bit-reproducible on one machine, with the
    same threads), bf16 (CPU bfloat16 autocast, faster where oneDNN has AMX, 10x slower
    without; distributions, loss and Adam stay float32; not bit-reproducible) or ``auto``
    (default): the start's probe takes bf16 only where it is at least 1.3x faster than
    float32. A run records what it used (its checkpoints' ``config`` and ``meta``); give
    ``threads`` and ``precision: float32`` for runs that must repeat bit for bit"""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if f.name == "threads":
                self.threads = _threads(self.threads)
            elif f.name in _RANGES:
                lo, hi = _RANGES[f.name]
                setattr(self, f.name, _setting(f.name, getattr(self, f.name), f.type, lo, hi))
            elif not isinstance(getattr(self, f.name), str):
                raise InputError(f"{f.name} must be text, got {shown(getattr(self, f.name))}")
        if self.eps_end > self.eps_start:
            raise InputError(
                f"eps_end ({self.eps_end:g}) must not be above eps_start ({self.eps_start:g})"
            )
        if self.precision not in ("auto", "float32", "bf16"):
            raise InputError(f"precision must be auto, float32 or bf16, got {self.precision!r}")
        if self.discount not in ("decision", "frame"):
            raise InputError(f"discount must be decision or frame, got {self.discount!r}")
        if self.targets not in ("taken", "all"):
            raise InputError(f"targets must be taken or all, got {self.targets!r}")
        if self.support not in ("reward", "frames"):
            raise InputError(f"support must be reward or frames, got {self.support!r}")

    def scaled(self, steps: int) -> RainbowConfig:
        """The paper's schedule in proportion for a run of ``steps`` (epsilon over all of
        them, learning start, target period and evaluations scaled from 300k)."""
        scale = steps / 300_000
        return dataclasses.replace(
            self,
            steps=steps,
            eps_steps=steps,
            learning_starts=max(200, int(20_000 * scale)),
            target_every=max(100, int(8_000 * scale)),
            eval_every=max(500, steps // 12),
        )

    @classmethod
    def from_file(cls, path: str | Path | None, **overrides: Any) -> RainbowConfig:
        """The defaults, then the YAML file's settings (checked here, every error naming the
        file), then ``overrides`` (command-line values; None: not given)."""
        values: dict[str, Any] = {}
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if path is not None:
            from edge_buffet.core.fileio import load_yaml

            p = Path(path)
            if not p.is_file():
                raise InputError(f"config file not found: {p}")
            raw = load_yaml(p)
            doc = Reader(p).mapping({} if raw is None else raw, "agent settings", fields)
            try:
                cls(**doc)
            except InputError as exc:
                raise InputError(f"{p}: {exc}") from None
            values.update(doc)
        values.update({k: v for k, v in overrides.items() if v is not None})
        for k in values:
            if k not in fields:
                raise InputError(f"unknown agent setting {shown(k)}{suggest(str(k), fields)}")
        return cls(**values)


#: the range of every numeric setting (the buffer and the network are allocated from these:
#: a replay of 10 million transitions is about 600 MB)
_RANGES: dict[str, tuple[float, float]] = {
    "steps": (1, 10**10),
    "learning_starts": (0, 10**10),
    "eps_start": (0.0, 1.0),
    "eps_end": (0.0, 1.0),
    "eps_steps": (1, 10**10),
    "target_every": (1, 10**10),
    "update_every": (1, 10**6),
    "batch_size": (1, 65_536),
    "gamma": (0.0, 0.999999),  # 1 makes the value support infinite
    "n_step": (1, 1_000),
    "atoms": (2, 10_001),
    "lr": (1e-12, 1.0),
    "adam_eps": (1e-16, 1.0),
    "buffer": (1, 10_000_000),
    "hidden": (1, 65_536),
    "eval_every": (1, 10**10),
    "seed": (0, 2**63 - 1),
    "threads": (1, 1_024),
}


def _threads(value: Any) -> int | str:
    """The ``threads`` setting checked: ``auto`` or a whole number in its range."""
    if isinstance(value, str) and value == "auto":
        return value
    lo, hi = _RANGES["threads"]
    try:
        return int(_setting("threads", value, int, lo, hi))
    except InputError:
        raise InputError(
            f"threads must be auto or a whole number in [{lo:g}, {hi:g}], got {shown(value)}"
        ) from None


def _setting(name: str, value: Any, kind: Any, lo: float, hi: float) -> Any:
    """A numeric setting checked: a whole number for ``int`` fields (1.0 is taken), a finite
    number for ``float`` ones, in [lo, hi]; else an InputError naming the setting."""
    integer = kind in (int, "int")
    what = "a whole number" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{name} must be {what} in [{lo:g}, {hi:g}], got {shown(value)}")
    if isinstance(value, int):  # exact: 2**63 - 1 is a seed, its float is not
        inside, whole = lo <= value <= hi, True
    else:
        inside, whole = lo <= value <= hi, math.isfinite(value) and value == int(value)
    if not inside or (integer and not whole):  # also refuses nan
        raise InputError(f"{name} must be {what} in [{lo:g}, {hi:g}], got {shown(value)}")
    return int(value) if integer else float(value)


class QNetwork(nn.Module):
    """Nature-DQN convolutions, dueling C51 head: (B, C, 84, 84) uint8 -> (B, A, atoms) log-probs."""

    def __init__(self, channels: int, actions: int, atoms: int, hidden: int = 512) -> None:
        super().__init__()
        self.actions, self.atoms = actions, atoms
        self.conv = nn.Sequential(
            nn.Conv2d(channels, 32, 8, 4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, 2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, 1),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.value = nn.Sequential(nn.Linear(3136, hidden), nn.ReLU(), nn.Linear(hidden, atoms))
        self.advantage = nn.Sequential(
            nn.Linear(3136, hidden), nn.ReLU(), nn.Linear(hidden, actions * atoms)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.conv(obs.float() / 255.0)
        v = self.value(h).view(-1, 1, self.atoms)
        a = self.advantage(h).view(-1, self.actions, self.atoms)
        return torch.log_softmax(v + a - a.mean(dim=1, keepdim=True), dim=-1)


class QValues(nn.Module):
    """What is exported: observation -> expected return per action."""

    def __init__(self, net: QNetwork, z: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("z", z)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (self.net(obs).exp() * self.z).sum(-1)


class Replay:
    """Transitions as observation keys (4 ints), actions, rewards and episode ends."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.keys = np.zeros((capacity, 4), np.int32)
        self.actions = np.zeros(capacity, np.int64)
        self.rewards = np.zeros(capacity, np.float64)
        self.dones = np.zeros(capacity, bool)
        self.frames = np.ones(capacity, np.int32)  # frames each decision spans
        self.truncated = np.zeros(capacity, bool)
        self.next_keys = np.zeros((capacity, 4), np.int32)
        self.size = 0
        self.pos = 0

    def add(
        self,
        key: tuple[int, ...],
        action: int,
        reward: float,
        done: bool,
        next_key: tuple[int, ...],
        frames: int = 1,
    ) -> None:
        i = self.pos
        self.truncated[i] = False
        self.frames[i] = frames
        self.keys[i], self.actions[i], self.rewards[i], self.dones[i], self.next_keys[i] = (
            key,
            action,
            reward,
            done,
            next_key,
        )
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(
        self, rng: np.random.Generator, batch: int, n: int, gamma: float, per_frame: bool = False
    ) -> tuple[np.ndarray, ...]:
        """Indices with their n-step return, bootstrap discount and bootstrap key
        (``per_frame``: each transition discounted by gamma ** the frames it spans)."""
        idx = rng.integers(0, self.size - n + 1, batch)
        idx = (
            idx + (self.pos if self.size == self.capacity else 0)
        ) % self.capacity  # skip the write head
        rets, discs, boot = np.zeros(batch), np.zeros(batch), np.zeros((batch, 4), np.int32)
        for j, i in enumerate(idx):
            span = [(i + m) % self.capacity for m in range(n)]
            r, d, used = nstep(
                self.rewards[span],
                self.dones[span],
                gamma,
                self.truncated[span],
                self.frames[span] if per_frame else None,
            )
            rets[j], discs[j], boot[j] = r, d, self.next_keys[span[used - 1]]
        return idx, rets, discs, boot

    def state(self) -> dict[str, Any]:
        return {
            "keys": torch.from_numpy(self.keys[: self.size].copy()),
            "actions": torch.from_numpy(self.actions[: self.size].copy()),
            "rewards": torch.from_numpy(self.rewards[: self.size].copy()),
            "dones": torch.from_numpy(self.dones[: self.size].copy()),
            "next_keys": torch.from_numpy(self.next_keys[: self.size].copy()),
            "frames": torch.from_numpy(self.frames[: self.size].copy()),
            "pos": self.pos,
        }

    def load(self, st: dict[str, Any]) -> None:
        n = int(st["keys"].shape[0])
        self.keys[:n], self.actions[:n], self.rewards[:n] = (
            st["keys"].numpy(),
            st["actions"].numpy(),
            st["rewards"].numpy(),
        )
        self.dones[:n], self.next_keys[:n] = st["dones"].numpy(), st["next_keys"].numpy()
        self.frames[:n] = st["frames"].numpy() if "frames" in st else 1  # older checkpoints
        self.size, self.pos = n, int(st["pos"])
        # the episode running at the save does not continue after a resume: cut it there
        if n:
            self.truncated[(self.pos - 1) % self.capacity] = True


def make_optimizer(net: nn.Module, cfg: RainbowConfig) -> torch.optim.Adam:
    """Adam with the paper's settings; the fused kernel (one pass over each parameter
    instead of a dozen) makes an update about 1.4x faster on CPU (bench/bench_rl.py)."""
    return torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=cfg.adam_eps, fused=True)


def value_support(env: Any, cfg: RainbowConfig) -> torch.Tensor:
    """Rewards are not clipped: per-frame AP in [0, 1], summed over the 1 + k frames a
    decision covers; the support's upper end follows ``cfg.support``."""
    k_max = int(max(env.fixed_k)) if env.fixed_k is not None else 30
    if cfg.discount == "frame":
        # a frame f scores once, discounted from its decision's frame (>= f - k_max)
        v_max = cfg.gamma**-k_max / (1 - cfg.gamma)
    else:
        v_max = (1 + k_max) / (1 - cfg.gamma)
    if cfg.support == "frames":
        v_max = min(v_max, float(max(s.length for s in env.seqs)))
    return support(0.0, v_max, cfg.atoms)


def _batch_obs(env: Any, keys: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.stack([env.observe(tuple(int(v) for v in k)) for k in keys]))


def _logp(model: QNetwork, x: torch.Tensor, bf16: bool) -> torch.Tensor:
    """A network pass, under CPU bfloat16 autocast with ``bf16``; log-probs in float32."""
    with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        return model(x).float()


def _target_distribution(
    net: QNetwork,
    target: QNetwork,
    z: torch.Tensor,
    returns: torch.Tensor,
    discounts: torch.Tensor,
    next_obs: torch.Tensor,
    bf16: bool,
) -> torch.Tensor:
    """The projected double-Q C51 target: the online net picks the next action, the target
    net gives its return distribution, shifted to ``returns + discounts * z``."""
    with torch.no_grad():
        next_a = (_logp(net, next_obs, bf16).exp() * z).sum(-1).argmax(1)
        next_p = _logp(target, next_obs, bf16).exp()[torch.arange(len(next_a)), next_a]
        return project(next_p, returns, discounts, z)


def _step(net: QNetwork, opt: torch.optim.Optimizer, loss: torch.Tensor) -> float:
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), 10.0)
    opt.step()
    return float(loss.detach())


def update(
    net: QNetwork,
    target: QNetwork,
    opt: torch.optim.Optimizer,
    z: torch.Tensor,
    obs: torch.Tensor,
    actions: torch.Tensor,
    returns: torch.Tensor,
    discounts: torch.Tensor,
    next_obs: torch.Tensor,
    bf16: bool = False,
) -> float:
    """One C51 double-Q update; returns the mean cross-entropy loss.

    ``bf16`` runs the three network passes under CPU bfloat16 autocast (oneDNN uses AMX
    where the CPU has it); the distributions, projection, loss and Adam stay float32."""
    m = _target_distribution(net, target, z, returns, discounts, next_obs, bf16)
    logp = _logp(net, obs, bf16)[torch.arange(len(actions)), actions]
    return _step(net, opt, -(m * logp).sum(-1).mean())


def update_all_actions(
    net: QNetwork,
    target: QNetwork,
    opt: torch.optim.Optimizer,
    z: torch.Tensor,
    obs: torch.Tensor,
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    next_obs: torch.Tensor,
    bf16: bool = False,
) -> float:
    """One C51 double-Q update on every action of each state: ``rewards`` and
    ``discounts`` (B, A) are each action's one-step reward and bootstrap discount (0 at the
    end of a sequence), ``next_obs`` (B * A, ...) its successor's observation (row b * A + a)."""
    b, n_act = rewards.shape
    m = _target_distribution(
        net, target, z, rewards.reshape(-1), discounts.reshape(-1), next_obs, bf16
    ).view(b, n_act, -1)
    logp = _logp(net, obs, bf16)  # (B, A, atoms)
    return _step(net, opt, -(m * logp).sum(-1).mean())


Outcome = tuple[float, tuple[int, int, int, int], bool, int]


def _all_action_update(
    env: Any,
    net: QNetwork,
    target: QNetwork,
    opt: torch.optim.Optimizer,
    z: torch.Tensor,
    cfg: RainbowConfig,
    keys: np.ndarray,
    outcomes: dict[tuple[int, ...], list[Outcome]],
) -> float:
    """:func:`update_all_actions` on the sampled states, each action's outcome read from the
    table (:meth:`BuffetEnv.transition`, remembered per state)."""
    n_act = len(env.names)
    rewards = np.zeros((len(keys), n_act))
    discounts = np.zeros((len(keys), n_act))
    nxt = np.zeros((len(keys) * n_act, 4), np.int32)
    for i, k in enumerate(keys):
        key = tuple(int(v) for v in k)
        outs = outcomes.get(key)
        if outs is None:
            outs = [env.transition(key, a) for a in range(n_act)]
            if len(outcomes) > 1_000_000:
                outcomes.clear()
            outcomes[key] = outs
        for a, (r, nk, done, frames) in enumerate(outs):
            rewards[i, a] = r
            g = cfg.gamma**frames if cfg.discount == "frame" else cfg.gamma
            discounts[i, a] = 0.0 if done else g
            nxt[i * n_act + a] = nk
    return update_all_actions(
        net,
        target,
        opt,
        z,
        _batch_obs(env, keys),
        torch.from_numpy(rewards).float(),
        torch.from_numpy(discounts).float(),
        _batch_obs(env, nxt),
        bf16=cfg.precision == "bf16",
    )


def greedy(net: QNetwork, z: torch.Tensor) -> Callable[[np.ndarray], int]:
    def act(obs: np.ndarray) -> int:
        with torch.no_grad():
            return int((net(torch.from_numpy(obs[None])).exp() * z).sum(-1).argmax(1))

    return act


def evaluate_greedy(env: Any, act: Callable[[np.ndarray], int]) -> tuple[float, np.ndarray]:
    """Mean per-frame AP and action counts of a greedy policy on every sequence of ``env``."""
    from edge_buffet.lab.env import play

    ap, counts, _ = play(env, lambda obs, info: act(obs))
    return ap, counts


def _last_record(log_path: Path, names: Sequence[str], best: float) -> dict[str, Any]:
    """The summary of a resumed run's latest logged evaluation (what a finished run returns)."""
    try:
        with log_path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError:
        return {}
    if not rows:
        return {}
    row = rows[-1]
    try:
        return {
            "step": int(row["step"]),
            "eval_ap": float(row["eval_ap"]),
            "best": best,
            "usage": [int(row[f"use_{n}"]) for n in names],
            "steps_per_s": float(row["steps_per_s"]),
        }
    except (KeyError, TypeError, ValueError):
        return {}


def _restore(
    st: dict[str, Any],
    cfg: RainbowConfig,
    z: torch.Tensor,
    net: nn.Module,
    target: nn.Module,
    opt: Any,
    replay: Replay,
    last: Path,
) -> tuple[int, float, int]:
    """Load a ``--resume`` checkpoint into the run's objects: (step, best, episode)."""
    saved = dict(st.get("config") or {})
    if saved.get("discount", "decision") != cfg.discount:
        raise InputError(
            f"--resume: {last} was trained with discount {saved.get('discount', 'decision')!r}, "
            f"this run asks for {cfg.discount!r}"
        )
    if saved.get("targets", "taken") != cfg.targets:
        raise InputError(
            f"--resume: {last} was trained with targets {saved.get('targets', 'taken')!r}, "
            f"this run asks for {cfg.targets!r}"
        )
    if st["z"].shape != z.shape or not torch.allclose(st["z"], z):
        raise InputError(
            f"--resume: {last} was trained with the value support [0, {float(st['z'][-1]):g}] "
            f"over {st['z'].numel()} atoms; these settings give [0, {float(z[-1]):g}] over "
            f"{z.numel()} (same support, atoms, gamma, sequences and profile needed)"
        )
    net.load_state_dict(st["net"])
    target.load_state_dict(st["target"])
    opt.load_state_dict(st["opt"])
    replay.load(st["replay"])
    return int(st["step"]), float(st["best"]), int(st["episode"])


def _epsilon(cfg: RainbowConfig, step: int) -> float:
    """The exploration rate at ``step``: linear from eps_start to eps_end over eps_steps."""
    return max(
        cfg.eps_end,
        cfg.eps_start + (cfg.eps_end - cfg.eps_start) * step / max(1, cfg.eps_steps),
    )


class _Log:
    """log.csv: one row per evaluation, appended to on a resume (a fresh run starts it anew)."""

    def __init__(self, path: Path, names: Sequence[str], resume: bool) -> None:
        self.path = path
        new_log = not path.exists() or not resume
        self.fh = path.open("w" if new_log else "a", newline="", encoding="utf-8")
        self.writer = csv.writer(self.fh)
        if new_log:
            self.writer.writerow(
                [
                    "step",
                    "episode",
                    "epsilon",
                    "loss",
                    "eval_ap",
                    "steps_per_s",
                    *[f"use_{n}" for n in names],
                ]
            )

    def write(self, row: Sequence[Any]) -> None:
        """One row, flushed (a run stopped later keeps it)."""
        self.writer.writerow(row)
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


class _Progress:
    """The caller's progress bar over the steps still to run (none: every call does nothing)."""

    def __init__(
        self,
        progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None,
        start: int,
        steps: int,
    ) -> None:
        self.bar: Any = None
        if progress is not None:
            self.bar = iter(progress(range(start, steps), steps - start, "steps"))

    def tick(self) -> None:
        """One environment step done."""
        if self.bar is not None:
            next(self.bar, None)

    def show(self, eps: float, ap: float) -> None:
        """The latest evaluation beside the bar, where it can show one."""
        if self.bar is not None and hasattr(self.bar, "set_postfix"):
            self.bar.set_postfix(eps=f"{eps:.2f}", ap=f"{ap:.3f}")


def probe_job(shape: tuple[int, int, int, int, int], all_actions: bool = False) -> Any:
    """One update of a network of ``shape`` (channels, actions, atoms, hidden, batch) on a
    random batch, as ``job(bf16)``: what :func:`edge_buffet.rl.probe.settle` times."""

    channels, actions, atoms, hidden, batch = shape
    net, target = (
        QNetwork(channels, actions, atoms, hidden),
        QNetwork(channels, actions, atoms, hidden),
    )
    opt = make_optimizer(net, RainbowConfig(threads=1, precision="float32"))
    z = support(0.0, 100.0, atoms)
    obs = torch.randint(0, 256, (batch, channels, 84, 84), dtype=torch.uint8)
    gamma = torch.full((batch,), 0.97)
    if all_actions:
        nxt = torch.randint(0, 256, (batch * actions, channels, 84, 84), dtype=torch.uint8)
        rewards = torch.rand(batch, actions)
        return lambda bf16: update_all_actions(
            net, target, opt, z, obs, rewards, gamma[:, None].expand(-1, actions), nxt, bf16
        )
    acts = torch.randint(0, actions, (batch,))
    return lambda bf16: update(net, target, opt, z, obs, acts, torch.rand(batch), gamma, obs, bf16)


class _Run:
    """One training run's state: the networks, optimizer, replay, random generator and
    counters, which the checkpoints save and a resume restores."""

    def __init__(
        self, env: Any, val_env: Any, cfg: RainbowConfig, out: Path, meta: dict[str, Any] | None
    ) -> None:
        self.env, self.val_env, self.cfg, self.out = env, val_env, cfg, out
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.z = value_support(env, cfg)
        channels = env.obs_shape[0]
        self.net = QNetwork(channels, len(env.names), cfg.atoms, cfg.hidden)
        self.target = QNetwork(channels, len(env.names), cfg.atoms, cfg.hidden)
        self.target.load_state_dict(self.net.state_dict())
        self.opt = make_optimizer(self.net, cfg)
        self.replay = Replay(min(cfg.buffer, max(cfg.steps, cfg.batch_size + cfg.n_step + 1)))
        self.step, self.best, self.episode = 0, -1.0, 0
        self.losses: list[float] = []
        #: each state's outcome under every action (``targets: all``), read from the table once
        self.outcomes: dict[tuple[int, ...], list[Outcome]] = {}
        self.meta = _run_meta(env, cfg, self.z, channels, meta)
        #: the config a resumed checkpoint was trained with (None: a fresh run)
        self.resumed: dict[str, Any] | None = None

    def resume(self, last: Path) -> None:
        """Continue from the checkpoint ``last``; the random draws go on from its step."""
        if not last.is_file():
            raise InputError(f"--resume: no checkpoint at {last}")
        st = read_checkpoint(last)
        self.resumed = dict(st.get("config") or {})
        try:
            self.step, self.best, self.episode = _restore(
                st, self.cfg, self.z, self.net, self.target, self.opt, self.replay, last
            )
        except InputError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
            raise InputError(
                f"--resume: {last}: not a checkpoint of this run ({_first(exc)})"
            ) from None
        self.rng = np.random.default_rng([self.cfg.seed, self.step])

    def act(self, obs: np.ndarray, eps: float) -> int:
        """Epsilon-greedy: a uniform random action with probability ``eps``, else the one of
        the highest expected return."""
        if self.rng.random() < eps:
            return int(self.rng.integers(len(self.env.names)))
        with torch.no_grad():
            return int((self.net(torch.from_numpy(obs[None])).exp() * self.z).sum(-1).argmax(1))

    def learning_due(self) -> bool:
        """Whether this step updates: past the learning start, every ``update_every`` steps,
        once the replay holds a batch and its n-step spans."""
        cfg = self.cfg
        return (
            self.step >= cfg.learning_starts
            and self.step % cfg.update_every == 0
            and self.replay.size > cfg.batch_size + cfg.n_step
        )

    def learn(self) -> float:
        """One update on a sampled batch: n-step targets of the actions taken, or (``targets:
        all``) every action's one-step target from the table; returns the loss."""
        cfg, replay = self.cfg, self.replay
        idx, rets, discs, boot = replay.sample(
            self.rng, cfg.batch_size, cfg.n_step, cfg.gamma, cfg.discount == "frame"
        )
        if cfg.targets == "all":
            return _all_action_update(
                self.env,
                self.net,
                self.target,
                self.opt,
                self.z,
                cfg,
                replay.keys[idx],
                self.outcomes,
            )
        return update(
            self.net,
            self.target,
            self.opt,
            self.z,
            _batch_obs(self.env, replay.keys[idx]),
            torch.from_numpy(replay.actions[idx]),
            torch.from_numpy(rets).float(),
            torch.from_numpy(discs).float(),
            _batch_obs(self.env, boot),
            bf16=cfg.precision == "bf16",
        )

    def settle(self, resumed: dict[str, Any] | None = None) -> Settings:
        """Threads and precision settled before the first update: the config's, or where it
        says ``auto``, the ``resumed`` checkpoint config's (a run goes on as it began), else
        a probe's (:func:`~edge_buffet.rl.probe.settle`); set, kept in the config the
        checkpoints save and in the run's metadata."""
        cfg = self.cfg
        if resumed and "auto" in (cfg.threads, cfg.precision):
            threads = resumed.get("threads") if cfg.threads == "auto" else cfg.threads
            precision = resumed.get("precision") if cfg.precision == "auto" else cfg.precision
            if isinstance(threads, int) and precision in ("float32", "bf16"):
                settings = Settings(threads, str(precision), "resumed")
                return self._use(settings)
        shape = (self.env.obs_shape[0], len(self.env.names), cfg.atoms, cfg.hidden, cfg.batch_size)
        return self._use(
            settle(cfg.threads, cfg.precision, lambda: probe_job(shape, cfg.targets == "all"))
        )

    def _use(self, settings: Settings) -> Settings:
        torch.set_num_threads(settings.threads)
        self.cfg = dataclasses.replace(
            self.cfg, threads=settings.threads, precision=settings.precision
        )
        self.meta["updates"] = settings.record()
        return settings

    def evaluate(self, eps: float, log: _Log, t0: float, s0: int) -> dict[str, Any]:
        """The greedy policy on the validation sequences: best.pt when it is the best yet, a
        log row, last.pt; returns the run's record (steps per second since ``t0``, step ``s0``)."""
        ap, counts = evaluate_greedy(self.val_env, greedy(self.net, self.z))
        if ap > self.best:
            self.best = ap
            self.save(self.out / "best.pt")
        sps = (self.step - s0) / max(1e-9, time.perf_counter() - t0)
        losses = self.losses
        log.write(
            [
                self.step,
                self.episode,
                round(eps, 4),
                round(float(np.mean(losses[-500:])), 5) if losses else "",
                round(ap, 6),
                round(sps, 1),
                *counts.tolist(),
            ]
        )
        record = {
            "step": self.step,
            "eval_ap": ap,
            "best": self.best,
            "usage": counts.tolist(),
            "steps_per_s": sps,
        }
        self.save(self.out / "last.pt")
        return record

    def save(self, path: Path) -> None:
        """A checkpoint of everything a resume needs, written atomically."""
        state = {
            "net": self.net.state_dict(),
            "target": self.target.state_dict(),
            "opt": self.opt.state_dict(),
            "replay": self.replay.state(),
            "step": self.step,
            "best": self.best,
            "episode": self.episode,
            "config": asdict(self.cfg),
            "meta": json.dumps(self.meta),
            "z": self.z,
        }
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)


def _run_meta(
    env: Any, cfg: RainbowConfig, z: torch.Tensor, channels: int, meta: dict[str, Any] | None
) -> dict[str, Any]:
    """The metadata a checkpoint carries (the caller's ``meta``, then what the environment
    and the agent settings say: actions, observation, accounting, value support, ...)."""
    info_meta = dict(meta or {})
    info_meta.update(
        {
            "actions": list(env.names),
            "observation": env.observation_kind,
            "setting": env.setting_name,
            "accounting": env.accounting,
            "extrapolation": env.extrapolation,
            "channels": channels,
            "age_scale": env.age_scale,
            "support": [float(z[0]), float(z[-1])],
            "learner": "rainbow-all" if cfg.targets == "all" else "rainbow",
            "discount": cfg.discount,
        }
    )
    return info_meta


def train(
    env: Any,
    val_env: Any,
    cfg: RainbowConfig,
    out: str | Path,
    resume: bool = False,
    progress: Callable[[Iterable[Any], int, str], Iterable[Any]] | None = None,
    meta: dict[str, Any] | None = None,
    report: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train on ``env``'s sequences, evaluate on ``val_env``'s; write ``out``/last.pt, best.pt,
    log.csv (``report``: told the threads and precision the updates use, and why)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(env, val_env, cfg, out, meta)  # seeds torch and numpy, builds the networks
    if resume:
        run.resume(out / "last.pt")
    settings = run.settle(run.resumed)
    if report is not None:
        report(settings.describe())
    cfg = run.cfg
    log = _Log(out / "log.csv", env.names, resume)
    obs, _ = env.reset(seed=cfg.seed + run.episode)
    key = env.key()
    t0, s0 = time.perf_counter(), run.step
    bar = _Progress(progress, run.step, cfg.steps)
    record = _last_record(log.path, env.names, run.best) if resume else {}
    try:
        while run.step < cfg.steps:
            eps = _epsilon(cfg, run.step)
            a = run.act(obs, eps)
            obs, r, done, _, info = env.step(a)
            # a terminal transition is never bootstrapped; past the sequence end there is no
            # frame to observe, so it keeps its own (valid) key
            next_key = env.key() if not done else key
            run.replay.add(key, a, r, done, next_key, int(info.get("frames", 1)))
            run.step += 1
            bar.tick()
            if done:
                run.episode += 1
                obs, _ = env.reset()
            key = env.key()
            if run.learning_due():
                run.losses.append(run.learn())
            if run.step % cfg.target_every == 0:
                run.target.load_state_dict(run.net.state_dict())
            if run.step % cfg.eval_every == 0 or run.step == cfg.steps:
                record = run.evaluate(eps, log, t0, s0)
                bar.show(eps, record["eval_ap"])
    finally:
        log.close()
    if record:
        record["new_steps"] = run.step - s0
    return record


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A policy checkpoint's saved state (``weights_only``: no pickled objects)."""
    return load_torch_state(path, "agent checkpoint")


def load_agent(path: str | Path) -> tuple[QNetwork, torch.Tensor, dict[str, Any]]:
    """The online network, its value support and its metadata from a checkpoint."""
    return agent_from_state(read_checkpoint(path), path)


def agent_from_state(
    st: dict[str, Any], path: str | Path
) -> tuple[QNetwork, torch.Tensor, dict[str, Any]]:
    """:func:`load_agent` on a state :func:`read_checkpoint` has read."""
    if "net" not in st or "meta" not in st:
        raise InputError(f"{path}: not an edge-buffet agent checkpoint")
    try:
        meta = json.loads(st["meta"])
        cfg = st["config"]
        net = QNetwork(
            _count(meta["channels"]),
            len(meta["actions"]),
            _count(cfg["atoms"]),
            _count(cfg["hidden"]),
        )
        net.load_state_dict(st["net"])
        z = st["z"]
        if not isinstance(z, torch.Tensor) or z.shape != (net.atoms,):
            raise ValueError(f"value support of shape {getattr(z, 'shape', None)}")
    except (KeyError, TypeError, ValueError, RuntimeError, RecursionError) as exc:
        raise InputError(
            f"{path}: not a valid edge-buffet agent checkpoint ({_first(exc)})"
        ) from None
    net.eval()
    return net, z, meta


def _count(value: Any, hi: int = 65_536) -> int:
    """A layer size or count from a checkpoint: a whole number in [1, hi] (a corrupt one
    must not allocate a network of billions of weights)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= hi:
        raise ValueError(f"{shown(value)} is not a size in [1, {hi}]")
    return value


def _first(exc: BaseException) -> str:
    """An exception's message, first line (its type when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
