"""``fuse``: run a fusion method on detection tables.

The late-fusion methods apply their per-sample rule (:mod:`lt3d.fusion.match`,
:mod:`lt3d.fusion.late_fusion`) to all samples at once: :func:`prepare_late` validates and codes
the inputs and matches the whole split (:func:`lt3d.fusion.batch.match_split`), and
:func:`fuse_late` applies the score rules to every matched pair (:func:`~lt3d.fusion.
late_fusion.fuse_pairs`); the results are those of the rule run sample by sample, bit for bit.

Inputs are the store's tables: LiDAR detections (``detections_3d``), camera 2D detections
(``detections_2d``, for the late-fusion methods), camera 3D detections (``detections_3d``, for
``mmf``) and the ``sensors`` rows of the cameras (``sample_token``, ``channel``, intrinsics, image
size and poses; other rows, such as LIDAR_TOP, are ignored). The output is a ``detections_3d``
table of the fused detections, in the LiDAR table's row order less the deleted ones (score gate,
MMF), each keeping the ``detection_index`` of its LiDAR detection; a ``provenance`` table
(:data:`PROVENANCE`, :mod:`lt3d.fusion.provenance`) with one row per output row; and the
``suppressed`` rows, the provenance of the deleted LiDAR detections. Where the score changed,
``logit`` is null; a relabelled detection takes the 2D class and a null ``attribute_name``.

``mmlf-3d`` (``match_mode = "center_3d"``) matches by BEV centre distance instead of IoU: the 2D
detections are inflated to 3D with each sample's key-frame LiDAR points (``points``;
:mod:`lt3d.fusion.inflate`), or given 3D centres (``det_centers``), and matched per camera by
:func:`lt3d.fusion.batch.match_split_center`; the score rules are the same.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError, SchemaError
from lt3d.fusion.batch import SplitMatch, match_split, match_split_center
from lt3d.fusion.cameras import camera_rows
from lt3d.fusion.inflate import camera_SE3_lidar, inflate_boxes
from lt3d.fusion.late_fusion import (
    NOT_PROJECTED,
    PASSTHROUGH,
    RELABELLED,
    SOURCES,
    SUPPRESSED,
    FusedRows,
    fuse_pairs,
)
from lt3d.fusion.match import camera_order
from lt3d.fusion.mmf import mmf_sample
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.fusion.points import LIDAR_CHANNEL
from lt3d.fusion.provenance import OUTCOME_OF_SOURCE, PROVENANCE
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch
from lt3d.geometry.se3 import poses_from_columns
from lt3d.io.parquet import conform
from lt3d.io.schemas import BOX_FIELDS
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

#: The LiDAR points of each sample, LiDAR sensor frame: sample token -> (N, 3) array, or a
#: callable taking a sample token (``center_3d`` matching, :func:`fuse`'s ``points``).
PointSource = Mapping[str, Any] | Callable[[str], Any]

_SENSOR_COLUMNS = (
    "sample_token",
    "channel",
    "camera_intrinsic",
    "width_px",
    "height_px",
    *(f"{p}_{a}" for p in ("ego", "sensor") for a in ("tx_m", "ty_m", "tz_m")),
    *(f"{p}_q{a}" for p in ("ego", "sensor") for a in "wxyz"),
)


class FusionResult(NamedTuple):
    """The output of :func:`fuse`.

    Attributes:
        detections: the fused detections (``detections_3d`` schema).
        provenance: one row per detection, same order (:data:`PROVENANCE`).
        suppressed: one row per LiDAR detection the method deleted (a score gate, MMF's
            filter), in the LiDAR table's order (:data:`PROVENANCE`, ``source`` and ``outcome``
            ``suppressed``): with ``provenance``, one row per LiDAR detection.
    """

    detections: pa.Table
    provenance: pa.Table
    suppressed: pa.Table = PROVENANCE.empty_table()


NDArrayStr = np.ndarray[Any, np.dtype[np.str_]]


def _strings(table: pa.Table, name: str) -> NDArrayStr:
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=np.str_)


def _floats(table: pa.Table, name: str) -> NDArrayF64:
    col = table.column(name)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)


def _nullable_floats(table: pa.Table, name: str, origin: str) -> NDArrayF64:
    """A nullable float column with null -> NaN; a NaN that is not null is refused."""
    col = table.column(name)
    values = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
    null = np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)
    bad = np.isnan(values) & ~null
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise InputError(
            "expected a number or null, got NaN",
            file=origin,
            record=str(table.column("sample_token")[i]),
            field=name,
        )
    return values


def _finite(table: pa.Table, names: tuple[str, ...], origin: str) -> None:
    for name in names:
        v = _floats(table, name)
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.nonzero(bad)[0][0])
            raise InputError(
                f"expected a finite number, got {v[i]}",
                file=origin,
                record=str(table.column("sample_token")[i]),
                field=name,
            )


def _conform(table: pa.Table, name: str, origin: str) -> pa.Table:
    try:
        return conform(table, name, origin=origin)
    except SchemaError as exc:
        raise InputError(str(exc), file=origin) from None


def _groups(keys: NDArrayStr) -> dict[str, NDArrayI64]:
    """Row indices of each key, ascending."""
    if keys.size == 0:
        return {}
    names, inverse = np.unique(keys, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    cuts = np.cumsum(np.bincount(inverse, minlength=names.size))[:-1]
    return {
        str(k): idx.astype(np.int64)
        for k, idx in zip(names, np.split(order, cuts), strict=True)
    }


def _check_scores_for_logits(
    scores: NDArrayF64, logits: NDArrayF64, table: pa.Table, origin: str
) -> None:
    bad = np.isnan(logits) & ((scores < 0) | (scores > 1))
    if bad.any():
        i = int(np.nonzero(bad)[0][0])
        raise InputError(
            f"expected a score in [0, 1] (its logit is needed; no logit given), got {scores[i]}",
            file=origin,
            record=str(table.column("sample_token")[i]),
            field="score",
        )


def _gate(scores: NDArrayF64, gate: str, threshold: float) -> NDArrayBool:
    if gate == "gt":
        return np.asarray(scores > threshold, dtype=bool)
    if gate == "ge":
        return np.asarray(scores >= threshold, dtype=bool)
    return np.ones(scores.shape, dtype=bool)


def _subset_batch(batch: CameraBatch, idx: NDArrayI64) -> CameraBatch:
    return CameraBatch(
        batch.intrinsics[idx],
        batch.cam_SE3_global_rotation[idx],
        batch.cam_SE3_global_translation[idx],
        batch.width_px[idx],
        batch.height_px[idx],
    )


def _boxes(table: pa.Table, origin: str) -> Boxes3D:
    _finite(table, BOX_FIELDS, origin)
    try:
        return Boxes3D.from_columns({f: _floats(table, f) for f in BOX_FIELDS})
    except ValueError as exc:
        raise InputError(str(exc), file=origin) from None


class _Out:
    """Per-LiDAR-row results, filled by the method."""

    def __init__(self, lidar: pa.Table) -> None:
        n = lidar.num_rows
        self.keep = np.zeros(n, dtype=bool)
        self.score = _floats(lidar, "score").copy()
        book, code = _encode(lidar.column("class_name"))
        self.book: NDArrayStr = book
        self.class_code: NDArrayI64 = code
        self.source = np.full(n, PASSTHROUGH, dtype=np.int64)
        #: The matched 2D detection of each row (a row of ``dets``), -1 if none.
        self.det_row = np.full(n, -1, dtype=np.int64)
        self.dets: pa.Table | None = None
        self.camera_index = np.full(n, -1, dtype=np.int64)
        self.iou = np.full(n, np.nan)
        self.center_dist = np.full(n, np.nan)


def _encode(column: pa.ChunkedArray | pa.Array) -> tuple[NDArrayStr, NDArrayI64]:
    """Sorted distinct strings of a string column and each row's index among them."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    enc = pc.dictionary_encode(arr.cast(pa.string()))
    values = np.asarray(enc.dictionary.to_numpy(zero_copy_only=False), dtype=np.str_)
    idx = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)
    if values.size == 0:
        return values, idx
    order = np.argsort(values, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return values[order], rank[idx]


def _recode(book: NDArrayStr, values: NDArrayStr, idx: NDArrayI64) -> NDArrayI64:
    """Codes in ``book`` (sorted, holding every value) of rows coded ``idx`` into ``values``."""
    if values.size == 0:
        return np.zeros(idx.shape, dtype=np.int64)
    return np.searchsorted(book, values).astype(np.int64)[idx]


class LateData(NamedTuple):
    """The validated inputs of a late fusion, coded, and their matches (:func:`prepare_late`).

    Attributes:
        book: sorted class code book (LiDAR and 2D classes, and ``""``).
        cls3: (N,) LiDAR class codes.
        s3: (N,) LiDAR scores.
        l3: (N,) LiDAR logits (NaN: none).
        keep: (N,) LiDAR rows passing the score gate.
        sample: (N,) sample code of each LiDAR row.
        c2d: the 2D detections passing their gate (the rows ``det`` indexes).
        cls2: (M,) their class codes.
        s2: (M,) their scores.
        l2: (M,) their logits (NaN: none).
        first_det: (N,) first row of ``c2d`` of the LiDAR row's sample, -1 if none.
        match: the matches; rows of the LiDAR table, rows of ``c2d``.
    """

    book: NDArrayStr
    cls3: NDArrayI64
    s3: NDArrayF64
    l3: NDArrayF64
    keep: NDArrayBool
    sample: NDArrayI64
    c2d: pa.Table
    cls2: NDArrayI64
    s2: NDArrayF64
    l2: NDArrayF64
    first_det: NDArrayI64
    match: SplitMatch


def _first_bad(
    dictionary: NDArrayStr, bad: NDArrayBool
) -> int:
    """The bad sample with the smallest token (the per-sample loop's first error)."""
    idx = np.nonzero(bad)[0]
    return int(idx[np.argmin(dictionary[idx])]) if idx.size > 1 else int(idx[0])


def prepare_late(
    lidar: pa.Table,
    camera_2d: pa.Table,
    sensors: pa.Table,
    params: FusionParams,
    points: PointSource | None = None,
    det_centers: NDArrayF64 | None = None,
) -> LateData:
    """Validate and code the inputs of a late fusion and match the whole split at once.

    The tables must conform to their schemas already. ``points`` and ``det_centers``: as
    :func:`fuse` (``center_3d`` matching only). Errors: as :func:`fuse`.
    """
    n = lidar.num_rows
    s3 = _floats(lidar, "score")
    l3 = _nullable_floats(lidar, "logit", "lidar")
    boxes = _boxes(lidar, "lidar")
    gate3 = _gate(s3, params.lidar_score_gate, params.lidar_score_threshold)

    _finite(camera_2d, ("score", "x1_px", "y1_px", "x2_px", "y2_px"), "camera_2d")
    s2_all = _floats(camera_2d, "score")
    l2_all = _nullable_floats(camera_2d, "logit", "camera_2d")
    if params.calibration == "temperature":
        _check_scores_for_logits(s3, l3, lidar, "lidar")
        _check_scores_for_logits(s2_all, l2_all, camera_2d, "camera_2d")
    keep2 = _gate(s2_all, params.camera_score_gate, params.camera_score_threshold)
    c2d = camera_2d.filter(pa.array(keep2))
    s2 = s2_all[keep2]
    l2 = l2_all[keep2]
    xyxy2 = np.column_stack(
        [_floats(c2d, f) for f in ("x1_px", "y1_px", "x2_px", "y2_px")]
    ).reshape(-1, 4)

    missing = [c for c in _SENSOR_COLUMNS if c not in sensors.column_names]
    if missing:
        raise InputError(
            f"expected the sensors columns {missing}", file="sensors", field=missing[0]
        )
    cams = camera_rows(sensors)  # every camera record checked: record and field on error
    try:
        batch = CameraBatch.from_columns(cams) if cams.num_rows else None
    except ValueError as exc:
        raise InputError(str(exc), file="sensors") from None

    # Samples: those of the LiDAR rows; the cameras and 2D detections of others are ignored.
    tok = lidar.column("sample_token").combine_chunks().cast(pa.string())
    enc = pc.dictionary_encode(tok)
    tokens = enc.dictionary
    sample = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)
    ns = len(tokens)
    active = np.bincount(sample[gate3], minlength=ns) > 0  # the samples the loop would fuse

    def sample_of(table: pa.Table) -> NDArrayI64:
        idx = pc.index_in(table.column("sample_token").cast(pa.string()), value_set=tokens)
        return np.asarray(idx.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)

    cam_s = sample_of(cams)
    det_s = sample_of(c2d)
    ch_book = np.unique(np.concatenate([_strings(cams, "channel"), _strings(c2d, "channel")]))
    ch_rank = np.empty(ch_book.size, dtype=np.int64)
    ch_rank[camera_order([str(c) for c in ch_book])] = np.arange(ch_book.size)
    cam_ch = ch_rank[np.searchsorted(ch_book, _strings(cams, "channel"))]
    det_ch = ch_rank[np.searchsorted(ch_book, _strings(c2d, "channel"))]
    act = np.append(active, False)  # index -1 (a sample without LiDAR rows): not active
    det_s = np.where(act[det_s], det_s, -1)
    sel = np.nonzero(act[cam_s])[0]
    sel = sel[np.lexsort((sel, cam_ch[sel], cam_s[sel]))]
    cs, cc = cam_s[sel], cam_ch[sel]
    nch = max(int(ch_book.size), 1)
    cam_key = cs * nch + cc
    dup = np.zeros(ns, dtype=bool)
    same = np.nonzero(cam_key[1:] == cam_key[:-1])[0]
    dup[cs[same]] = True
    det_rows = np.nonzero(det_s >= 0)[0]
    det_key = det_s[det_rows] * nch + det_ch[det_rows]
    pos = np.searchsorted(cam_key, det_key)
    found = pos < cam_key.size
    found[found] = cam_key[pos[found]] == det_key[found]
    unknown = np.zeros(ns, dtype=bool)
    unknown[det_s[det_rows[~found]]] = True
    if dup.any() or unknown.any():
        names = np.asarray(tokens.to_numpy(zero_copy_only=False), dtype=np.str_)
        bad = _first_bad(names, dup | unknown)
        record = str(names[bad])
        cam_names = _strings(cams, "channel")
        channels = [str(c) for c in cam_names[sel[cs == bad]]]
        if dup[bad]:
            raise InputError(
                f"expected one sensors row per camera, got channels {channels}",
                file="sensors",
                record=record,
                field="channel",
            )
        det_names = _strings(c2d, "channel")
        got = sorted({str(c) for c in det_names[det_s == bad]} - set(channels))
        raise InputError(
            f"expected 2D detections of the sample's cameras {channels}, got {got}",
            file="camera_2d",
            record=record,
            field="channel",
        )
    cam_start = np.searchsorted(cs, np.arange(ns), side="left").astype(np.int64)
    cam_count = np.searchsorted(cs, np.arange(ns), side="right").astype(np.int64) - cam_start
    det_image = np.full(c2d.num_rows, -1, dtype=np.int64)
    det_image[det_rows] = pos
    first_det = np.full(ns, -1, dtype=np.int64)
    with_det, first = np.unique(det_s[det_rows], return_index=True)
    first_det[with_det] = det_rows[first]

    book3, code3 = _encode(lidar.column("class_name"))
    book2, code2 = _encode(c2d.column("class_name"))
    book = np.unique(np.concatenate([book3, book2, np.array([""], dtype=np.str_)]))
    cls3 = _recode(book, book3, code3)
    cls2 = _recode(book, book2, code2)

    rows = np.nonzero(gate3)[0]
    sub_batch = _subset_batch(batch, sel) if batch is not None and sel.size else None
    if params.match_mode == "center_3d":
        if det_centers is not None:
            dc = np.asarray(det_centers, dtype=np.float64)
            if dc.shape != (camera_2d.num_rows, 3):
                raise InputError(f"expected det_centers of shape ({camera_2d.num_rows}, 3), got "
                                 f"{dc.shape}", file="camera_2d", field="det_centers")
            dc = dc[keep2][det_rows]
        else:
            dc = None
        names = np.asarray(tokens.to_numpy(zero_copy_only=False), dtype=np.str_)
        box_xy, det_xy = _center_inputs(
            boxes, sample, names, sensors, sub_batch, cs, det_s[det_rows], det_image[det_rows],
            xyxy2[det_rows], points, dc, params,
        )
        m = match_split_center(
            boxes.subset(rows), cls3[rows], sample[rows], box_xy[rows], sub_batch, cam_start,
            cam_count, det_image[det_rows], det_xy, cls2[det_rows], params,
        )
    else:
        m = match_split(
            boxes.subset(rows), cls3[rows], sample[rows], sub_batch, cam_start, cam_count,
            det_image[det_rows], xyxy2[det_rows], cls2[det_rows], params,
        )
    projected = np.zeros(n, dtype=bool)
    projected[rows] = m.projected
    match = SplitMatch(projected, rows[m.row], m.cam, det_rows[m.det], m.iou, m.n_cams)
    return LateData(book, cls3, s3, l3, gate3, sample, c2d, cls2, s2, l2, first_det[sample],
                    match)


