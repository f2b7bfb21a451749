"""Every Parquet table of lt3d, declared once as a versioned Arrow schema.

Conventions (shared spec style.md, conventions 1 and 2):

* Boxes use the av2 field order ``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx, qy, qz``
  and are always accessed by name. Box centres are the geometric centre of the box.
* Quaternions are scalar-first (w, x, y, z). Poses are named ``target_SE3_src``: the ``ego_*``
  columns of a sample or sensor record are ``global_SE3_ego`` (the ego pose in the global frame),
  the ``sensor_*`` columns are ``ego_SE3_sensor`` (the sensor's extrinsics).
* Units and frames are in the names (``_m``, ``_m_per_s``, ``_us``, ``_px``) and in each field's
  metadata (``unit``, ``frame``).
* Tokens are the dataset's own record tokens, as strings.

Tables are read and written only through :mod:`lt3d.io.parquet`, which validates against these
schemas. ``SCHEMA_VERSION`` is stored in every file's metadata; a file of another version is
refused.
"""

from __future__ import annotations

import pyarrow as pa

from lt3d.errors import UnknownName

SCHEMA_VERSION = 1

_STR = pa.string()
_F64 = pa.float64()
_I64 = pa.int64()
_I32 = pa.int32()


def _f(
    name: str,
    type_: pa.DataType,
    *,
    nullable: bool = False,
    unit: str | None = None,
    frame: str | None = None,
    doc: str = "",
) -> pa.Field:
    meta = {"doc": doc}
    if unit is not None:
        meta["unit"] = unit
    if frame is not None:
        meta["frame"] = frame
    return pa.field(name, type_, nullable=nullable, metadata=meta)


def _pose(prefix: str, frame: str, what: str) -> list[pa.Field]:
    return [
        _f(f"{prefix}_tx_m", _F64, unit="m", frame=frame, doc=f"{what}: translation x"),
        _f(f"{prefix}_ty_m", _F64, unit="m", frame=frame, doc=f"{what}: translation y"),
        _f(f"{prefix}_tz_m", _F64, unit="m", frame=frame, doc=f"{what}: translation z"),
        _f(f"{prefix}_qw", _F64, frame=frame, doc=f"{what}: rotation quaternion w"),
        _f(f"{prefix}_qx", _F64, frame=frame, doc=f"{what}: rotation quaternion x"),
        _f(f"{prefix}_qy", _F64, frame=frame, doc=f"{what}: rotation quaternion y"),
        _f(f"{prefix}_qz", _F64, frame=frame, doc=f"{what}: rotation quaternion z"),
    ]


def _box(frame: str, *, nullable: bool = False) -> list[pa.Field]:
    return [
        _f("tx_m", _F64, nullable=nullable, unit="m", frame=frame, doc="box centre x"),
        _f("ty_m", _F64, nullable=nullable, unit="m", frame=frame, doc="box centre y"),
        _f("tz_m", _F64, nullable=nullable, unit="m", frame=frame, doc="box centre z"),
        _f("length_m", _F64, nullable=nullable, unit="m", doc="extent along the box x axis"),
        _f("width_m", _F64, nullable=nullable, unit="m", doc="extent along the box y axis"),
        _f("height_m", _F64, nullable=nullable, unit="m", doc="extent along the box z axis"),
        _f("qw", _F64, nullable=nullable, frame=frame, doc="box rotation quaternion w"),
        _f("qx", _F64, nullable=nullable, frame=frame, doc="box rotation quaternion x"),
        _f("qy", _F64, nullable=nullable, frame=frame, doc="box rotation quaternion y"),
        _f("qz", _F64, nullable=nullable, frame=frame, doc="box rotation quaternion z"),
    ]


BOX_FIELDS = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")


def _schema(table: str, fields: list[pa.Field], doc: str) -> pa.Schema:
    return pa.schema(
        fields,
        metadata={
            "lt3d.table": table,
            "lt3d.schema_version": str(SCHEMA_VERSION),
            "lt3d.doc": doc,
        },
    )


