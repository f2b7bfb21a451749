"""Ingest MCAP recordings (Foxglove, ROS 2, ROS 1) into the store: one scene per file.

The dataset has the tables of every other ingestion (``scenes``, ``samples``, ``sensors``,
``sweeps``, ``annotations``; :mod:`lt3d.io.schemas`) and is committed the same way (a staged
folder, its file record, the manifest with warnings, under the dataset's lock). Its sensor files
live inside the dataset folder (``dataroot`` is ``.``, the dataset folder itself):

* ``samples/<CHANNEL>/<scene>__<CHANNEL>__<timestamp_us>.pcd.bin``: each key-frame LiDAR cloud
  as nuScenes ``.pcd.bin`` (float32 ``x, y, z, intensity, ring``, the cloud's own frame; NaN
  points dropped), so the detectors and the fusion's point lookup read it as any nuScenes sweep;
* ``samples/<CHANNEL>/<scene>__<CHANNEL>__<timestamp_us>.jpg`` (or ``.png``): each key-frame
  image, its JPEG / PNG bytes unchanged (raw images as lossless PNG);
* ``sweeps/<CHANNEL>/...``: the same for non-key-frame messages, with ``sweeps = true``.

Per file (:func:`read_recording`): a survey (channels, log times and, with a chunk index, every
chunk's messages from the message indexes, :mod:`lt3d.mcap.survey`), the mapping
(:mod:`lt3d.mcap.mapping`), the key frames and the sensor message chosen for each (by log time),
and the calibration message each chosen camera message takes (the nearest in log time). Then one
streaming pass (:class:`_Pass`) in file order: with message indexes, a chunk none of whose
messages is wanted is not read, and a wanted message is sliced out of its decompressed chunk by
its index offset (no record of the chunk is parsed, no log-time queue); without, the reader's
records in file order. Only the chosen sensor messages, the chosen calibrations, the boxes and
the transforms are decoded. A file whose messages are out of log-time order gives the same
tables: boxes, calibrations and transforms carry their log time and file position, and are
ordered by them. Each chosen sensor message is written at once, by one worker thread that
hashes (SHA-256) the bytes it writes, so the file record reads no file back. Then poses from
the transform tree at each message's own capture time (``timestamp`` / ``header.stamp``;
:mod:`lt3d.mcap.tf`), boxes to the global frame, ``num_lidar_pts`` from the key-frame cloud
(unless the box carries it; a compiled kernel), velocities by the devkit's ``box_velocity``
over each instance's track, classes through the raw taxonomy. Boxes are columns, never an
object per box; points are arrays.

The dataset's fingerprint covers its tables and the SHA-256 of every sensor file it holds: it
changes exactly when what the dataset holds changes. The source files are not hashed; each
``sources`` entry records the file's size, modification time and the CRCs its footer and data
end record carry (provenance; the benchmark's ingest key hashes the files themselves).

Record tokens: the ``lt3d-tokens`` metadata record of ``lt3d export mcap`` (sample,
sample_data, ego_pose, calibrated_sensor and sweep tokens) is used when its samples are the key
frames (as many), so a round trip keeps every token; otherwise tokens are deterministic hashes
of the scene token and the record's key. ``split``: the first of the scene's splits in the
order the split lists give the nuScenes ``version`` of the ``lt3d-export`` record (its
``mini_*`` splits for ``v1.0-mini``, as ``lt3d ingest nuscenes`` does); without a version, the
first of the scene's splits in the lists' order (``val`` before ``mini_val``).

A metadata-only ``lt3d export mcap`` file (an ``lt3d-export`` record, boxes, no point cloud or
image channel: a dataset without its sensor files) is ingested as a metadata-only dataset, as a
nuScenes metadata-only download: samples at the box messages, the GT boxes, and the key-frame
sensor records of the export's ``base_link -> <channel>`` transforms (their capture times, ego
poses, extrinsics, and the calibrations of the cameras), whose files are absent; it is counted in
the warnings (``metadata_only_scenes``).

Refused (:class:`~lt3d.errors.InputError` naming the file, channel or frame; nothing is
committed): an unreadable (truncated, corrupt) file, a file without point-cloud or image
channels (naming the channels it has) but a metadata-only export, a mapped topic that is absent
or of another kind, a camera without calibration messages, a sensor or box frame with no path
to the global frame (or not in the transform tree at all), bad boxes (non-positive size,
non-unit quaternion), two files of one scene name. Tolerated and counted in the manifest's
``warnings`` (totals, and per file in ``sources``): channels of unknown schemas (skipped, by
topic, and their messages by schema), messages out of log-time order, NaN points dropped, boxes
of unknown categories (null class), boxes not near any key frame, key frames without a message
of some sensor, poses extrapolated or held past the transform tree's ends, scenes in no split.
Channels of known schemas that the mapping does not use (Foxglove ImageAnnotations, detection
SceneUpdates, uncalibrated images, standard ROS messages) are skipped without a warning and
listed per file (``sources[].unused_channels``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import tempfile
from array import array
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from collections.abc import Mapping as TMapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

import lt3d
from lt3d.data import SplitLists, load_splits
from lt3d.errors import InputError
from lt3d.io.schemas import SCHEMA_VERSION
from lt3d.io.store import (
    DATASET_TABLES,
    Store,
    check_name,
    file_digest,
    staged_dir,
    write_manifest,
)
from lt3d.mcap.boxes import UNKNOWN_COUNT, BoxColumns, count_boxes, decode_boxes
from lt3d.mcap.decode import (
    Decoders,
    frame_id,
    header_stamp_ns,
    known_schema,
    schema_name,
    transforms,
)
from lt3d.mcap.images import Calibration, decode_calibration, encode_image, image_size
from lt3d.mcap.mapping import Mapping, detect_frames, load_mapping_doc, resolve
from lt3d.mcap.points import decode_cloud, points_in_boxes
from lt3d.mcap.survey import (
    ChunkMessages,
    Survey,
    message_at,
    open_file,
    read_chunk,
    survey,
)
from lt3d.mcap.tf import UNIT_QUATERNION_TOL, TfTree, quat_multiply, quat_rotate
from lt3d.typing import NDArrayF64, NDArrayI64

log = logging.getLogger(__name__)

#: The raw category of a box whose message names none.
NO_CATEGORY = "(none)"
#: The metadata record of record tokens (``lt3d export mcap``).
TOKENS_RECORD = "lt3d-tokens"
#: The metadata record of an ``lt3d export mcap`` file (dataset, nuScenes version, ...).
EXPORT_RECORD = "lt3d-export"
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")
_MODALITY_ORDER = {"lidar": 0, "camera": 1, "radar": 2}


@dataclass
class McapIngestResult:
    """What an ingestion wrote (``path`` None for ``check``)."""

    name: str
    path: Path | None
    counts: dict[str, int]
    warnings: dict[str, Any] = field(default_factory=dict)
    fingerprint: str = ""
    raw_taxonomy: str = "nuscenes"
    scenes: list[str] = field(default_factory=list)


@dataclass
class _Row:
    """One ingested sensor message (or, metadata-only, one sensor record without its file)."""

    channel: str
    modality: str
    topic: str
    key: bool
    sample: int
    log_ns: int
    stamp_ns: int
    frame: str
    file_path: str
    fileformat: str
    width: int | None = None
    height: int | None = None
    pose_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    pose_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    intrinsic: tuple[float, ...] | None = None
    written: bool = True  # its file is in the dataset folder


@dataclass
class Scene:
    """The tables of one recording, before the annotations' classes and velocities."""

    name: str
    source: dict[str, Any]
    scenes: pa.Table
    samples: pa.Table
    sensors: pa.Table
    sweeps: pa.Table
    annotations: pa.Table  # the columns finish_annotations takes, rows local to the scene
    warnings: dict[str, Any]
    mapping: Mapping


@dataclass
class _Built:
    """What :func:`_build` wrote: counts, warnings, scenes, sources, the sensor files' digests."""

    counts: dict[str, int]
    warnings: dict[str, Any]
    scenes: list[str]
    raw_taxonomy: str
    sources: list[dict[str, Any]]
    files: dict[str, tuple[int, int, str]]  # relative path -> (bytes, mtime_ns, sha256)


def _token(*parts: object) -> str:
    return hashlib.sha256("/".join(map(str, parts)).encode()).hexdigest()[:32]


def _fingerprint(digests: TMapping[str, str]) -> str:
    """The fingerprint of named digests (``lt3d ingest nuscenes``'s rule)."""
    h = hashlib.sha256()
    for name in sorted(digests):
        h.update(f"{name}:{digests[name]}\n".encode())
    return h.hexdigest()