def fuse_late(data: LateData, params: FusionParams, rows: NDArrayI64 | None = None) -> FusedRows:
    """The score rules on prepared inputs: all LiDAR rows, or ``rows`` (sorted) only.

    Rows failing the LiDAR gate get the rules' values too (the caller drops them).
    """
    m = data.match
    sel: slice | NDArrayI64
    pair: slice | NDArrayI64
    if rows is None:
        sel = slice(None)
        pair = slice(None)
        pair_box = m.row
    else:
        sel = rows
        lo = np.searchsorted(m.row, rows, side="left")
        hi = np.searchsorted(m.row, rows, side="right")
        cnt = hi - lo
        pair = np.repeat(lo - np.cumsum(cnt) + cnt, cnt) + np.arange(int(cnt.sum()))
        pair_box = np.repeat(np.arange(rows.size), cnt)
    return fuse_pairs(
        data.book, data.cls3[sel], data.s3[sel], data.l3[sel], m.projected[sel],
        data.first_det[sel], pair_box, m.cam[pair], m.det[pair], m.iou[pair], m.n_cams,
        data.cls2, data.s2, data.l2, params,
    )


def _late(
    lidar: pa.Table,
    camera_2d: pa.Table,
    sensors: pa.Table,
    params: FusionParams,
    out: _Out,
    points: PointSource | None = None,
    det_centers: NDArrayF64 | None = None,
) -> None:
    _fill_late(prepare_late(lidar, camera_2d, sensors, params, points, det_centers), params,
               out)


