"""MMF, multimodal filtering: keep a LiDAR detection only if the camera saw something there.

For the classes the preset filters (``mmf_classes``), a LiDAR detection is kept iff a camera-3D
detection of the same class lies at a centre distance strictly below ``mmf_radius_m`` (``bev``:
in the ground plane, xy; ``3d``: xyz). A sample with no camera-3D detection of a class therefore
drops all its LiDAR detections of that class. Other classes pass through. Scores are unchanged.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from lt3d.fusion.params import FusionParams
from lt3d.typing import NDArrayBool, NDArrayI64


def mmf_sample(
    lidar_xyz: npt.ArrayLike,
    lidar_classes: npt.ArrayLike,
    camera_xyz: npt.ArrayLike,
    camera_classes: npt.ArrayLike,
    params: FusionParams,
) -> tuple[NDArrayBool, NDArrayBool, NDArrayI64]:
    """Which of one sample's LiDAR detections MMF keeps.

    Args:
        lidar_xyz: (N, 3) LiDAR box centres.
        lidar_classes: (N,) their classes.
        camera_xyz: (K, 3) camera-3D box centres (same frame).
        camera_classes: (K,) their classes.
        params: ``mmf_radius_m``, ``mmf_distance``, ``mmf_classes``.

    Returns:
        ``keep`` (N,), ``filtered`` (N,) whether the class is filtered, and ``nearest`` (N,) the
        index of the nearest same-class camera-3D detection within the radius (-1 if none).
    """
    lx = np.asarray(lidar_xyz, dtype=np.float64).reshape(-1, 3)
    cx = np.asarray(camera_xyz, dtype=np.float64).reshape(-1, 3)
    lc = np.asarray(lidar_classes).astype(np.str_)
    cc = np.asarray(camera_classes).astype(np.str_)
    n, k = lx.shape[0], cx.shape[0]
    filtered = np.isin(lc, np.array(params.mmf_classes, dtype=np.str_))
    nearest = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return np.zeros(0, dtype=bool), filtered, nearest
    if k == 0:
        return ~filtered, filtered, nearest
    dims = 2 if params.mmf_distance == "bev" else 3
    d2 = ((lx[:, None, :dims] - cx[None, :, :dims]) ** 2).sum(axis=2)
    d2 = np.where(lc[:, None] == cc[None, :], d2, np.inf)
    j = np.argmin(d2, axis=1)
    near = np.sqrt(d2[np.arange(n), j]) < params.mmf_radius_m
    nearest[near] = j[near]
    keep = ~filtered | near
    return keep, filtered, nearest
