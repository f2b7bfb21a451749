"""The region of interest (ROI) of an AV2 log's map, and which boxes lie in it, as av2 0.3.6 does.

av2 (``ArgoverseStaticMap.from_map_dir(..., build_raster=True)``, ``RoiMapLayer``,
``compute_objects_in_roi_mask``) builds the ROI of a log like this, and so does this module:

1. the drivable areas of the map's ``log_map_archive_*.json`` (exactly one such file), each a
   polygon of its ``area_boundary`` points (the first point repeated at the end);
2. the grid: 0.1 m cells; bounds ``floor(min x)``, ``floor(min y)``, ``ceil(max x)``,
   ``ceil(max y)`` over every vertex; ``H = int((ymax - ymin + 1) * 10)``,
   ``W = int((xmax - xmin + 1) * 10)``; city -> grid is the Sim(2) ``p_grid = 10 * (p_city -
   (xmin, ymin))``;
3. each polygon's vertices in grid coordinates rounded to integers (``np.round``) and filled,
   with its outline, into one 8-bit raster by Pillow's polygon fill (``ImageDraw.polygon(...,
   outline=1, fill=1)``: the rasteriser av2 calls, whose edge rules this module does not
   re-derive);
4. dilated by 5 m: a cell is in the ROI iff its exact L2 distance to the nearest drivable cell
   is <= 50 cells (OpenCV's ``distanceTransform(DIST_L2, DIST_MASK_PRECISE)`` of the complement,
   as av2; both libraries are lt3d dependencies);
5. a query point (city x, y) maps to ``10 * (p - (xmin, ymin))`` truncated toward zero
   (``astype(int64)``); outside the grid is outside the ROI;
6. a box is in the ROI iff **any** of its 8 vertices is: vertices ``(l, w, h) / 2 * (+-1, +-1,
   +-1)`` through the box pose (its quaternion normalised, as scipy does) and the sweep's ego
   pose ``city_SE3_egovehicle`` (the same 4x4 products as av2's ``SE3.compose``).

The raster of each fixture map is golden-tested against av2's own (``tests/golden/av2``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from lt3d.errors import InputError

#: Raster cell size (av2 ``ONLINE_RASTER_RESOLUTION_M``) and its inverse, the Sim(2) scale.
RESOLUTION_M = 0.1
SCALE = 1 / RESOLUTION_M
#: ROI dilation of the drivable area (av2 ``ROI_ISOCONTOUR_M``), metres and cells.
DILATION_M = 5.0
DILATION_CELLS = DILATION_M * SCALE

#: Unit cuboid vertices in av2's order (``Cuboid.vertices_m``).
_UNIT_VERTICES = np.array(
    [[+1, +1, +1], [+1, -1, +1], [+1, -1, -1], [+1, +1, -1],
     [-1, +1, +1], [-1, -1, +1], [-1, -1, -1], [-1, +1, -1]], dtype=np.float64)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
#: Boxes transformed at once (bounds the temporaries: ~100 MB).
_CHUNK = 1 << 17


@dataclass(frozen=True)
class RoiRaster:
    """A log's ROI raster: ``array[row, col]`` is 1 in the ROI; grid = SCALE * (city - origin)."""

    log_id: str
    array: npt.NDArray[np.uint8]
    origin: tuple[float, float]  # (xmin, ymin), integers in the city frame

    def contains(self, xy_city: FloatArray) -> BoolArray:
        """Whether each city-frame point ``(x, y)`` (N, 2) lies in the ROI."""
        t = np.array([-self.origin[0], -self.origin[1]], dtype=np.float64)
        grid = ((xy_city @ np.eye(2).T) + t) * SCALE  # av2's Sim2.transform_from
        ij = grid.astype(np.int64)
        h, w = self.array.shape
        ok = (ij[:, 1] >= 0) & (ij[:, 1] < h) & (ij[:, 0] >= 0) & (ij[:, 0] < w)
        out = np.zeros(len(ij), dtype=bool)
        out[ok] = self.array[ij[ok, 1], ij[ok, 0]] == 1
        return out