def _sample_points(points: PointSource, token: str) -> NDArrayF64:
    """One sample's (N, 3) points from a :data:`PointSource`, checked."""
    try:
        value = points(token) if callable(points) else points[token]
    except KeyError:
        raise InputError("expected the sample's LiDAR points, got none", file="points",
                         record=token) from None
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 3:
        raise InputError(f"expected points of shape (N, 3), got {a.shape}", file="points",
                         record=token)
    a = a[:, :3]
    if not np.isfinite(a).all():
        raise InputError("expected finite point coordinates, got NaN or inf", file="points",
                         record=token)
    return a


def _center_inputs(
    boxes: Boxes3D,
    sample: NDArrayI64,
    names: NDArrayStr,
    sensors: pa.Table,
    batch: CameraBatch | None,
    image_sample: NDArrayI64,
    det_sample: NDArrayI64,
    det_image: NDArrayI64,
    det_xyxy: NDArrayF64,
    points: PointSource | None,
    det_centers: NDArrayF64 | None,
    params: FusionParams,
) -> tuple[NDArrayF64, NDArrayF64]:
    """BEV centres (ego frame of the LIDAR_TOP key frame) of the boxes and the 2D detections.

    A detection's centre is ``det_centers`` (global frame) where given, else its inflated
    centre (:mod:`lt3d.fusion.inflate`; NaN where not inflated). Every sample with a detection
    needs its ``LIDAR_TOP`` sensors row (its poses) and, to inflate, its points.
    """
    ns = names.size
    need = np.unique(det_sample)
    lid = sensors.filter(pc.field("channel") == LIDAR_CHANNEL)
    lid_s = np.asarray(pc.index_in(lid.column("sample_token").cast(pa.string()),
                                   value_set=pa.array(names.tolist(), type=pa.string()))
                       .fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)
    count = np.bincount(lid_s[lid_s >= 0], minlength=ns)
    used = np.isin(lid_s, need)  # only the rows of samples with a detection are read
    lid, lid_s = lid.filter(pa.array(used)), lid_s[used]
    bad = need[count[need] != 1]
    if bad.size:
        b = _first_bad(names, np.isin(np.arange(ns), bad))
        got = "none" if count[b] == 0 else f"{count[b]}"
        raise InputError(f"expected one {LIDAR_CHANNEL} row for the sample (its key-frame poses"
                         f"{'' if det_centers is not None else ' and points'}), got {got}",
                         file="sensors", record=str(names[b]), field="channel")
    try:
        r_ge, t_ge = poses_from_columns(lid, "ego")  # global_SE3_ego(t_lidar)
        r_el, t_el = poses_from_columns(lid, "sensor")  # ego_SE3_lidar
    except ValueError as exc:
        raise InputError(str(exc), file="sensors", field="channel") from None
    # Per sample (identity where it has no LIDAR_TOP row: its boxes have no detection to meet).
    R_ge = np.tile(np.eye(3), (ns, 1, 1))
    T_ge = np.zeros((ns, 3))
    R_el = np.tile(np.eye(3), (ns, 1, 1))
    T_el = np.zeros((ns, 3))
    R_ge[lid_s], T_ge[lid_s] = r_ge, t_ge
    R_el[lid_s], T_el[lid_s] = r_el, t_el

    def to_ego(xyz: NDArrayF64, smp: NDArrayI64) -> NDArrayF64:
        r = R_ge[smp]
        return np.asarray(np.einsum("nji,nj->ni", r, xyz - T_ge[smp]), dtype=np.float64)

    box_xy = to_ego(boxes.center_m, sample)[:, :2]
    if det_sample.size == 0 or batch is None:
        return box_xy, np.zeros((0, 2))
    if det_centers is not None:
        return box_xy, to_ego(det_centers, det_sample)[:, :2]
    if points is None:
        raise InputError(f"method {params.name!r} ({params.match_mode} matching) needs the "
                         "samples' LiDAR points", field="points")
    clouds = [_sample_points(points, str(names[s])) for s in need.tolist()]
    point_start = np.zeros(need.size + 1, dtype=np.int64)
    point_start[1:] = np.cumsum([c.shape[0] for c in clouds])
    pts = np.concatenate(clouds) if clouds else np.zeros((0, 3))
    slot = np.zeros(ns, dtype=np.int64)
    slot[need] = np.arange(need.size)
    # global_SE3_lidar = global_SE3_ego(t_lidar) o ego_SE3_lidar, per image's sample.
    R_gl = R_ge @ R_el
    T_gl = np.einsum("nij,nj->ni", R_ge, T_el) + T_ge
    rot, shift = camera_SE3_lidar(batch.cam_SE3_global_rotation, batch.cam_SE3_global_translation,
                                  R_gl[image_sample], T_gl[image_sample])
    inf = inflate_boxes(pts, point_start, slot[image_sample], rot, shift, batch.intrinsics,
                        det_image, det_xyxy, near_m=params.near_m,
                        statistic=params.depth_statistic, min_points=params.min_points)
    r_cg = batch.cam_SE3_global_rotation[det_image]
    t_cg = batch.cam_SE3_global_translation[det_image]
    center_g = np.einsum("nji,nj->ni", r_cg, inf.center_cam - t_cg)
    return box_xy, to_ego(center_g, det_sample)[:, :2]


