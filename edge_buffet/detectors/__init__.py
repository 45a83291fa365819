"""The buffet's detectors and how a portfolio entry becomes one.

Kinds map to classes through one explicit dict (:data:`KINDS`), not subclass discovery.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from edge_buffet.core.classes import ClassList
from edge_buffet.core.errors import InputError
from edge_buffet.detectors.base import Detector, LabelMap, frame_image
from edge_buffet.detectors.portfolio import DetectorSpec, Portfolio


def _onnx(spec: DetectorSpec, classes: ClassList | None, context: dict[str, Any]) -> Detector:
    from edge_buffet.detectors.onnx import OnnxDetector

    assert spec.model is not None
    return OnnxDetector(
        spec.model, spec.name, classes, providers=context.get("providers", ("cpu",)), **spec.options
    )


def _recorded(spec: DetectorSpec, classes: ClassList | None, context: dict[str, Any]) -> Detector:
    from edge_buffet.detectors.recorded import RecordedDetector

    table = context.get("table")
    if table is None:
        raise InputError(f"recorded detector {spec.name!r} needs a prediction table (--table FILE)")
    source = str(spec.options.get("detector", spec.name))
    return RecordedDetector(table, source, spec.name)


def _hog(spec: DetectorSpec, classes: ClassList | None, context: dict[str, Any]) -> Detector:
    from edge_buffet.detectors.hog import OpenCvHogDetector

    return OpenCvHogDetector(spec.name, classes, spec.modality, **spec.options)


#: portfolio kind -> factory
KINDS: dict[str, Callable[[DetectorSpec, ClassList | None, dict[str, Any]], Detector]] = {
    "onnx": _onnx,
    "recorded": _recorded,
    "opencv-hog": _hog,
}


def build_detector(
    spec: DetectorSpec, classes: ClassList | None = None, **context: Any
) -> Detector:
    """A detector from a portfolio entry; bad options are one-line errors naming the detector
    (and the portfolio file, ``context["source"]``, when given)."""
    source = context.get("source")
    at = f"{source}: " if source is not None else ""
    factory = KINDS.get(spec.kind)
    if factory is None:
        raise InputError(
            f"{at}detector {spec.name!r}: unknown kind {spec.kind!r}; kinds: {', '.join(KINDS)}"
        )
    try:
        det = factory(spec, classes, context)
    except TypeError as exc:  # an option the detector does not take
        raise InputError(f"{at}detector {spec.name!r}: {_option_error(exc)}") from None
    except InputError as exc:
        if str(exc).startswith(("option ", "unknown option")):  # a bad option: say where
            raise InputError(f"{at}detector {spec.name!r}: {exc}") from None
        raise
    if det.modality != spec.modality:
        raise InputError(
            f"detector {spec.name!r}: the portfolio says modality {spec.modality!r}, the model {det.modality!r}"
        )
    return det


def build_portfolio(
    portfolio: Portfolio, providers: Sequence[str] = ("cpu",), table: Any = None
) -> list[Detector]:
    """Every detector of a portfolio, created (and warmed up) before the first frame."""
    classes = ClassList(portfolio.classes) if portfolio.classes else None
    return [
        build_detector(s, classes, providers=providers, table=table, source=portfolio.path)
        for s in portfolio.detectors
    ]


def _option_error(exc: TypeError) -> str:
    msg = str(exc)
    if "unexpected keyword argument" in msg:
        return "unknown option " + msg.split("unexpected keyword argument", 1)[1].strip()
    return msg


__all__ = ["KINDS", "Detector", "LabelMap", "build_detector", "build_portfolio", "frame_image"]
