"""Detectors that run inside the pipeline.

Simulated ones (for the demo and controlled studies, always labelled as simulated) and OpenCV's
HOG people detector on real pixels.

The names below are imported on first use (PEP 562), so that importing the package (or a
light submodule of it, such as a ``cli`` module) does not load the compiled kernels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lt3d._lazy import lazy_exports

if TYPE_CHECKING:
    from lt3d.detectors.registry import DETECTORS, RegisteredDetector, get_detector

__all__ = ["DETECTORS", "RegisteredDetector", "get_detector"]

_HOME = {
    "DETECTORS": "lt3d.detectors.registry",
    "RegisteredDetector": "lt3d.detectors.registry",
    "get_detector": "lt3d.detectors.registry",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
