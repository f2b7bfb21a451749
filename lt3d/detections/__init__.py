"""The detection stage: detection tables, file formats, and the detection cache.

* :mod:`lt3d.detections.tables`: :class:`Detections3D` / :class:`Detections2D` containers.
* :mod:`lt3d.detections.formats`: nuScenes submission, COCO results and reference txt I/O.
* :mod:`lt3d.detections.cache`: :class:`DetectionCache`, keyed by detector, config, weights,
  dataset fingerprint and split; resumable, atomic.
* :mod:`lt3d.detections.stage`: import a file into the cache, export an entry.
* :mod:`lt3d.detections.cli`: the ``lt3d detections`` sub-commands.
"""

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