def map_json_path(map_dir: Path, log_id: str) -> Path:
    """The one ``log_map_archive_*.json`` of a log's map folder.

    Raises:
        InputError: the folder is missing or holds no (or several) such files.
    """
    if not map_dir.is_dir():
        raise InputError(
            f"expected the map folder of log {log_id} (ROI filtering is on; --no-roi turns it "
            "off), found none", file=str(map_dir), record=log_id, field="map")
    found = sorted(map_dir.glob("log_map_archive_*.json"))
    if len(found) != 1:
        raise InputError(
            f"expected exactly one log_map_archive_*.json in the map folder of log {log_id}, "
            f"found {len(found)}", file=str(map_dir), record=log_id, field="map")
    return found[0]


def _drivable_polygons(path: Path, log_id: str) -> list[FloatArray]:
    try:
        doc = json.loads(path.read_text())
        areas = doc["drivable_areas"]
        polys = []
        for da in areas.values():
            pts = np.array([[float(p["x"]), float(p["y"])] for p in da["area_boundary"]],
                           dtype=np.float64).reshape(-1, 2)
            polys.append(np.vstack([pts, pts[:1]]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(f"expected an AV2 vector map with drivable areas, got an unreadable "
                         f"one ({type(exc).__name__}: {exc})", file=str(path), record=log_id,
                         field="drivable_areas") from None
    if not polys or any(len(p) < 2 for p in polys):
        raise InputError("expected at least one drivable area with points", file=str(path),
                         record=log_id, field="drivable_areas")
    return polys


def build_roi_raster(map_dir: Path, log_id: str) -> RoiRaster:
    """The ROI raster of a log from its map folder (module docstring).

    Raises:
        InputError: the map folder or its vector map is missing or unreadable.
    """
    import cv2
    from PIL import Image, ImageDraw

    polys = _drivable_polygons(map_json_path(map_dir, log_id), log_id)
    xmin = math.floor(min(float(p[:, 0].min()) for p in polys))
    ymin = math.floor(min(float(p[:, 1].min()) for p in polys))
    xmax = math.ceil(max(float(p[:, 0].max()) for p in polys))
    ymax = math.ceil(max(float(p[:, 1].max()) for p in polys))
    h = int((ymax - ymin + 1) * SCALE)
    w = int((xmax - xmin + 1) * SCALE)
    t = np.array([-xmin, -ymin], dtype=np.float64)
    img = Image.new("L", size=(w, h), color=0)
    draw = ImageDraw.Draw(img)
    for p in polys:
        v = np.round(((p @ np.eye(2).T) + t) * SCALE).astype(np.int32)
        draw.polygon([(int(x), int(y)) for x, y in v.tolist()], outline=1, fill=1)
    drivable = np.asarray(img, dtype=np.uint8)
    dist = cv2.distanceTransform(np.ones_like(drivable) - drivable, distanceType=cv2.DIST_L2,
                                 maskSize=cv2.DIST_MASK_PRECISE)
    roi = np.less_equal(dist.astype(np.float32), DILATION_CELLS).astype(np.uint8)
    return RoiRaster(log_id=log_id, array=roi, origin=(float(xmin), float(ymin)))


def build_rasters(map_dirs: Mapping[str, Path]) -> dict[str, RoiRaster]:
    """:func:`build_roi_raster` of each log, on a thread per core (as av2 loads its maps).

    OpenCV's distance transform, the largest part, runs without the GIL. The rasters do not
    depend on one another; an error is raised for the first failing log in ``map_dirs`` order.
    """
    import os
    from concurrent.futures import ThreadPoolExecutor

    items = list(map_dirs.items())
    if len(items) <= 1:
        return {log: build_roi_raster(d, log) for log, d in items}
    with ThreadPoolExecutor(max_workers=min(len(items), os.cpu_count() or 1)) as pool:
        built = list(pool.map(lambda item: build_roi_raster(item[1], item[0]), items))
    return {r.log_id: r for r in built}


def quat_to_mat(q_wxyz: FloatArray) -> FloatArray:
    """(N, 4) scalar-first quaternions -> (N, 3, 3) rotations, as scipy computes them.

    scipy's ``Rotation.from_quat(xyzw).as_matrix()``: the quaternion divided by its norm, then
    the usual products (same operations, same order).
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0] = x2 - y2 - z2 + w2
    out[:, 1, 0] = 2 * (xy + zw)
    out[:, 2, 0] = 2 * (xz - yw)
    out[:, 0, 1] = 2 * (xy - zw)
    out[:, 1, 1] = -x2 + y2 - z2 + w2
    out[:, 2, 1] = 2 * (yz + xw)
    out[:, 0, 2] = 2 * (xz + yw)
    out[:, 1, 2] = 2 * (yz - xw)
    out[:, 2, 2] = -x2 - y2 + z2 + w2
    return out


@dataclass(frozen=True)
class LogPoses:
    """A log's ego poses ``city_SE3_egovehicle``: sorted timestamps and their 4x4 transforms."""

    log_id: str
    timestamps: npt.NDArray[np.int64]
    transforms: FloatArray  # (n, 4, 4)
    origin: str

    @classmethod
    def from_table(cls, log_id: str, table: pa.Table, origin: str) -> LogPoses:
        """From a pose table (timestamp_ns, qw, qx, qy, qz, tx_m, ty_m, tz_m)."""
        ts = table.column("timestamp_ns").to_numpy().astype(np.int64)
        q = np.column_stack([table.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")])
        xyz = np.column_stack([table.column(c).to_numpy() for c in ("tx_m", "ty_m", "tz_m")])
        order = np.argsort(ts, kind="stable")
        t = np.zeros((len(ts), 4, 4))
        t[:, :3, :3] = quat_to_mat(q[order].astype(np.float64))
        t[:, :3, 3] = xyz[order]
        t[:, 3, 3] = 1.0
        return cls(log_id, ts[order], t, origin)

    def index(self, timestamps: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """The rows of :attr:`transforms` of the poses at ``timestamps``.

        Raises:
            InputError: a timestamp without a pose (av2 raises ``KeyError``).
        """
        i = np.searchsorted(self.timestamps, timestamps)
        i = np.minimum(i, max(len(self.timestamps) - 1, 0))
        ok = (self.timestamps[i] == timestamps) if len(self.timestamps) else np.zeros(
            len(timestamps), bool)
        if not np.all(ok):
            bad = int(timestamps[np.flatnonzero(~ok)[0]])
            raise InputError(
                f"expected an ego pose of log {self.log_id} at timestamp_ns {bad} (ROI "
                "filtering needs the sweep's pose; av2 raises KeyError), found none",
                file=self.origin, record=f"{self.log_id}:{bad}", field="timestamp_ns")
        return i.astype(np.int64)


def box_vertices_city(geom: FloatArray, pose: FloatArray) -> FloatArray:
    """(N, 8, 3) city-frame vertices of ego-frame boxes ``geom`` (N, 10) at poses (N, 4, 4)."""
    n = len(geom)
    obj = np.zeros((n, 4, 4))
    obj[:, :3, :3] = quat_to_mat(geom[:, 6:10])
    obj[:, :3, 3] = geom[:, :3]
    obj[:, 3, 3] = 1.0
    city = np.matmul(pose, obj)
    verts_obj = (geom[:, None, 3:6] / 2.0) * _UNIT_VERTICES[None]
    rot_t = np.transpose(city[:, :3, :3], (0, 2, 1))
    out: FloatArray = np.matmul(verts_obj, rot_t) + city[:, None, :3, 3]
    return out


class Av2Roi:
    """The ROI rasters and ego poses of a set of logs; :meth:`mask` tests boxes against them."""

    def __init__(self, rasters: Mapping[str, RoiRaster], poses: Mapping[str, LogPoses]) -> None:
        self.rasters = dict(rasters)
        self.poses = dict(poses)

    @classmethod
    def from_dataset_dir(cls, root: Path, log_ids: Iterable[str]) -> Av2Roi:
        """From av2's ``dataset_dir``: ``<root>/<log_id>/{map/, city_SE3_egovehicle.feather}``.

        Raises:
            InputError: a log without its map or pose file.
        """
        from lt3d.io.av2.feather import POSES, read_feather

        logs = list(log_ids)
        poses = {}
        for log in logs:
            pose_path = root / log / "city_SE3_egovehicle.feather"
            if not pose_path.is_file():
                raise InputError(
                    f"expected the ego poses of log {log} (ROI filtering is on; --no-roi turns "
                    "it off), found none", file=str(pose_path), record=log, field="poses")
            poses[log] = LogPoses.from_table(log, read_feather(pose_path, POSES, "ego pose"),
                                             str(pose_path))
        return cls(build_rasters({log: root / log / "map" for log in logs}), poses)

    @classmethod
    def from_store(cls, av2_dir: Path, log_ids: Iterable[str]) -> Av2Roi:
        """From an ingested dataset's ``av2/`` folder (``city_SE3_egovehicle.parquet``, ``maps/``).

        Raises:
            InputError: the pose table is missing, or a log has no poses or no map.
        """
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        path = av2_dir / "city_SE3_egovehicle.parquet"
        if not path.is_file():
            raise InputError("expected the AV2 ego-pose table of the dataset (ROI filtering is "
                             "on; --no-roi turns it off), found none", file=str(path))
        table = pq.read_table(path)
        logs = list(log_ids)
        poses = {}
        for log in logs:
            rows = table.filter(pc.equal(table.column("log_id"), log))
            if rows.num_rows == 0:
                raise InputError(f"expected ego poses of log {log}, found none",
                                 file=str(path), record=log, field="log_id")
            poses[log] = LogPoses.from_table(log, rows, str(path))
        return cls(build_rasters({log: av2_dir / "maps" / log for log in logs}), poses)

    def mask(self, log_id: pa.Array | pa.ChunkedArray, timestamp_ns: npt.NDArray[np.int64],
             geom: FloatArray, origin: str, rows: npt.NDArray[np.int64] | None = None,
             need: BoolArray | None = None) -> BoolArray:
        """Whether each ego-frame box ``geom`` (N, 10) of its sweep lies in the ROI.

        ``rows`` (the boxes' row numbers in ``origin``) names the row of an error. With
        ``need``, only those boxes are tested (the others come back False), but every box's
        log and pose are still looked up (as av2 does: an unknown one is an error).

        Raises:
            InputError: a log without map and poses here (av2 raises ``KeyError``), or a sweep
                without an ego pose.
        """
        import pyarrow.compute as pc

        n = len(geom)
        out = np.zeros(n, dtype=bool)
        if n == 0:
            return out
        enc = pc.dictionary_encode(log_id)
        if isinstance(enc, pa.ChunkedArray):
            enc = enc.combine_chunks()
        codes = enc.indices.to_numpy(zero_copy_only=False)
        logs: list[Any] = enc.dictionary.to_pylist()
        for k, log in enumerate(logs):
            sel = np.flatnonzero(codes == k)
            if not len(sel):
                continue
            if log not in self.rasters:
                row = int(rows[sel[0]]) if rows is not None else int(sel[0])
                raise InputError(
                    f"expected a log_id with ground truth, map and poses (ROI filtering is on; "
                    f"av2 raises KeyError), got {log!r}", file=origin, record=f"row {row}",
                    field="log_id")
            pose_idx = self.poses[log].index(timestamp_ns[sel])
            if need is not None:
                keep = need[sel]
                sel, pose_idx = sel[keep], pose_idx[keep]
            for c in range(0, len(sel), _CHUNK):  # bounded temporaries
                part = sel[c:c + _CHUNK]
                pose = self.poses[log].transforms[pose_idx[c:c + _CHUNK]]
                verts = box_vertices_city(geom[part], pose)
                inside = self.rasters[log].contains(verts.reshape(-1, 3)[:, :2])
                out[part] = inside.reshape(-1, 8).any(axis=1)
        return out