def files_digest(files: TMapping[str, tuple[int, int, str]]) -> str:
    """One SHA-256 over the sensor files' paths and SHA-256 digests (sorted by path)."""
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(f"{rel}:{files[rel][2]}\n".encode())
    return h.hexdigest()


class _Files:
    """Sensor files written, and hashed from the bytes written, by one worker thread.

    Files are handed over in batches (:meth:`write` queues, :meth:`submit` hands the queue to
    the worker: the pass does after each chunk); at most :attr:`MAX_PENDING` batches wait
    (bounded memory). Both the write and SHA-256 release the GIL, so they overlap the decoding
    of the next messages. :meth:`flush` waits for every file and returns ``relative path ->
    (bytes, mtime_ns, sha256)``.
    """

    MAX_PENDING = 4
    #: A batch is handed over at this many files at the latest.
    MAX_BATCH = 64

    def __init__(self, root: Path) -> None:
        self.root = str(root)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lt3d-mcap-files")
        self._pending: deque[Future[list[tuple[str, int, int, str]]]] = deque()
        self._batch: list[tuple[str, str, Any]] = []
        self.written: dict[str, tuple[int, int, str]] = {}
        self._dirs: set[str] = set()

    def write(self, rel: str, data: Any) -> None:
        """Queue ``data`` (bytes or a C-contiguous array) for ``root / rel``."""
        path = os.path.join(self.root, rel)
        folder = os.path.dirname(path)
        if folder not in self._dirs:
            os.makedirs(folder, exist_ok=True)
            self._dirs.add(folder)
        self._batch.append((path, rel, data))
        if len(self._batch) >= self.MAX_BATCH:
            self.submit()

    def submit(self) -> None:
        """Hand the queued files to the worker (waiting while too many batches wait)."""
        if not self._batch:
            return
        while len(self._pending) >= self.MAX_PENDING:
            self._collect(self._pending.popleft())
        self._pending.append(self._pool.submit(_write_files, self._batch))
        self._batch = []

    def _collect(self, fut: Future[list[tuple[str, int, int, str]]]) -> None:
        for rel, size, mtime, sha in fut.result():
            self.written[rel] = (size, mtime, sha)

    def flush(self) -> dict[str, tuple[int, int, str]]:
        """Write every queued file, wait for them; their sizes, modification times, digests."""
        self.submit()
        while self._pending:
            self._collect(self._pending.popleft())
        return self.written

    def close(self) -> None:
        """Stop the worker (files not yet written are dropped: on an error)."""
        self._batch = []
        self._pool.shutdown(wait=True, cancel_futures=True)


def _write_files(batch: list[tuple[str, str, Any]]) -> list[tuple[str, int, int, str]]:
    return [_write_file(path, rel, data) for path, rel, data in batch]


def _write_file(path: str, rel: str, data: Any) -> tuple[str, int, int, str]:
    view = memoryview(data).cast("B")
    digest = hashlib.sha256(view).hexdigest()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        done = 0
        while done < len(view):
            done += os.write(fd, view[done:])
        st = os.fstat(fd)
    finally:
        os.close(fd)
    return rel, st.st_size, st.st_mtime_ns, digest


def expand_paths(paths: Iterable[str | Path]) -> list[Path]:
    """The files of ``paths``: a folder stands for its ``*.mcap`` (sorted).

    Raises:
        InputError: a path that does not exist, a folder without ``.mcap`` files, no file.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise InputError("expected .mcap files in the folder, found none", file=str(p))
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise InputError("no such file or folder", file=str(p))
    if not out:
        raise InputError("expected at least one MCAP file")
    return out


def ingest_mcap(
    paths: Sequence[str | Path],
    store: Store | str | Path | None = None,
    *,
    name: str,
    mapping: str | Path | dict[str, Any] | None = None,
    splits: SplitLists | None = None,
    check: bool = False,
) -> McapIngestResult:
    """Ingest MCAP files as dataset ``name`` (module docstring).

    Args:
        paths: files, or folders standing for their ``*.mcap``; one scene per file.
        store: the store (or its root).
        name: the dataset name.
        mapping: a mapping TOML file (or its document); sections left out are detected per file.
        splits: scene-name split lists (default: the official nuScenes lists).
        check: read and check everything, commit nothing (``path`` is None in the result).

    Returns:
        The result: counts, warnings (totals), fingerprint, scene names.

    Raises:
        InputError: bad input (module docstring); nothing is written.
    """
    from lt3d.io.integrity import record_files

    files = expand_paths(paths)
    if not isinstance(store, Store):
        store = Store(store)
    name = check_name(name)
    doc = load_mapping_doc(mapping) if isinstance(mapping, str | Path) else mapping
    origin = str(mapping) if isinstance(mapping, str | Path) else "mapping"
    split_lists = splits if splits is not None else load_splits("nuscenes")
    custom = splits is not None
    if check:
        tmp = Path(tempfile.mkdtemp(prefix="lt3d-mcap-check-"))
        try:
            b = _build(files, tmp, doc, origin, split_lists, custom)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return McapIngestResult(name, None, b.counts, b.warnings, "", b.raw_taxonomy, b.scenes)
    # Store.stage_dataset, with the file record written here from the digests of the pass.
    with store.lock("dataset", name), staged_dir(store.dataset_path(name),
                                                 record=False) as staging:
        b = _build(files, staging, doc, origin, split_lists, custom)
        tables = {t: file_digest(staging / f"{t}.parquet") for t in DATASET_TABLES}
        sensor_digest = files_digest(b.files)
        fingerprint = _fingerprint({**tables, "sensor_files": sensor_digest})
        manifest = {
            "name": name,
            "kind": "mcap",
            "dataroot": ".",
            "schema_version": SCHEMA_VERSION,
            "lt3d_version": lt3d.__version__,
            "taxonomies": ["nuscenes-lt3d", "nuscenes-detection"],
            "raw_taxonomy": b.raw_taxonomy,
            "splits_provenance": split_lists.provenance,
            "counts": b.counts,
            "sweeps_ingested": any(s["mapping"].get("sweeps") for s in b.sources),
            "metadata_only": all(s.get("metadata_only") for s in b.sources),
            "warnings": b.warnings,
            "sources": b.sources,
            "table_sha256": tables,
            "sensor_files": {"count": len(b.files), "sha256": sensor_digest},
            "fingerprint": fingerprint,
        }
        versions = {src.get("version") for src in b.sources}
        if len(versions) == 1 and None not in versions:  # lt3d exports of one nuScenes version
            manifest["version"] = versions.pop()  # (what `lt3d export mcap` writes again)
        write_manifest(staging / "_manifest.json", manifest)
        record_files(staging, known=b.files)
    for key, val in b.warnings.items():
        log.warning("%s: %s: %s", name, key, val)
    return McapIngestResult(name, store.dataset_path(name), b.counts, b.warnings, fingerprint,
                            b.raw_taxonomy, b.scenes)


def _build(files: list[Path], out: Path, doc: dict[str, Any] | None, origin: str,
           split_lists: SplitLists, custom_splits: bool) -> _Built:
    """Read every file into ``out`` and write the dataset's tables there."""
    from lt3d.io.parquet import write_table

    scenes: list[Scene] = []
    seen: dict[str, Path] = {}
    raw_tax: str | None = None
    writer = _Files(out)
    try:
        for f in files:
            sc = read_recording(f, out, doc, origin, split_lists, writer, custom_splits)
            if sc.name in seen:
                raise InputError(f"scene {sc.name!r} is also the scene of {seen[sc.name]}: one "
                                 "scene per file, each of its own name", file=str(f))
            seen[sc.name] = f
            if raw_tax is not None and sc.mapping.raw_taxonomy != raw_tax:
                raise InputError(f"expected one raw taxonomy for the dataset, got {raw_tax!r} and "
                                 f"{sc.mapping.raw_taxonomy!r}", file=str(f), field="raw_taxonomy")
            raw_tax = sc.mapping.raw_taxonomy
            scenes.append(sc)
        written = dict(writer.flush())
    finally:
        writer.close()
    assert raw_tax is not None
    from lt3d.io.ingest.outputs import finish_annotations

    counts: dict[str, int] = {}
    for table in ("scenes", "samples", "sensors", "sweeps"):
        t = pa.concat_tables([getattr(sc, table) for sc in scenes])
        write_table(t, out / f"{table}.parquet", table)
        counts[table] = t.num_rows
    # Annotation rows: global table order; prev/next rows shifted by each scene's offset.
    parts = []
    offset = 0
    for sc in scenes:
        a = sc.annotations
        for col in ("prev_row", "next_row"):
            v = a.column(col).to_numpy()
            a = a.set_column(a.schema.get_field_index(col), col,
                             pa.array(np.where(v >= 0, v + offset, -1), pa.int64()))
        a = a.set_column(a.schema.get_field_index("table_index"), "table_index",
                         pa.array(np.arange(offset, offset + a.num_rows), pa.int64()))
        parts.append(a)
        offset += a.num_rows
    ann = pa.concat_tables(parts)
    # Attributes come by name (box metadata): each name is its own token.
    flat = pc.list_flatten(ann.column("attribute_tokens"))
    names = sorted(pc.unique(flat).to_pylist()) if len(flat) else []
    attributes = pa.table({"token": pa.array(names, pa.string()),
                           "name": pa.array(names, pa.string())})
    ann, ann_warn = finish_annotations(ann, attributes, raw_tax)
    write_table(ann, out / "annotations.parquet", "annotations")
    counts["annotations"] = ann.num_rows
    warnings = _merge([sc.warnings for sc in scenes])
    warnings.update(ann_warn)
    unsplit = sum(1 for sc in scenes if sc.scenes.column("split")[0].as_py() is None)
    if unsplit:
        warnings["scenes_without_split"] = unsplit
    return _Built(counts, warnings, [sc.name for sc in scenes], raw_tax,
                  [sc.source for sc in scenes], written)


