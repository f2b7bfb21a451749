"""Fusion provenance: where each fused detection came from, as a table of its own.

:data:`PROVENANCE` is the schema of :attr:`lt3d.fusion.api.FusionResult.provenance` (one row per
fused detection) and of :attr:`~lt3d.fusion.api.FusionResult.provenance_all` (one row per LiDAR
input detection, the deleted ones included), which a fused cache entry stores beside each scene's
detections (``scene=<token>/provenance.parquet``, :data:`SIDE_TABLES`). Rows are keyed by
``(sample_token, detection_index)``, the LiDAR detection's: a fused detection keeps the
``detection_index`` of its LiDAR input.

``source`` (:data:`lt3d.fusion.late_fusion.SOURCES`) says what fusion did with the LiDAR
detection, ``outcome`` the same in four words and a fifth (:data:`OUTCOME_OF_SOURCE`):

==================  ============  =====================================================
``source``          ``outcome``   meaning
==================  ============  =====================================================
``fused``           fused         same-class match, fused score
``relabelled``      relabelled    class mismatch: the 2D class and score
``unmatched_lidar`` unmatched     projected, matched in no camera: score times w
``not_projected``   unmatched     in no camera (score kept, or times w)
``passthrough``     passthrough   unchanged (``lidar-only``; ``mmf``: kept)
``suppressed``      suppressed    deleted: a score gate, or MMF's filter (no fused row)
==================  ============  =====================================================

The registration puts the schema in :data:`lt3d.io.schemas.TABLES` (under ``fusion_provenance``)
so that the store reads and writes it through :mod:`lt3d.io.parquet` like every other table.
"""

from __future__ import annotations

import pyarrow as pa

from lt3d.io import schemas

TABLE = "fusion_provenance"
"""The table name of the provenance schema (``lt3d.table`` metadata)."""

#: The side tables of a fused cache entry: file stem -> table (``scene=<token>/<stem>.parquet``).
SIDE_TABLES = {"provenance": TABLE}

#: ``source`` -> ``outcome`` (module docstring).
OUTCOME_OF_SOURCE = {
    "fused": "fused",
    "relabelled": "relabelled",
    "unmatched_lidar": "unmatched",
    "not_projected": "unmatched",
    "passthrough": "passthrough",
    "suppressed": "suppressed",
}
OUTCOMES = ("fused", "relabelled", "unmatched", "passthrough", "suppressed")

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
        pa.field("center_dist_m", pa.float64()),
        pa.field("outcome", pa.string(), nullable=False),
    ],
    metadata={"lt3d.table": TABLE, "lt3d.schema_version": str(schemas.SCHEMA_VERSION)},
)
"""One row per detection: where it came from.

``detection_index`` is the LiDAR detection's (and so the fused detection's);
``lidar_detection_index`` repeats it (it was another number when fused detections were
renumbered). ``source`` and ``outcome``: the module docstring. ``channel``,
``sample_data_token`` and ``camera_detection_index`` name the matched 2D detection (for
``mmf``: the nearest same-class camera-3D detection within the radius,
``camera_detection_index`` only), null if none; ``iou`` is the match's IoU (image-plane
matching), ``center_dist_m`` its centre distance in metres (BEV for ``center_3d`` matching,
``mmlf-3d``; for ``mmf``, the distance ``mmf_distance`` names); each null where not applicable.
``center_dist_m`` and ``outcome`` were added after ``iou`` (readers of the earlier columns are
unaffected)."""

schemas.TABLES.setdefault(TABLE, PROVENANCE)
