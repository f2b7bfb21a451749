"""Point clouds of any field layout (Foxglove PointCloud, ROS PointCloud2) as ``.pcd.bin`` rows.

A cloud's bytes are viewed through one numpy structured dtype built from its field list
(names, offsets, numeric types, the point stride, the byte order), so no Python object is made
per point. The result is the nuScenes ``.pcd.bin`` layout every lt3d reader uses: float32
``(x, y, z, intensity, ring)`` per point, in the cloud's own frame. ``intensity`` is the field
of that name (else ``i``, else ``reflectivity``; 0 without one) and ``ring`` the field ``ring``
(else ``ring_id``, ``laser_id``, ``channel``, ``line``; 0 without one).

Organised clouds (ROS ``height > 1``, rows of ``row_step`` bytes, possibly padded) are read row by
row as one strided view. Points with a NaN or infinite coordinate (organised clouds mark missing
returns so) are dropped and counted; points at exactly (0, 0, 0) (some drivers' missing returns)
are dropped only when asked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lt3d.errors import InputError
from lt3d.jit import njit
from lt3d.mcap.decode import get, quat_wxyz, raw_bytes, xyz
from lt3d.typing import NDArrayF64, NDArrayI64

#: Foxglove PackedElementField numeric types.
FOXGLOVE_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}
_FOXGLOVE_NAMES = {"UINT8": 1, "INT8": 2, "UINT16": 3, "INT16": 4, "UINT32": 5, "INT32": 6,
                   "FLOAT32": 7, "FLOAT64": 8}
#: ROS sensor_msgs/PointField datatypes.
ROS_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_FIELDS = ("intensity", "i", "reflectivity")
RING_FIELDS = ("ring", "ring_id", "laser_id", "channel", "line")
#: float32 columns per point of a ``.pcd.bin`` file.
PCD_BIN_COLUMNS = 5
#: The fields of a cloud already in the ``.pcd.bin`` layout: (name, offset, numpy type).
_PCD_LAYOUT = [(n, 4 * i, "f4") for i, n in enumerate(("x", "y", "z", "intensity", "ring"))]


@dataclass
class Cloud:
    """One decoded cloud.

    Attributes:
        points: (N, 5) float32 ``x, y, z, intensity, ring`` in the cloud frame.
        dropped_nan: points dropped for a non-finite coordinate.
        dropped_origin: points dropped at (0, 0, 0) (only with ``drop_origin``).
        pose_wxyz: rotation of the cloud frame in ``frame_id`` (Foxglove ``pose``; identity).
        pose_xyz: translation of the cloud frame in ``frame_id``.
    """

    points: np.ndarray[Any, np.dtype[np.float32]]
    dropped_nan: int
    dropped_origin: int
    pose_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    pose_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _numeric_type(value: Any) -> int:
    if isinstance(value, str):
        return _FOXGLOVE_NAMES.get(value.upper(), 0)
    return int(value or 0)


def _dtype(fields: list[tuple[str, int, str]], stride: int, big_endian: bool, where: str,
           origin: str) -> np.dtype[Any]:
    order = ">" if big_endian else "<"
    names: list[str] = []
    formats: list[str] = []
    offsets: list[int] = []
    for name, offset, code in fields:
        size = np.dtype(code).itemsize
        if offset < 0 or offset + size > stride:
            raise InputError(
                f"point field {name!r} at offset {offset} ({size} bytes) does not fit in the "
                f"point stride of {stride} bytes", file=origin, record=where, field="fields")
        names.append(name)
        formats.append(order + code)
        offsets.append(offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})


def _pick(available: dict[str, tuple[int, str]], wanted: tuple[str, ...]) -> str | None:
    for n in wanted:
        if n in available:
            return n
    return None


def _to_pcd(records: np.ndarray[Any, Any], names: dict[str, str | None],
            drop_origin: bool) -> tuple[np.ndarray[Any, np.dtype[np.float32]], int, int]:
    n = len(records)
    out = np.zeros((n, PCD_BIN_COLUMNS), dtype=np.float32)
    for col, key in enumerate(("x", "y", "z", "intensity", "ring")):
        name = names[key]
        if name is not None:
            out[:, col] = records[name]
    finite = np.isfinite(out[:, :3]).all(axis=1)
    dropped_nan = int(n - np.count_nonzero(finite))
    keep = finite
    dropped_origin = 0
    if drop_origin:
        origin = (out[:, 0] == 0) & (out[:, 1] == 0) & (out[:, 2] == 0)
        dropped_origin = int(np.count_nonzero(origin & finite))
        keep = finite & ~origin
    if dropped_nan or dropped_origin:
        out = out[keep]
    return np.ascontiguousarray(out), dropped_nan, dropped_origin


def decode_cloud(msg: Any, schema: str, *, drop_origin: bool = False, origin: str = "",
                 where: str = "") -> Cloud:
    """The points of a ``foxglove.PointCloud`` or ``sensor_msgs/PointCloud2`` message.

    Args:
        msg: the decoded message.
        schema: its normalised schema name.
        drop_origin: also drop points at exactly (0, 0, 0).
        origin: the file (for errors).
        where: the channel and time (for errors).

    Raises:
        InputError: no x/y/z fields, a field outside the stride, an unknown numeric type, or
            data shorter than the layout says.
    """
    data = raw_bytes(get(msg, "data"))
    available: dict[str, tuple[int, str]] = {}
    if schema == "foxglove.PointCloud":
        stride = int(get(msg, "point_stride", default=0) or 0)
        types = FOXGLOVE_TYPES
        big = False
        for f in get(msg, "fields", default=[]) or []:
            code = types.get(_numeric_type(get(f, "type")))
            name = str(get(f, "name", default=""))
            if code is None:
                raise InputError(f"point field {name!r} has an unknown numeric type "
                                 f"{get(f, 'type')!r}", file=origin, record=where, field="fields")
            available.setdefault(name, (int(get(f, "offset", default=0) or 0), code))
        if stride <= 0:
            raise InputError(f"expected a positive point_stride, got {stride}", file=origin,
                             record=where, field="point_stride")
        rows, width, row_step = 1, len(data) // stride, len(data) // stride * stride
    else:
        stride = int(get(msg, "point_step", default=0) or 0)
        big = bool(get(msg, "is_bigendian", default=False))
        for f in get(msg, "fields", default=[]) or []:
            code = ROS_TYPES.get(int(get(f, "datatype", default=0) or 0))
            name = str(get(f, "name", default=""))
            if code is None:
                raise InputError(f"point field {name!r} has an unknown datatype "
                                 f"{get(f, 'datatype')!r}", file=origin, record=where,
                                 field="fields")
            available.setdefault(name, (int(get(f, "offset", default=0) or 0), code))
        rows = int(get(msg, "height", default=1) or 0)
        width = int(get(msg, "width", default=0) or 0)
        row_step = int(get(msg, "row_step", default=0) or 0) or width * stride
        if stride <= 0 and rows * width:
            raise InputError(f"expected a positive point_step, got {stride}", file=origin,
                             record=where, field="point_step")
        if row_step < width * stride:
            raise InputError(f"row_step {row_step} is shorter than width x point_step "
                             f"({width} x {stride})", file=origin, record=where, field="row_step")
        if len(data) < rows * row_step - (row_step - width * stride):
            raise InputError(f"expected {rows} rows of {row_step} bytes, got {len(data)} bytes "
                             "of data", file=origin, record=where, field="data")
    missing = [a for a in "xyz" if a not in available]
    if missing:
        raise InputError(f"expected point fields x, y and z, got {sorted(available)}",
                         file=origin, record=where, field="fields")
    names = {
        "x": "x", "y": "y", "z": "z",
        "intensity": _pick(available, INTENSITY_FIELDS),
        "ring": _pick(available, RING_FIELDS),
    }
    wanted = [(n, *available[n]) for n in dict.fromkeys(v for v in names.values() if v)]
    n_points = rows * width
    if not n_points:
        return Cloud(np.zeros((0, PCD_BIN_COLUMNS), dtype=np.float32), 0, 0)
    dt = _dtype(wanted, stride, big, where, origin)
    if not big and wanted == _PCD_LAYOUT and (rows == 1 or row_step == width * stride):
        # Already the .pcd.bin layout (lt3d's exports): the message's bytes are the file.
        flat = np.frombuffer(data, dtype="<f4", count=n_points * PCD_BIN_COLUMNS)
        view = flat.reshape(n_points, PCD_BIN_COLUMNS)
        finite = bool(np.isfinite(flat).all()) or bool(np.isfinite(view[:, :3]).all())
        if finite and not (drop_origin and bool(
                ((view[:, 0] == 0) & (view[:, 1] == 0) & (view[:, 2] == 0)).any())):
            return _with_pose(Cloud(view, 0, 0), msg, schema)
    buf = np.frombuffer(data, dtype=np.uint8)
    if rows == 1 or row_step == width * stride:
        records = np.frombuffer(data, dtype=dt, count=n_points)
    else:  # padded rows: one strided view over the rows, then the points of each row
        full = np.lib.stride_tricks.as_strided(
            buf, shape=(rows, width * stride), strides=(row_step, 1), writeable=False)
        records = np.ascontiguousarray(full).view(dt).reshape(-1)
    points, nan, at_origin = _to_pcd(records, names, drop_origin)
    return _with_pose(Cloud(points, nan, at_origin), msg, schema)


def _with_pose(cloud: Cloud, msg: Any, schema: str) -> Cloud:
    """A Foxglove cloud's own pose in its frame."""
    if schema == "foxglove.PointCloud":
        pose = get(msg, "pose")
        if pose is not None:
            cloud.pose_xyz = xyz(get(pose, "position"))
            cloud.pose_wxyz = quat_wxyz(get(pose, "orientation"))
    return cloud


