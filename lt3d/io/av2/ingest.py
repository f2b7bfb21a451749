"""Ingest the Argoverse 2 sensor dataset (``lt3d ingest av2 ROOT --split S``) into the store.

**Source layout** (one folder per log under ``ROOT/<split>/``)::

    <log_id>/annotations.feather              the 3D boxes (ego frame of their sweep)
    <log_id>/city_SE3_egovehicle.feather      ego poses in the city frame (every sensor time)
    <log_id>/calibration/egovehicle_SE3_sensor.feather, calibration/intrinsics.feather
    <log_id>/sensors/lidar/<timestamp_ns>.feather          the LiDAR sweeps (ego frame)
    <log_id>/sensors/cameras/<camera>/<timestamp_ns>.jpg   the ring and stereo camera frames
    <log_id>/map/                                          the log's map files

**Tables** (the nuScenes-shaped tables every stage reads, :mod:`lt3d.io.schemas`):

* ``scenes``: one row per log; ``scene_token`` = ``scene_name`` = ``log_token`` = the log id,
  ``location`` the city of the map archive's name (``..____PIT_city_47896.json`` -> ``PIT``),
  ``split`` the log's split folder, ``splits`` ``[split]`` (``--split`` may be repeated: one
  dataset then holds several splits' logs, ``train`` first).
* ``samples``: one per annotated LiDAR sweep (the distinct ``timestamp_ns`` of
  ``annotations.feather``; a log without annotations, as in the test split: one per LiDAR
  sweep file), in time order; ``sample_token`` by :func:`sample_token`; ``timestamp_us`` the
  sweep's time rounded to the microsecond; the ego pose is the pose table's row **at exactly
  the sweep's timestamp** (AV2 writes a pose at every sensor time; a sweep without one is
  refused, as av2 itself looks poses up by exact timestamp).
* ``sensors``: per sample, the LiDAR row (channel ``LIDAR_TOP``, the channel every lt3d stage
  reads the key-frame LiDAR from; ``file_path`` ``<split>/<log>/sensors/lidar/<ns>.feather``
  relative to ``ROOT``, the manifest's ``dataroot``; fileformat ``feather``; its points are in
  the ego frame, so ``ego_SE3_sensor`` is the identity), then one row per calibrated camera (the
  order of ``intrinsics.feather``, channel = the AV2 camera name, e.g. ``ring_front_center``)
  with the camera frame nearest in time to the sweep (a tie: the earlier; none farther than
  :data:`CAMERA_TOLERANCE_NS`), ``global_SE3_ego`` at the frame's own timestamp: the pose row of
  that timestamp when there is one (AV2 has one for every image), else interpolated between
  the two poses around it (translation linear, rotation slerp; counted in the warnings
  ``camera_poses_interpolated``), ``ego_SE3_sensor`` from ``egovehicle_SE3_sensor.feather``,
  ``camera_intrinsic`` ``[fx, 0, cx, 0, fy, cy, 0, 0, 1]``, width / height from
  ``intrinsics.feather`` (the distortion ``k1..k3`` is in the side table). Tokens:
  ``sample_data_token`` = ``<sample_token>:<channel>``, ``ego_pose_token`` =
  ``<log>:pose:<frame ns>``, ``calibrated_sensor_token`` = ``<log>:calibration:<channel>``;
  ``prev`` / ``next`` chain a channel's rows of the log. ``sweeps`` is empty.
* ``annotations``: one per box of ``annotations.feather``, in (log, file row) order;
  ``annotation_token`` = ``<sample_token>:<track_uuid>``, ``instance_token`` = the
  ``track_uuid``, ``table_index`` = the row in ``av2/annotations.parquet``, ``raw_category`` =
  the AV2 category, the box in the **city frame** (``city_SE3_egovehicle`` at the sweep times the
  ego-frame box: centre ``t + R c``, rotation ``q_pose * q_box``; sizes unchanged),
  ``num_lidar_pts`` = ``num_interior_pts``, ``num_radar_pts`` 0, no visibility or attribute;
  ``prev`` / ``next`` the track's neighbouring boxes in time; velocities as the nuScenes devkit's
  ``box_velocity`` computes them over the track (:func:`lt3d.io.ingest.outputs.box_velocity`,
  times in µs from the nanosecond timestamps). **Classes**: the ``av2-lt3d`` class of the
  category (its ``[mapping]``; the four dropped categories get a null class) is stored in
  ``class_nuscenes_lt3d``, the LT3D class column every stage reads, and the manifest's
  ``class_columns`` says so (``{"av2-lt3d": "class_nuscenes_lt3d"}``;
  :meth:`lt3d.io.store.Dataset.class_column`); ``class_nuscenes_detection`` is null.

**AV2 side tables** in ``<dataset>/av2/`` (plain Parquet, zstd; not lt3d schema tables):
``annotations.parquet`` (``log_id`` then the columns of ``annotations.feather`` in AV2's
order, ego frame, the original values, rows in (log, file row) order), ``city_SE3_egovehicle
.parquet`` (``log_id`` + the pose columns, the file's rows), ``egovehicle_SE3_sensor.parquet``
and ``intrinsics.parquet`` (``log_id`` + the calibration columns), and ``maps/<log_id>/``: the
log's ``map/`` files copied byte for byte. Logs are in sorted ``log_id`` order throughout.

**Manifest**: ``kind`` ``av2``, ``taxonomies`` ``["av2-lt3d"]``, ``raw_taxonomy`` ``av2``,
``class_columns``, ``av2`` (the token rule, the logs, the side tables); the fingerprint covers
every table, side table and map file (the sensor files are referenced, not hashed, as nuScenes
sensor files are). The dataset is staged and committed atomically under its lock.

**Metadata-only logs**: a log with annotations and poses but no sensor files (no LiDAR sweep,
no camera frame; with or without ``calibration/``) ingests as a nuScenes metadata-only download
does: its samples, boxes and LiDAR rows (their files absent), no camera rows (their times are
those of the image files); counted in ``metadata_only_logs`` and warned.

**Refused** (:class:`~lt3d.errors.InputError` naming the file, the row and the field; nothing is
written): a missing split folder or ``--logs`` id, a log without ``city_SE3_egovehicle.feather``
(naming the log and the file), a feather file that cannot be read, a missing column, a column
of the wrong type, a null, NaN or infinity, a non-unit quaternion (1e-3), a negative box size
or point count, an unknown category (not one of the ``av2-lt3d`` raw categories), a track twice
in one sweep, two poses of one timestamp, a sweep without a pose at its timestamp, a camera frame
outside the poses' time span, a log with neither annotations nor LiDAR sweeps. **Tolerated** and
counted in the manifest's ``warnings``: LiDAR sweeps without their file
(``lidar_sweeps_without_file``), logs without a map (``logs_without_map``), camera folders
without calibration (``cameras_without_calibration``), sweeps without a camera frame within the
tolerance (``camera_frames_missing``), interpolated camera poses.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.errors import InputError
from lt3d.io.av2 import feather as fx
from lt3d.io.schemas import SCHEMA_VERSION
from lt3d.io.store import Store, check_name, file_digest, staged_dir, write_manifest
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

log = logging.getLogger(__name__)

#: The splits of the AV2 sensor dataset.
SPLITS = ("train", "val", "test")
#: The channel of the LiDAR rows (the merged up/down sweep): the one every lt3d stage reads.
LIDAR_CHANNEL = "LIDAR_TOP"
#: A camera frame farther than this from the sweep is not taken (100 ms: one LiDAR period;
#: the 5 Hz stereo cameras have a frame within 100 ms of every 10 Hz sweep).
CAMERA_TOLERANCE_NS = 100_000_000
#: The taxonomy of the dataset and the raw-category set its categories are read through.
TAXONOMY = "av2-lt3d"
RAW_TAXONOMY = "av2"
#: The annotations column holding the ``av2-lt3d`` class (module docstring).
CLASS_COLUMN = "class_nuscenes_lt3d"
#: The folder of the AV2 side tables inside the dataset folder.
SIDE_DIR = "av2"
_PARQUET_OPTS: dict[str, Any] = {"compression": "zstd", "compression_level": 1}
_NS_FILE = re.compile(r"^([0-9]+)\.(feather|jpg)$")
_CITY = re.compile(r"^log_map_archive_.*____([A-Za-z]+)_city_[0-9]+\.json$")


# -- the sample_token rule -----------------------------------------------------------------------
def sample_token(log_id: str, timestamp_ns: int) -> str:
    """The ``sample_token`` of the AV2 sweep ``(log_id, timestamp_ns)``: ``"<log_id>:<ns>"``.

    The log id, a colon, the sweep's ``timestamp_ns`` in decimal (no padding, no sign for the
    non-negative AV2 times): ``sample_token("7fab2350-...-6937a4c1bede", 315966253660357000)``
    is ``"7fab2350-...-6937a4c1bede:315966253660357000"``. Readable and reversible
    (:func:`parse_sample_token`); AV2 log ids contain no colon. :func:`sample_tokens` is the
    same rule over columns.
    """
    return f"{log_id}:{int(timestamp_ns)}"


def sample_tokens(log_ids: Any, timestamps_ns: Any) -> pa.Array:
    """:func:`sample_token` per row: a log id (a string or a column) and a timestamp column."""
    ts = pa.array(np.asarray(timestamps_ns, dtype=np.int64)) if not isinstance(
        timestamps_ns, pa.Array | pa.ChunkedArray) else timestamps_ns
    if isinstance(log_ids, str):
        logs: Any = pa.scalar(log_ids, pa.string())
    else:
        logs = log_ids.combine_chunks() if isinstance(log_ids, pa.ChunkedArray) else log_ids
        if pa.types.is_dictionary(logs.type) or pa.types.is_large_string(logs.type):
            logs = logs.cast(pa.string())
    if isinstance(ts, pa.ChunkedArray):
        ts = ts.combine_chunks()
    out = pc.binary_join_element_wise(logs, pc.cast(ts, pa.string()), ":")
    return out.combine_chunks() if isinstance(out, pa.ChunkedArray) else out


def parse_sample_token(token: str) -> tuple[str, int]:
    """The ``(log_id, timestamp_ns)`` of a :func:`sample_token`.

    Raises:
        InputError: not a token of the rule.
    """
    log_id, sep, ns = token.rpartition(":")
    if not sep or not log_id or ":" in log_id or not ns.isdigit():
        raise InputError(f"expected an AV2 sample token '<log_id>:<timestamp_ns>', got "
                         f"{token!r}", record=token, field="sample_token")
    return log_id, int(ns)


def parse_sample_tokens(tokens: pa.Array | pa.ChunkedArray) -> tuple[pa.Array, NDArrayI64]:
    """:func:`parse_sample_token` over a column: the log ids and the timestamps.

    Raises:
        InputError: a token not of the rule (naming the first).
    """
    arr = tokens.combine_chunks() if isinstance(tokens, pa.ChunkedArray) else tokens
    if not len(arr):
        return pa.array([], pa.string()), np.zeros(0, dtype=np.int64)
    ok = pc.fill_null(pc.match_substring_regex(arr, r"^[^:]+:[0-9]+$"), False)
    bad = np.flatnonzero(~np.asarray(ok.to_numpy(zero_copy_only=False)))
    if len(bad):
        parse_sample_token(str(arr[int(bad[0])].as_py()))
    parts = pc.split_pattern(arr, ":", max_splits=1, reverse=True)
    logs = pc.list_element(parts, 0)
    ts = np.asarray(pc.cast(pc.list_element(parts, 1), pa.int64()).to_numpy(
        zero_copy_only=False), dtype=np.int64)
    return logs, ts


# -- results -----------------------------------------------------------------------------------
@dataclass
class Av2IngestResult:
    """What an ingestion wrote."""

    name: str
    path: Path
    counts: dict[str, int]
    warnings: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    logs: list[str] = field(default_factory=list)


@dataclass
class _Log:
    """One log's source files, read and validated."""

    log_id: str
    folder: Path
    rel: str  # "<split>/<log_id>", relative to the root
    annotations: pa.Table | None
    poses: pa.Table  # the file's rows
    pose_ts: NDArrayI64  # sorted
    pose_q: NDArrayF64
    pose_t: NDArrayF64
    extrinsics: pa.Table | None
    intrinsics: pa.Table | None
    lidar_ts: NDArrayI64
    cameras: dict[str, NDArrayI64]
    map_files: list[Path]
    metadata_only: bool
    warnings: dict[str, Any] = field(default_factory=dict)


