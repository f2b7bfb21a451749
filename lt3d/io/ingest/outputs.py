"""The big tables of an ingested dataset: ``sensors``, ``sweeps`` and ``annotations``.

Each is a join of validated tables (:class:`lt3d.io.ingest.load.Tables`) computed as row
arrays from the token indexes, then ``take`` of the columns (no copy where every row is kept),
written row group by row group into a validated Parquet writer: the memory of a table being
written is one row group's. The values are those of the SQL the joins replace (quoted in each
function: inner joins drop the records without a match, left joins give NULL, ``nullif``,
``round()::bigint`` half away from zero), and the row groups are those the files had, so the
files are the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.io.ingest.load import Tables, blank
from lt3d.io.parquet import table_writer
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI32, NDArrayI64

#: The taxonomies whose class is stored per annotation (column ``class_<name with _>``).
TAXONOMIES = ("nuscenes-lt3d", "nuscenes-detection")
#: The raw taxonomy of a version no category map claims: the nuScenes categories, mapped by the
#: taxonomies themselves.
DEFAULT_RAW_TAXONOMY = "nuscenes"
#: Rows per row group of ``sensors``/``sweeps``: the batches DuckDB gave them (with 2+ threads).
SENSOR_ROW_GROUP = 122_880
#: Rows per row group of ``annotations`` (:func:`lt3d.io.parquet.write_table`'s).
ANNOTATION_ROW_GROUP = 256 * 1024

_A = TypeVar("_A", bound=np.generic)


class Selection:
    """Rows of a table picked by a mask, in table order (all of them: no copy)."""

    def __init__(self, mask: NDArrayBool) -> None:
        self.all = bool(mask.all())
        self.rows: NDArrayI64 = np.arange(len(mask)) if self.all else np.flatnonzero(mask)

    def __len__(self) -> int:
        return len(self.rows)

    def part(self, start: int, stop: int) -> Selection:
        """The picked rows ``start:stop`` (positions among the picked)."""
        out = Selection.__new__(Selection)
        out.rows = self.rows[start:stop]
        out.all = self.all and start == 0 and stop >= len(self.rows)
        return out

    def col(self, values: pa.ChunkedArray | pa.Array) -> pa.ChunkedArray | pa.Array:
        """``values`` at the picked rows (a slice where they are contiguous)."""
        if self.all:
            return values
        if len(self.rows) and self.rows[-1] - self.rows[0] + 1 == len(self.rows):
            return values.slice(int(self.rows[0]), len(self.rows))
        return values.take(pa.array(self.rows))

    def of(self, values: npt.NDArray[_A]) -> npt.NDArray[_A]:
        """A per-row numpy array at the picked rows."""
        return values if self.all else values[self.rows]


def take(values: pa.Array | pa.ChunkedArray, rows: NDArrayI32 | NDArrayI64
         ) -> pa.Array | pa.ChunkedArray:
    """``values[rows]``, null where ``rows`` is -1 (a left join's miss)."""
    miss = rows < 0
    index = pa.array(rows, mask=miss) if miss.any() else pa.array(rows)
    return pc.take(values, index)


def through(rows: NDArrayI32, then: NDArrayI32) -> NDArrayI32:
    """Compose two joins: ``then[rows]``, -1 where ``rows`` is -1."""
    if len(then) == 0:
        return np.full(len(rows), -1, dtype=np.int32)
    return np.where(rows >= 0, then[np.maximum(rows, 0)], -1)


def one_chunk(col: pa.ChunkedArray | pa.Array) -> pa.Array:
    """``col`` as one array (no copy when it is one chunk, as ``combine_chunks`` would make)."""
    if isinstance(col, pa.ChunkedArray):
        return col.chunk(0) if col.num_chunks == 1 else col.combine_chunks()
    return col


def vectors(col: pa.ChunkedArray | pa.Array, n: int) -> NDArrayF64:
    """A validated vector column (every row a list of ``n`` numbers) as an (N, n) array.

    A view of the column's values where it can be.
    """
    flat = pc.list_flatten(one_chunk(col))
    return np.asarray(flat.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, n)


def _mask(arr: pa.Array | pa.ChunkedArray) -> NDArrayBool:
    return np.asarray(pc.fill_null(arr, False).to_numpy(zero_copy_only=False), dtype=np.bool_)


def _null_where(mask: NDArrayBool, values: pa.Array | pa.ChunkedArray
                ) -> pa.Array | pa.ChunkedArray:
    """``values`` with NULL where ``mask`` is true (its own nulls kept).

    The values' buffers are shared, only the validity bitmap is new: a NULL slot's bytes stay
    in the data, unread (as Arrow allows), so no string is copied.
    """
    if not mask.any():
        return values
    arr = one_chunk(values)
    if arr.type.num_fields:  # nested: a new validity alone would not do
        return pc.if_else(pa.array(mask), pa.scalar(None, arr.type), arr)
    keep = ~mask
    if arr.null_count:
        keep &= _mask(arr.is_valid())
    bits = np.packbits(np.concatenate([np.zeros(arr.offset, dtype=np.bool_), keep]),
                       bitorder="little")
    return pa.Array.from_buffers(arr.type, len(arr), [pa.py_buffer(bits), *arr.buffers()[1:]],
                                 null_count=int(np.count_nonzero(~keep)), offset=arr.offset)


def self_rows(r: Tables, table: str, col: str) -> NDArrayI32:
    """Rows of ``table`` its ``col`` points to: ``nullif(col, '')`` joined to the table."""
    rows = r.rows(table, col, table)
    empty = blank(r[table].column(col))
    return np.where(empty, -1, rows) if empty.any() else rows


def _rounded_us(r: Tables, table: str, pick: Selection) -> pa.Array:
    """SQL ``round(timestamp)::bigint`` (half away from zero, exactly; refused out of range)."""
    ts = pick.col(r[table].column("timestamp"))
    t = np.asarray(pc.fill_null(ts, 0.0).to_numpy(zero_copy_only=False), dtype=np.float64)
    whole = np.trunc(t)
    out = whole + np.where(np.abs(t - whole) >= 0.5, np.sign(t), 0.0)
    valid = _mask(ts.is_valid())
    bad = valid & ~((out >= -(2.0**63)) & (out < 2.0**63))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"expected a timestamp in the 64-bit range, got {t[k]!r}",
                         file=r.file(table), record=str(r[table].column("token")[
                             int(pick.rows[k])]), field="timestamp")
    return pa.array(out.astype(np.int64), mask=None if valid.all() else ~valid)