def _fill_late(data: LateData, params: FusionParams, out: _Out) -> None:
    f = fuse_late(data, params)
    rows = np.nonzero(data.keep)[0]
    out.keep[rows] = True
    out.score[rows] = f.score[rows]
    out.book = data.book
    out.class_code = np.where(data.keep, f.class_code, data.cls3)
    out.source[rows] = f.source[rows]
    out.det_row[rows] = f.det[rows]
    if params.match_mode == "center_3d":
        out.center_dist[rows] = f.iou[rows]
    else:
        out.iou[rows] = f.iou[rows]
    out.dets = data.c2d
    idx2 = np.asarray(data.c2d.column("detection_index").to_numpy(), dtype=np.int64)
    hit = rows[f.det[rows] >= 0]
    out.camera_index[hit] = idx2[f.det[hit]]


def fuse_prepared(lidar: pa.Table, data: LateData, params: FusionParams) -> FusionResult:
    """:func:`fuse` of a late-fusion method on inputs already prepared by :func:`prepare_late`.

    Args:
        lidar: the LiDAR table ``data`` was prepared from (conformed).
        data: the prepared inputs (their matching parameters must be those of ``params``).
        params: the fusion parameters.

    Returns:
        What :func:`fuse` returns for these inputs and parameters.
    """
    out = _Out(lidar)
    _fill_late(data, params, out)
    return _assemble(lidar, out, params)


