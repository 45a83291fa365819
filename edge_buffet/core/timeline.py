"""The paper's central rule, written once: which prediction each frame of a decision is
credited with.

A decision on frame ``t`` dispatches a detector that blocks ``k`` frames: its result is
ready by frame ``t + k``'s deadline (the arrival of frame ``t + k + 1``), and the next
decision is on frame ``t + k + 1``. The frames ``t .. t + k`` it covers are credited, per
accounting:

- ``paper`` (eq. 1 of the paper): frame ``t`` with the new prediction, however late it
  came; frames ``t + 1 .. t + k`` with the latest earlier one, carried forward.
- ``streaming`` (what a real-time system shows): frames ``t .. t + k - 1`` with the latest
  earlier prediction, frame ``t + k`` with the new one. A result that would be ready only
  after the sequence's last frame never counts.

Predictions are opaque handles (a (detector, row) pair in the env and the oracle, a
:class:`~edge_buffet.runtime.scheduler.Prediction` in the runtime); each frame also gets
the prediction before the credited one, which sets constant-velocity motion
(:mod:`edge_buffet.extrapolate`). Used by :class:`~edge_buffet.env.BuffetEnv`, the oracle
(:func:`edge_buffet.policies.action_values`), the runtime's dispatch
(:func:`ready_frame`) and its scorer (:class:`~edge_buffet.runtime.score.Scorer`).
"""

from __future__ import annotations

from typing import TypeVar

ACCOUNTINGS = ("paper", "streaming")

P = TypeVar("P")


def ready_frame(t: int, k: int) -> int:
    """The first frame that is answered with the result of a decision on frame ``t`` that
    blocks ``k`` frames (streaming); the device is free again on the frame after it."""
    return t + k


def credits(
    accounting: str, t: int, k: int, end: int, new: P, latest: P, before: P
) -> list[tuple[int, P, P, bool]]:
    """The frames a decision on frame ``t`` covers, each as (frame, the prediction it is
    credited with, the one before that, new?), under ``accounting``.

    ``k``: the frames the chosen detector blocks; ``end``: one past the sequence's last
    frame (frames at or after it are not covered); ``new``: the decision's own prediction;
    ``latest`` and ``before``: the latest earlier prediction and the one before it (the
    caller's "none" handle where there is none)."""
    left = end - t - 1  # frames after t in the sequence
    n = min(k, left)
    if accounting == "paper":
        return [(t, new, latest, True)] + [(t + i, latest, before, False) for i in range(1, n + 1)]
    if accounting != "streaming":
        raise ValueError(f"accounting must be one of {ACCOUNTINGS}, got {accounting!r}")
    if ready_frame(t, k) >= end:  # ready only after the sequence: it never counts
        return [(t + i, latest, before, False) for i in range(n + 1)]
    return [(t + i, latest, before, False) for i in range(n)] + [(t + n, new, latest, True)]
