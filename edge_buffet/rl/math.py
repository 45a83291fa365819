"""The agent's math as pure functions (Dopamine style), tested against hand-computed numbers.

* :func:`support` - the fixed atoms z_i of the return distribution (C51, Bellemare et al. 2017).
* :func:`project` - the categorical projection of r + gamma^n z onto the support (Algorithm 1
  of Bellemare et al.).
* :func:`nstep` - n-step returns R = sum_{i<n} gamma^i r_{t+i}, cut at the episode end, and
  the bootstrap discount gamma^n (0 when the episode ended within n steps).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch


def support(v_min: float, v_max: float, atoms: int) -> torch.Tensor:
    if atoms < 2 or not v_max > v_min:
        raise ValueError(f"need atoms >= 2 and v_max > v_min, got {atoms}, [{v_min}, {v_max}]")
    return torch.linspace(v_min, v_max, atoms)


def project(
    next_probs: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor, z: torch.Tensor
) -> torch.Tensor:
    """Project the distribution ``next_probs`` (B, N) shifted to ``rewards + discounts * z``
    back onto the support ``z`` (N,). Returns (B, N) probabilities."""
    v_min, v_max = float(z[0]), float(z[-1])
    n = z.numel()
    dz = (v_max - v_min) / (n - 1)
    tz = (rewards[:, None] + discounts[:, None] * z[None, :]).clamp(v_min, v_max)
    b = (tz - v_min) / dz
    lower, upper = b.floor().long(), b.ceil().long()
    # when b lands exactly on an atom, lower == upper: give it all the mass
    lower[(upper > 0) & (lower == upper)] -= 1
    upper[(lower < n - 1) & (lower == upper)] += 1
    out = torch.zeros_like(next_probs)
    out.scatter_add_(1, lower, next_probs * (upper.float() - b))
    out.scatter_add_(1, upper, next_probs * (b - lower.float()))
    return out


def nstep(
    rewards: npt.NDArray[np.float64],
    dones: npt.NDArray[np.bool_],
    gamma: float,
    truncated: npt.NDArray[np.bool_] | None = None,
    frames: npt.NDArray[np.integer] | None = None,
) -> tuple[float, float, int]:
    """(return, bootstrap discount, steps used) for the next len(rewards) transitions.

    A ``done`` transition ends the episode (no bootstrap: discount 0); a ``truncated`` one
    (the stream was cut there, e.g. by a resume) stops the sum but still bootstraps from it.
    ``frames``: how many frames each transition spans; the discount after it is then
    gamma ** frames instead of gamma (the semi-MDP discount).
    """
    total, discount = 0.0, 1.0
    for i, (r, d) in enumerate(zip(rewards, dones, strict=True)):
        total += discount * float(r)
        discount *= gamma if frames is None else gamma ** int(frames[i])
        if d:
            return total, 0.0, i + 1
        if truncated is not None and truncated[i]:
            return total, discount, i + 1
    return total, discount, len(rewards)
