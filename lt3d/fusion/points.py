"""Reading the key-frame LiDAR point clouds a fusion method needs (``mmlf-3d``).

A sample's points are those of its key-frame ``LIDAR_TOP`` record in the ``sensors`` table
(``file_path``, relative to the dataset root): the nuScenes ``.pcd.bin`` encoding, float32
``(x, y, z, intensity, ring)`` per point, LiDAR sensor frame; or, for an AV2 dataset, the sweep's
``.feather`` table (ego frame, which its row's identity extrinsic makes the sensor frame:
:func:`lt3d.io.av2.sweeps.read_sweep_xyz`). Only ``x, y, z`` are returned.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.typing import NDArrayF64

#: The key-frame LiDAR channel whose sweep inflates the 2D boxes.
LIDAR_CHANNEL = "LIDAR_TOP"
#: float32 values per point of a ``.pcd.bin`` file.
PCD_BIN_COLUMNS = 5


def read_pcd_bin(path: Path, *, record: str | None = None) -> NDArrayF64:
    """The (N, 3) points of a nuScenes ``.pcd.bin`` file, LiDAR sensor frame.

    Raises:
        InputError: the file cannot be read, its size is not a whole number of points, or a
            coordinate is not finite.
    """
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise InputError(f"cannot read the point cloud: {exc.strerror or exc}", file=str(path),
                         record=record, field="file_path") from None
    if raw.size % PCD_BIN_COLUMNS:
        raise InputError(
            f"expected {PCD_BIN_COLUMNS} float32 values per point, got {raw.size} values",
            file=str(path), record=record, field="file_path",
        )
    xyz = raw.reshape(-1, PCD_BIN_COLUMNS)[:, :3].astype(np.float64)
    if not np.isfinite(xyz).all():
        raise InputError("expected finite point coordinates, got NaN or inf", file=str(path),
                         record=record, field="file_path")
    return xyz


def lidar_rows(sensors: pa.Table) -> pa.Table:
    """The key-frame ``LIDAR_TOP`` rows of a ``sensors`` table."""
    return sensors.filter(pc.field("channel") == LIDAR_CHANNEL)


def load_points(dataroot: Path, sensors: pa.Table, samples: list[str]) -> dict[str, NDArrayF64]:
    """The key-frame LiDAR points of each sample, read from ``dataroot``.

    Args:
        dataroot: the dataset root (``file_path`` is relative to it).
        sensors: ``sensors`` rows holding the samples' ``LIDAR_TOP`` rows.
        samples: the sample tokens.

    Returns:
        sample token -> (N, 3) points, LiDAR sensor frame.

    Raises:
        InputError: a sample without a ``LIDAR_TOP`` row, or an unreadable point file.
    """
    rows = lidar_rows(sensors)
    tok = [str(t) for t in rows.column("sample_token").to_pylist()]
    path = [str(p) for p in rows.column("file_path").to_pylist()]
    where = dict(zip(tok, path, strict=True))
    out: dict[str, NDArrayF64] = {}
    for s in samples:
        if s not in where:
            raise InputError(f"expected a {LIDAR_CHANNEL} row for the sample (its point cloud)",
                             file="sensors", record=s, field="channel")
        out[s] = read_points(Path(dataroot) / where[s], record=s)
    return out


def read_points(path: Path, *, record: str | None = None) -> NDArrayF64:
    """The (N, 3) points of a LiDAR file, by its encoding (``.feather``: AV2; else ``.pcd.bin``)."""
    if path.suffix == ".feather":
        from lt3d.io.av2.sweeps import read_sweep_xyz

        return read_sweep_xyz(path, record=record)
    return read_pcd_bin(path, record=record)