# -- entry point -------------------------------------------------------------------------------
def ingest_av2(
    root: str | Path,
    split: str | Sequence[str],
    store: Store | str | Path | None = None,
    *,
    logs: list[str] | None = None,
    name: str | None = None,
) -> Av2IngestResult:
    """Ingest the logs of one split (or several) of an AV2 sensor dataset as dataset ``name``.

    Args:
        root: the dataset root (holding ``train/``, ``val/``, ``test/``).
        split: ``train``, ``val`` or ``test``, or several of them (one dataset holding each
            split's logs, ``train`` first: its scenes' ``splits`` say which; the train logs'
            box counts give the ``av2-lt3d`` Many / Medium / Few groups of an evaluation).
        store: the store (or its root).
        logs: the log ids to ingest (default every log folder of the splits); with several
            splits, each id must be in one of them.
        name: the dataset name (default ``av2-<split>``, ``av2-<split>-<split>`` for several).

    Returns:
        The result: counts, warnings, fingerprint, the logs.

    Raises:
        InputError: bad input (module docstring); nothing is written.
    """
    from lt3d.io.integrity import record_files

    root = Path(root)
    splits = [split] if isinstance(split, str) else list(dict.fromkeys(split))
    if not splits:
        raise InputError(f"expected a split of {list(SPLITS)}, got none", field="--split")
    for sp in splits:
        if sp not in SPLITS:
            raise InputError(f"expected a split of {list(SPLITS)}, got {sp!r}", field="--split")
        if not (root / sp).is_dir():
            raise InputError(f"expected the split folder {sp!r} under the dataset root, found "
                             "none", file=str(root / sp))
    splits.sort(key=SPLITS.index)
    pairs = _split_logs(root, splits, logs)
    log_ids = [log_id for _, log_id in pairs]
    if not isinstance(store, Store):
        store = Store(store)
    name = check_name(name or "av2-" + "-".join(splits))
    with store.lock("dataset", name), staged_dir(store.dataset_path(name),
                                                 record=False) as staging:
        counts, warnings, sources, hashed = _build(root, pairs, staging)
        fingerprint = _fingerprint({rel: h[2] for rel, h in hashed.items()})
        manifest = {
            "name": name,
            "kind": "av2",
            "dataset": "av2",
            "split": "+".join(splits),
            "splits": splits,
            "dataroot": str(root.resolve()),
            "schema_version": SCHEMA_VERSION,
            "lt3d_version": lt3d.__version__,
            "taxonomies": [TAXONOMY],
            "raw_taxonomy": RAW_TAXONOMY,
            "class_columns": {TAXONOMY: CLASS_COLUMN},
            "counts": counts,
            "sweeps_ingested": False,
            "metadata_only": all(s["metadata_only"] for s in sources),
            "warnings": warnings,
            "sources": sources,
            "av2": {
                "sample_token": "<log_id>:<timestamp_ns>",
                "logs": log_ids,
                "side_tables": sorted(r for r in hashed if r.startswith(SIDE_DIR + "/")
                                      and r.endswith(".parquet")),
                "lidar_channel": LIDAR_CHANNEL,
            },
            "table_sha256": {rel: h[2] for rel, h in sorted(hashed.items())},
            "fingerprint": fingerprint,
        }
        write_manifest(staging / "_manifest.json", manifest)
        record_files(staging, known=hashed)
    for key, val in warnings.items():
        log.warning("%s: %s: %s", name, key, val)
    return Av2IngestResult(name, store.dataset_path(name), counts, warnings, fingerprint,
                           log_ids)