def _mmf(lidar: pa.Table, camera_3d: pa.Table, params: FusionParams, out: _Out) -> None:
    _finite(lidar, ("tx_m", "ty_m", "tz_m"), "lidar")
    _finite(camera_3d, ("score", "tx_m", "ty_m", "tz_m"), "camera_3d")
    tokens = _strings(lidar, "sample_token")
    cls3 = _strings(lidar, "class_name")
    xyz = np.column_stack([_floats(lidar, f) for f in ("tx_m", "ty_m", "tz_m")])
    ctok = _strings(camera_3d, "sample_token")
    ccls = _strings(camera_3d, "class_name")
    cxyz = np.column_stack([_floats(camera_3d, f) for f in ("tx_m", "ty_m", "tz_m")])
    cidx = np.asarray(camera_3d.column("detection_index").to_numpy(), dtype=np.int64)
    cgroups = _groups(ctok)
    camera_row = np.full(lidar.num_rows, -1, dtype=np.int64)
    for sample, rows in _groups(tokens).items():
        crow = cgroups.get(sample, np.zeros(0, dtype=np.int64))
        keep, _, nearest = mmf_sample(xyz[rows], cls3[rows], cxyz[crow], ccls[crow], params)
        out.keep[rows] = keep
        near = nearest >= 0
        out.camera_index[rows[near]] = cidx[crow[nearest[near]]]
        camera_row[rows[near]] = crow[nearest[near]]
    # The distance MMF measured to each nearest camera-3D detection (its provenance).
    hit = np.nonzero(camera_row >= 0)[0]
    dims = 2 if params.mmf_distance == "bev" else 3
    diff = xyz[hit, :dims] - cxyz[camera_row[hit], :dims]
    out.center_dist[hit] = np.sqrt((diff**2).sum(axis=1))