SCENES = _schema(
    "scenes",
    [
        _f("scene_token", _STR),
        _f("scene_name", _STR),
        _f("description", _STR, nullable=True),
        _f("log_token", _STR),
        _f("location", _STR, nullable=True),
        _f("vehicle", _STR, nullable=True),
        _f("date_captured", _STR, nullable=True),
        _f("nbr_samples", _I32, doc="samples of the scene found in the sample table"),
        _f("first_sample_token", _STR, nullable=True),
        _f("last_sample_token", _STR, nullable=True),
        _f("split", _STR, nullable=True, doc="the split of this version (train/val/test/mini_*)"),
        _f("splits", pa.list_(_STR), doc="every named split the scene belongs to"),
    ],
    "one row per scene",
)

SAMPLES = _schema(
    "samples",
    [
        _f("sample_token", _STR),
        _f("scene_token", _STR),
        _f("scene_name", _STR),
        _f("sample_index", _I32, doc="position of the sample in its scene, 0-based, by time"),
        _f("timestamp_us", _I64, unit="us"),
        _f("split", _STR, nullable=True),
        _f("splits", pa.list_(_STR)),
        _f("prev", _STR, nullable=True),
        _f("next", _STR, nullable=True),
        _f("lidar_token", _STR, nullable=True, doc="key-frame LIDAR_TOP sample_data token"),
        *[
            pa.field(f.name, f.type, nullable=True, metadata=f.metadata)
            for f in _pose("ego", "global", "global_SE3_ego at the LIDAR_TOP key frame")
        ],
    ],
    "one row per key-frame sample, in the dataset's sample-table order",
)

_SENSOR_FIELDS = [
    _f("sample_data_token", _STR),
    _f("sample_token", _STR),
    _f("channel", _STR),
    _f("modality", _STR, nullable=True),
    _f("is_key_frame", pa.bool_()),
    _f("timestamp_us", _I64, unit="us"),
    _f("file_path", _STR, doc="relative to the dataset root"),
    _f("fileformat", _STR, nullable=True),
    _f("width_px", _I32, nullable=True, unit="px"),
    _f("height_px", _I32, nullable=True, unit="px"),
    *_pose("ego", "global", "global_SE3_ego at capture time"),
    *_pose("sensor", "ego", "ego_SE3_sensor (extrinsics)"),
    _f(
        "camera_intrinsic",
        pa.list_(_F64, 9),
        nullable=True,
        unit="px",
        doc="row-major 3x3 intrinsic matrix K (cameras only)",
    ),
    _f("prev", _STR, nullable=True),
    _f("next", _STR, nullable=True),
    _f("ego_pose_token", _STR),
    _f("calibrated_sensor_token", _STR),
]

SENSORS = _schema(
    "sensors", _SENSOR_FIELDS, "one row per key-frame sample_data record (sample x channel)"
)
SWEEPS = _schema("sweeps", _SENSOR_FIELDS, "one row per non-key-frame sample_data record")

ANNOTATIONS = _schema(
    "annotations",
    [
        _f("annotation_token", _STR),
        _f("sample_token", _STR),
        _f("scene_token", _STR),
        _f("instance_token", _STR),
        _f("table_index", _I64, doc="row of the record in sample_annotation (devkit list order)"),
        _f("raw_category", _STR),
        _f("class_nuscenes_lt3d", _STR, nullable=True, doc="class under nuscenes-lt3d"),
        _f("class_nuscenes_detection", _STR, nullable=True, doc="class under nuscenes-detection"),
        *_box("global"),
        _f(
            "vx_m_per_s",
            _F64,
            unit="m/s",
            frame="global",
            doc="velocity x as nuscenes-devkit box_velocity computes it; NaN where undefined",
        ),
        _f("vy_m_per_s", _F64, unit="m/s", frame="global", doc="velocity y; NaN where undefined"),
        _f("num_lidar_pts", _I32),
        _f("num_radar_pts", _I32),
        _f("visibility_token", _STR, nullable=True),
        _f("visibility_level", _STR, nullable=True, doc="v0-40 / v40-60 / v60-80 / v80-100"),
        _f("attribute_name", _STR, nullable=True, doc="the attribute if exactly one, else null"),
        _f("attribute_names", pa.list_(_STR)),
        _f("prev", _STR, nullable=True),
        _f("next", _STR, nullable=True),
    ],
    "one row per 3D box annotation, in sample_annotation table order",
)

