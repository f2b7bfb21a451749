"""Detectors that run inside the pipeline.

Simulated ones (for the demo and controlled studies, always labelled as simulated) and OpenCV's
HOG people detector on real pixels.
"""

from lt3d.detectors.registry import DETECTORS, RegisteredDetector, get_detector

__all__ = ["DETECTORS", "RegisteredDetector", "get_detector"]