def _int32(r: Tables, table: str, col: str, pick: Selection, *, zero_is_null: bool = False
           ) -> pa.Array | pa.ChunkedArray:
    """SQL ``col::integer`` (``nullif(col, 0)::integer``): refused out of the int32 range."""
    values = pick.col(r[table].column(col))
    v = np.asarray(pc.fill_null(values, 0).to_numpy(zero_copy_only=False))
    bad = (v < -(2**31)) | (v >= 2**31)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InputError(f"expected a 32-bit integer, got {int(v[k])}", file=r.file(table),
                         record=str(r[table].column("token")[int(pick.rows[k])]), field=col)
    if zero_is_null:
        values = _null_where(v == 0, values)
    return values.cast(pa.int32())


# -- samples: the LIDAR_TOP key frame of each sample -------------------------------------------
def keyframe_lidar(r: Tables) -> pa.Table:
    """Each sample's first LIDAR_TOP key frame (in table order) with its ego pose lists.

    The SQL this computes (a sample without one has no row)::

        select sd.sample_token, arg_min(sd.token, sd.rowid) token,
               arg_min(e.translation, sd.rowid) translation, arg_min(e.rotation, sd.rowid) rotation
        from sample_data sd
        join calibrated_sensor cs on cs.token = sd.calibrated_sensor_token
        join sensor se on se.token = cs.sensor_token
        join ego_pose e on e.token = sd.ego_pose_token
        where se.channel = 'LIDAR_TOP' and sd.is_key_frame
        group by sd.sample_token
    """
    sd = r["sample_data"]
    cs_rows = r.rows("sample_data", "calibrated_sensor_token", "calibrated_sensor")
    se_rows = through(cs_rows, r.rows("calibrated_sensor", "sensor_token", "sensor"))
    e_rows = r.rows("sample_data", "ego_pose_token", "ego_pose")
    s_rows = r.rows("sample_data", "sample_token", "sample")
    lidar = np.flatnonzero(_mask(pc.equal(r["sensor"].column("channel"), "LIDAR_TOP")))
    ok = _mask(sd.column("is_key_frame")) & (e_rows >= 0) & (s_rows >= 0) & np.isin(se_rows, lidar)
    rows = np.flatnonzero(ok)
    _, first = np.unique(s_rows[rows], return_index=True)
    rows = np.sort(rows[first])
    ego = r["ego_pose"]
    e = e_rows[rows]
    return pa.table({
        "sample_token": take(r["sample"].column("token"), s_rows[rows]),
        "token": take(sd.column("token"), rows),
        "translation": take(ego.column("translation"), e),
        "rotation": take(ego.column("rotation"), e),
    })


