"""Scoring a run as it goes: per-frame AP in both accountings, in bounded memory.

``streaming`` scores what each frame was answered with. ``paper`` (eq. 1) credits a
decision frame with its own prediction, however late it came, and the other frames with
the previous decision's prediction (carried forward from it, with the one before it for
constant velocity). A decision frame waits for its result; everything else is scored in
batches as frames come, so a run of any length keeps only a few hundred frames.
"""

from __future__ import annotations

import numpy as np

from edge_buffet.core.detections import Detections, GroundTruth
from edge_buffet.core.metrics import PAPER_SETTINGS, frame_ap_settings, iou_thresholds
from edge_buffet.core.timeline import ACCOUNTINGS, credit_at
from edge_buffet.stream.dispatch import Decision, FrameOutput, Prediction, Sink, carry

#: a frame's credit: (frame, the prediction it is answered with, the one before it)
Credit = tuple[int, "Prediction | None", "Prediction | None"]

BATCH = 256
Size = tuple[float, float]


class Scorer(Sink):
    """A runtime sink; ``record`` keeps every frame's (frame, latest, before) credits."""

    def __init__(self, extrapolation: str, record: bool = False) -> None:
        self.extrapolation = extrapolation
        self.thresholds = [iou_thresholds(v) for v in PAPER_SETTINGS.values()]
        self.sums = {a: np.zeros(len(self.thresholds)) for a in ACCOUNTINGS}
        self.count = dict.fromkeys(ACCOUNTINGS, 0)
        self.buf: dict[str, list[tuple[GroundTruth, Detections]]] = {a: [] for a in ACCOUNTINGS}
        self.record = record
        self.records: dict[str, list[Credit]] = {a: [] for a in ACCOUNTINGS}
        self.scored = True  # False once a frame without ground truth arrives
        #: the last two predictions that became available
        self._history: list[Prediction] = []
        #: results of the last two decisions before the current
        self._prior: list[Prediction] = []
        #: the current decision (its result: the next prior)
        self._current: Decision | None = None
        #: (frame, gt, size, decision): the decision frame waiting for its result
        self._waiting: tuple[int, GroundTruth | None, Size, Decision] | None = None
        #: the state before the waiting decision
        self._undo: tuple[Decision | None, list[Prediction]] = (None, [])

    def _credit(
        self,
        acc: str,
        frame: int,
        gt: GroundTruth | None,
        size: Size,
        latest: Prediction | None,
        before: Prediction | None,
    ) -> None:
        if self.record:
            self.records[acc].append((frame, latest, before))
        if gt is None:
            self.scored = False
            return
        self.buf[acc].append((gt, carry(self.extrapolation, latest, before, frame, size)))
        if len(self.buf[acc]) >= BATCH:
            self._flush(acc)

    def _flush(self, acc: str) -> None:
        if not self.buf[acc]:
            return
        gts, preds = zip(*self.buf[acc], strict=True)
        self.sums[acc] += frame_ap_settings(list(gts), list(preds), self.thresholds).sum(axis=1)
        self.count[acc] += len(gts)
        self.buf[acc] = []

    def _resolve(self, final: bool = False) -> None:
        """Score the waiting decision frame once its result (or its failure) is known."""
        if self._waiting is None:
            return
        frame, gt, size, d = self._waiting
        if d.result is not None:  # the decision frame, with its own result (the rule's t)
            _, pred, old, _ = credit_at("paper", frame, 0, frame + 1, frame, d.result, *self._p12())
            self._credit("paper", frame, gt, size, pred, old)
        elif d.error is not None or final:  # no result: undo it, the frame keeps the latest
            if self._current is d:
                self._current, self._prior = self._undo
            self._credit("paper", frame, gt, size, *self._latest())
        else:
            return
        self._waiting = None

    def _latest(self) -> tuple[Prediction | None, Prediction | None]:
        """The newest successful result and the one before it (a failed decision's frame
        keeps what was there)."""
        if self._current is not None and self._current.result is not None:
            return self._current.result, self._p(1)
        return self._p(1), self._p(2)

    def _p(self, back: int) -> Prediction | None:
        return self._prior[-back] if len(self._prior) >= back else None

    def _p12(self) -> tuple[Prediction | None, Prediction | None]:
        """The results of the two decisions before the current one (latest, before)."""
        return self._p(1), self._p(2)

    # ------------------------------------------------------------------ sink API

    def write(self, out: FrameOutput) -> None:
        assert out.capture is not None, "the scorer needs each frame's capture"
        gt, size = out.capture.gt, out.capture.size
        h = self._history
        if out.source is not None and (not h or h[-1] is not out.source):
            h.append(out.source)
            del h[:-2]
        self._credit("streaming", out.frame, gt, size, out.source, h[-2] if len(h) > 1 else None)
        self._resolve()
        d = out.dispatched
        if d is not None:
            self._resolve(final=True)  # a decision before this one must not go unscored
            if d.error is not None:  # failed at once: the frame keeps the latest result
                self._credit("paper", out.frame, gt, size, *self._latest())
                return
            self._undo = (self._current, list(self._prior))
            if self._current is not None and self._current.result is not None:
                self._prior.append(self._current.result)
                del self._prior[:-2]
            self._current = d
            self._waiting = (out.frame, gt, size, d)
            self._resolve()
            return
        c = self._current
        if c is not None and c.result is not None and out.frame > c.frame:  # a frame it blocks
            _, pred, old, _ = credit_at(
                "paper",
                c.frame,
                out.frame - c.frame,
                out.frame + 1,
                out.frame,
                c.result,
                *self._p12(),
            )
        else:  # before the first decision, or after one that failed: the latest earlier
            pred, old = self._p12()
        self._credit("paper", out.frame, gt, size, pred, old)

    def close(self) -> None:
        self._resolve(final=True)
        for acc in ACCOUNTINGS:
            self._flush(acc)

    def result(self) -> dict[str, dict[str, float]] | None:
        """Mean per-frame AP per accounting and setting (None without ground truth)."""
        if not self.scored or not self.count["streaming"]:
            return None
        return {
            acc: {
                s: round(float(v / max(1, self.count[acc])), 6)
                for s, v in zip(PAPER_SETTINGS, self.sums[acc], strict=True)
            }
            for acc in ACCOUNTINGS
        }
