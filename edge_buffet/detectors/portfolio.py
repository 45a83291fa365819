"""The buffet: which detectors there are, their modality, kind and model file.

A portfolio is YAML (``yaml.safe_load``; unknown keys are errors)::

    schema: edge-buffet-portfolio/1
    classes: [car, pedestrian]          # the class list labels refer to
    detectors:
      - name: fbnet-rgb                 # unique; the name latency profiles use
        modality: rgb                   # rgb, lidar, ...
        kind: onnx                      # onnx | recorded | opencv-hog
        model: models/fbnet-rgb.onnx    # onnx: relative to this file
        classes: [car, pedestrian]      # optional: the model's own class order
        options: {score_threshold: 0.05}

Every detector must have a timing in the latency profile it is used with
(:meth:`Portfolio.check_profile`). Building the detector objects from the specs is the
job of ``edge_buffet.detectors`` (one explicit dict of kinds).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge_buffet.core.errors import InputError, suggest

SCHEMA = "edge-buffet-portfolio/1"
KINDS = ("onnx", "recorded", "opencv-hog")
_DETECTOR_KEYS = ("name", "modality", "kind", "model", "classes", "options")


@dataclass(frozen=True)
class DetectorSpec:
    name: str
    modality: str
    kind: str
    model: Path | None = None
    classes: tuple[str, ...] | None = None
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Portfolio:
    detectors: tuple[DetectorSpec, ...]
    classes: tuple[str, ...] = ()
    path: Path | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.detectors)

    def detector(self, name: str) -> DetectorSpec:
        for d in self.detectors:
            if d.name == name:
                return d
        raise InputError(
            f"portfolio {self.path or ''} has no detector {name!r}{suggest(name, self.names)}".replace(
                "  ", " "
            )
        )

    def check_profile(self, profile: Any) -> None:
        """Every detector needs a timing in ``profile`` (a LatencyProfile)."""
        for d in self.detectors:
            if d.name not in profile.detectors:
                raise InputError(
                    f"portfolio detector {d.name!r} has no timing in profile {profile.name}"
                    f"{suggest(d.name, profile.detectors)}; the profile has: {', '.join(profile.detectors)}"
                )


def load_portfolio(path: str | Path) -> Portfolio:
    from edge_buffet.core.fileio import load_yaml

    path = Path(path)
    if not path.is_file():
        raise InputError(f"portfolio file not found: {path}")
    return parse_portfolio(load_yaml(path), path)


def parse_portfolio(doc: Any, path: Path) -> Portfolio:
    def fail(where: str, what: str) -> InputError:
        return InputError(f"{path}: {where}: {what}")

    if not isinstance(doc, Mapping):
        raise fail("top level", "must be a mapping with 'detectors'")
    for key in doc:
        if key not in ("schema", "classes", "detectors"):
            raise fail(
                "top level",
                f"unknown key {key!r}{suggest(str(key), ['schema', 'classes', 'detectors'])}",
            )
    if doc.get("schema", SCHEMA) != SCHEMA:
        raise fail("schema", f"expected {SCHEMA!r}, got {doc.get('schema')!r}")
    classes = _names(doc.get("classes") or [], "classes", fail)
    items = doc.get("detectors")
    if not isinstance(items, list) or not items:
        raise fail("detectors", "must be a non-empty list")
    specs: list[DetectorSpec] = []
    for i, item in enumerate(items):
        where = f"detectors[{i}]"
        if not isinstance(item, Mapping):
            raise fail(where, "must be a mapping")
        for key in item:
            if key not in _DETECTOR_KEYS:
                raise fail(where, f"unknown key {key!r}{suggest(str(key), _DETECTOR_KEYS)}")
        for key in ("name", "modality", "kind"):
            if not isinstance(item.get(key), str) or not item[key].strip():
                raise fail(where, f"needs {key!r} (text)")
        name, kind = item["name"].strip(), item["kind"].strip()
        if name in (s.name for s in specs):
            raise fail(where, f"duplicate detector name {name!r}")
        if kind not in KINDS:
            raise fail(
                where, f"unknown kind {kind!r}{suggest(kind, KINDS)}; kinds: {', '.join(KINDS)}"
            )
        model = None
        if item.get("model") is not None:
            if not isinstance(item["model"], str) or not item["model"] or "\0" in item["model"]:
                raise fail(where, "model must be a path")
            model = Path(item["model"])
            model = model if model.is_absolute() else path.parent / model
        if kind == "onnx" and model is None:
            raise fail(where, "an onnx detector needs 'model: FILE.onnx'")
        options = item.get("options") or {}
        if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
            raise fail(where, "options must be a mapping of option name to value")
        own = (
            _names(item["classes"], f"{where}.classes", fail)
            if item.get("classes") is not None
            else None
        )
        specs.append(DetectorSpec(name, item["modality"].strip(), kind, model, own, dict(options)))
    return Portfolio(tuple(specs), classes, path)


def _names(value: Any, where: str, fail: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise fail(where, "must be a list of class names")
    if len(set(value)) != len(value):
        raise fail(where, "has duplicate class names")
    return tuple(value)