# -- sensors and sweeps ------------------------------------------------------------------------
def ego_of_sample_data(r: Tables) -> tuple[NDArrayBool, NDArrayF64]:
    """Per sample_data row: whether its ego pose is found, and the pose (N, 7: t, q; 0 if not)."""
    e_rows = r.rows("sample_data", "ego_pose_token", "ego_pose")
    ego = r["ego_pose"]
    found = e_rows >= 0
    if ego.num_rows == 0:
        return found, np.zeros((len(e_rows), 7))
    at = np.where(found, e_rows, 0)
    return found, np.concatenate(
        [vectors(ego.column("translation"), 3)[at], vectors(ego.column("rotation"), 4)[at]],
        axis=1,
    )


def write_sensor_tables(
    r: Tables, ego: tuple[NDArrayBool, NDArrayF64], out: Path, resolve_links: bool
) -> dict[str, int]:
    """Write ``sensors.parquet`` (key frames) and ``sweeps.parquet`` (the other sample_data).

    The SQL this computes, with ``key`` true for sensors and false for sweeps::

        select sd.token sample_data_token, sd.sample_token, se.channel, se.modality,
               sd.is_key_frame, round(sd.timestamp)::bigint timestamp_us,
               sd.filename file_path, sd.fileformat,
               nullif(sd.width, 0)::integer width_px, nullif(sd.height, 0)::integer height_px,
               e.translation[1] ego_tx_m, ..., e.rotation[4] ego_qz,
               cs.translation[1] sensor_tx_m, ..., cs.rotation[4] sensor_qz,
               case when len(cs.camera_intrinsic) = 3
                    then flatten(cs.camera_intrinsic) else null end camera_intrinsic,
               <prev> prev, <next> next, sd.ego_pose_token, sd.calibrated_sensor_token
        from sample_data sd
        join ego_pose e on e.token = sd.ego_pose_token
        join calibrated_sensor cs on cs.token = sd.calibrated_sensor_token
        join sensor se on se.token = cs.sensor_token
        where sd.is_key_frame = <key>
        order by sd.rowid

    Args:
        r: the loaded tables.
        ego: :func:`ego_of_sample_data`.
        out: the staging folder.
        resolve_links: prev/next resolved through the table (``p.token`` of a left join on
            ``nullif(sd.prev, '')``: a dangling pointer becomes NULL); otherwise they are
            resolved already (no dangling pointer) or point to sweeps not ingested, and are
            ``nullif(sd.prev, '')``.

    Returns:
        The row count of each table.
    """
    sd = r["sample_data"]
    # Per calibrated sensor (thousands): its sensor, extrinsics and intrinsic matrix.
    cur = r.cursor()
    try:
        cs = cur.sql(
            """
            select cs.rowid cs_row, se.channel, se.modality,
                   cs.translation[1] sensor_tx_m, cs.translation[2] sensor_ty_m,
                   cs.translation[3] sensor_tz_m,
                   cs.rotation[1] sensor_qw, cs.rotation[2] sensor_qx,
                   cs.rotation[3] sensor_qy, cs.rotation[4] sensor_qz,
                   case when len(cs.camera_intrinsic) = 3
                        then flatten(cs.camera_intrinsic) else null end camera_intrinsic
            from calibrated_sensor cs
            join sensor se on se.token = cs.sensor_token
            order by cs.rowid
            """
        ).to_arrow_table()
    finally:
        cur.close()
    at = np.full(r["calibrated_sensor"].num_rows, -1, dtype=np.int64)
    at[cs.column("cs_row").to_numpy()] = np.arange(cs.num_rows)
    c_rows = through(r.rows("sample_data", "calibrated_sensor_token", "calibrated_sensor"), at)
    has_ego, pose = ego
    key = sd.column("is_key_frame")
    joined = (c_rows >= 0) & has_ego
    if resolve_links:  # a pointer's token where it resolves (the same string): no take
        prev = _null_where(self_rows(r, "sample_data", "prev") < 0, sd.column("prev"))
        nxt = _null_where(self_rows(r, "sample_data", "next") < 0, sd.column("next"))
    else:
        prev = _null_where(blank(sd.column("prev")), sd.column("prev"))
        nxt = _null_where(blank(sd.column("next")), sd.column("next"))
    rows: dict[str, int] = {}
    for table, which in (("sensors", _mask(key)), ("sweeps", _mask(pc.invert(key)))):
        picked = Selection(which & joined)
        with table_writer(out / f"{table}.parquet", table) as w:
            for start in range(0, len(picked), SENSOR_ROW_GROUP):
                pick = picked.part(start, start + SENSOR_ROW_GROUP)
                c = pick.of(c_rows)
                p = pick.of(pose)
                cols: dict[str, Any] = {
                    "sample_data_token": pick.col(sd.column("token")),
                    "sample_token": pick.col(sd.column("sample_token")),
                    "channel": take(cs.column("channel"), c),
                    "modality": take(cs.column("modality"), c),
                    "is_key_frame": pick.col(key),
                    "timestamp_us": _rounded_us(r, "sample_data", pick),
                    "file_path": pick.col(sd.column("filename")),
                    "fileformat": pick.col(sd.column("fileformat")),
                    "width_px": _int32(r, "sample_data", "width", pick, zero_is_null=True),
                    "height_px": _int32(r, "sample_data", "height", pick, zero_is_null=True),
                }
                for k, name in enumerate(("ego_tx_m", "ego_ty_m", "ego_tz_m", "ego_qw",
                                          "ego_qx", "ego_qy", "ego_qz")):
                    cols[name] = p[:, k]
                for name in ("sensor_tx_m", "sensor_ty_m", "sensor_tz_m", "sensor_qw",
                             "sensor_qx", "sensor_qy", "sensor_qz", "camera_intrinsic"):
                    cols[name] = take(cs.column(name), c)
                cols["prev"] = pick.col(prev)
                cols["next"] = pick.col(nxt)
                cols["ego_pose_token"] = pick.col(sd.column("ego_pose_token"))
                cols["calibrated_sensor_token"] = pick.col(sd.column("calibrated_sensor_token"))
                w.write(pa.table(cols))
        rows[table] = w.rows
    return rows