def fuse(
    method: str,
    lidar: pa.Table,
    camera_2d: pa.Table | None = None,
    camera_3d: pa.Table | None = None,
    sensors: pa.Table | None = None,
    params: Mapping[str, Any] | None = None,
    *,
    points: PointSource | None = None,
    det_centers: NDArrayF64 | None = None,
) -> FusionResult:
    """Fuse LiDAR detections with camera detections by a named method (``presets/*.toml``).

    Args:
        method: ``mmlf``, ``mmlf-reference``, ``agreement-only`` (late fusion; need
            ``camera_2d`` and ``sensors``), ``mmf`` (needs ``camera_3d``) or ``lidar-only``.
        lidar: LiDAR detections, ``detections_3d`` schema, global frame.
        camera_2d: 2D detections, ``detections_2d`` schema.
        camera_3d: camera 3D detections, ``detections_3d`` schema, global frame.
        sensors: the ``sensors`` rows of the samples' cameras (and, for ``mmlf-3d``, their
            ``LIDAR_TOP`` rows: the key-frame poses of the points and of the BEV frame).
        params: overrides of the preset's parameters (:func:`~lt3d.fusion.params.resolve_params`).
        points: ``center_3d`` matching (``mmlf-3d``): each sample's key-frame LiDAR points,
            LiDAR sensor frame (:data:`PointSource`), read only for samples with a 2D
            detection; ignored by the other methods.
        det_centers: ``center_3d`` matching: (M, 3) global-frame 3D centres of the
            ``camera_2d`` rows, used instead of inflating them with ``points`` (e.g. the 2D
            boxes of a camera 3D detector, :func:`lt3d.fusion.camera3d.camera_3d_as_2d`).

    Returns:
        The fused detections and their provenance (module docstring). The provenance table's
        schema metadata holds the preset name, version, config hash and parameters.

    Raises:
        UnknownName: an unknown method.
        InputError: a missing input, a table not matching its schema, a NaN score, logit or box
            value, a 2D detection of a camera the sample has no sensors row for; for
            ``mmlf-3d``, a sample with 2D detections but no ``LIDAR_TOP`` row or no points.
    """
    p = resolve_params(method, params)
    lidar = _conform(lidar, "detections_3d", "lidar")
    _finite(lidar, ("score",), "lidar")
    out = _Out(lidar)
    if p.method == "identity":
        out.keep[:] = True
    elif p.method == "mmf":
        if camera_3d is None:
            raise InputError(f"method {method!r} needs camera_3d detections", field="camera_3d")
        _mmf(lidar, _conform(camera_3d, "detections_3d", "camera_3d"), p, out)
    else:
        if camera_2d is None:
            raise InputError(f"method {method!r} needs camera_2d detections", field="camera_2d")
        if sensors is None:
            raise InputError(f"method {method!r} needs the sensors table", field="sensors")
        _late(lidar, _conform(camera_2d, "detections_2d", "camera_2d"), sensors, p, out, points,
              det_centers)
    return _assemble(lidar, out, p)