def _merge(dicts: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for d in dicts:
        for k, v in d.items():
            if isinstance(v, dict):
                cur = out.setdefault(k, {})
                for kk, vv in v.items():
                    cur[kk] = cur.get(kk, 0) + vv if isinstance(vv, int) else vv
            elif isinstance(v, int):
                out[k] = out.get(k, 0) + v
            else:
                out[k] = v
    return {k: (dict(sorted(v.items())) if isinstance(v, dict) else v)
            for k, v in sorted(out.items())}


# -- one recording ---------------------------------------------------------------------------
def channel_summary(s: Survey) -> str:
    """The channels of a file, for error messages."""
    items = sorted({(c.topic, c.schema or "no schema") for c in s.channels.values()})
    return ", ".join(f"{t} ({sch})" for t, sch in items) or "none"


def _not_a_log(s: Survey) -> InputError:
    return InputError("not a driving log: no point cloud or image channel; its channels: "
                      + channel_summary(s), file=str(s.path))


def metadata_only_export(s: Survey) -> bool:
    """Whether a file is an ``lt3d export mcap`` of a dataset without its sensor files.

    That is: an ``lt3d-export`` record, box messages, no point-cloud or image channel.
    """
    if s.topics_of("pointcloud") or s.topics_of("image") or EXPORT_RECORD not in s.metadata:
        return False
    return any(c.count for c in s.channels.values() if c.kind == "boxes")


def check_mapping(s: Survey, m: Mapping, *, metadata_only: bool = False) -> None:
    """Refuse a mapping that names topics the file does not have (or of another kind).

    ``metadata_only`` (:func:`metadata_only_export`): a mapping without LiDAR and camera is
    fine, if it has a box topic.

    Raises:
        InputError: naming the file, the topic and what the file has.
    """
    path = str(s.path)
    if m.lidar is None and not m.cameras:
        if metadata_only:
            if not m.boxes.topic:
                raise _not_a_log(s)
        elif not s.topics_of("pointcloud") and not s.topics_of("image"):
            raise _not_a_log(s)
        else:
            raise InputError("the mapping names no LiDAR and no camera (give [lidar] or "
                             f"[[cameras]]); channels: {channel_summary(s)}", file=path)

    def need(topic: str, kind: str, what: str) -> None:
        ch = s.by_topic(topic)
        have = s.topics_of(kind)
        if ch is None:
            raise InputError(f"the {what} topic {topic!r} of the mapping is not in the file; "
                             f"its {kind} channels: {', '.join(have) or 'none'}", file=path,
                             record=topic)
        if ch.kind != kind:
            raise InputError(f"the {what} topic {topic!r} has schema {ch.schema!r}, not a {kind} "
                             f"schema; its {kind} channels: {', '.join(have) or 'none'}",
                             file=path, record=topic)

    if m.lidar is not None:
        need(m.lidar.topic, "pointcloud", "LiDAR")
    names = [m.lidar.channel] if m.lidar else []
    for cam in m.cameras:
        need(cam.topic, "image", f"camera {cam.channel}")
        ch = s.by_topic(cam.calibration)
        if ch is None or ch.kind != "calibration" or not ch.count:
            why = ("is not in the file" if ch is None else
                   f"has schema {ch.schema!r}" if ch.kind != "calibration" else
                   "has no messages")
            raise InputError(
                f"camera {cam.channel} ({cam.topic}) has no calibration: its calibration topic "
                f"{cam.calibration!r} {why}; calibration channels: "
                f"{', '.join(s.topics_of('calibration')) or 'none'}", file=path, record=cam.topic)
        names.append(cam.channel)
    if len(set(names)) != len(names):
        raise InputError(f"expected distinct sensor channel names, got {names}", file=path)
    if m.boxes.topic:
        need(m.boxes.topic, "boxes", "box")
    if m.keyframes.rule == "rate" and m.keyframes.rate_hz is None:
        raise InputError("keyframes.rule = 'rate' needs keyframes.rate_hz", file=path,
                         field="keyframes.rate_hz")


def key_times(s: Survey, m: Mapping) -> tuple[NDArrayI64, str]:
    """The key-frame log times of a file and the rule that gave them."""
    rule = m.keyframes.rule
    box_times = s.times_of(m.boxes.topic) if m.boxes.topic else np.zeros(0, dtype=np.int64)
    if rule == "auto":
        rule = "boxes" if len(box_times) else "lidar"
    if rule == "boxes":
        if not m.boxes.topic:
            raise InputError("keyframes.rule = 'boxes' needs a box topic ([boxes] topic)",
                             file=str(s.path), field="keyframes.rule")
        return np.unique(box_times), rule
    if m.lidar is None and not m.cameras:
        raise InputError(f"keyframes.rule = {rule!r} needs a LiDAR or a camera; this file has "
                         "boxes only (use rule = 'boxes')", file=str(s.path),
                         field="keyframes.rule")
    ref = m.lidar.topic if m.lidar is not None else m.cameras[0].topic
    times = np.unique(s.times_of(ref))
    if rule == "rate":
        assert m.keyframes.rate_hz is not None
        period = round(1e9 / m.keyframes.rate_hz)
        tol = int(m.keyframes.tolerance_ms * 1e6)
        kept: list[int] = []
        for t in times.tolist():
            if not kept or t >= kept[-1] + period - tol:
                kept.append(int(t))
        return np.asarray(kept, dtype=np.int64), rule
    return times, rule


def match(times: NDArrayI64, keys: NDArrayI64, tol_ns: int) -> dict[int, int]:
    """Per key frame the message nearest in log time within ``tol_ns``: log time -> key index.

    A message nearest to two key frames goes to the nearer (the other has none).
    """
    out: dict[int, tuple[int, int]] = {}
    if not len(times):
        return {}
    j = np.clip(np.searchsorted(times, keys), 1, max(len(times) - 1, 1))
    cand = np.stack([times[j - 1], times[np.minimum(j, len(times) - 1)]], axis=1)
    d = np.abs(cand - keys[:, None])
    best = cand[np.arange(len(keys)), np.argmin(d, axis=1)]
    dist = np.abs(best - keys)
    for k, (t, dt) in enumerate(zip(best.tolist(), dist.tolist(), strict=True)):
        if dt > tol_ns:
            continue
        prev = out.get(t)
        if prev is None or dt < prev[1]:
            out[t] = (k, dt)
    return {t: k for t, (k, _) in out.items()}


def nearest_key(times: NDArrayI64, keys: NDArrayI64) -> NDArrayI64:
    """Index of the nearest key frame of each time."""
    j = np.clip(np.searchsorted(keys, times), 1, max(len(keys) - 1, 1))
    lo = keys[j - 1]
    hi = keys[np.minimum(j, len(keys) - 1)]
    return np.where(np.abs(times - lo) <= np.abs(hi - times), j - 1,
                    np.minimum(j, len(keys) - 1)).astype(np.int64)


def scene_name_of(s: Survey) -> tuple[str, dict[str, str]]:
    """The scene name (``scene-info`` metadata ``name``, else the file stem) and the metadata."""
    meta = s.metadata.get("scene-info", {})
    return (meta.get("name") or s.path.stem), meta


def nearest_times(times: NDArrayI64, at: NDArrayI64) -> NDArrayI64:
    """Per time of ``at``, the index into sorted ``times`` of the nearest (a tie: the earlier).

    ``times`` must not be empty.
    """
    j = np.searchsorted(times, at, side="left")
    lo = np.clip(j - 1, 0, len(times) - 1)
    hi = np.clip(j, 0, len(times) - 1)
    earlier = (j == len(times)) | ((j > 0) & (at - times[lo] <= times[hi] - at))
    return np.where(earlier, lo, hi).astype(np.int64)


def read_recording(path: Path, out: Path, doc: dict[str, Any] | None, origin: str,
                   split_lists: SplitLists, files: _Files | None = None,
                   custom_splits: bool = False) -> Scene:
    """Read one file into ``out`` (sensor files) and its scene's tables (module docstring)."""
    own = files is None
    writer = _Files(out) if files is None else files
    try:
        return _read_recording(path, out, doc, origin, split_lists, writer, custom_splits)
    finally:
        if own:
            writer.flush()
            writer.close()


def _read_recording(path: Path, out: Path, doc: dict[str, Any] | None, origin: str,
                    split_lists: SplitLists, files: _Files, custom_splits: bool) -> Scene:
    s = survey(path)
    metadata_only = metadata_only_export(s)
    if not metadata_only and not s.topics_of("pointcloud") and not s.topics_of("image"):
        raise _not_a_log(s)
    m = resolve(s, doc, origin)
    check_mapping(s, m, metadata_only=metadata_only)
    warnings: dict[str, Any] = {}
    if metadata_only:
        warnings["metadata_only_scenes"] = 1
    if s.out_of_order:
        warnings["out_of_order_messages"] = s.out_of_order
    keys, rule = key_times(s, m)
    tol = round(m.keyframes.tolerance_ms * 1e6)
    scene, meta = scene_name_of(s)
    sensors: dict[str, tuple[str, str]] = {}  # topic -> (channel, modality)
    if m.lidar is not None:
        sensors[m.lidar.topic] = (m.lidar.channel, "lidar")
    for cam in m.cameras:
        sensors[cam.topic] = (cam.channel, "camera")
    chosen: dict[str, dict[int, tuple[int, bool]]] = {}  # topic -> log time -> (sample, key)
    missing: dict[str, int] = {}
    for topic, (channel, _) in sensors.items():
        times = np.unique(s.times_of(topic))
        picked = match(times, keys, tol)
        sel = {t: (k, True) for t, k in picked.items()}
        if m.sweeps and len(keys):
            rest = np.asarray([t for t in times.tolist() if t not in picked], dtype=np.int64)
            for t, k in zip(rest.tolist(), nearest_key(rest, keys).tolist(), strict=True):
                sel[int(t)] = (int(k), False)
        chosen[topic] = sel
        if len(picked) < len(keys):
            missing[channel] = len(keys) - len(picked)
    if missing:
        warnings["key_frames_without_channel"] = missing
    # The calibration message each chosen camera message takes: the nearest in log time.
    need_cal: dict[str, set[int]] = {}
    for cam in m.cameras:
        cal_times = s.times_of(cam.calibration)
        at = np.asarray(sorted(chosen[cam.topic]), dtype=np.int64)
        if len(cal_times) and len(at):
            need_cal.setdefault(cam.calibration, set()).update(
                cal_times[nearest_times(cal_times, at)].tolist())
    box_key = match(np.unique(s.times_of(m.boxes.topic)), keys, tol) if m.boxes.topic else {}
    used = _used_topics(s, m, metadata_only)
    unknown_topics: dict[str, str] = {}
    unknown: dict[str, int] = {}
    unused: dict[str, str] = {}
    for c in s.channels.values():
        if not c.count:
            continue
        sch = c.schema or "no schema"
        if not known_schema(c.schema):
            unknown_topics[c.topic] = sch
            unknown[sch] = unknown.get(sch, 0) + c.count
        elif c.topic not in used:
            unused[c.topic] = sch
    if unknown_topics:
        warnings["skipped_channels"] = dict(sorted(unknown_topics.items()))
        warnings["unknown_schema_messages"] = dict(sorted(unknown.items()))

    pass_ = _Pass(s, m, scene, out, files, sensors, chosen, box_key, need_cal, metadata_only)
    pass_.run(used)
    files.flush()  # every file written: the point counts read the key-frame clouds back
    warnings.update(pass_.warnings)
    sc = _assemble(s, m, scene, meta, keys, rule, pass_, warnings, split_lists, out,
                   custom_splits, tol)
    sc.source["unused_channels"] = dict(sorted(unused.items()))
    if metadata_only:
        sc.source["metadata_only"] = True
    version = s.metadata.get(EXPORT_RECORD, {}).get("version")
    if version:
        sc.source["version"] = version
    return sc


def _used_topics(s: Survey, m: Mapping, metadata_only: bool = False) -> set[str]:
    used = set(s.topics_of("tf"))
    if m.lidar is not None:
        used.add(m.lidar.topic)
    for cam in m.cameras:
        used.update((cam.topic, cam.calibration))
    if m.boxes.topic:
        used.add(m.boxes.topic)
    if metadata_only:
        used.update(s.topics_of("calibration"))
    return used


_SENSOR, _CALIB, _BOXES, _TF = 1, 2, 3, 4
#: Chunks read and decompressed ahead of the decoding (bounded memory).
PREFETCH = 3


class _Pass:
    """The one streaming pass over a file's messages (module docstring)."""

    def __init__(self, s: Survey, m: Mapping, scene: str, out: Path, files: _Files,
                 sensors: dict[str, tuple[str, str]],
                 chosen: dict[str, dict[int, tuple[int, bool]]], box_key: dict[int, int],
                 need_cal: dict[str, set[int]], metadata_only: bool = False) -> None:
        self.s, self.m, self.out, self.files = s, m, out, files
        self.scene_file = _SAFE.sub("_", scene) or "scene"
        self.sensors = sensors
        self.chosen = chosen
        self.box_key = box_key
        self.need_cal = need_cal
        self.metadata_only = metadata_only
        self.tree = TfTree(str(s.path), int(m.max_extrapolation_ms * 1e6))
        self.rows: list[_Row] = []
        #: calibration topic -> (log time, file position, calibration), in file order.
        self.calibs: dict[str, list[tuple[int, int, Calibration]]] = {}
        self.boxes = BoxColumns()
        #: metadata-only: every transform as (log time, parent, child, stamp), in log-time order.
        self.links: list[tuple[int, str, str, int]] = []
        # The transforms, as columns, added to the tree at the end (in log-time order).
        self._tf_parent: list[str] = []
        self._tf_child: list[str] = []
        self._tf_topic: list[str] = []
        self._tf_time = array("q")
        self._tf_log = array("q")
        self._tf_pos = array("q")
        self._tf_static = array("b")
        self._tf_geo = array("d")  # 7 per transform: x y z, w x y z
        self.warnings: dict[str, Any] = {}
        self._names: set[str] = set()
        self._taken: dict[str, set[int]] = {t: set() for t in sensors}
        self.nan_points = 0
        self.origin_points = 0
        self.dups = 0
        self.dropped_boxes = 0
        calib_topics = {c.calibration for c in m.cameras}
        self.roles: dict[int, int] = {}
        self.topic_of: dict[int, str] = {}
        self.schema_of: dict[int, str] = {}
        self.protobuf: set[int] = set()  # channels whose decoder takes a memoryview
        for cid, c in s.channels.items():
            if cid not in s.records:
                continue
            if c.topic in sensors:
                role = _SENSOR
            elif c.kind == "calibration" and (c.topic in calib_topics or metadata_only):
                role = _CALIB
            elif m.boxes.topic and c.topic == m.boxes.topic:
                role = _BOXES
            elif c.kind == "tf":
                role = _TF
            else:
                continue
            self.roles[cid] = role
            self.topic_of[cid] = c.topic
            self.schema_of[cid] = schema_name(s.records[cid][1])
            if c.message_encoding == "protobuf":
                self.protobuf.add(cid)

    # -- which messages --------------------------------------------------------------------
    def _wanted(self, cid: int, t: int) -> bool:
        role = self.roles.get(cid)
        if role == _SENSOR:
            topic = self.topic_of[cid]
            if t not in self.chosen[topic]:
                return False
            taken = self._taken[topic]
            if t in taken:
                self.dups += 1
                return False
            taken.add(t)
            return True
        if role == _CALIB:
            return self.metadata_only or t in self.need_cal.get(self.topic_of[cid], ())
        return role is not None

    def _picks(self, chunk: ChunkMessages, role_of: np.ndarray[Any, Any]
               ) -> list[tuple[int, int, int]]:
        keep = np.flatnonzero(role_of[chunk.channel] != 0)
        if not len(keep):
            return []
        return [(off, cid, t) for off, cid, t in zip(
            chunk.offset[keep].tolist(), chunk.channel[keep].tolist(),
            chunk.log_time[keep].tolist(), strict=True) if self._wanted(cid, t)]

    def run(self, topics: set[str]) -> None:
        """Read the file's wanted messages (module docstring)."""
        path = self.s.path
        decoders = Decoders(str(path))
        if self.s.indexed:
            role_of = np.zeros(1 << 16, dtype=np.int8)  # channel ids are uint16
            for cid, role in self.roles.items():
                role_of[cid] = role
            work = [(rank, chunk, picks) for rank, chunk in enumerate(self.s.chunks)
                    if (picks := self._picks(chunk, role_of))]  # a chunk of none: not read
            with open_file(path) as f:
                self._read_chunks(f, work, decoders)
        else:
            from mcap.reader import NonSeekingReader

            # Record by record in file order (the seeking reader's file order would first read
            # every chunk a chunk index lists: the whole file in memory).
            with open_file(path) as f:
                stream = NonSeekingReader(f, validate_crcs=True)
                for n, (_, channel, message) in enumerate(stream.iter_messages(
                        topics=sorted(topics), log_time_order=False)):
                    cid, t = channel.id, message.log_time
                    if cid in self.roles and self._wanted(cid, t):
                        self._message(cid, t, message.data, n, decoders)
        self._add_transforms()
        self.tree.finalize()
        for key, n in (("duplicate_sensor_messages_skipped", self.dups),
                       ("boxes_not_at_a_key_frame", self.dropped_boxes),
                       ("nan_points_dropped", self.nan_points),
                       ("origin_points_dropped", self.origin_points)):
            if n:
                self.warnings[key] = n

    # -- each message ------------------------------------------------------------------------
    def _message(self, cid: int, t: int, payload: bytes | memoryview, pos: int,
                 decoders: Decoders) -> None:
        channel, schema = self.s.records[cid]
        role = self.roles[cid]
        topic = self.topic_of[cid]
        sname = self.schema_of[cid]
        msg = decoders.decode(channel, schema, payload, t)
        if role == _SENSOR:
            sel = self.chosen[topic][t]
            if self.sensors[topic][1] == "lidar":
                self._cloud(topic, sname, msg, t, sel)
            else:
                self._image(topic, sname, msg, t, sel)
        elif role == _CALIB:
            cal = decode_calibration(msg, str(self.s.path), f"{topic} at {t} ns")
            self.calibs.setdefault(topic, []).append((t, pos, cal))
        elif role == _BOXES:
            k = self.box_key.get(t)
            if k is None:
                self.dropped_boxes += count_boxes(msg, sname)
                return
            start = len(self.boxes)
            decode_boxes(msg, sname, t, self.boxes)
            self.boxes.tag(start, k, t, pos)
        else:
            static = topic.rstrip("/").endswith("tf_static")
            for parent, child, ts, xyz, wxyz in transforms(msg, sname):
                self._tf_parent.append(parent)
                self._tf_child.append(child)
                self._tf_topic.append(topic)
                self._tf_time.append(ts or t)
                self._tf_log.append(t)
                self._tf_pos.append(pos)
                self._tf_static.append(static)
                self._tf_geo.extend(xyz)
                self._tf_geo.extend(wxyz)

    def _read_chunks(self, f: Any, work: list[tuple[int, ChunkMessages, list[Any]]],
                     decoders: Decoders) -> None:
        """Handle the wanted messages of the chunks in ``work``.

        Each chunk is read, decompressed and CRC-checked by a worker thread ahead of the
        decoding (:data:`PREFETCH` chunks).
        """
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lt3d-mcap-chunks")
        ahead: deque[tuple[int, list[Any], Future[bytes]]] = deque()
        todo = iter(work)

        def more() -> None:
            nxt = next(todo, None)
            if nxt is not None:
                ahead.append((nxt[0], nxt[2], pool.submit(read_chunk, f, nxt[1])))

        try:
            for _ in range(PREFETCH):
                more()
            while ahead:
                rank, picks, fut = ahead.popleft()
                data = memoryview(fut.result())
                more()
                for off, cid, t in picks:
                    _, payload = message_at(data, off, cid, t)
                    self._message(cid, t, payload if cid in self.protobuf else bytes(payload),
                                  (rank << 32) | off, decoders)
                del data
                self.files.submit()  # the chunk's files, in one batch
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _add_transforms(self) -> None:
        """The transforms read, to the tree, in log-time order (then file order)."""
        n = len(self._tf_time)
        if not n:
            return
        log_ns = np.frombuffer(self._tf_log, dtype=np.int64)
        order = (np.lexsort((np.frombuffer(self._tf_pos, dtype=np.int64), log_ns))
                 if self.s.out_of_order else np.arange(n))
        geo = np.frombuffer(self._tf_geo, dtype=np.float64).reshape(n, 7)[order]
        parents = [self._tf_parent[i] for i in order.tolist()]
        children = [self._tf_child[i] for i in order.tolist()]
        times = np.frombuffer(self._tf_time, dtype=np.int64)[order]
        logs = log_ns[order]
        topics = self._tf_topic

        def where(i: int) -> str:
            return f"{topics[int(order[i])]} at {int(logs[i])} ns"

        self.tree.add_batch(parents, children, times, geo[:, :3], geo[:, 3:],
                            np.frombuffer(self._tf_static, dtype=np.int8)[order].astype(bool),
                            where)
        if self.metadata_only:
            self.links = [(int(lg), p.lstrip("/"), c.lstrip("/"), int(t)) for lg, p, c, t in
                          zip(logs.tolist(), parents, children, times.tolist(), strict=True)]

    def _file(self, channel: str, key: bool, stamp: int, ext: str) -> str:
        folder = "samples" if key else "sweeps"
        stem = f"{self.scene_file}__{channel}__{(stamp + 500) // 1000}"
        name = f"{folder}/{channel}/{stem}.{ext}"
        n = 1
        while name in self._names:
            name = f"{folder}/{channel}/{stem}-{n}.{ext}"
            n += 1
        self._names.add(name)
        return name

    def _cloud(self, topic: str, sname: str, msg: Any, t: int, sel: tuple[int, bool]) -> None:
        assert self.m.lidar is not None
        channel = self.m.lidar.channel
        cloud = decode_cloud(msg, sname, drop_origin=self.m.lidar.drop_origin_points,
                             origin=str(self.s.path), where=f"{topic} at {t} ns")
        self.nan_points += cloud.dropped_nan
        self.origin_points += cloud.dropped_origin
        stamp = header_stamp_ns(msg) or t
        rel = self._file(channel, sel[1], stamp, "pcd.bin")
        self.files.write(rel, np.ascontiguousarray(cloud.points, dtype="<f4"))
        self.rows.append(_Row(channel, "lidar", topic, sel[1], sel[0], t, stamp, frame_id(msg),
                              rel, "pcd", pose_wxyz=cloud.pose_wxyz, pose_xyz=cloud.pose_xyz))

    def _image(self, topic: str, sname: str, msg: Any, t: int, sel: tuple[int, bool]) -> None:
        channel = self.sensors[topic][0]
        img = encode_image(msg, sname, str(self.s.path), f"{topic} at {t} ns")
        stamp = header_stamp_ns(msg) or t
        rel = self._file(channel, sel[1], stamp, img.ext)
        self.files.write(rel, img.data)
        self.rows.append(_Row(channel, "camera", topic, sel[1], sel[0], t, stamp, frame_id(msg),
                              rel, img.ext, img.width or None, img.height or None))

    # -- metadata-only records ----------------------------------------------------------------
    def metadata_rows(self, ego: str, keys: NDArrayI64, tol: int) -> int:
        """Add the key-frame sensor records of a metadata-only export (module docstring).

        One per ``ego -> frame`` transform logged at a key frame (channel = the frame
        upper-cased); a camera when a calibration of that frame is logged there, a LiDAR or a
        radar by its name. Returns the number of such transforms of no known modality (left
        out).
        """
        key_of = {t: k for k, t in enumerate(keys.tolist())}

        def key_index(t: int) -> int | None:
            k = key_of.get(t)
            if k is None and len(keys):
                j = int(nearest_key(np.asarray([t], dtype=np.int64), keys)[0])
                k = j if abs(int(keys[j]) - t) <= tol else None
            return k

        cal_at: dict[tuple[int, str], Calibration] = {}
        for items in self.calibs.values():
            for t, _, c in sorted(items, key=lambda it: (it[0], it[1])):
                k = key_index(t)
                if k is not None:
                    cal_at.setdefault((k, c.frame_id), c)
        seen: set[tuple[int, str]] = set()
        other = 0
        for t, parent, child, stamp in self.links:
            if parent != ego or child == ego:
                continue
            k = key_index(t)
            channel = _SAFE.sub("_", child).upper()
            if k is None or (k, channel) in seen:
                continue
            seen.add((k, channel))
            cal = cal_at.get((k, child))
            modality = ("camera" if cal is not None else "radar" if channel.startswith("RADAR")
                        else "lidar" if channel.startswith("LIDAR") else None)
            if modality is None:
                other += 1
                continue
            ext, fmt = {"camera": ("jpg", "jpg"), "lidar": ("pcd.bin", "pcd"),
                        "radar": ("pcd", "pcd")}[modality]
            row = _Row(channel, modality, "/tf", True, k, t, stamp, child,
                       self._file(channel, True, stamp, ext), fmt, written=False)
            if cal is not None:
                row.intrinsic = cal.k
                row.width, row.height = (cal.width, cal.height) if cal.width > 0 and \
                    cal.height > 0 else (None, None)
            self.rows.append(row)
        return other


def _quat_ok(q: NDArrayF64, what: str, path: str, where: Callable[[int], str]) -> NDArrayF64:
    norm = np.sqrt(np.sum(q * q, axis=1))
    zero = norm == 0
    q = q.copy()
    q[zero] = (1.0, 0.0, 0.0, 0.0)
    bad = np.flatnonzero(~zero & (np.abs(norm - 1.0) > UNIT_QUATERNION_TOL))
    if len(bad):
        i = int(bad[0])
        raise InputError(f"expected a unit quaternion for the {what}, got "
                         f"{q[i].tolist()} (w, x, y, z; norm {norm[i]:.6g})", file=path,
                         record=where(i), field="orientation")
    return q


def _assemble(s: Survey, m: Mapping, scene: str, meta: dict[str, str], keys: NDArrayI64,
              rule: str, p: _Pass, warnings: dict[str, Any], split_lists: SplitLists,
              out: Path, custom_splits: bool = False, tol: int = 0) -> Scene:
    """The scene's tables from the pass (poses, calibrations, boxes, tokens)."""
    path = str(s.path)
    tree = p.tree
    rows = p.rows
    lidar_rows = [r for r in rows if r.modality == "lidar"]
    first_frame = lidar_rows[0].frame if lidar_rows else (rows[0].frame if rows else None)
    g, ego = detect_frames(m, tree.frames, tree.root, first_frame)
    if ego != g:
        tree.check_path(g, ego, "the ego frame")
    if p.metadata_only:
        other = p.metadata_rows(ego, keys, tol)
        if other:
            warnings["transforms_of_no_sensor"] = other
    scene_token = meta.get("scene_token") or meta.get("token") or _token("mcap", scene,
                                                                          s.path.name)
    # Record tokens written by `lt3d export mcap` (used when its samples are these key frames).
    tokens = s.metadata.get(TOKENS_RECORD, {})
    if sum(1 for k in tokens if k.startswith("sample.")) != len(keys):
        tokens = {}
    # -- sensor rows: frames, poses, calibrations --------------------------------------
    cals = _camera_calibrations(p, m, path)
    checked: set[str] = set()
    for i, r in enumerate(rows):
        cal = cals.get(i)
        if not r.frame and cal is not None:
            r.frame = cal.frame_id
        if not r.frame:
            raise InputError(f"the {r.channel} message logged at {r.log_ns} ns has no frame_id",
                             file=path, record=r.topic, field="frame_id")
        if r.frame not in checked:
            tree.check_path(g, r.frame, f"{r.channel} sensor frame, topic {r.topic}")
            checked.add(r.frame)
        if cal is not None:
            r.intrinsic = cal.k
            if cal.width > 0 and cal.height > 0:
                r.width, r.height = cal.width, cal.height
            elif r.width is None and r.written:
                r.width, r.height = image_size((out / r.file_path).read_bytes())
    stamps = np.asarray([r.stamp_ns for r in rows], dtype=np.int64)
    ego_q, ego_t = tree.lookup(g, ego, stamps)
    sen_q = np.zeros((len(rows), 4))
    sen_t = np.zeros((len(rows), 3))
    by_frame: dict[str, list[int]] = {}
    for i, r in enumerate(rows):
        by_frame.setdefault(r.frame, []).append(i)
    for frame in sorted(by_frame):
        idx = np.asarray(by_frame[frame], dtype=np.int64)
        q, t = tree.lookup(ego, frame, stamps[idx])
        sen_q[idx], sen_t[idx] = q, t
    # A Foxglove cloud's own pose in its frame_id: ego_SE3_cloud = ego_SE3_frame * frame_SE3_cloud.
    pq = _quat_ok(np.asarray([r.pose_wxyz for r in rows], dtype=np.float64).reshape(-1, 4),
                  "point cloud pose", path, lambda i: rows[i].topic)
    pt = np.asarray([r.pose_xyz for r in rows], dtype=np.float64).reshape(-1, 3)
    moved = np.any(pt != 0, axis=1) | np.any(pq != (1.0, 0.0, 0.0, 0.0), axis=1)
    if moved.any():
        sen_t[moved] = sen_t[moved] + quat_rotate(sen_q[moved], pt[moved])
        sen_q[moved] = quat_multiply(sen_q[moved], pq[moved])
    if tree.extrapolated:
        warnings["pose_lookups_extrapolated"] = tree.extrapolated
    # -- samples -----------------------------------------------------------------------
    n = len(keys)
    sample_tokens = [tokens.get(f"sample.{i}") or _token(scene_token, "sample", int(k))
                     for i, k in enumerate(keys.tolist())]
    order = {ch: i for i, ch in enumerate(
        ([m.lidar.channel] if m.lidar else []) + [c.channel for c in m.cameras])}
    for _, ch in sorted({(_MODALITY_ORDER.get(r.modality, 9), r.channel) for r in rows
                         if r.channel not in order}):  # metadata-only records
        order[ch] = len(order)
    rows_idx = sorted(range(len(rows)), key=lambda i: (rows[i].sample, order[rows[i].channel],
                                                       rows[i].stamp_ns, rows[i].log_ns))
    sd_tokens = [tokens.get(f"sample_data.{r.sample}.{r.channel}" if r.key else
                            f"sweep.{r.channel}.{(r.stamp_ns + 500) // 1000}")
                 or _token(scene_token, "sample_data", r.channel, r.log_ns, r.file_path)
                 for r in rows]
    lidar_key: dict[int, int] = {}
    for i in rows_idx:
        r = rows[i]
        if r.key and r.modality == "lidar" and r.sample not in lidar_key:
            lidar_key[r.sample] = i
    sample_ts = np.empty(n, dtype=np.int64)
    for k in range(n):
        li = lidar_key.get(k)
        sample_ts[k] = rows[li].stamp_ns if li is not None else int(keys[k])
    if len(lidar_key) < n and m.lidar is not None:
        warnings["samples_without_lidar_top_keyframe"] = n - len(lidar_key)
    # Sample ego pose: the key-frame LiDAR's; else the tree's at the sample time.
    s_q, s_t = tree.lookup(g, ego, sample_ts) if n else (np.zeros((0, 4)), np.zeros((0, 3)))
    for k, i in lidar_key.items():
        s_q[k], s_t[k] = ego_q[i], ego_t[i]
    if tree.held:
        warnings["pose_lookups_held_at_an_end"] = tree.held
    ts_us = (sample_ts + 500) // 1000
    splits = split_lists.splits_of(scene)
    primary = primary_split(splits, split_lists, s.metadata.get(EXPORT_RECORD, {}).get("version"),
                            custom_splits)
    samples = pa.table({
        "sample_token": sample_tokens,
        "scene_token": [scene_token] * n,
        "scene_name": [scene] * n,
        "sample_index": pa.array(np.arange(n, dtype=np.int32)),
        "timestamp_us": pa.array(ts_us),
        "split": pa.array([primary] * n, pa.string()),
        "splits": pa.array([list(splits)] * n, pa.list_(pa.string())),
        "prev": pa.array([sample_tokens[k - 1] if k else None for k in range(n)], pa.string()),
        "next": pa.array([sample_tokens[k + 1] if k + 1 < n else None for k in range(n)],
                         pa.string()),
        "lidar_token": pa.array([sd_tokens[lidar_key[k]] if k in lidar_key else None
                                 for k in range(n)], pa.string()),
        **_pose_cols("ego", s_q, s_t),
    })
    # -- sensors / sweeps --------------------------------------------------------------
    chain: dict[str, list[int]] = {}
    for i in sorted(range(len(rows)), key=lambda i: (rows[i].channel, rows[i].stamp_ns,
                                                     rows[i].log_ns)):
        chain.setdefault(rows[i].channel, []).append(i)
    prev: dict[int, str | None] = {}
    nxt: dict[int, str | None] = {}
    for ids in chain.values():
        for j, i in enumerate(ids):
            prev[i] = sd_tokens[ids[j - 1]] if j else None
            nxt[i] = sd_tokens[ids[j + 1]] if j + 1 < len(ids) else None
    tables = {}
    for table, key in (("sensors", True), ("sweeps", False)):
        ids = [i for i in rows_idx if rows[i].key is key]
        sel = np.asarray(ids, dtype=np.int64)
        rr = [rows[i] for i in ids]
        tables[table] = pa.table({
            "sample_data_token": [sd_tokens[i] for i in ids],
            "sample_token": [sample_tokens[r.sample] for r in rr],
            "channel": [r.channel for r in rr],
            "modality": [r.modality for r in rr],
            "is_key_frame": pa.array([key] * len(rr), pa.bool_()),
            "timestamp_us": pa.array([(r.stamp_ns + 500) // 1000 for r in rr], pa.int64()),
            "file_path": [r.file_path for r in rr],
            "fileformat": [r.fileformat for r in rr],
            "width_px": pa.array([r.width for r in rr], pa.int32()),
            "height_px": pa.array([r.height for r in rr], pa.int32()),
            **_pose_cols("ego", ego_q[sel] if len(sel) else np.zeros((0, 4)),
                         ego_t[sel] if len(sel) else np.zeros((0, 3))),
            **_pose_cols("sensor", sen_q[sel] if len(sel) else np.zeros((0, 4)),
                         sen_t[sel] if len(sel) else np.zeros((0, 3))),
            "camera_intrinsic": pa.array([list(r.intrinsic) if r.intrinsic else None
                                          for r in rr], pa.list_(pa.float64(), 9)),
            "prev": pa.array([prev[i] for i in ids], pa.string()),
            "next": pa.array([nxt[i] for i in ids], pa.string()),
            "ego_pose_token": [
                (tokens.get(f"ego_pose.{r.sample}.{r.channel}") if key else None)
                or _token(scene_token, "ego_pose", r.stamp_ns) for r in rr],
            "calibrated_sensor_token": [
                (tokens.get(f"calibrated_sensor.{r.sample}.{r.channel}") if key else None)
                or _token(scene_token, "calibrated_sensor", r.channel,
                       *np.round(sen_t[i], 9).tolist(), *np.round(sen_q[i], 12).tolist(),
                       *(r.intrinsic or ()))
                for i, r in zip(ids, rr, strict=True)],
        })
    # -- annotations -------------------------------------------------------------------
    ann = _annotations(s, m, p, g, scene_token, sample_tokens, ts_us, lidar_key, rows,
                       ego_q, ego_t, sen_q, sen_t, out, warnings)
    scenes = pa.table({
        "scene_token": [scene_token],
        "scene_name": [scene],
        "description": pa.array([meta.get("description")], pa.string()),
        "log_token": [meta.get("log_token") or _token("mcap-log", scene_token)],
        "location": pa.array([meta.get("location")], pa.string()),
        "vehicle": pa.array([meta.get("vehicle")], pa.string()),
        "date_captured": pa.array([meta.get("date_captured")], pa.string()),
        "nbr_samples": pa.array([n], pa.int32()),
        "first_sample_token": pa.array([sample_tokens[0] if n else None], pa.string()),
        "last_sample_token": pa.array([sample_tokens[-1] if n else None], pa.string()),
        "split": pa.array([primary], pa.string()),
        "splits": pa.array([list(splits)], pa.list_(pa.string())),
    })
    source = {
        "file": str(s.path.resolve()),
        "file_name": s.path.name,
        "bytes": s.path.stat().st_size,
        "mtime_ns": s.path.stat().st_mtime_ns,
        **s.crcs,
        "scene_name": scene,
        "profile": s.profile,
        "library": s.library,
        "global_frame": g,
        "ego_frame": ego,
        "key_frame_rule": rule,
        "mapping": m.doc(),
        "warnings": {k: v for k, v in sorted(warnings.items())},
    }
    return Scene(scene, source, scenes, samples, tables["sensors"], tables["sweeps"], ann,
                 warnings, m)


def primary_split(splits: Sequence[str], split_lists: SplitLists, version: str | None,
                  custom: bool) -> str | None:
    """A scene's ``split`` among the splits it is in (module docstring).

    With a nuScenes ``version`` (an ``lt3d-export`` record's): the first of them in the order the
    split lists give that version, as ``lt3d ingest nuscenes`` (with user split lists and a
    version they do not name, every list in order; with the official lists, none: NULL).
    Without: the first of them in the lists' order.
    """
    if not version:
        return next(iter(splits), None)
    order = split_lists.versions.get(version, tuple(split_lists.splits) if custom else ())
    return next((sp for sp in order if sp in splits), None)


def _camera_calibrations(p: _Pass, m: Mapping, path: str) -> dict[int, Calibration]:
    """Row index -> the calibration of each camera row of a mapped camera.

    Its calibration topic's message nearest in log time (a tie: the earlier; of one log time,
    the first in the file). Rows of metadata-only records carry theirs already.

    Raises:
        InputError: a camera whose calibration topic gave no decodable calibration.
    """
    out: dict[int, Calibration] = {}
    by_topic = {c.topic: c for c in m.cameras}
    want: dict[str, list[int]] = {}
    for i, r in enumerate(p.rows):
        if r.modality == "camera" and r.intrinsic is None and r.topic in by_topic:
            want.setdefault(r.topic, []).append(i)
    for topic, idx in want.items():
        cam = by_topic[topic]
        items = sorted(p.calibs.get(cam.calibration, []), key=lambda it: (it[0], it[1]))
        if not items:
            raise InputError(f"camera {cam.channel} ({cam.topic}) has no calibration: no "
                             f"decodable message on {cam.calibration!r}", file=path,
                             record=cam.topic)
        times = np.asarray([it[0] for it in items], dtype=np.int64)
        first = np.concatenate([[True], times[1:] != times[:-1]])  # of one time, the first
        kept = np.flatnonzero(first)
        at = np.asarray([p.rows[i].log_ns for i in idx], dtype=np.int64)
        pick = kept[nearest_times(times[kept], at)]
        for i, j in zip(idx, pick.tolist(), strict=True):
            out[i] = items[j][2]
    return out


def _pose_cols(prefix: str, q: NDArrayF64, t: NDArrayF64) -> dict[str, pa.Array]:
    return {
        f"{prefix}_tx_m": pa.array(t[:, 0], pa.float64()),
        f"{prefix}_ty_m": pa.array(t[:, 1], pa.float64()),
        f"{prefix}_tz_m": pa.array(t[:, 2], pa.float64()),
        f"{prefix}_qw": pa.array(q[:, 0], pa.float64()),
        f"{prefix}_qx": pa.array(q[:, 1], pa.float64()),
        f"{prefix}_qy": pa.array(q[:, 2], pa.float64()),
        f"{prefix}_qz": pa.array(q[:, 3], pa.float64()),
    }


def _strings(values: list[str | None], order: NDArrayI64) -> pa.Array:
    """A per-box string column in box order."""
    arr = pa.array(values, pa.string())
    return arr.take(pa.array(order)) if len(arr) else arr


def _annotations(s: Survey, m: Mapping, p: _Pass, g: str, scene_token: str,
                 sample_tokens: list[str], ts_us: NDArrayI64, lidar_key: TMapping[int, int],
                 rows: list[_Row], ego_q: NDArrayF64, ego_t: NDArrayF64, sen_q: NDArrayF64,
                 sen_t: NDArrayF64, out: Path, warnings: dict[str, Any]) -> pa.Table:
    """The scene's annotation rows, as ``finish_annotations`` takes them (columns throughout)."""
    path = str(s.path)
    tree = p.tree
    bx = p.boxes
    nb = len(bx)
    if not nb:
        return _empty_annotations()
    order = bx.order()  # sample, then message (log time, position), then in-message order
    geo = bx.geometry_array()[order]
    centre = np.ascontiguousarray(geo[:, 0:3])
    lwh = np.ascontiguousarray(geo[:, 7:10])

    def where(i: int) -> str:
        key = bx.key[int(order[i])]
        return f"{m.boxes.topic} entity {key or '#' + str(i)}"

    quat = _quat_ok(np.ascontiguousarray(geo[:, 3:7]), "box", path, where)
    bad = np.flatnonzero(~(np.isfinite(centre).all(axis=1) & np.isfinite(lwh).all(axis=1)
                           & (lwh > 0).all(axis=1)))
    if len(bad):
        i = int(bad[0])
        raise InputError(f"expected a finite box with positive sizes, got centre "
                         f"{centre[i].tolist()} size {lwh[i].tolist()}", file=path,
                         record=where(i), field="size")
    # To the global frame, each box at its own time.
    frames = pa.array(bx.frame, pa.string()).take(pa.array(order)).dictionary_encode()
    frame_code = frames.indices.to_numpy(zero_copy_only=False)
    times = bx.ints("time_ns")[order]
    for c, frame in sorted(enumerate(frames.dictionary.to_pylist()), key=lambda it: it[1]):
        idx = np.flatnonzero(frame_code == c)
        if frame == g:
            continue
        if not frame:
            raise InputError("a box has no frame_id", file=path, record=where(int(idx[0])),
                             field="frame_id")
        tree.check_path(g, frame, f"box frame, topic {m.boxes.topic}")
        q, t = tree.lookup(g, frame, times[idx])
        centre[idx] = t + quat_rotate(q, centre[idx])
        quat[idx] = quat_multiply(q, quat[idx])
    sample_of = bx.ints("sample")[order]
    # Categories (through the mapping's names), instances, tokens: per distinct value.
    cat = pa.array(bx.category, pa.string()).take(pa.array(order)).dictionary_encode()
    cats = m.boxes.categories
    names = [cats.get(c, c) if c else NO_CATEGORY for c in cat.dictionary.to_pylist()]
    cat_code = pc.fill_null(cat.indices, len(names)).to_numpy(zero_copy_only=False)
    raw = pa.array([*names, NO_CATEGORY], pa.string()).take(pa.array(cat_code))
    keys = pa.array(bx.key, pa.string()).take(pa.array(order)).dictionary_encode()
    key_tokens = [_token(scene_token, "instance", k) for k in keys.dictionary.to_pylist()]
    given = _strings(bx.instance_token, order)
    inst_arr = pc.coalesce(given, pa.array(key_tokens, pa.string()).take(keys.indices))
    if inst_arr.null_count:  # no token, no key: each box its own instance
        inst_list = inst_arr.to_pylist()
        inst_arr = pa.array([v if v is not None else _token(scene_token, "instance", "box", i)
                             for i, v in enumerate(inst_list)], pa.string())
    ann_given = _strings(bx.annotation_token, order)
    if ann_given.null_count:
        ann_list = ann_given.to_pylist()
        ann_arr = pa.array([v or _token(scene_token, "annotation", sample_tokens[k], i)
                            for i, (v, k) in enumerate(zip(ann_list, sample_of.tolist(),
                                                           strict=True))], pa.string())
    else:
        ann_arr = ann_given
    # Tracks: prev / next within each instance, by sample time (then box order).
    inst_code = inst_arr.dictionary_encode().indices.to_numpy(zero_copy_only=False)
    track = np.lexsort((np.arange(nb), ts_us[sample_of], inst_code))
    same = inst_code[track[1:]] == inst_code[track[:-1]]
    prev_row = np.full(nb, -1, dtype=np.int64)
    next_row = np.full(nb, -1, dtype=np.int64)
    prev_row[track[1:][same]] = track[:-1][same]
    next_row[track[:-1][same]] = track[1:][same]
    repeated = int(np.count_nonzero(same & (sample_of[track[1:]] == sample_of[track[:-1]])))
    if repeated:
        warnings["instances_repeated_in_a_sample"] = repeated
    # num_lidar_pts from the key-frame cloud when the box does not carry it.
    npts = bx.ints("num_lidar_pts")[order]
    rot = _rotmats(quat)
    for k in np.unique(sample_of[npts == UNKNOWN_COUNT]).tolist():
        idx = np.flatnonzero((sample_of == k) & (npts == UNKNOWN_COUNT))
        li = lidar_key.get(int(k))
        if li is None or not rows[li].written:
            npts[idx] = 0
            continue
        i = li
        pts = np.fromfile(out / rows[i].file_path, dtype="<f4").reshape(-1, 5)[:, :3]
        pts64 = pts.astype(np.float64)
        # global_SE3_lidar = global_SE3_ego * ego_SE3_lidar
        gq = quat_multiply(ego_q[i], sen_q[i])
        gt = ego_t[i] + quat_rotate(ego_q[i], sen_t[i])
        r = _rotmats(gq[None])[0]
        pg = np.empty_like(pts64)
        for axis in range(3):  # pts @ R.T + t, without a BLAS call
            pg[:, axis] = (pts64[:, 0] * r[axis, 0] + pts64[:, 1] * r[axis, 1]
                           + pts64[:, 2] * r[axis, 2] + gt[axis])
        npts[idx] = points_in_boxes(pg, centre[idx], rot[idx], 0.5 * lwh[idx])
    radar = bx.ints("num_radar_pts")[order]
    radar[radar == UNKNOWN_COUNT] = 0
    ann_tokens = ann_arr
    prev_tok = ann_tokens.take(pa.array(np.where(prev_row >= 0, prev_row, 0))).to_numpy(
        zero_copy_only=False)
    next_tok = ann_tokens.take(pa.array(np.where(next_row >= 0, next_row, 0))).to_numpy(
        zero_copy_only=False)
    sample_arr = pa.array(sample_tokens, pa.string()).take(pa.array(sample_of))
    return pa.table({
        "annotation_token": ann_tokens,
        "sample_token": sample_arr,
        "scene_token": pa.repeat(pa.scalar(scene_token, pa.string()), nb),
        "instance_token": inst_arr,
        "table_index": pa.array(np.arange(nb, dtype=np.int64)),
        "raw_category": raw,
        "tx_m": centre[:, 0], "ty_m": centre[:, 1], "tz_m": centre[:, 2],
        "length_m": lwh[:, 0], "width_m": lwh[:, 1], "height_m": lwh[:, 2],
        "qw": quat[:, 0], "qx": quat[:, 1], "qy": quat[:, 2], "qz": quat[:, 3],
        "num_lidar_pts": pa.array(npts.astype(np.int32)),
        "num_radar_pts": pa.array(radar.astype(np.int32)),
        "visibility_token": _strings(bx.visibility_token, order),
        "visibility_level": _strings(bx.visibility, order),
        "attribute_tokens": bx.attribute_lists(order),
        "prev": pa.array(np.where(prev_row >= 0, prev_tok, None), pa.string()),
        "next": pa.array(np.where(next_row >= 0, next_tok, None), pa.string()),
        "prev_row": pa.array(prev_row),
        "next_row": pa.array(next_row),
        "sample_timestamp": pa.array(ts_us[sample_of].astype(np.float64)),
    })


def _rotmats(q: NDArrayF64) -> NDArrayF64:
    from lt3d.geometry.se3 import quat_to_rotmat

    if not len(q):
        return np.zeros((0, 3, 3))
    return quat_to_rotmat(q)


def _empty_annotations() -> pa.Table:
    f64 = pa.float64()
    cols: dict[str, pa.Array] = {
        "annotation_token": pa.array([], pa.string()),
        "sample_token": pa.array([], pa.string()),
        "scene_token": pa.array([], pa.string()),
        "instance_token": pa.array([], pa.string()),
        "table_index": pa.array([], pa.int64()),
        "raw_category": pa.array([], pa.string()),
    }
    for c in ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz"):
        cols[c] = pa.array([], f64)
    cols.update({
        "num_lidar_pts": pa.array([], pa.int32()),
        "num_radar_pts": pa.array([], pa.int32()),
        "visibility_token": pa.array([], pa.string()),
        "visibility_level": pa.array([], pa.string()),
        "attribute_tokens": pa.array([], pa.list_(pa.string())),
        "prev": pa.array([], pa.string()),
        "next": pa.array([], pa.string()),
        "prev_row": pa.array([], pa.int64()),
        "next_row": pa.array([], pa.int64()),
        "sample_timestamp": pa.array([], f64),
    })
    return pa.table(cols)
