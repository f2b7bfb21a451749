"""AV2 detection files (3D): av2's ego-frame box table, one row per box, as a ``.feather``.

Columns (av2's ``evaluate`` and leaderboard layout, shared spec lt3d_reference.md section 5):
``tx_m, ty_m, tz_m, length_m, width_m, height_m, qw, qx, qy, qz`` (the box in the **ego frame**
of its sweep, centre at the box's middle, scalar-first quaternion), ``score``, ``log_id``,
``timestamp_ns``, ``category``; optionally ``vx, vy`` (ego-frame velocity, as the LT3D CSVs
have; both or neither). Other columns are ignored.

Import (:func:`read_av2`): the file is read and validated by
:func:`lt3d.io.av2.boxes.read_av2_boxes` (``kind="dts"``, the reader of ``lt3d evaluate``); each
row's sweep ``(log_id, timestamp_ns)`` is a sample of the
dataset (an ``lt3d ingest av2`` dataset) through :func:`lt3d.io.av2.ingest.sample_token`, and
it must be in the split; the box goes to the global (city) frame with that sample's pose
(``samples.ego_*``, ``city_SE3_egovehicle`` at the sweep): centre ``t + R c``, rotation
``q_pose * q_box``; the velocity ``(vx, vy, 0)`` is rotated by ``R`` and its x, y kept (the box
moves in the ego's ground plane), so the map is exactly invertible; no ``vx, vy``: NaN.
``category`` is the class (of ``av2-lt3d``); ``detection_index`` is the position of the row
among its sweep's rows in file order. Refused (naming the file, the row and the field): a file
that is not feather, a missing column, a wrong dtype, a null, NaN or infinity in the geometry or
the score, a sweep that is not a sample of the dataset or not in the split (naming the row, the
``log_id`` and the ``timestamp_ns``), a category that is not a class of the taxonomy.

Export (:func:`write_av2`): the inverse, rows by sample (sample-table order: log, time) then
``detection_index``; ``vx, vy`` are written when any detection has a velocity. The file is
written by :func:`lt3d.io.av2.boxes.write_av2_boxes` (feather, atomically): the same table gives
the same bytes. Import
-> export gives the original values (to rounding: 1e-9 m) and rows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.detections.formats.common import check_output_file, first, not_in_split
from lt3d.detections.lookup import check_taxonomy
from lt3d.detections.tables import Detections3D, DetectionValueError, positions_within
from lt3d.errors import InputError
from lt3d.io.store import Dataset
from lt3d.typing import NDArrayF64

#: The default taxonomy of AV2 detection files.
TAXONOMY = "av2-lt3d"
#: Box columns in av2's order; then score and the sweep key.
BOX_COLUMNS = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
_POSE = ("ego_tx_m", "ego_ty_m", "ego_tz_m", "ego_qw", "ego_qx", "ego_qy", "ego_qz")


def check_av2_dataset(dataset: Dataset) -> None:
    """Refuse a dataset not ingested by ``lt3d ingest av2`` (its samples have no AV2 keys).

    Raises:
        InputError: naming the dataset and its kind.
    """
    kind = dataset.manifest.get("kind")
    if kind != "av2":
        raise InputError(f"expected an AV2 dataset (lt3d ingest av2) for AV2 detection files, "
                         f"got dataset {dataset.name!r} of kind {kind!r}",
                         file=str(dataset.path / "_manifest.json"), field="kind")


def _samples(dataset: Dataset, split: str | None) -> pa.Table:
    """The samples with their poses (and whether each is in ``split``)."""
    from lt3d.io.store import in_split

    t = dataset.read("samples", columns=["sample_token", "scene_token", "splits", *_POSE])
    mask = (in_split(t.column("splits"), split) if split is not None
            else pa.array(np.ones(t.num_rows, dtype=bool)))
    return t.append_column("in_split", mask)


def _stack(table: pa.Table, names: Any) -> NDArrayF64:
    """Columns of a table as an (N, k) float64 array."""
    out = np.empty((table.num_rows, len(names)), dtype=np.float64)
    for k, c in enumerate(names):
        out[:, k] = table.column(c).to_numpy()
    return out


def _pose(samples: pa.Table, rows: Any) -> tuple[NDArrayF64, NDArrayF64]:
    """The sample poses ``(q, t)`` at ``rows`` of ``samples``."""
    idx = np.asarray(rows, dtype=np.int64)
    q = _stack(samples, _POSE[3:])[idx]
    t = _stack(samples, _POSE[:3])[idx]
    return q, t


def read_av2(path: str | Path, dataset: Dataset, split: str,
             taxonomy: str = TAXONOMY) -> Detections3D:
    """Import an AV2 detection file (module docstring).

    Raises:
        InputError: bad input, naming the file, the row and the field.
    """
    from lt3d.io.av2.boxes import read_av2_boxes
    from lt3d.io.av2.ingest import sample_tokens
    from lt3d.mcap.tf import quat_multiply, quat_rotate

    origin = str(path)
    check_av2_dataset(dataset)
    check_taxonomy(dataset, taxonomy)
    table = read_av2_boxes(Path(path), "dts")
    has_v = [c in table.column_names for c in ("vx", "vy")]
    if any(has_v) and not all(has_v):
        raise InputError("expected both velocity columns vx and vy, or neither", file=origin,
                         field="vy" if has_v[0] else "vx")
    n = table.num_rows
    vel = np.full((n, 2), np.nan)
    if all(has_v):
        for k, c in enumerate(("vx", "vy")):
            col = table.column(c)
            if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
                raise InputError(f"expected a floating-point column, got {col.type}",
                                 file=origin, field=c)
            v = np.asarray(pc.fill_null(col.cast(pa.float64()), np.nan).to_numpy(
                zero_copy_only=False), dtype=np.float64)
            row = first(np.isinf(v))
            if row is not None:
                raise InputError(f"expected a finite velocity or NaN, got {v[row]!r}",
                                 file=origin, record=f"row {row}", field=c)
            vel[:, k] = v
    logs = table.column("log_id")
    ts = table.column("timestamp_ns").to_numpy()
    tokens = sample_tokens(logs, ts)
    samples = _samples(dataset, split)
    pos = pc.index_in(tokens, value_set=samples.column("sample_token"))
    known = np.asarray(pos.is_valid().to_numpy(zero_copy_only=False))
    row = first(~known)
    if row is not None:
        raise InputError(
            f"expected a sweep of dataset {dataset.name!r}, got log_id {logs[row].as_py()!r} "
            f"timestamp_ns {int(ts[row])}, which is no sample of it", file=origin,
            record=f"row {row} (log_id {logs[row].as_py()}, timestamp_ns {int(ts[row])})",
            field="timestamp_ns")
    pos_np = np.asarray(pos.to_numpy(zero_copy_only=False), dtype=np.int64)
    inside = np.asarray(samples.column("in_split").combine_chunks().take(
        pa.array(pos_np)).to_numpy(zero_copy_only=False))
    row = first(~inside)
    if row is not None:
        tok = tokens[row].as_py()
        raise InputError(
            f"expected a sweep of split {split!r}, {not_in_split(dataset, tok)}", file=origin,
            record=f"row {row} (log_id {logs[row].as_py()}, timestamp_ns {int(ts[row])})",
            field="timestamp_ns")
    q_p, t_p = _pose(samples, pos_np)
    centre = _stack(table, ("tx_m", "ty_m", "tz_m"))
    quat = _stack(table, ("qw", "qx", "qy", "qz"))
    g_c = t_p + quat_rotate(q_p, centre) if n else np.zeros((0, 3))
    g_q = quat_multiply(q_p, quat) if n else np.zeros((0, 4))
    g_v = _rotate_xy(q_p, vel) if n and all(has_v) else vel
    scenes = samples.column("scene_token").combine_chunks().take(pa.array(pos_np))
    out = pa.table({
        "sample_token": tokens,
        "scene_token": scenes,
        "detection_index": pa.array(positions_within(tokens).astype(np.int32)),
        "class_name": table.column("category"),
        "score": table.column("score"),
        "tx_m": g_c[:, 0], "ty_m": g_c[:, 1], "tz_m": g_c[:, 2],
        "length_m": table.column("length_m"), "width_m": table.column("width_m"),
        "height_m": table.column("height_m"),
        "qw": g_q[:, 0], "qx": g_q[:, 1], "qy": g_q[:, 2], "qz": g_q[:, 3],
        "vx_m_per_s": g_v[:, 0], "vy_m_per_s": g_v[:, 1],
        "attribute_name": pa.nulls(n, pa.string()),
        "logit": pa.nulls(n, pa.float64()),
    })
    fields = {"class_name": "category", "vx_m_per_s": "vx", "vy_m_per_s": "vy"}
    try:
        return Detections3D.from_arrow(out, taxonomy, origin=origin)
    except DetectionValueError as exc:
        raise InputError(exc.reason, file=origin, record=f"row {exc.row}",
                         field=fields.get(exc.field or "", exc.field)) from None


def _rot2(q: NDArrayF64) -> NDArrayF64:
    """(N, 2, 2) upper-left blocks of the rotation matrices of unit quaternions."""
    from lt3d.geometry.se3 import quat_to_rotmat

    return np.asarray(quat_to_rotmat(q)[:, :2, :2], dtype=np.float64)


def _rotate_xy(q: NDArrayF64, v: NDArrayF64) -> NDArrayF64:
    """The x, y of ``R (vx, vy, 0)``: the ego-frame ground velocity in the global frame."""
    return np.asarray(np.einsum("nij,nj->ni", _rot2(q), v), dtype=np.float64)


def _unrotate_xy(q: NDArrayF64, v: NDArrayF64) -> NDArrayF64:
    """The inverse of :func:`_rotate_xy` (a 2x2 solve per row)."""
    r = _rot2(q)
    det = r[:, 0, 0] * r[:, 1, 1] - r[:, 0, 1] * r[:, 1, 0]
    inv = np.stack([np.stack([r[:, 1, 1], -r[:, 0, 1]], axis=1),
                    np.stack([-r[:, 1, 0], r[:, 0, 0]], axis=1)], axis=1) / det[:, None, None]
    return np.asarray(np.einsum("nij,nj->ni", inv, v), dtype=np.float64)


def av2_table(dets: Detections3D, dataset: Dataset) -> pa.Table:
    """The AV2 (ego-frame) table of ``dets`` (module docstring).

    Raises:
        InputError: a dataset not of ``lt3d ingest av2``, a detection of no sample of it.
    """
    from lt3d.detections.formats.common import canonical_order
    from lt3d.io.av2.ingest import parse_sample_tokens
    from lt3d.mcap.tf import quat_conjugate, quat_multiply, quat_rotate

    check_av2_dataset(dataset)
    samples = _samples(dataset, None)
    order = canonical_order(dets, samples)  # rows taken by index: no re-validated container
    take = pa.array(order)
    tokens = dets.sample_token.take(take)
    pos = pc.index_in(tokens, value_set=samples.column("sample_token"))
    bad = first(~np.asarray(pos.is_valid().to_numpy(zero_copy_only=False)))
    if bad is not None:
        raise InputError(f"expected a detection of a sample of dataset {dataset.name!r}, got "
                         "one of another sample", record=dets.records([int(order[bad])])[0],
                         field="sample_token")
    pos_np = np.asarray(pos.to_numpy(zero_copy_only=False), dtype=np.int64)
    n = len(order)

    def col(name: str) -> NDArrayF64:
        return np.asarray(getattr(dets, name)[order], dtype=np.float64)

    q_p, t_p = _pose(samples, pos_np)
    g_c = np.empty((n, 3))
    g_q = np.empty((n, 4))
    for k, c in enumerate(("tx_m", "ty_m", "tz_m")):
        g_c[:, k] = col(c)
    for k, c in enumerate(("qw", "qx", "qy", "qz")):
        g_q[:, k] = col(c)
    conj = quat_conjugate(q_p)
    e_c = quat_rotate(conj, g_c - t_p) if n else np.zeros((0, 3))
    e_q = quat_multiply(conj, g_q) if n else np.zeros((0, 4))
    logs, ts = parse_sample_tokens(tokens)
    cols: dict[str, Any] = {
        "tx_m": e_c[:, 0], "ty_m": e_c[:, 1], "tz_m": e_c[:, 2],
        "length_m": col("length_m"), "width_m": col("width_m"), "height_m": col("height_m"),
        "qw": e_q[:, 0], "qx": e_q[:, 1], "qy": e_q[:, 2], "qz": e_q[:, 3],
    }
    g_v = np.column_stack([col("vx_m_per_s"), col("vy_m_per_s")])
    if n and np.isfinite(g_v).any():
        e_v = _unrotate_xy(q_p, g_v)
        cols["vx"], cols["vy"] = e_v[:, 0], e_v[:, 1]
    classes = pa.array(list(dets.classes), pa.string())
    cols.update({"score": col("score"), "log_id": logs,
                 "timestamp_ns": pa.array(ts, pa.int64()),
                 "category": classes.take(pa.array(dets.class_index[order]))})
    return pa.table({k: v if isinstance(v, pa.Array) else pa.array(v, pa.float64())
                     for k, v in cols.items()})


def write_av2(dets: Detections3D, path: str | Path, dataset: Dataset) -> Path:
    """Export to an AV2 detection file, atomically (module docstring).

    Raises:
        InputError: as :func:`av2_table`, or ``path`` is a directory.
    """
    from lt3d.io.av2.boxes import write_av2_boxes

    path = check_output_file(path)
    return write_av2_boxes(av2_table(dets, dataset), path)