# -- annotations -------------------------------------------------------------------------------
def write_annotations(
    r: Tables, out: Path, raw_taxonomy: str = DEFAULT_RAW_TAXONOMY
) -> tuple[int, dict[str, Any]]:
    """Write ``annotations.parquet`` (boxes, classes, velocities, attributes, visibility).

    The rows :func:`finish_annotations` finishes are those of this SQL (row group by row group;
    the velocities and the warnings are computed over the whole table first)::

        select a.token annotation_token, a.sample_token, s.scene_token, a.instance_token,
               a.rowid table_index, c.name raw_category,
               a.translation[1] tx_m, ..., a.size[2] length_m, a.size[1] width_m,
               a.size[3] height_m, a.rotation[1] qw, ..., a.rotation[4] qz,
               a.num_lidar_pts::integer num_lidar_pts, a.num_radar_pts::integer num_radar_pts,
               v.token visibility_token, v.level visibility_level,
               coalesce(a.attribute_tokens, []::varchar[]) attribute_tokens,
               p.token prev, n.token next,
               coalesce(p.rowid, -1) prev_row, coalesce(n.rowid, -1) next_row,
               s.timestamp sample_timestamp
        from sample_annotation a
        join sample s on s.token = a.sample_token
        join instance i on i.token = a.instance_token
        join category c on c.token = i.category_token
        left join visibility v on v.token = nullif(a.visibility_token, '')
        left join sample_annotation p on p.token = nullif(a.prev, '')
        left join sample_annotation n on n.token = nullif(a.next, '')
        order by a.rowid

    Returns:
        The row count and the warnings (``annotations_with_several_attributes``,
        ``unknown_categories``).
    """
    a = r["sample_annotation"]
    s_rows = r.rows("sample_annotation", "sample_token", "sample")
    i_rows = r.rows("sample_annotation", "instance_token", "instance")
    c_rows = through(i_rows, r.rows("instance", "category_token", "category"))
    v_rows = r.rows("sample_annotation", "visibility_token", "visibility")
    v_rows = np.where(blank(a.column("visibility_token")), -1, v_rows)
    p_rows = self_rows(r, "sample_annotation", "prev")
    n_rows = self_rows(r, "sample_annotation", "next")
    picked = Selection((s_rows >= 0) & (i_rows >= 0) & (c_rows >= 0))
    sample, vis = r["sample"], r["visibility"]
    t = picked.of(vectors(a.column("translation"), 3))
    size = picked.of(vectors(a.column("size"), 3))
    q = picked.of(vectors(a.column("rotation"), 4))
    stamp = take(sample.column("timestamp"), picked.of(s_rows))
    stamp_us = np.asarray(stamp.to_numpy(zero_copy_only=False), dtype=np.float64)
    prev_row, next_row = picked.of(p_rows), picked.of(n_rows)
    raw = take(r["category"].column("name"), picked.of(c_rows))
    warnings: dict[str, Any] = {}
    multi = 0
    attributes = r["attribute"].select(["token", "name"])
    with table_writer(out / "annotations.parquet", "annotations") as w:
        for start in range(0, len(picked), ANNOTATION_ROW_GROUP):
            stop = start + ANNOTATION_ROW_GROUP
            pick = picked.part(start, stop)
            attrs = pick.col(a.column("attribute_tokens"))
            if attrs.null_count:
                attrs = _empty_for_null(attrs)
            v = pick.of(v_rows)
            ann = pa.table({
                "annotation_token": pick.col(a.column("token")),
                "sample_token": pick.col(a.column("sample_token")),
                "scene_token": take(sample.column("scene_token"), pick.of(s_rows)),
                "instance_token": pick.col(a.column("instance_token")),
                "table_index": pick.col(a.column("rowid")),
                "raw_category": raw.slice(start, len(pick)),
                "tx_m": t[start:stop, 0], "ty_m": t[start:stop, 1], "tz_m": t[start:stop, 2],
                "length_m": size[start:stop, 1], "width_m": size[start:stop, 0],
                "height_m": size[start:stop, 2],
                "qw": q[start:stop, 0], "qx": q[start:stop, 1], "qy": q[start:stop, 2],
                "qz": q[start:stop, 3],
                "num_lidar_pts": _int32(r, "sample_annotation", "num_lidar_pts", pick),
                "num_radar_pts": _int32(r, "sample_annotation", "num_radar_pts", pick),
                # the token where it resolves is the annotation's own string: no take
                "visibility_token": _null_where(v < 0, pick.col(a.column("visibility_token"))),
                "visibility_level": take(vis.column("level"), v),
                "attribute_tokens": attrs,
                "prev": _null_where(pick.of(p_rows) < 0, pick.col(a.column("prev"))),
                "next": _null_where(pick.of(n_rows) < 0, pick.col(a.column("next"))),
            })
            vel = box_velocity(t, stamp_us, prev_row, next_row,
                               rows=np.arange(start, start + len(pick)))
            part, part_multi = finish_rows(ann, vel, attributes, raw_taxonomy)
            multi += part_multi
            w.write(part)
    if multi:
        warnings["annotations_with_several_attributes"] = multi
    unknown = unknown_categories(raw, raw_taxonomy)
    if unknown:
        warnings["unknown_categories"] = unknown
    return w.rows, warnings


