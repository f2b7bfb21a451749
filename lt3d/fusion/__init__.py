"""Fusion of LiDAR 3D detections with camera detections: MMLF (2D late fusion) and MMF.

Methods are named parameter sets stored as data (``presets/*.toml``): ``mmlf`` (the paper),
``mmlf-reference`` (mayechi/lt3d-lf as run), ``agreement-only``, ``mmf`` and ``lidar-only``.
"""

from lt3d.fusion.api import PROVENANCE, FusionResult, fuse
from lt3d.fusion.params import FusionParams, available_presets, load_preset, resolve_params

__all__ = [
    "PROVENANCE",
    "FusionParams",
    "FusionResult",
    "available_presets",
    "fuse",
    "load_preset",
    "resolve_params",
]
