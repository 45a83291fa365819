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
:class:`~edge_buffet.stream.dispatch.Prediction` in the runtime); each frame also gets
the prediction before the credited one, which sets constant-velocity motion
(:mod:`edge_buffet.stream.extrapolate`). Used by :class:`~edge_buffet.lab.env.BuffetEnv`, the oracle
(:func:`edge_buffet.stream.policies.action_values`), the runtime's dispatch
(:func:`ready_frame`) and its scorer (:class:`~edge_buffet.stream.score.Scorer`).
"""

from __future__ import annotations

from typing import TypeVar

ACCOUNTINGS = ("paper", "streaming")

P = TypeVar("P")


def ready_frame(t: int, k: int) -> int:
    """The first frame that is answered with the result of a decision on frame ``t`` that
    blocks ``k`` frames (streaming); the device is free again on the frame after it."""
    return t + k


def credit_at(
    accounting: str, t: int, k: int, end: int, frame: int, new: P, latest: P, before: P
) -> tuple[int, P, P, bool]:
    """The entry of :func:`credits` for one ``frame`` of the decision (``t <= frame <=
    t + min(k, end - t - 1)``), in constant time: a runtime scoring frame by frame asks
    for the frame that just came (``k = frame - t``, ``end = frame + 1``: the frames so
    far) without knowing yet when the next decision is."""
    n = min(k, end - t - 1)
    if not t <= frame <= t + n:
        raise ValueError(f"frame {frame} is not covered by a decision on {t} blocking {k}")
    if accounting == "paper":
        return (frame, new, latest, True) if frame == t else (frame, latest, before, False)
    if accounting != "streaming":
        raise ValueError(f"accounting must be one of {ACCOUNTINGS}, got {accounting!r}")
    if ready_frame(t, k) < end and frame == ready_frame(t, k):
        return (frame, new, latest, True)
    return (frame, latest, before, False)  # not ready yet, or only after the sequence


def credits(
    accounting: str, t: int, k: int, end: int, new: P, latest: P, before: P
) -> list[tuple[int, P, P, bool]]:
    """The frames a decision on frame ``t`` covers, each as (frame, the prediction it is
    credited with, the one before that, new?), under ``accounting``.

    ``k``: the frames the chosen detector blocks; ``end``: one past the sequence's last
    frame (frames at or after it are not covered); ``new``: the decision's own prediction;
    ``latest`` and ``before``: the latest earlier prediction and the one before it (the
    caller's "none" handle where there is none)."""
    n = min(k, end - t - 1)  # the frames after t it covers
    return [credit_at(accounting, t, k, end, t + i, new, latest, before) for i in range(n + 1)]