DETECTIONS_3D = _schema(
    "detections_3d",
    [
        _f("sample_token", _STR),
        _f("scene_token", _STR, doc="scene of the sample (the cache's partition key)"),
        _f("detection_index", _I32, doc="position of the box in its sample's list"),
        _f("class_name", _STR, doc="a class of the dataset's taxonomy"),
        _f("score", _F64),
        *_box("global"),
        _f("vx_m_per_s", _F64, unit="m/s", frame="global", doc="NaN where not predicted"),
        _f("vy_m_per_s", _F64, unit="m/s", frame="global", doc="NaN where not predicted"),
        _f("attribute_name", _STR, nullable=True),
        _f("logit", _F64, nullable=True, doc="the detector's raw logit, where it has one"),
    ],
    "3D detections in the global frame",
)

DETECTIONS_2D = _schema(
    "detections_2d",
    [
        _f("sample_token", _STR),
        _f("scene_token", _STR, doc="scene of the sample (the cache's partition key)"),
        _f("sample_data_token", _STR, doc="the image: key-frame camera sample_data record"),
        _f("channel", _STR, doc="camera channel, e.g. CAM_FRONT"),
        _f("detection_index", _I32, doc="position of the box in its image's list"),
        _f("class_name", _STR, doc="a class of the dataset's taxonomy"),
        _f("score", _F64),
        _f("x1_px", _F64, unit="px", frame="image"),
        _f("y1_px", _F64, unit="px", frame="image"),
        _f("x2_px", _F64, unit="px", frame="image"),
        _f("y2_px", _F64, unit="px", frame="image"),
        _f("logit", _F64, nullable=True),
    ],
    "2D detections in image pixels",
)

#: Thresholds of the evaluation tables' per-threshold columns (suffix ``_<d>m``, "." -> "_").
EVAL_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def threshold_suffix(d: float) -> str:
    """Column suffix of a matching threshold: 0.5 -> ``0_5m``."""
    return f"{float(d)}".replace(".", "_") + "m"


EVAL_DETECTIONS = _schema(
    "eval_detections",
    [
        _f("row", _I64, doc="row number, referenced by eval_gt"),
        _f("sample_token", _STR),
        _f("detection_index", _I32, doc="position of the box in its sample's submitted list"),
        _f("class_name", _STR),
        _f("score", _F64),
        _f("ego_dist_m", _F64, unit="m", doc="BEV distance to the ego (LIDAR_TOP key frame)"),
        *[
            f
            for d in EVAL_THRESHOLDS
            for f in (
                _f(f"tp_{threshold_suffix(d)}", pa.bool_(), doc=f"TP at {d} m (LCA 0)"),
                _f(
                    f"gt_token_{threshold_suffix(d)}",
                    _STR,
                    nullable=True,
                    doc=f"matched GT annotation at {d} m (LCA 0)",
                ),
                _f(
                    f"lca1_{threshold_suffix(d)}",
                    _STR,
                    nullable=True,
                    doc=f"TP / ignored / FP at {d} m, LCA 1 (null if not evaluated)",
                ),
                _f(
                    f"lca2_{threshold_suffix(d)}",
                    _STR,
                    nullable=True,
                    doc=f"TP / ignored / FP at {d} m, LCA 2 (null if not evaluated)",
                ),
            )
        ],
        *[
            _f(m, _F64, nullable=True, doc=f"{m} of the match at the TP threshold (null if FP)")
            for m in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
        ],
    ],
    "one row per prediction kept by the evaluation filters",
)

EVAL_GT = _schema(
    "eval_gt",
    [
        _f("annotation_token", _STR),
        _f("sample_token", _STR),
        _f("class_name", _STR),
        _f("ego_dist_m", _F64, unit="m"),
        _f("visibility_level", _STR, nullable=True),
        _f("num_pts", _I64, doc="num_lidar_pts + num_radar_pts"),
        *[
            f
            for d in EVAL_THRESHOLDS
            for f in (
                _f(f"matched_{threshold_suffix(d)}", pa.bool_(), doc=f"matched at {d} m (LCA 0)"),
                _f(
                    f"pred_row_{threshold_suffix(d)}",
                    _I64,
                    nullable=True,
                    doc=f"eval_detections.row of the matching prediction at {d} m",
                ),
            )
        ],
    ],
    "one row per GT box kept by the evaluation filters",
)

