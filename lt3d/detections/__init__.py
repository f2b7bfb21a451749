"""The detection stage: detection tables, file formats, and the detection cache.

* :mod:`lt3d.detections.tables`: :class:`Detections3D` / :class:`Detections2D` containers.
* :mod:`lt3d.detections.formats`: nuScenes submission, COCO results and reference txt I/O.
* :mod:`lt3d.detections.cache`: :class:`DetectionCache`, keyed by detector, config, weights,
  dataset fingerprint and split; resumable, atomic.
* :mod:`lt3d.detections.stage`: import a file into the cache, export an entry.
* :mod:`lt3d.detections.cli`: the ``lt3d detections`` sub-commands.

The names below are imported on first use (PEP 562), so that importing the package (or a
light submodule of it, such as a ``cli`` module) does not load the compiled kernels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lt3d._lazy import lazy_exports

if TYPE_CHECKING:
    from lt3d.detections.cache import CacheEntry, DetectionCache, DetectorSpec
    from lt3d.detections.tables import Detections2D, Detections3D, DetectionValueError

__all__ = [
    "CacheEntry",
    "DetectionCache",
    "DetectionValueError",
    "Detections2D",
    "Detections3D",
    "DetectorSpec",
]

_HOME = {
    "CacheEntry": "lt3d.detections.cache",
    "DetectionCache": "lt3d.detections.cache",
    "DetectionValueError": "lt3d.detections.tables",
    "Detections2D": "lt3d.detections.tables",
    "Detections3D": "lt3d.detections.tables",
    "DetectorSpec": "lt3d.detections.cache",
}


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