def _fingerprint(digests: dict[str, str]) -> str:
    """The fingerprint of named digests (``lt3d ingest nuscenes``'s rule)."""
    h = hashlib.sha256()
    for key in sorted(digests):
        h.update(f"{key}:{digests[key]}\n".encode())
    return h.hexdigest()


def _split_logs(root: Path, splits: list[str], logs: list[str] | None
                ) -> list[tuple[str, str]]:
    """(split, log id) of each log to ingest: by split (``SPLITS`` order), then by log id."""
    if len(splits) == 1:
        return [(splits[0], log_id) for log_id in _log_ids(root / splits[0], logs)]
    pairs = []
    wanted = sorted(set(logs)) if logs else None
    for sp in splits:
        have = _log_ids(root / sp, None)
        pairs += [(sp, x) for x in have if wanted is None or x in wanted]
    if wanted is not None:
        found = {x for _, x in pairs}
        missing = next((x for x in wanted if x not in found), None)
        if missing is not None:
            raise InputError(f"expected log {missing!r} in one of the split folders "
                             f"{splits}, found it in none", file=str(root), field="--logs")
    return pairs


def _log_ids(split_dir: Path, logs: list[str] | None) -> list[str]:
    if logs:
        out = sorted(set(logs))
        for log_id in out:
            if not log_id or "/" in log_id or log_id.startswith(".") or ":" in log_id:
                raise InputError(f"expected a log id, got {log_id!r}", field="--logs")
            if not (split_dir / log_id).is_dir():
                raise InputError(f"expected log {log_id!r} in the split folder, found no such "
                                 "folder", file=str(split_dir / log_id), field="--logs")
        return out
    out = sorted(p.name for p in split_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not out:
        raise InputError("expected log folders in the split folder, found none",
                         file=str(split_dir))
    bad = next((x for x in out if ":" in x), None)
    if bad is not None:
        raise InputError(f"expected log ids without ':', got {bad!r}", file=str(split_dir / bad))
    return out


# -- reading one log ---------------------------------------------------------------------------
def _ns_files(folder: Path, ext: str) -> tuple[NDArrayI64, int]:
    """The sorted timestamps of ``<ns>.<ext>`` files in a folder, and how many others it has."""
    if not folder.is_dir():
        return np.zeros(0, dtype=np.int64), 0
    stamps: list[int] = []
    other = 0
    with os.scandir(folder) as it:
        for entry in it:
            m = _NS_FILE.match(entry.name)
            if m is not None and m.group(2) == ext and entry.is_file():
                stamps.append(int(m.group(1)))
            elif not entry.name.startswith("."):
                other += 1
    return np.sort(np.asarray(stamps, dtype=np.int64)), other


def read_log(folder: Path, rel: str) -> _Log:
    """Read and validate one log folder (module docstring).

    Raises:
        InputError: as :func:`ingest_av2`.
    """
    from lt3d.taxonomy import load_taxonomy

    log_id = folder.name
    warnings: dict[str, Any] = {}
    pose_path = folder / "city_SE3_egovehicle.feather"
    if not pose_path.is_file():
        raise InputError(f"log {log_id} has no ego poses: expected city_SE3_egovehicle.feather",
                         file=str(pose_path), record=log_id)
    poses = fx.read_feather(pose_path, fx.POSES, "ego pose")
    fx.check_unit_quaternions(poses, str(pose_path))
    raw_ts = poses.column("timestamp_ns").to_numpy()
    order = np.argsort(raw_ts, kind="stable")
    pose_ts = raw_ts[order]
    dup = np.flatnonzero(pose_ts[1:] == pose_ts[:-1])
    if len(dup):
        row = int(order[dup[0] + 1])
        raise InputError(f"expected one pose per timestamp, got two of {int(pose_ts[dup[0]])}",
                         file=str(pose_path), record=f"row {row}", field="timestamp_ns")
    pose_q = np.column_stack([poses.column(c).to_numpy()[order] for c in ("qw", "qx", "qy", "qz")])
    pose_t = np.column_stack([poses.column(c).to_numpy()[order] for c in ("tx_m", "ty_m", "tz_m")])
    ann_path = folder / "annotations.feather"
    annotations = None
    if ann_path.is_file():
        annotations = fx.read_feather(ann_path, fx.ANNOTATIONS, "annotations")
        _check_annotations(annotations, str(ann_path),
                           load_taxonomy(TAXONOMY).raw_categories)
    cal = folder / "calibration"
    extrinsics = intrinsics = None
    if (cal / "egovehicle_SE3_sensor.feather").is_file() or (cal / "intrinsics.feather").is_file():
        ext_path, int_path = cal / "egovehicle_SE3_sensor.feather", cal / "intrinsics.feather"
        extrinsics = fx.read_feather(ext_path, fx.EXTRINSICS, "sensor extrinsics")
        fx.check_unit_quaternions(extrinsics, str(ext_path))
        _unique(extrinsics, "sensor_name", str(ext_path))
        intrinsics = fx.read_feather(int_path, fx.INTRINSICS, "camera intrinsics")
        _unique(intrinsics, "sensor_name", str(int_path))
        _check_intrinsics(intrinsics, str(int_path))
    sensors_dir = folder / "sensors"
    lidar_ts, _ = _ns_files(sensors_dir / "lidar", "feather")
    cameras: dict[str, NDArrayI64] = {}
    cam_root = sensors_dir / "cameras"
    if cam_root.is_dir():
        for cam in sorted(p.name for p in cam_root.iterdir() if p.is_dir()):
            cameras[cam] = _ns_files(cam_root / cam, "jpg")[0]
    metadata_only = not len(lidar_ts) and not any(len(v) for v in cameras.values())
    if annotations is None and not len(lidar_ts):
        raise InputError(f"log {log_id} has neither annotations.feather nor LiDAR sweeps "
                         "(sensors/lidar/<ns>.feather): nothing to ingest", file=str(folder),
                         record=log_id)
    map_dir = folder / "map"
    map_files = sorted((p for p in map_dir.rglob("*") if p.is_file() and not any(
        part.startswith(".") for part in p.relative_to(map_dir).parts)),
        key=lambda p: p.relative_to(map_dir).as_posix()) if map_dir.is_dir() else []
    if not map_files:
        warnings["logs_without_map"] = 1
    return _Log(log_id, folder, rel, annotations, poses, pose_ts, pose_q, pose_t, extrinsics,
                intrinsics, lidar_ts, cameras, map_files, metadata_only, warnings)


def _unique(table: pa.Table, col: str, origin: str) -> None:
    values = table.column(col)
    if len(pc.unique(values)) != len(values):
        seen: set[str] = set()
        for i, v in enumerate(values.to_pylist()):  # a handful of sensors
            if v in seen:
                raise InputError(f"expected one row per sensor, got {v!r} twice", file=origin,
                                 record=f"row {i}", field=col)
            seen.add(v)


def _codes(col: pa.Array | pa.ChunkedArray) -> NDArrayI64:
    """Dictionary codes of a string column (first-appearance order)."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    return np.asarray(pc.dictionary_encode(arr).indices.to_numpy(zero_copy_only=False),
                      dtype=np.int64)


def _check_intrinsics(table: pa.Table, origin: str) -> None:
    for col in ("fx_px", "fy_px", "width_px", "height_px"):
        v = table.column(col).to_numpy()
        bad = np.flatnonzero((v <= 0) | (v >= 2**31))
        if len(bad):
            raise InputError(f"expected a positive value, got {v[bad[0]]!r}", file=origin,
                             record=f"row {int(bad[0])}", field=col)


def _check_annotations(table: pa.Table, origin: str, categories: tuple[str, ...]) -> None:
    fx.check_known(table.column("category"), categories, origin, "category",
                   "an AV2 category (one of the av2-lt3d raw categories)")
    fx.check_unit_quaternions(table, origin)
    for col in ("length_m", "width_m", "height_m", "num_interior_pts"):
        v = table.column(col).to_numpy()
        bad = np.flatnonzero(v < 0)
        if len(bad):
            raise InputError(f"expected a non-negative value, got {v[bad[0]]!r}", file=origin,
                             record=f"row {int(bad[0])}", field=col)
    pts = table.column("num_interior_pts").to_numpy()
    bad = np.flatnonzero(pts >= 2**31)
    if len(bad):
        raise InputError(f"expected a 32-bit point count, got {int(pts[bad[0]])}", file=origin,
                         record=f"row {int(bad[0])}", field="num_interior_pts")
    ts = table.column("timestamp_ns").to_numpy()
    bad = np.flatnonzero(ts < 0)
    if len(bad):
        raise InputError(f"expected a non-negative timestamp, got {int(ts[bad[0]])}",
                         file=origin, record=f"row {int(bad[0])}", field="timestamp_ns")
    codes = _codes(table.column("track_uuid"))
    order = np.lexsort((np.arange(len(ts)), ts, codes))
    same = (codes[order][1:] == codes[order][:-1]) & (ts[order][1:] == ts[order][:-1])
    if same.any():
        k = int(np.flatnonzero(same)[0])
        row = int(order[k + 1])
        raise InputError(f"expected a track once per sweep, got track "
                         f"{table.column('track_uuid')[row].as_py()} twice at timestamp_ns "
                         f"{int(ts[row])} (rows {int(order[k])} and {row})", file=origin,
                         record=f"row {row}", field="track_uuid")


# -- geometry ----------------------------------------------------------------------------------
def _poses_at(lg: _Log, ts: NDArrayI64, what: str) -> tuple[NDArrayF64, NDArrayF64, NDArrayBool]:
    """The ego poses ``(q, t)`` at times ``ts``: exact rows, else interpolated; which were."""
    from lt3d.mcap.tf import slerp

    n = len(lg.pose_ts)
    j = np.searchsorted(lg.pose_ts, ts)
    exact = (j < n) & (lg.pose_ts[np.minimum(j, n - 1)] == ts)
    outside = ~exact & ((j == 0) | (j == n))
    if outside.any():
        k = int(np.flatnonzero(outside)[0])
        raise InputError(f"expected a {what} time within the poses' span [{int(lg.pose_ts[0])}, "
                         f"{int(lg.pose_ts[-1])}], got {int(ts[k])}",
                         file=str(lg.folder / "city_SE3_egovehicle.feather"),
                         record=f"{lg.log_id} timestamp_ns {int(ts[k])}", field="timestamp_ns")
    jj = np.minimum(j, n - 1)
    q = lg.pose_q[jj].copy()
    t = lg.pose_t[jj].copy()
    interp = np.flatnonzero(~exact)
    if len(interp):
        hi = j[interp]
        lo = hi - 1
        s = (ts[interp] - lg.pose_ts[lo]).astype(np.float64) / (
            lg.pose_ts[hi] - lg.pose_ts[lo]).astype(np.float64)
        t[interp] = lg.pose_t[lo] + s[:, None] * (lg.pose_t[hi] - lg.pose_t[lo])
        q[interp] = slerp(lg.pose_q[lo], lg.pose_q[hi], s)
    return q, t, ~exact


def _nearest(times: NDArrayI64, at: NDArrayI64) -> NDArrayI64:
    """Per time of ``at``, the index of the nearest of sorted non-empty ``times`` (tie: earlier)."""
    j = np.searchsorted(times, at, side="left")
    lo = np.clip(j - 1, 0, len(times) - 1)
    hi = np.clip(j, 0, len(times) - 1)
    earlier = (j == len(times)) | ((j > 0) & (at - times[lo] <= times[hi] - at))
    return np.where(earlier, lo, hi).astype(np.int64)


def _pose_cols(prefix: str, q: NDArrayF64, t: NDArrayF64) -> dict[str, Any]:
    return {
        f"{prefix}_tx_m": t[:, 0], f"{prefix}_ty_m": t[:, 1], f"{prefix}_tz_m": t[:, 2],
        f"{prefix}_qw": q[:, 0], f"{prefix}_qx": q[:, 1], f"{prefix}_qy": q[:, 2],
        f"{prefix}_qz": q[:, 3],
    }


def _join(*parts: Any) -> pa.Array:
    """Row-wise concatenation of string columns and literal strings."""
    out = pc.binary_join_element_wise(
        *(pa.scalar(p, pa.string()) if isinstance(p, str) else p for p in parts), "")
    return out.combine_chunks() if isinstance(out, pa.ChunkedArray) else out


def _repeat(value: str, n: int) -> pa.Array:
    """A string column of ``n`` times ``value``."""
    return pa.array([value], pa.string()).take(pa.array(np.zeros(n, dtype=np.int64)))


def _str_ns(values: NDArrayI64) -> pa.Array:
    return pc.cast(pa.array(np.asarray(values, dtype=np.int64)), pa.string())


def _chain(group: NDArrayI64) -> tuple[NDArrayI64, NDArrayI64]:
    """The prev / next rows (-1: none) of rows in time order within each ``group`` code."""
    n = len(group)
    order = np.lexsort((np.arange(n), group))
    same = group[order][1:] == group[order][:-1]
    prev = np.full(n, -1, dtype=np.int64)
    nxt = np.full(n, -1, dtype=np.int64)
    prev[order[1:][same]] = order[:-1][same]
    nxt[order[:-1][same]] = order[1:][same]
    return prev, nxt


def _pointers(tokens: pa.Array, rows: NDArrayI64) -> pa.Array:
    """The token of each pointed-to row, null where the row is -1."""
    if not len(rows):
        return pa.array([], pa.string())
    return tokens.take(pa.array(rows, mask=rows < 0))


# -- one log's tables --------------------------------------------------------------------------
def _log_tables(lg: _Log, split: str, table_offset: int) -> tuple[dict[str, pa.Table],
                                                                  dict[str, Any]]:
    """The scenes / samples / sensors / annotations rows of one log, and its warnings."""
    warnings = dict(lg.warnings)
    log_id = lg.log_id
    if lg.annotations is not None:
        sweep_ts = np.unique(lg.annotations.column("timestamp_ns").to_numpy())
    else:
        sweep_ts = lg.lidar_ts
    n = len(sweep_ts)
    j = np.searchsorted(lg.pose_ts, sweep_ts)
    ok = (j < len(lg.pose_ts)) & (lg.pose_ts[np.minimum(j, len(lg.pose_ts) - 1)] == sweep_ts)
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise InputError(f"expected an ego pose at every sweep's timestamp, got none at "
                         f"{int(sweep_ts[k])} (log {log_id})",
                         file=str(lg.folder / "city_SE3_egovehicle.feather"),
                         record=f"{log_id} timestamp_ns {int(sweep_ts[k])}", field="timestamp_ns")
    sq, st = lg.pose_q[j], lg.pose_t[j]
    tokens = sample_tokens(log_id, sweep_ts)
    ts_us = (sweep_ts + 500) // 1000
    idx = np.arange(n, dtype=np.int64)
    samples = pa.table({
        "sample_token": tokens,
        "scene_token": _repeat(log_id, n),
        "scene_name": _repeat(log_id, n),
        "sample_index": pa.array(idx.astype(np.int32)),
        "timestamp_us": pa.array(ts_us),
        "split": _repeat(split, n),
        "splits": pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32)),
                                           _repeat(split, n)),
        "prev": _pointers(tokens, idx - 1),
        "next": _pointers(tokens, np.where(idx + 1 < n, idx + 1, -1)),
        "lidar_token": _join(tokens, ":" + LIDAR_CHANNEL),
        **_pose_cols("ego", sq, st),
    })
    sensors = _sensor_rows(lg, split, sweep_ts, tokens, sq, st, warnings)
    annotations = (_annotation_rows(lg, sweep_ts, tokens, sq, st, table_offset)
                   if lg.annotations is not None else None)
    location = next((m.group(1) for p in lg.map_files
                     if (m := _CITY.match(p.name)) is not None), None)
    scenes = pa.table({
        "scene_token": [log_id], "scene_name": [log_id],
        "description": pa.array([None], pa.string()), "log_token": [log_id],
        "location": pa.array([location], pa.string()),
        "vehicle": pa.array([None], pa.string()),
        "date_captured": pa.array([None], pa.string()),
        "nbr_samples": pa.array([n], pa.int32()),
        "first_sample_token": pa.array([tokens[0].as_py() if n else None], pa.string()),
        "last_sample_token": pa.array([tokens[n - 1].as_py() if n else None], pa.string()),
        "split": [split], "splits": pa.array([[split]], pa.list_(pa.string())),
    })
    out = {"scenes": scenes, "samples": samples, "sensors": sensors}
    if annotations is not None:
        out["annotations"] = annotations
    return out, warnings


def _sensor_rows(lg: _Log, split: str, sweep_ts: NDArrayI64, tokens: pa.Array, sq: NDArrayF64,
                 st: NDArrayF64, warnings: dict[str, Any]) -> pa.Table:
    """The LiDAR row and the camera rows of each sample (module docstring)."""
    log_id = lg.log_id
    n = len(sweep_ts)
    have = np.isin(sweep_ts, lg.lidar_ts)
    if not lg.metadata_only and (~have).any():
        warnings["lidar_sweeps_without_file"] = int(np.count_nonzero(~have))
    channels = [LIDAR_CHANNEL]
    # per row: sample, channel code, frame time, poses, intrinsics
    r_sample = [np.arange(n, dtype=np.int64)]
    r_chan = [np.zeros(n, dtype=np.int64)]
    r_ts = [sweep_ts]
    r_eq, r_et = [sq], [st]
    r_sq, r_st = [np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))], [np.zeros((n, 3))]
    prefixes = [f"{lg.rel}/sensors/lidar/"]
    suffixes = [".feather"]
    intr: list[tuple[float, ...] | None] = [None]
    sizes: list[tuple[int | None, int | None]] = [(None, None)]
    uncal = sorted(set(lg.cameras) - set(lg.intrinsics.column("sensor_name").to_pylist()
                                         if lg.intrinsics is not None else []))
    if uncal:
        warnings["cameras_without_calibration"] = len(uncal)
    interpolated = 0
    missing: dict[str, int] = {}
    if lg.intrinsics is not None and lg.extrinsics is not None:
        ext_names = lg.extrinsics.column("sensor_name").to_pylist()
        for row in lg.intrinsics.to_pylist():  # a handful of cameras
            cam = str(row["sensor_name"])
            stamps = lg.cameras.get(cam)
            if stamps is None or not len(stamps):
                continue
            if cam not in ext_names:
                raise InputError(f"expected extrinsics of camera {cam!r}, found none",
                                 file=str(lg.folder / "calibration" /
                                          "egovehicle_SE3_sensor.feather"), record=cam,
                                 field="sensor_name")
            pick = _nearest(stamps, sweep_ts)
            frame = stamps[pick]
            near = np.abs(frame - sweep_ts) <= CAMERA_TOLERANCE_NS
            if (~near).any():
                missing[cam] = int(np.count_nonzero(~near))
            rows = np.flatnonzero(near)
            q, t, interp = _poses_at(lg, frame[rows], f"camera {cam} frame")
            interpolated += int(np.count_nonzero(interp))
            e = lg.extrinsics.slice(ext_names.index(cam), 1).to_pylist()[0]
            code = len(channels)
            channels.append(cam)
            r_sample.append(rows)
            r_chan.append(np.full(len(rows), code, dtype=np.int64))
            r_ts.append(frame[rows])
            r_eq.append(q)
            r_et.append(t)
            r_sq.append(np.tile([e["qw"], e["qx"], e["qy"], e["qz"]], (len(rows), 1)))
            r_st.append(np.tile([e["tx_m"], e["ty_m"], e["tz_m"]], (len(rows), 1)))
            prefixes.append(f"{lg.rel}/sensors/cameras/{cam}/")
            suffixes.append(".jpg")
            intr.append((row["fx_px"], 0.0, row["cx_px"], 0.0, row["fy_px"], row["cy_px"],
                         0.0, 0.0, 1.0))
            sizes.append((int(row["width_px"]), int(row["height_px"])))
    if interpolated:
        warnings["camera_poses_interpolated"] = interpolated
    if missing:
        warnings["camera_frames_missing"] = dict(sorted(missing.items()))
    sample = np.concatenate(r_sample)
    chan = np.concatenate(r_chan)
    order = np.lexsort((chan, sample))  # per sample: LiDAR, then the cameras
    sample, chan = sample[order], chan[order]
    frame_ts = np.concatenate(r_ts)[order]
    eq, et = np.concatenate(r_eq)[order], np.concatenate(r_et)[order]
    sen_q, sen_t = np.concatenate(r_sq)[order], np.concatenate(r_st)[order]
    m = len(sample)
    chan_names = pa.array(channels, pa.string())
    chan_col = chan_names.take(pa.array(chan))
    is_cam = chan > 0
    k_flat = np.asarray([v if v is not None else (0.0,) * 9 for v in intr], dtype=np.float64)
    intrinsic = pa.FixedSizeListArray.from_arrays(pa.array(k_flat[chan].reshape(-1)), 9,
                                                  mask=pa.array(~is_cam))
    widths = pa.array([s[0] for s in sizes], pa.int32()).take(pa.array(chan))
    heights = pa.array([s[1] for s in sizes], pa.int32()).take(pa.array(chan))
    sd_tokens = _join(tokens.take(pa.array(sample)), pa.scalar(":", pa.string()), chan_col)
    prev, nxt = _chain(chan)
    frame_str = _str_ns(frame_ts)
    return pa.table({
        "sample_data_token": sd_tokens,
        "sample_token": tokens.take(pa.array(sample)),
        "channel": chan_col,
        "modality": pa.array(["lidar", "camera"], pa.string()).take(
            pa.array(is_cam.astype(np.int64))),
        "is_key_frame": pa.array(np.ones(m, dtype=bool)),
        "timestamp_us": pa.array((frame_ts + 500) // 1000),
        "file_path": _join(pa.array(prefixes, pa.string()).take(pa.array(chan)), frame_str,
                           pa.array(suffixes, pa.string()).take(pa.array(chan))),
        "fileformat": pa.array(["feather", "jpg"], pa.string()).take(
            pa.array(is_cam.astype(np.int64))),
        "width_px": widths,
        "height_px": heights,
        **_pose_cols("ego", eq, et),
        **_pose_cols("sensor", sen_q, sen_t),
        "camera_intrinsic": intrinsic,
        "prev": _pointers(sd_tokens, prev),
        "next": _pointers(sd_tokens, nxt),
        "ego_pose_token": _join(f"{log_id}:pose:", frame_str),
        "calibrated_sensor_token": _join(f"{log_id}:calibration:", chan_col),
    })


def _annotation_rows(lg: _Log, sweep_ts: NDArrayI64, tokens: pa.Array, sq: NDArrayF64,
                     st: NDArrayF64, table_offset: int) -> pa.Table:
    """The boxes of one log in the city frame, with tracks, velocities and classes."""
    from lt3d.io.ingest.outputs import box_velocity
    from lt3d.mcap.tf import quat_multiply, quat_rotate
    from lt3d.taxonomy import load_taxonomy

    a = lg.annotations
    assert a is not None
    n = a.num_rows
    ts = a.column("timestamp_ns").to_numpy()
    k = np.searchsorted(sweep_ts, ts)  # every box's sweep is a sample
    centre = np.column_stack([a.column(c).to_numpy() for c in ("tx_m", "ty_m", "tz_m")])
    quat = np.column_stack([a.column(c).to_numpy() for c in ("qw", "qx", "qy", "qz")])
    g_centre = st[k] + quat_rotate(sq[k], centre) if n else np.zeros((0, 3))
    g_quat = quat_multiply(sq[k], quat) if n else np.zeros((0, 4))
    track = a.column("track_uuid")
    codes = _codes(track)
    order = np.lexsort((np.arange(n), ts, codes))
    same = codes[order][1:] == codes[order][:-1]
    prev = np.full(n, -1, dtype=np.int64)
    nxt = np.full(n, -1, dtype=np.int64)
    prev[order[1:][same]] = order[:-1][same]
    nxt[order[:-1][same]] = order[1:][same]
    vel = box_velocity(g_centre, ts.astype(np.float64) / 1000.0, prev, nxt) if n else \
        np.zeros((0, 2))
    sample_tok = tokens.take(pa.array(k))
    ann_tokens = _join(sample_tok, pa.scalar(":", pa.string()), track)
    tax = load_taxonomy(TAXONOMY)
    keys = pa.array(list(tax.mapping), pa.string())
    vals = pa.array(list(tax.mapping.values()), pa.string())
    category = a.column("category")
    cls = pc.take(vals, pc.index_in(category, value_set=keys))
    return pa.table({
        "annotation_token": ann_tokens,
        "sample_token": sample_tok,
        "scene_token": _repeat(lg.log_id, n),
        "instance_token": track,
        "table_index": pa.array(np.arange(table_offset, table_offset + n, dtype=np.int64)),
        "raw_category": category,
        "class_nuscenes_lt3d": cls,
        "class_nuscenes_detection": pa.nulls(n, pa.string()),
        "tx_m": g_centre[:, 0], "ty_m": g_centre[:, 1], "tz_m": g_centre[:, 2],
        "length_m": a.column("length_m"), "width_m": a.column("width_m"),
        "height_m": a.column("height_m"),
        "qw": g_quat[:, 0], "qx": g_quat[:, 1], "qy": g_quat[:, 2], "qz": g_quat[:, 3],
        "vx_m_per_s": vel[:, 0], "vy_m_per_s": vel[:, 1],
        "num_lidar_pts": pc.cast(a.column("num_interior_pts"), pa.int32()),
        "num_radar_pts": pa.array(np.zeros(n, dtype=np.int32)),
        "visibility_token": pa.nulls(n, pa.string()),
        "visibility_level": pa.nulls(n, pa.string()),
        "attribute_name": pa.nulls(n, pa.string()),
        "attribute_names": pa.ListArray.from_arrays(pa.array(np.zeros(n + 1, dtype=np.int32)),
                                                    pa.array([], pa.string())),
        "prev": _pointers(ann_tokens, prev),
        "next": _pointers(ann_tokens, nxt),
    })


# -- side tables -------------------------------------------------------------------------------
def _side_schema(spec: fx.Spec, doc: str) -> pa.Schema:
    types = {"int": pa.int64(), "float": pa.float64(), "str": pa.string()}
    return pa.schema([pa.field("log_id", pa.string(), nullable=False),
                      *[pa.field(c, types[k], nullable=False) for c, k in spec]],
                     metadata={"lt3d.table": "av2", "lt3d.doc": doc})


_SIDE = {
    "annotations": (fx.ANNOTATIONS, "each log's annotations.feather (ego frame) with its log_id"),
    "city_SE3_egovehicle": (fx.POSES, "each log's city_SE3_egovehicle.feather with its log_id"),
    "egovehicle_SE3_sensor": (fx.EXTRINSICS, "each log's calibration/egovehicle_SE3_sensor"),
    "intrinsics": (fx.INTRINSICS, "each log's calibration/intrinsics.feather"),
}


def _side_rows(table: pa.Table, spec: fx.Spec, schema: pa.Schema, log_id: str) -> pa.Table:
    cols = [_repeat(log_id, table.num_rows)]
    cols += [table.column(c) for c, _ in spec]
    return pa.Table.from_arrays(cols, schema=schema)


# -- the build ---------------------------------------------------------------------------------
def _build(root: Path, pairs: list[tuple[str, str]], out: Path
           ) -> tuple[dict[str, int], dict[str, Any], list[dict[str, Any]],
                      dict[str, tuple[int, int, str]]]:
    """Read every log and write the tables, side tables and maps into ``out``."""
    import pyarrow.parquet as pq

    from lt3d.io.parquet import table_writer

    side_dir = out / SIDE_DIR
    side_dir.mkdir()
    schemas = {k: _side_schema(spec, doc) for k, (spec, doc) in _SIDE.items()}
    counts = dict.fromkeys(("scenes", "samples", "sensors", "sweeps", "annotations"), 0)
    warnings: dict[str, Any] = {}
    sources: list[dict[str, Any]] = []
    offset = 0
    with ExitStack() as stack:
        writers = {t: stack.enter_context(table_writer(out / f"{t}.parquet", t)) for t in counts}
        side = {k: stack.enter_context(pq.ParquetWriter(side_dir / f"{k}.parquet", s,
                                                        **_PARQUET_OPTS))
                for k, s in schemas.items()}
        for split, log_id in pairs:
            lg = read_log(root / split / log_id, f"{split}/{log_id}")
            tables, log_warn = _log_tables(lg, split, offset)
            for t, tab in tables.items():
                writers[t].write(tab)
                counts[t] += tab.num_rows
            if lg.annotations is not None:
                side["annotations"].write_table(
                    _side_rows(lg.annotations, fx.ANNOTATIONS, schemas["annotations"], log_id))
                offset += lg.annotations.num_rows
            side["city_SE3_egovehicle"].write_table(
                _side_rows(lg.poses, fx.POSES, schemas["city_SE3_egovehicle"], log_id))
            if lg.extrinsics is not None and lg.intrinsics is not None:
                side["egovehicle_SE3_sensor"].write_table(
                    _side_rows(lg.extrinsics, fx.EXTRINSICS, schemas["egovehicle_SE3_sensor"],
                               log_id))
                side["intrinsics"].write_table(
                    _side_rows(lg.intrinsics, fx.INTRINSICS, schemas["intrinsics"], log_id))
            maps = _copy_maps(lg, side_dir / "maps" / log_id)
            if lg.metadata_only:
                log_warn["metadata_only_logs"] = 1
            _merge(warnings, log_warn)
            sources.append({
                "log_id": log_id,
                "folder": f"{split}/{log_id}",
                "metadata_only": lg.metadata_only,
                "annotations": lg.annotations is not None,
                "samples": tables["samples"].num_rows,
                "boxes": lg.annotations.num_rows if lg.annotations is not None else 0,
                "lidar_files": len(lg.lidar_ts),
                "cameras": {c: len(v) for c, v in sorted(lg.cameras.items())},
                "map_files": maps,
                "warnings": dict(sorted(log_warn.items())),
            })
    hashed: dict[str, tuple[int, int, str]] = {}
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        rel = path.relative_to(out).as_posix()
        st = path.stat()
        hashed[rel] = (st.st_size, st.st_mtime_ns, file_digest(path))
    return counts, dict(sorted(warnings.items())), sources, hashed


def _copy_maps(lg: _Log, dest: Path) -> list[str]:
    if not lg.map_files:
        return []
    map_dir = lg.folder / "map"
    names = []
    for src in lg.map_files:
        rel = src.relative_to(map_dir)
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, target)
        names.append(rel.as_posix())
    return names


def _merge(total: dict[str, Any], part: dict[str, Any]) -> None:
    for k, v in part.items():
        if isinstance(v, dict):
            cur = total.setdefault(k, {})
            for kk, vv in v.items():
                cur[kk] = cur.get(kk, 0) + vv
            total[k] = dict(sorted(cur.items()))
        else:
            total[k] = total.get(k, 0) + v
