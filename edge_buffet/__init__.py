"""edge-buffet: per-frame choice of detector from a modality buffet, in real time.

Implements Dorka, Meyer and Burgard, *Modality-Buffet for Real-Time Object Detection*.
The runtime path needs only numpy, onnxruntime, opencv, pyyaml and psutil (no torch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any


def _version() -> str:
    """The installed distribution's version (pyproject.toml is the one place it is set)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("edge-buffet")
    except PackageNotFoundError:  # a source tree on sys.path without an install
        return "0+unknown"


__version__ = _version()

__all__ = [
    "ANY_CLASS",
    "ClassList",
    "Dataset",
    "Detections",
    "Frame",
    "GroundTruth",
    "InputError",
    "PredictionSet",
    "PredictionTable",
    "Sequence",
    "__version__",
]

_LAZY = {
    "ANY_CLASS": "edge_buffet.core.detections",
    "Detections": "edge_buffet.core.detections",
    "GroundTruth": "edge_buffet.core.detections",
    "ClassList": "edge_buffet.core.classes",
    "InputError": "edge_buffet.core.errors",
    "Dataset": "edge_buffet.data.types",
    "Frame": "edge_buffet.data.types",
    "PredictionSet": "edge_buffet.data.types",
    "Sequence": "edge_buffet.data.types",
    "PredictionTable": "edge_buffet.data.table",
}

if TYPE_CHECKING:
    from edge_buffet.core.classes import ClassList
    from edge_buffet.core.detections import ANY_CLASS, Detections, GroundTruth
    from edge_buffet.core.errors import InputError
    from edge_buffet.data.table import PredictionTable
    from edge_buffet.data.types import Dataset, Frame, PredictionSet, Sequence


def __getattr__(name: str) -> Any:
    # import on first use: `import edge_buffet` stays cheap for the CLI and the runtime
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'edge_buffet' has no attribute {name!r}")
