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
from edge_buffet.core.schema import Reader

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
    r = Reader(path)
    top = r.mapping(doc, "top level", ("schema", "classes", "detectors"), required=("detectors",))
    if top.get("schema", SCHEMA) != SCHEMA:
        raise r.fail("schema", f"expected {SCHEMA!r}, got {top.get('schema')!r}")
    classes = r.names(top.get("classes") or [], "classes", "class names", nonempty=False)
    items = r.array(top["detectors"], "detectors", nonempty=True)
    specs: list[DetectorSpec] = []
    for i, item in enumerate(items):
        spec = _detector(r, item, f"detectors[{i}]", path)
        if spec.name in (s.name for s in specs):
            raise r.fail(f"detectors[{i}]", f"duplicate detector name {spec.name!r}")
        specs.append(spec)
    return Portfolio(tuple(specs), classes, path)


def _detector(r: Reader, item: Any, where: str, path: Path) -> DetectorSpec:
    """One entry of ``detectors``; a relative ``model`` is relative to the portfolio file."""
    m = r.mapping(item, where, _DETECTOR_KEYS)
    for key in ("name", "modality", "kind"):
        if not isinstance(m.get(key), str) or not m[key].strip():
            raise r.fail(where, f"needs {key!r} (text)")
    name, kind = m["name"].strip(), m["kind"].strip()
    if kind not in KINDS:
        raise r.fail(
            where, f"unknown kind {kind!r}{suggest(kind, KINDS)}; kinds: {', '.join(KINDS)}"
        )
    model = None
    if m.get("model") is not None:
        if not isinstance(m["model"], str) or not m["model"] or "\0" in m["model"]:
            raise r.fail(where, "model must be a path")
        model = Path(m["model"])
        model = model if model.is_absolute() else path.parent / model
    if kind == "onnx" and model is None:
        raise r.fail(where, "an onnx detector needs 'model: FILE.onnx'")
    options = m.get("options") or {}
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        raise r.fail(where, "options must be a mapping of option name to value")
    own = (
        r.names(m["classes"], f"{where}.classes", "class names", nonempty=False)
        if m.get("classes") is not None
        else None
    )
    return DetectorSpec(name, m["modality"].strip(), kind, model, own, dict(options))