def points_in_boxes(points_global: NDArrayF64, centres: NDArrayF64, rotations: NDArrayF64,
                    half_lwh: NDArrayF64) -> np.ndarray[Any, np.dtype[np.int64]]:
    """Points inside (or on the surface of) each box: ``all(|R^T (p - c)| <= half)``.

    The rule of the synthetic world's ``num_lidar_pts`` (``lt3d.synth.lidar``). The points are
    sorted by x once; each box tests only the slab of points within its bounding radius in x
    (a contiguous slice: two binary searches), in one compiled loop (:func:`_count_kernel`), no
    Python work per box or point.

    Args:
        points_global: (N, 3) points, global frame.
        centres: (A, 3) box centres, global frame.
        rotations: (A, 3, 3) box-to-global rotations.
        half_lwh: (A, 3) half sizes along the box axes (length, width, height).

    Returns:
        (A,) point counts.
    """
    if not len(points_global) or not len(centres):
        return np.zeros(len(centres), dtype=np.int64)
    order = np.argsort(points_global[:, 0], kind="stable")
    pts = np.ascontiguousarray(points_global[order], dtype=np.float64)
    centres = np.ascontiguousarray(centres, dtype=np.float64)
    half = np.ascontiguousarray(half_lwh, dtype=np.float64)
    radius = np.sqrt(np.sum(half * half, axis=1)) * (1 + 1e-9) + 1e-9
    lo = np.searchsorted(pts[:, 0], centres[:, 0] - radius, side="left").astype(np.int64)
    hi = np.searchsorted(pts[:, 0], centres[:, 0] + radius, side="right").astype(np.int64)
    out: np.ndarray[Any, np.dtype[np.int64]] = _count_kernel(
        pts, centres, np.ascontiguousarray(rotations, dtype=np.float64), half, radius, lo, hi)
    return out