def _empty_for_null(lists: pa.ChunkedArray | pa.Array) -> pa.Array:
    """SQL ``coalesce(lists, [])``: a null list becomes an empty one."""
    arr = one_chunk(lists)
    lengths = pc.fill_null(pc.list_value_length(arr), 0).to_numpy(zero_copy_only=False)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pc.list_flatten(arr))


def box_velocity(
    translation_m: NDArrayF64,
    sample_timestamp_us: NDArrayF64,
    prev_row: NDArrayI64 | NDArrayI32,
    next_row: NDArrayI64 | NDArrayI32,
    *,
    rows: NDArrayI64 | None = None,
) -> NDArrayF64:
    """Annotation velocities as nuscenes-devkit 1.2.0 ``box_velocity`` computes them.

    Args:
        translation_m: (N, 3) box centres, global frame, in table order.
        sample_timestamp_us: (N,) timestamp of each annotation's sample, µs, exactly as stored.
        prev_row: (N,) row of the previous annotation of the instance, -1 if none.
        next_row: (N,) row of the next annotation of the instance, -1 if none.
        rows: the annotations to compute (default all): the same values, for part of a table.

    Returns:
        (N, 2) velocity (vx, vy) in m/s, NaN where undefined (N: ``len(rows)`` if given).
    """
    if rows is None:
        idx = np.arange(translation_m.shape[0])
    else:
        idx, prev_row, next_row = rows, prev_row[rows], next_row[rows]
    has_prev = prev_row >= 0
    has_next = next_row >= 0
    first = np.where(has_prev, prev_row, idx)
    last = np.where(has_next, next_row, idx)
    pos_diff = translation_m[last] - translation_m[first]
    # each timestamp converted to seconds before the subtraction
    time_diff = 1e-6 * sample_timestamp_us[last] - 1e-6 * sample_timestamp_us[first]
    max_time_diff = np.where(has_prev & has_next, 3.0, 1.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel = pos_diff[:, :2] / time_diff[:, None]
    undefined = (~has_prev & ~has_next) | (time_diff > max_time_diff)
    vel[undefined] = np.nan
    return np.asarray(vel, dtype=np.float64)


def unknown_categories(
    raw: pa.Array | pa.ChunkedArray, raw_taxonomy: str = DEFAULT_RAW_TAXONOMY
) -> dict[str, int]:
    """The raw categories no taxonomy of :data:`TAXONOMIES` knows, with their counts (sorted).

    The first taxonomy that finds any is the one counted.
    """
    for tax_name in TAXONOMIES:
        known = pa.array(list(load_taxonomy(tax_name, raw_taxonomy).raw_categories))
        mask = pc.invert(pc.is_in(raw, value_set=known))
        if pc.any(mask).as_py():
            vc = pc.value_counts(pc.filter(raw, mask)).to_pylist()
            return dict(sorted((str(d["values"]), int(d["counts"])) for d in vc))
    return {}


def finish_rows(
    ann: pa.Table, vel: NDArrayF64, attributes: pa.Table, raw_taxonomy: str = DEFAULT_RAW_TAXONOMY
) -> tuple[pa.Table, int]:
    """The ``annotations`` rows of joined annotation rows (see :func:`finish_annotations`).

    Args:
        ann: the joined rows (the columns of :func:`finish_annotations`' input but the
            velocity inputs).
        vel: (N, 2) their velocities (:func:`box_velocity` over the whole table).
        attributes: the attribute table (``token``, ``name``).
        raw_taxonomy: how raw categories map to the class columns.

    Returns:
        The rows, and how many of them have several attributes.
    """
    # Attribute names, vectorised over the flattened token lists.
    attr_tokens = one_chunk(ann.column("attribute_tokens"))
    flat_tokens = pc.list_flatten(attr_tokens)
    flat_names = pc.take(
        one_chunk(attributes.column("name")),
        pc.index_in(flat_tokens, value_set=one_chunk(attributes.column("token"))),
    )
    offsets = pc.list_value_length(attr_tokens).to_numpy(zero_copy_only=False).astype(np.int64)
    offs = np.concatenate([[0], np.cumsum(offsets)]).astype(np.int32)
    attr_names = pa.ListArray.from_arrays(pa.array(offs), flat_names)
    single_idx = pa.array(np.where(offsets == 1, offs[:-1], -1)).cast(pa.int64())
    single_idx = pc.if_else(pc.equal(single_idx, -1), pa.scalar(None, pa.int64()), single_idx)
    single = pc.take(flat_names, single_idx)
    multi = int(np.count_nonzero(offsets > 1))
    # Classes under each taxonomy (raw categories read through the raw taxonomy); unknown raw
    # categories keep a null class.
    raw = ann.column("raw_category")
    cols: dict[str, pa.Array | pa.ChunkedArray] = {}
    for tax_name in TAXONOMIES:
        tax = load_taxonomy(tax_name, raw_taxonomy)
        keys = pa.array(list(tax.mapping))
        vals = pa.array(list(tax.mapping.values()))
        cols[f"class_{tax_name.replace('-', '_')}"] = pc.take(
            vals, pc.index_in(raw, value_set=keys)
        )
    keep = [
        "annotation_token",
        "sample_token",
        "scene_token",
        "instance_token",
        "table_index",
        "raw_category",
    ]
    out = {c: ann.column(c) for c in keep}
    out.update(cols)
    for c in ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz"):
        out[c] = ann.column(c)
    out["vx_m_per_s"] = pa.array(vel[:, 0])
    out["vy_m_per_s"] = pa.array(vel[:, 1])
    for c in ("num_lidar_pts", "num_radar_pts", "visibility_token", "visibility_level"):
        out[c] = ann.column(c)
    out["attribute_name"] = single
    out["attribute_names"] = attr_names
    out["prev"] = ann.column("prev")
    out["next"] = ann.column("next")
    return pa.table(out), multi


def finish_annotations(
    ann: pa.Table, attributes: pa.Table, raw_taxonomy: str = DEFAULT_RAW_TAXONOMY
) -> tuple[pa.Table, dict[str, Any]]:
    """The ``annotations`` table of joined annotation rows, and its warnings.

    Args:
        ann: per annotation, in table order: the ``annotations`` columns that come from the
            tables, ``raw_category``, ``attribute_tokens`` and the velocity inputs
            (``prev_row``/``next_row``: rows of ``ann``, -1 for none; ``sample_timestamp``).
        attributes: the attribute table (``token``, ``name``).
        raw_taxonomy: how raw categories map to the class columns.

    Returns:
        The table and the warnings (``annotations_with_several_attributes``,
        ``unknown_categories``).
    """
    translation = np.column_stack(
        [ann.column(c).to_numpy() for c in ("tx_m", "ty_m", "tz_m")]
    ).astype(np.float64)
    vel = box_velocity(
        translation,
        ann.column("sample_timestamp").to_numpy().astype(np.float64),
        ann.column("prev_row").to_numpy().astype(np.int64),
        ann.column("next_row").to_numpy().astype(np.int64),
    )
    out, multi = finish_rows(ann, vel, attributes, raw_taxonomy)
    warnings: dict[str, Any] = {}
    if multi:
        warnings["annotations_with_several_attributes"] = multi
    unknown = unknown_categories(ann.column("raw_category"), raw_taxonomy)
    if unknown:
        warnings["unknown_categories"] = unknown
    return out, warnings
