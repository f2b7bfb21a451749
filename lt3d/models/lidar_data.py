"""LiDAR frames for the learned detector: points and GT in the key frame's ego frame (numpy only).

A :class:`Frame` is one key-frame sample: its points ``(x, y, z, intensity, dt)`` in the ego
frame at the key frame (``dt``: seconds the point's sweep precedes the key frame, 0 for the key
frame's own sweep) and its GT boxes ``(x, y, z, l, w, h, yaw, vx, vy)`` in the same frame with
their fine-class codes. With ``sweeps > 1`` the ``sweeps - 1`` latest ``LIDAR_TOP`` sweeps before
the key frame (from the store's ``sweeps`` table; key frames of earlier samples also count, as
in nuScenes) are moved into the key frame's ego frame through each sweep's own ego pose and
extrinsics, and concatenated.

Point files are nuScenes ``.pcd.bin`` (float32 ``x, y, z, intensity, ring``, sensor frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.geometry.se3 import quat_to_rotmat, yaw_from_quat
from lt3d.io.store import Dataset
from lt3d.typing import NDArrayF32, NDArrayF64, NDArrayI64

LIDAR_CHANNEL = "LIDAR_TOP"
PCD_COLUMNS = 5
#: Box columns of :attr:`Frame.boxes`.
BOX_COLUMNS = ("x", "y", "z", "l", "w", "h", "yaw", "vx", "vy")


@dataclass(frozen=True)
class Frame:
    """One key-frame sample as the model sees it.

    Attributes:
        sample_token: the sample.
        scene_token: its scene.
        points: (N, 5) float32 ``x, y, z, intensity, dt``, key-frame ego frame.
        ego_rotation: (3, 3) ``global_R_ego`` at the key frame.
        ego_translation: (3,) ``global_t_ego`` at the key frame.
        boxes: (G, 9) GT ``x, y, z, l, w, h, yaw, vx, vy`` (ego frame; NaN velocity -> 0).
        labels: (G,) fine-class codes of the boxes (taxonomy order).
    """

    sample_token: str
    scene_token: str
    points: NDArrayF32
    ego_rotation: NDArrayF64
    ego_translation: NDArrayF64
    boxes: NDArrayF64
    labels: NDArrayI64


def read_pcd(path: Path, *, record: str) -> NDArrayF32:
    """The (N, 4) ``x, y, z, intensity`` of a ``.pcd.bin`` file (sensor frame).

    Raises:
        InputError: unreadable, not a whole number of points, non-finite, or empty (names
            the sample).
    """
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise InputError(f"cannot read the point cloud: {exc.strerror or exc}", file=str(path),
                         record=record, field="file_path") from None
    if raw.size % PCD_COLUMNS:
        raise InputError(f"expected {PCD_COLUMNS} float32 values per point, got {raw.size} "
                         "values", file=str(path), record=record, field="file_path")
    pts = raw.reshape(-1, PCD_COLUMNS)[:, :4]
    if not np.isfinite(pts[:, :3]).all():
        raise InputError("expected finite point coordinates, got NaN or inf", file=str(path),
                         record=record, field="file_path")
    return np.ascontiguousarray(pts, dtype=np.float32)


def _poses(rows: pa.Table, prefix: str) -> tuple[NDArrayF64, NDArrayF64]:
    t = np.column_stack([rows.column(f"{prefix}_t{a}_m").to_numpy() for a in "xyz"])
    q = np.column_stack([rows.column(f"{prefix}_q{a}").to_numpy() for a in "wxyz"])
    return quat_to_rotmat(q).reshape(-1, 3, 3), t.astype(np.float64).reshape(-1, 3)


def _lidar_rows(dataset: Dataset, samples: pa.Table, sweeps: int) -> pa.Table:
    """Key-frame (and, for ``sweeps > 1``, sweep) LIDAR_TOP rows with their scene tokens."""
    cols = ["sample_token", "is_key_frame", "timestamp_us", "file_path", "ego_tx_m", "ego_ty_m",
            "ego_tz_m", "ego_qw", "ego_qx", "ego_qy", "ego_qz", "sensor_tx_m", "sensor_ty_m",
            "sensor_tz_m", "sensor_qw", "sensor_qx", "sensor_qy", "sensor_qz"]
    tables = [dataset.read("sensors", ["channel", *cols])]
    if sweeps > 1:
        tables.append(dataset.read("sweeps", ["channel", *cols]))
    rows = pa.concat_tables([t.filter(pc.field("channel") == LIDAR_CHANNEL).select(cols)
                             for t in tables])
    scene = pc.take(samples.column("scene_token"),
                    pc.index_in(rows.column("sample_token"), value_set=samples.column(
                        "sample_token")))
    return rows.append_column("scene_token", scene)


def split_samples(dataset: Dataset, split: str) -> pa.Table:
    """The samples of ``split`` (by scene, then time).

    Raises:
        InputError: no sample belongs to the split.
    """
    samples = dataset.read("samples")
    col = samples.column("splits").combine_chunks()
    flat = pc.list_flatten(col)
    parent = pc.list_parent_indices(col).to_numpy()
    hit = np.asarray(pc.equal(flat, split).fill_null(False).to_numpy(zero_copy_only=False))
    keep = np.zeros(samples.num_rows, dtype=bool)
    keep[parent[hit]] = True
    out = samples.filter(pa.array(keep)).sort_by([("scene_token", "ascending"),
                                                  ("sample_index", "ascending")])
    if out.num_rows == 0:
        raise InputError(f"no sample in split {split!r}", file=f"dataset {dataset.name}",
                         field="split")
    return out


def load_frames(dataset: Dataset, samples: pa.Table, *, sweeps: int = 1,
                taxonomy_classes: tuple[str, ...] = (), with_gt: bool = True,
                class_column: str = "class_nuscenes_lt3d") -> list[Frame]:
    """Read the frames of ``samples`` (rows of the ``samples`` table).

    Args:
        dataset: the dataset.
        samples: the samples to read.
        sweeps: sweeps per frame (1: the key frame's only).
        taxonomy_classes: the classes (their codes are the positions); GT of other classes
            (or none) is left out.
        with_gt: read the GT boxes.
        class_column: the annotations column with the class names.

    Raises:
        InputError: a sample without a LIDAR_TOP record, an unreadable or empty point cloud.
    """
    rows = _lidar_rows(dataset, samples, sweeps)
    gt = _gt_by_sample(dataset, samples, taxonomy_classes, class_column) if with_gt else {}
    return frames_from_rows(dataset.dataroot, rows, samples, sweeps=sweeps, gt=gt)


def frames_from_rows(root: Path, rows: pa.Table, samples: pa.Table, *, sweeps: int = 1,
                     gt: dict[str, tuple[NDArrayF64, NDArrayI64]] | None = None
                     ) -> list[Frame]:
    """Frames of ``samples`` from their LIDAR_TOP rows (``sensors``/``sweeps`` columns).

    Args:
        root: the dataset root (``file_path`` is relative to it).
        rows: LIDAR_TOP rows with ``scene_token``; key frames have ``is_key_frame``.
        samples: the samples (``sample_token``, ``scene_token``).
        sweeps: sweeps per frame.
        gt: sample token -> global GT boxes and labels (moved to each frame's ego frame).

    Raises:
        InputError: a sample without a LIDAR_TOP record, an unreadable or empty point cloud.
    """
    gt = gt or {}
    rows = rows.filter(pc.field("channel") == LIDAR_CHANNEL) if "channel" in \
        rows.column_names else rows
    tok = rows.column("sample_token").to_pylist()
    ts = rows.column("timestamp_us").to_numpy()
    is_key = np.asarray(rows.column("is_key_frame").to_numpy(zero_copy_only=False), dtype=bool)
    key_of = {t: i for i, t in enumerate(tok) if is_key[i]}
    paths = rows.column("file_path").to_pylist()
    erot, etr = _poses(rows, "ego")
    srot, strn = _poses(rows, "sensor")
    scene_rows = np.array([str(x) for x in rows.column("scene_token").to_pylist()], dtype=object)
    by_scene: dict[str, NDArrayI64] = {}
    if sweeps > 1 and len(tok):
        order = np.lexsort((ts, scene_rows.astype(str)))
        sc_sorted = scene_rows[order]
        for sc in dict.fromkeys(sc_sorted.tolist()):
            by_scene[str(sc)] = order[sc_sorted == sc]
    frames = []
    stoks = samples.column("sample_token").to_pylist()
    sscene = samples.column("scene_token").to_pylist()
    for s, scene in zip(stoks, sscene, strict=True):
        if s not in key_of:
            raise InputError(f"expected a {LIDAR_CHANNEL} record for the sample (its point "
                             "cloud)", file="sensors", record=s, field="channel")
        k = key_of[s]
        use = [k]
        if sweeps > 1:
            cand = by_scene.get(str(scene), np.zeros(0, np.int64))
            earlier = cand[ts[cand] < ts[k]]
            use += [int(i) for i in earlier[::-1][: sweeps - 1]]
        parts = []
        for i in use:
            p = read_pcd(root / str(paths[i]), record=s)
            xyz = p[:, :3].astype(np.float64) @ srot[i].T + strn[i]   # sensor -> sweep ego
            if i != k:  # sweep ego -> global -> key-frame ego
                xyz = (xyz @ erot[i].T + etr[i] - etr[k]) @ erot[k]
            dt = np.full((len(p), 1), (ts[k] - ts[i]) * 1e-6)
            parts.append(np.hstack([xyz, p[:, 3:4], dt]).astype(np.float32))
        points = np.concatenate(parts)
        if len(points) == 0:
            raise InputError("empty point cloud (0 points): nothing to detect from",
                             file=str(root / str(paths[k])), record=s, field="file_path")
        boxes, labels = gt.get(s, (np.zeros((0, 9)), np.zeros(0, np.int64)))
        if len(boxes):
            boxes = _to_ego(boxes, erot[k], etr[k])
        frames.append(Frame(s, str(scene), points, erot[k], etr[k], boxes, labels))
    return frames


def _gt_by_sample(dataset: Dataset, samples: pa.Table, classes: tuple[str, ...],
                  column: str) -> dict[str, tuple[NDArrayF64, NDArrayI64]]:
    ann = dataset.read("annotations")
    ann = ann.filter(pc.is_in(ann.column("sample_token"), value_set=samples.column(
        "sample_token")))
    names = ann.column(column)
    code = pc.index_in(names, value_set=pa.array(list(classes), pa.string()))
    ann = ann.append_column("_code", code).filter(pc.is_valid(code))
    if ann.num_rows == 0:
        return {}
    c = np.column_stack([ann.column(k).to_numpy() for k in
                         ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m")])
    yaw = yaw_from_quat(np.column_stack([ann.column(f"q{a}").to_numpy() for a in "wxyz"]))
    vel = np.nan_to_num(np.column_stack([
        np.asarray(ann.column(k).to_numpy(zero_copy_only=False), dtype=np.float64)
        for k in ("vx_m_per_s", "vy_m_per_s")]))
    boxes = np.column_stack([c, yaw, vel]).astype(np.float64)
    labels = ann.column("_code").to_numpy().astype(np.int64)
    tok = np.array(ann.column("sample_token").to_pylist(), dtype=object)
    order = np.argsort(tok.astype(str), kind="stable")
    tok_s = tok[order]
    out = {}
    starts = np.flatnonzero(np.r_[True, tok_s[1:] != tok_s[:-1]])
    ends = np.r_[starts[1:], len(tok_s)]
    for a, b in zip(starts, ends, strict=True):
        idx = order[a:b]
        out[str(tok_s[a])] = (boxes[idx], labels[idx])
    return out


def _to_ego(boxes: NDArrayF64, rot: NDArrayF64, tr: NDArrayF64) -> NDArrayF64:
    """Global boxes -> the ego frame of (``rot``, ``tr``) (yaw about z)."""
    out = boxes.copy()
    out[:, :3] = (boxes[:, :3] - tr) @ rot
    ego_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    out[:, 6] = boxes[:, 6] - ego_yaw
    v = np.column_stack([boxes[:, 7:9], np.zeros(len(boxes))]) @ rot
    out[:, 7:9] = v[:, :2]
    return out


def to_global(boxes: NDArrayF64, rot: NDArrayF64, tr: NDArrayF64) -> NDArrayF64:
    """Ego-frame boxes (``x .. vy``) -> global, the inverse of the reading's transform."""
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ rot.T + tr
    out[:, 6] = boxes[:, 6] + float(np.arctan2(rot[1, 0], rot[0, 0]))
    v = np.column_stack([boxes[:, 7:9], np.zeros(len(boxes))]) @ rot.T
    out[:, 7:9] = v[:, :2]
    return out
