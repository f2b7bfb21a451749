"""Detectors that run inside the pipeline.

Simulated ones (for the demo and controlled studies, always labelled as simulated) and OpenCV's
HOG people detector on real pixels.

The names below are imported on first use (PEP 562), so that importing the package (or a
light submodule of it, such as a ``cli`` module) does not load the compiled kernels.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lt3d.detectors.registry import DETECTORS, RegisteredDetector, get_detector

__all__ = ["DETECTORS", "RegisteredDetector", "get_detector"]

_HOME = {
    "DETECTORS": "lt3d.detectors.registry",
    "RegisteredDetector": "lt3d.detectors.registry",
    "get_detector": "lt3d.detectors.registry",
}


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # the next lookup is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
