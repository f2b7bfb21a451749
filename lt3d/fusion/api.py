"""``fuse``: run a fusion method on detection tables, one sample at a time.

Inputs are the store's tables: LiDAR detections (``detections_3d``), camera 2D detections
(``detections_2d``, for the late-fusion methods), camera 3D detections (``detections_3d``, for
``mmf``) and the ``sensors`` rows of the cameras (``sample_token``, ``channel``, intrinsics, image
size and poses; other rows, such as LIDAR_TOP, are ignored). The output is a ``detections_3d``
table of the fused detections, in the LiDAR table's row order less the deleted ones (score gate,
MMF), with ``detection_index`` renumbered per sample; and a ``provenance`` table
(:data:`PROVENANCE`) with one row per output row. Where the score changed, ``logit`` is null;
a relabelled detection takes the 2D class and a null ``attribute_name``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa

from lt3d.errors import InputError, SchemaError
from lt3d.fusion.late_fusion import (
    NOT_PROJECTED,
    PASSTHROUGH,
    RELABELLED,
    SOURCES,
    fuse_sample,
)
from lt3d.fusion.match import camera_order, match_sample
from lt3d.fusion.mmf import mmf_sample
from lt3d.fusion.params import FusionParams, resolve_params
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import CameraBatch
from lt3d.io.parquet import conform
from lt3d.io.schemas import BOX_FIELDS
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

PROVENANCE = pa.schema(
    [
        pa.field("sample_token", pa.string(), nullable=False),
        pa.field("detection_index", pa.int32(), nullable=False),
        pa.field("lidar_detection_index", pa.int32(), nullable=False),
        pa.field("source", pa.string(), nullable=False),
        pa.field("lidar_class_name", pa.string(), nullable=False),
        pa.field("lidar_score", pa.float64(), nullable=False),
        pa.field("channel", pa.string()),
        pa.field("sample_data_token", pa.string()),
        pa.field("camera_detection_index", pa.int32()),
        pa.field("iou", pa.float64()),
    ],
    metadata={"lt3d.table": "fusion_provenance", "lt3d.schema_version": "1"},
)
"""One row per fused detection: where it came from.