@njit(cache=True, nogil=True)
def _count_kernel(pts: NDArrayF64, centres: NDArrayF64, rot: NDArrayF64, half: NDArrayF64,
                  radius: NDArrayF64, lo: NDArrayI64, hi: NDArrayI64) -> NDArrayI64:
    """Per box, the points of its slab ``lo:hi`` (sorted by x) within its half sizes.

    Per point: ``local_a = d_x R[0, a] + d_y R[1, a] + d_z R[2, a]`` (``d = p - c``), in that
    order, without fused multiply-adds (numba's default): the arithmetic of the numpy form.
    """
    n_box = centres.shape[0]
    counts = np.zeros(n_box, dtype=np.int64)
    for i in range(n_box):
        cx, cy, cz = centres[i, 0], centres[i, 1], centres[i, 2]
        r = radius[i]
        n = 0
        for j in range(lo[i], hi[i]):
            dy = pts[j, 1] - cy
            if abs(dy) > r:
                continue
            dx = pts[j, 0] - cx
            dz = pts[j, 2] - cz
            inside = True
            for a in range(3):
                local = dx * rot[i, 0, a] + dy * rot[i, 1, a] + dz * rot[i, 2, a]
                if not abs(local) <= half[i, a]:
                    inside = False
                    break
            if inside:
                n += 1
        counts[i] = n
    return counts