METRICS_DETAILS = _schema(
    "metrics_details",
    [
        _f("class_name", _STR),
        _f("dist_th_m", _F64, unit="m"),
        _f("lca", _I32),
        *[
            _f(k, pa.list_(_F64, 101), doc="101-point curve over recall 0..1")
            for k in (
                "recall",
                "precision",
                "confidence",
                "trans_err",
                "vel_err",
                "scale_err",
                "orient_err",
                "attr_err",
            )
        ],
    ],
    "the 101-point curves per class, threshold and LCA level",
)

BREAKDOWN_CONFUSION = _schema(
    "breakdown_confusion",
    [
        _f("superclass", _STR),
        _f("gt_class", _STR),
        _f("pred_class", _STR),
        _f("count", _I64),
        _f("fraction", _F64, doc="count / matched predictions on GT of gt_class (NaN if none)"),
    ],
    "confusion within each superclass: predictions matched within 2 m to GT of the superclass",
)
BREAKDOWN_DISTANCE = _schema(
    "breakdown_distance",
    [
        _f("bin_lo_m", _F64, unit="m"),
        _f("bin_hi_m", _F64, unit="m"),
        _f("class_name", _STR),
        _f("num_gt", _I64),
        _f("ap", _F64, doc="mean AP over the thresholds, LCA 0, GT and predictions in the bin"),
    ],
    "AP per ego-distance bin",
)
BREAKDOWN_VISIBILITY = _schema(
    "breakdown_visibility",
    [
        _f("visibility_level", _STR),
        _f("class_name", _STR, doc="a class, or (all)"),
        _f("num_gt", _I64),
        _f("num_matched", _I64),
        _f("recall", _F64),
    ],
    "recall at the TP threshold per visibility level",
)
BREAKDOWN_SUPERCLASS = _schema(
    "breakdown_superclass",
    [
        _f("superclass", _STR),
        _f("num_gt", _I64),
        _f("num_matched", _I64),
        _f("recall", _F64),
    ],
    "recall at the TP threshold per superclass",
)

GT_2D = _schema(
    "gt_2d",
    [
        _f("sample_token", _STR, doc="the annotation's sample"),
        _f("sample_data_token", _STR, doc="the camera key frame (sensors.sample_data_token)"),
        _f("channel", _STR, doc="camera channel, e.g. CAM_FRONT"),
        _f("annotation_token", _STR, doc="the projected 3D annotation"),
        _f("instance_token", _STR, doc="the annotation's instance"),
        _f("class_name", _STR, doc="class under the taxonomy"),
        _f("x1_px", _F64, unit="px", frame="image", doc="left"),
        _f("y1_px", _F64, unit="px", frame="image", doc="top"),
        _f("x2_px", _F64, unit="px", frame="image", doc="right"),
        _f("y2_px", _F64, unit="px", frame="image", doc="bottom"),
        _f("depth_m", _F64, unit="m", frame="camera", doc="depth of the box centre"),
        _f("visibility_level", _STR, nullable=True, doc="v0-40 / v40-60 / v60-80 / v80-100"),
    ],
    "3D GT projected into the camera images: one row per annotation x image",
)

TABLES: dict[str, pa.Schema] = {
    s.metadata[b"lt3d.table"].decode(): s
    for s in (
        SCENES,
        SAMPLES,
        SENSORS,
        SWEEPS,
        ANNOTATIONS,
        DETECTIONS_3D,
        DETECTIONS_2D,
        EVAL_DETECTIONS,
        EVAL_GT,
        METRICS_DETAILS,
        BREAKDOWN_CONFUSION,
        BREAKDOWN_DISTANCE,
        BREAKDOWN_VISIBILITY,
        BREAKDOWN_SUPERCLASS,
        GT_2D,
    )
}


def schema_of(table: str) -> pa.Schema:
    """The declared schema of a table.

    Raises:
        UnknownName: no table of that name.
    """
    try:
        return TABLES[table]
    except KeyError:
        raise UnknownName(f"unknown table {table!r}; expected one of {sorted(TABLES)}") from None