``source`` is one of ``fused`` (same-class match, fused score), ``relabelled`` (class mismatch:
the 2D class and score), ``unmatched_lidar`` (projected, matched nowhere: score times w),
``not_projected`` (in no camera) or ``passthrough`` (unchanged: ``lidar-only``, or ``mmf``).
``channel`` / ``sample_data_token`` / ``camera_detection_index`` name the matched 2D detection
(for ``mmf``: the nearest same-class camera-3D detection, ``camera_detection_index`` only), null
if none; ``iou`` is the match's IoU."""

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
    """

    detections: pa.Table
    provenance: pa.Table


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
    """Per-LiDAR-row results, filled sample by sample."""

    def __init__(self, lidar: pa.Table) -> None:
        n = lidar.num_rows
        self.keep = np.zeros(n, dtype=bool)
        self.score = _floats(lidar, "score").copy()
        self.class_name = _strings(lidar, "class_name").astype(object)
        self.source = np.full(n, PASSTHROUGH, dtype=np.int64)
        self.channel: list[str | None] = [None] * n
        self.sample_data_token: list[str | None] = [None] * n
        self.camera_index = np.full(n, -1, dtype=np.int64)
        self.iou = np.full(n, np.nan)


def _late(
    lidar: pa.Table,
    camera_2d: pa.Table,
    sensors: pa.Table,
    params: FusionParams,
    out: _Out,
) -> None:
    tokens = _strings(lidar, "sample_token")
    cls3 = _strings(lidar, "class_name")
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
    tok2 = _strings(c2d, "sample_token")
    ch2 = _strings(c2d, "channel")
    cls2 = _strings(c2d, "class_name")
    s2 = s2_all[keep2]
    l2 = l2_all[keep2]
    xyxy2 = np.column_stack([_floats(c2d, f) for f in ("x1_px", "y1_px", "x2_px", "y2_px")])
    idx2 = np.asarray(c2d.column("detection_index").to_numpy(), dtype=np.int64)
    sdt2 = _strings(c2d, "sample_data_token")

    missing = [c for c in _SENSOR_COLUMNS if c not in sensors.column_names]
    if missing:
        raise InputError(
            f"expected the sensors columns {missing}", file="sensors", field=missing[0]
        )
    cams = sensors.filter(sensors.column("camera_intrinsic").is_valid())
    try:
        batch = CameraBatch.from_columns(cams) if cams.num_rows else None
    except ValueError as exc:
        raise InputError(str(exc), file="sensors") from None
    cam_tok = _strings(cams, "sample_token")
    cam_ch = _strings(cams, "channel")
    det_row = np.full(lidar.num_rows, -1, dtype=np.int64)  # matched row of c2d per LiDAR row
    cam_groups = _groups(cam_tok)
    det_groups = _groups(tok2)

    for sample, rows_all in _groups(tokens).items():
        rows = rows_all[gate3[rows_all]]
        out.keep[rows] = True
        if rows.size == 0:
            continue
        crow = cam_groups.get(sample, np.zeros(0, dtype=np.int64))
        crow = crow[camera_order([str(c) for c in cam_ch[crow]])]
        channels = [str(c) for c in cam_ch[crow]]
        if len(set(channels)) != len(channels):
            raise InputError(
                f"expected one sensors row per camera, got channels {channels}",
                file="sensors",
                record=sample,
                field="channel",
            )
        drow = det_groups.get(sample, np.zeros(0, dtype=np.int64))
        slot = {c: i for i, c in enumerate(channels)}
        unknown = sorted({str(c) for c in ch2[drow]} - set(slot))
        if unknown:
            raise InputError(
                f"expected 2D detections of the sample's cameras {channels}, got {unknown}",
                file="camera_2d",
                record=sample,
                field="channel",
            )
        cam_of_det = np.array([slot[str(c)] for c in ch2[drow]], dtype=np.int64)
        batch_s = _subset_batch(batch, crow) if batch is not None and crow.size else None
        m = match_sample(
            boxes.subset(rows), cls3[rows], batch_s, cam_of_det, xyxy2[drow], cls2[drow], params
        )
        f = fuse_sample(
            m, cls3[rows], s3[rows], l3[rows], cls2[drow], s2[drow], l2[drow], params
        )
        out.score[rows] = f.score
        out.class_name[rows] = f.class_name
        out.source[rows] = f.source
        has = f.match >= 0
        det_row[rows[has]] = drow[f.match[has]]
        out.iou[rows] = f.iou
    # Names of the matched 2D detections and their images, for all samples at once.
    hit = np.nonzero(det_row >= 0)[0]
    d = det_row[hit]
    channel = np.full(lidar.num_rows, None, dtype=object)
    sdt = np.full(lidar.num_rows, None, dtype=object)
    channel[hit] = ch2[d]
    sdt[hit] = sdt2[d]
    out.channel = list(channel)
    out.sample_data_token = list(sdt)
    out.camera_index[hit] = idx2[d]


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
    for sample, rows in _groups(tokens).items():
        crow = cgroups.get(sample, np.zeros(0, dtype=np.int64))
        keep, _, nearest = mmf_sample(xyz[rows], cls3[rows], cxyz[crow], ccls[crow], params)
        out.keep[rows] = keep
        near = nearest >= 0
        out.camera_index[rows[near]] = cidx[crow[nearest[near]]]


def fuse(
    method: str,
    lidar: pa.Table,
    camera_2d: pa.Table | None = None,
    camera_3d: pa.Table | None = None,
    sensors: pa.Table | None = None,
    params: Mapping[str, Any] | None = None,
) -> FusionResult:
    """Fuse LiDAR detections with camera detections by a named method (``presets/*.toml``).

    Args:
        method: ``mmlf``, ``mmlf-reference``, ``agreement-only`` (late fusion; need
            ``camera_2d`` and ``sensors``), ``mmf`` (needs ``camera_3d``) or ``lidar-only``.
        lidar: LiDAR detections, ``detections_3d`` schema, global frame.
        camera_2d: 2D detections, ``detections_2d`` schema.
        camera_3d: camera 3D detections, ``detections_3d`` schema, global frame.
        sensors: the ``sensors`` rows of the samples' cameras.
        params: overrides of the preset's parameters (:func:`~lt3d.fusion.params.resolve_params`).

    Returns:
        The fused detections and their provenance (module docstring). The provenance table's
        schema metadata holds the preset name, version, config hash and parameters.

    Raises:
        UnknownName: an unknown method.
        InputError: a missing input, a table not matching its schema, a NaN score, logit or box
            value, a 2D detection of a camera the sample has no sensors row for.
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
        _late(lidar, _conform(camera_2d, "detections_2d", "camera_2d"), sensors, p, out)
    return _assemble(lidar, out, p)


def _assemble(lidar: pa.Table, out: _Out, p: FusionParams) -> FusionResult:
    rows = np.nonzero(out.keep)[0]
    kept = lidar.take(pa.array(rows, type=pa.int64()))
    tokens = _strings(kept, "sample_token")
    new_index = np.zeros(rows.size, dtype=np.int64)
    for idx in _groups(tokens).values():
        new_index[idx] = np.arange(idx.size)
    source = out.source[rows]
    changed = ~np.isin(source, [PASSTHROUGH, NOT_PROJECTED]) | (
        (source == NOT_PROJECTED) & (p.not_projected == "unmatched")
    )
    relabelled = source == RELABELLED
    logit = kept.column("logit").to_numpy(zero_copy_only=False).astype(np.float64)
    logit_mask = changed | np.isnan(logit)
    attr = kept.column("attribute_name").combine_chunks()
    attr_mask = np.asarray(attr.is_null().to_numpy(zero_copy_only=False), dtype=bool) | relabelled
    det = kept
    for name, arr in (
        ("detection_index", pa.array(new_index, type=pa.int32())),
        ("class_name", pa.array(list(out.class_name[rows]), type=pa.string())),
        ("score", pa.array(out.score[rows], type=pa.float64())),
        ("logit", pa.array(logit, type=pa.float64(), mask=logit_mask)),
        (
            "attribute_name",
            pa.array(attr.to_pylist(), type=pa.string(), mask=attr_mask),
        ),
    ):
        det = det.set_column(det.schema.get_field_index(name), name, arr)
    det = conform(det, "detections_3d", origin="fusion output")
    ci = out.camera_index[rows]
    iou = out.iou[rows]
    meta = {
        "lt3d.table": "fusion_provenance",
        "lt3d.schema_version": "1",
        "lt3d.fusion.preset": p.name,
        "lt3d.fusion.version": str(p.version),
        "lt3d.fusion.config_hash": p.config_hash(),
        "lt3d.fusion.params": json.dumps(p.as_dict(), sort_keys=True),
    }
    prov = pa.table(
        {
            "sample_token": kept.column("sample_token"),
            "detection_index": pa.array(new_index, type=pa.int32()),
            "lidar_detection_index": kept.column("detection_index"),
            "source": pa.array([SOURCES[s] for s in source], type=pa.string()),
            "lidar_class_name": kept.column("class_name"),
            "lidar_score": kept.column("score"),
            "channel": pa.array([out.channel[r] for r in rows], type=pa.string()),
            "sample_data_token": pa.array(
                [out.sample_data_token[r] for r in rows], type=pa.string()
            ),
            "camera_detection_index": pa.array(ci, type=pa.int32(), mask=ci < 0),
            "iou": pa.array(iou, type=pa.float64(), mask=np.isnan(iou)),
        },
        schema=PROVENANCE.with_metadata(meta),
    )
    return FusionResult(det, prov)