def _take_strings(values: pa.Array | pa.ChunkedArray, idx: NDArrayI64) -> pa.Array:
    """``values[idx]`` as a string array, null where ``idx < 0``."""
    arr = values.combine_chunks() if isinstance(values, pa.ChunkedArray) else values
    return pc.take(arr.cast(pa.string()), pa.array(idx, type=pa.int64(), mask=idx < 0))


def _assemble(lidar: pa.Table, out: _Out, p: FusionParams) -> FusionResult:
    rows = np.nonzero(out.keep)[0]
    kept = lidar if rows.size == lidar.num_rows else lidar.take(pa.array(rows, type=pa.int64()))
    source = out.source[rows]
    changed = ~np.isin(source, [PASSTHROUGH, NOT_PROJECTED]) | (
        (source == NOT_PROJECTED) & (p.not_projected == "unmatched")
    )
    relabelled = source == RELABELLED
    logit = kept.column("logit").to_numpy(zero_copy_only=False).astype(np.float64)
    logit_mask = changed | np.isnan(logit)
    attr = kept.column("attribute_name").combine_chunks()
    attr_mask = np.asarray(attr.is_null().to_numpy(zero_copy_only=False), dtype=bool) | relabelled
    book = pa.array(out.book.tolist(), type=pa.string())
    det = kept
    for name, arr in (
        ("class_name", pc.take(book, pa.array(out.class_code[rows], type=pa.int64()))),
        ("score", pa.array(out.score[rows], type=pa.float64())),
        ("logit", pa.array(logit, type=pa.float64(), mask=logit_mask)),
        (
            "attribute_name",
            pc.if_else(pa.array(attr_mask), pa.nulls(len(attr), pa.string()),
                       attr.cast(pa.string())),
        ),
    ):
        det = det.set_column(det.schema.get_field_index(name), name, arr)
    det = conform(det, "detections_3d", origin="fusion output")
    ci = out.camera_index[rows]
    iou = out.iou[rows]
    dist = out.center_dist[rows]
    meta = {
        **{k.decode(): v.decode() for k, v in (PROVENANCE.metadata or {}).items()},
        "lt3d.fusion.preset": p.name,
        "lt3d.fusion.version": str(p.version),
        "lt3d.fusion.config_hash": p.config_hash(),
        "lt3d.fusion.params": json.dumps(p.as_dict(), sort_keys=True),
    }
    schema = PROVENANCE.with_metadata(meta)
    dr = out.det_row[rows]
    if out.dets is not None:
        channel = _take_strings(out.dets.column("channel"), dr)
        sdt = _take_strings(out.dets.column("sample_data_token"), dr)
    else:
        channel = pa.nulls(rows.size, pa.string())
        sdt = pa.nulls(rows.size, pa.string())
    prov = pa.table(
        {
            "sample_token": kept.column("sample_token"),
            "detection_index": kept.column("detection_index"),
            "lidar_detection_index": kept.column("detection_index"),
            "source": pc.take(_SOURCE_NAMES, pa.array(source, type=pa.int64())),
            "lidar_class_name": kept.column("class_name"),
            "lidar_score": kept.column("score"),
            "channel": channel,
            "sample_data_token": sdt,
            "camera_detection_index": pa.array(ci, type=pa.int32(), mask=ci < 0),
            "iou": pa.array(iou, type=pa.float64(), mask=np.isnan(iou)),
            "center_dist_m": pa.array(dist, type=pa.float64(), mask=np.isnan(dist)),
            "outcome": pc.take(_OUTCOME_NAMES, pa.array(source, type=pa.int64())),
        },
        schema=schema,
    )
    return FusionResult(det, prov, _suppressed(lidar, out.keep, schema))


