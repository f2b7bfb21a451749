"""Reading an AV2 LiDAR sweep file (``sensors/lidar/<timestamp_ns>.feather``).

A sweep is an Arrow feather table of ``x, y, z`` (float16 in AV2's files; any float type is
taken), ``intensity``, ``laser_number``, ``offset_ns``: both LiDARs' points, motion-compensated
into the **ego frame** at the sweep's timestamp. The ``LIDAR_TOP`` rows of an
``lt3d ingest av2`` dataset point to these files with an identity ``ego_SE3_sensor``, so the
points of :func:`read_sweep_xyz` are in that row's sensor frame as well.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lt3d.errors import InputError
from lt3d.typing import NDArrayF64


def read_sweep_xyz(path: Path, *, record: str | None = None) -> NDArrayF64:
    """The (N, 3) float64 points of an AV2 sweep file, ego frame.

    Raises:
        InputError: the file cannot be read, lacks ``x, y, z`` or holds a non-finite point.
    """
    import pyarrow as pa
    import pyarrow.feather as feather

    try:
        table = feather.read_table(path, columns=["x", "y", "z"], memory_map=False)
    except FileNotFoundError:
        raise InputError("expected the LiDAR sweep file, found none", file=str(path),
                         record=record, field="file_path") from None
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(f"expected an AV2 sweep feather with x, y, z, got {detail}",
                         file=str(path), record=record, field="file_path") from None
    for c in ("x", "y", "z"):
        if not pa.types.is_floating(table.column(c).type):
            raise InputError(f"expected a floating-point column, got {table.column(c).type}",
                             file=str(path), record=record, field=c)
    xyz = np.column_stack([np.asarray(table.column(c).to_numpy(), dtype=np.float64)
                           for c in ("x", "y", "z")]) if table.num_rows else np.zeros((0, 3))
    if not np.isfinite(xyz).all():
        raise InputError("expected finite point coordinates, got NaN or inf", file=str(path),
                         record=record, field="x/y/z")
    return xyz
