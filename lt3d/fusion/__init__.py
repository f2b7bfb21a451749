"""Fusion of LiDAR 3D detections with camera detections: MMLF (2D late fusion) and MMF.

Methods are named parameter sets stored as data (``presets/*.toml``): ``mmlf`` (the paper),
``mmlf-reference`` (mayechi/lt3d-lf as run), ``agreement-only``, ``mmf`` and ``lidar-only``.

The names below are imported on first use (PEP 562), so that a light submodule such as
:mod:`lt3d.fusion.provenance` (the provenance schema the SQL views read) loads without the
compiled fusion kernels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lt3d._lazy import lazy_exports

if TYPE_CHECKING:
    from lt3d.fusion.api import FusionResult, fuse
    from lt3d.fusion.params import (
        FusionParams,
        available_presets,
        load_preset,
        resolve_params,
    )
    from lt3d.fusion.provenance import PROVENANCE

__all__ = [
    "PROVENANCE",
    "FusionParams",
    "FusionResult",
    "available_presets",
    "fuse",
    "load_preset",
    "resolve_params",
]

_HOME = {
    "PROVENANCE": "lt3d.fusion.provenance",
    "FusionParams": "lt3d.fusion.params",
    "FusionResult": "lt3d.fusion.api",
    "available_presets": "lt3d.fusion.params",
    "fuse": "lt3d.fusion.api",
    "load_preset": "lt3d.fusion.params",
    "resolve_params": "lt3d.fusion.params",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