#: Names of the provenance codes (:data:`~lt3d.fusion.late_fusion.SOURCES`) and their outcomes.
_SOURCE_NAMES = pa.array(SOURCES, type=pa.string())
_OUTCOME_NAMES = pa.array([OUTCOME_OF_SOURCE[s] for s in SOURCES], type=pa.string())


def _suppressed(lidar: pa.Table, keep: NDArrayBool, schema: pa.Schema) -> pa.Table:
    """The provenance of the LiDAR rows not kept (``suppressed``), in LiDAR row order."""
    gone = np.nonzero(~keep)[0]
    if gone.size == 0:
        return schema.empty_table()
    lost = lidar.select(["sample_token", "detection_index", "class_name", "score"]).take(
        pa.array(gone, type=pa.int64()))
    k = int(gone.size)
    name = SOURCES[SUPPRESSED]
    return pa.table(
        {
            "sample_token": lost.column("sample_token"),
            "detection_index": lost.column("detection_index"),
            "lidar_detection_index": lost.column("detection_index"),
            "source": pa.repeat(name, k),
            "lidar_class_name": lost.column("class_name"),
            "lidar_score": lost.column("score"),
            "channel": pa.nulls(k, pa.string()),
            "sample_data_token": pa.nulls(k, pa.string()),
            "camera_detection_index": pa.nulls(k, pa.int32()),
            "iou": pa.nulls(k, pa.float64()),
            "center_dist_m": pa.nulls(k, pa.float64()),
            "outcome": pa.repeat(OUTCOME_OF_SOURCE[name], k),
        },
        schema=schema,
    )
