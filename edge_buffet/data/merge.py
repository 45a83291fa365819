"""Joining prediction tables: :func:`merge` puts the sequences of several tables into one
(``edge-buffet table merge``)."""

from __future__ import annotations

import datetime as _dt
from collections.abc import Sequence as Seq
from dataclasses import replace

import numpy as np

from edge_buffet.core.errors import InputError
from edge_buffet.data.ragged import concat, row_offsets
from edge_buffet.data.table import PredictionTable
from edge_buffet.data.types import SequenceInfo


def merge(
    tables: Seq[PredictionTable],
    prefixes: Seq[str] | None = None,
    labels: Seq[str] | None = None,
) -> PredictionTable:
    """One table holding every sequence of ``tables``, in order.

    The tables must agree on classes, detectors (names, modalities, order), IoU settings
    and ``max_age``. ``prefixes`` (one per table) are put before that table's sequence
    names, so tables whose sequences share names (two recordings numbered alike) can be
    merged; the result's names must be unique. ``labels`` name the tables in errors.
    """
    if not tables:
        raise InputError("merge needs at least one prediction table")
    labels = list(labels) if labels is not None else [f"table {i + 1}" for i in range(len(tables))]
    prefixes = list(prefixes) if prefixes is not None else [""] * len(tables)
    if len(prefixes) != len(tables) or len(labels) != len(tables):
        raise InputError(
            f"merge: {len(tables)} tables but {len(prefixes)} prefixes and {len(labels)} labels"
        )
    _check_compatible(tables, labels)
    first = tables[0]
    seqs = _merged_sequences(tables, prefixes, labels)
    obs_shift = row_offsets([t.obs.shape[0] for t in tables])
    obs_index = np.concatenate(
        [
            np.where(t.obs_index >= 0, t.obs_index + int(b), -1)
            for t, b in zip(tables, obs_shift[:-1], strict=True)
        ]
    ).astype(np.int64)
    sources = [str(t.meta.get("source", "")) or lab for t, lab in zip(tables, labels, strict=True)]
    return PredictionTable(
        classes=first.classes,
        sequences=seqs,
        detectors=first.detectors,
        settings=first.settings,
        thresholds=first.thresholds,
        frame_index=np.concatenate([t.frame_index for t in tables]),
        timestamp=np.concatenate([t.timestamp for t in tables]),
        mean_pixel=np.concatenate([t.mean_pixel for t in tables]),
        sharpness=np.concatenate([t.sharpness for t in tables]),
        obs_index=obs_index,
        obs=np.concatenate([t.obs for t in tables]),
        gt_rows=concat([t.gt_rows for t in tables]),
        pred_rows=tuple(
            concat([t.pred_rows[d] for t in tables]) for d in range(len(first.detectors))
        ),
        ap_cache=np.concatenate([t.ap_cache for t in tables], axis=2),
        empty_ap=np.concatenate([t.empty_ap for t in tables]),
        meta={
            "source": "merged: " + " + ".join(sources),
            "built": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        },
        conditions={  # groups every table has
            k: np.concatenate([t.conditions[k] for t in tables])
            for k in first.conditions
            if all(k in t.conditions for t in tables)
        },
    )


def _check_compatible(tables: Seq[PredictionTable], labels: Seq[str]) -> None:
    """The tables agree on classes, detectors, IoU settings and ``max_age``."""
    first, label0 = tables[0], labels[0]
    for t, label in zip(tables[1:], labels[1:], strict=True):
        checks = (
            ("classes", first.classes.to_json(), t.classes.to_json()),
            (
                "detectors",
                [(d.name, d.modality) for d in first.detectors],
                [(d.name, d.modality) for d in t.detectors],
            ),
            (
                "IoU settings",
                [(n, th.tolist()) for n, th in zip(first.settings, first.thresholds, strict=True)],
                [(n, th.tolist()) for n, th in zip(t.settings, t.thresholds, strict=True)],
            ),
            ("max_age", first.max_age, t.max_age),
        )
        for what, a, b in checks:
            if a != b:
                raise InputError(f"cannot merge {label} into {label0}: {what} differ ({b} vs {a})")


def _merged_sequences(
    tables: Seq[PredictionTable], prefixes: Seq[str], labels: Seq[str]
) -> tuple[SequenceInfo, ...]:
    """Every table's sequences, renamed with its prefix and moved to their merged rows."""
    seqs: list[SequenceInfo] = []
    seen: dict[str, str] = {}
    base = 0  # first row of the table in the merged one
    for t, prefix, label in zip(tables, prefixes, labels, strict=True):
        for s in t.sequences:
            name = prefix + s.name
            if name in seen:
                raise InputError(
                    f"sequence {name!r} is in both {seen[name]} and {label}; "
                    "give the tables name prefixes (--prefix)"
                )
            seen[name] = label
            seqs.append(replace(s, name=name, start=base + s.start))
        base += t.num_frames
    return tuple(seqs)
