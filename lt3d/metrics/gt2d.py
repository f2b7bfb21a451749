"""2D ground truth: the 3D GT boxes of a split projected into every camera image of their sample.

Each annotation of a sample is projected into each camera key frame of that sample with
:mod:`lt3d.geometry.camera` (the chain global -> ego at the image's timestamp -> camera ->
pixels); the pairs that project to a 2D box with area in the image are kept, one row each
(:data:`GT_2D`). Rows are ordered by sample (the given sample order), channel name, then the
annotation's ``table_index``.

The default rule is ``clip`` with ``hull=True``: the box is clipped at the near plane (0.1 m) and
the 2D box is the exact extent of its image inside the image. For the boxes with every corner in
front of the camera this is the rule of the nuScenes 2D boxes that mmdetection3d records in its
infos (``cam_instances``), which it reproduces to 0.052 px on a real sample
(``tests/lt3d/geometry/test_nuscenes_demo.py``); unlike that rule it also gets boxes straddling the
camera plane right.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError
from lt3d.geometry.boxes import Boxes3D
from lt3d.geometry.camera import (
    NEAR_M,
    REFERENCE_MIN_DEPTH_M,
    CameraBatch,
    ProjectionRule,
)
from lt3d.io.schemas import BOX_FIELDS, schema_of
from lt3d.io.store import Dataset, in_split
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayF64, NDArrayI64

#: Pairs (annotation, camera) projected per chunk (bounds the memory to some hundred MB).
PAIR_CHUNK = 65536

_POSE = [
    f"{p}_{c}" for p in ("ego", "sensor") for c in ("tx_m", "ty_m", "tz_m", "qw", "qx", "qy", "qz")
]


#: Schema of the 2D GT table (declared with the others in :mod:`lt3d.io.schemas`).
GT_2D = schema_of("gt_2d")


def _class_names(annotations: pa.Table, taxonomy: str) -> pa.Array:
    """Class of each annotation under ``taxonomy`` (null where the taxonomy drops it)."""
    col = f"class_{taxonomy.replace('-', '_')}"
    if col in annotations.column_names:
        return annotations.column(col).combine_chunks()
    tax = load_taxonomy(taxonomy)
    raw = annotations.column("raw_category").combine_chunks()
    uniq = pc.unique(raw)
    mapped = pa.array([tax.class_of(r) for r in uniq.to_pylist()], type=pa.string())
    return pc.take(mapped, pc.index_in(raw, value_set=uniq))


def project_gt_2d(
    annotations: pa.Table,
    sensors: pa.Table,
    *,
    taxonomy: str = "nuscenes-lt3d",
    sample_tokens: Sequence[str] | None = None,
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
    truncate: bool = False,
    hull: bool = True,
) -> pa.Table:
    """Project 3D GT into the cameras of its samples (module docstring).

    Args:
        annotations: rows of the ``annotations`` table (global-frame boxes).
        sensors: rows of the ``sensors`` table; rows without ``camera_intrinsic`` (LiDAR, radar)
            are ignored.
        taxonomy: the class taxonomy; annotations it drops (null class) are left out. The
            ``class_<taxonomy>`` column is used where the table has it, else ``raw_category`` is
            mapped.
        sample_tokens: the samples to project, in output order; default every sample of
            ``sensors`` in order of first appearance.
        rule: projection rule (:mod:`lt3d.geometry.camera`).
        near_m: near plane of ``clip``, metres.
        min_depth_m: minimum corner depth of ``reference``, metres.
        truncate: truncate pixel coordinates toward zero before the min/max.
        hull: the bounds of the box's image cut to the image (else the clamped min/max).

    Returns:
        A table of schema :data:`GT_2D`.
    """
    cams = sensors.filter(pc.is_valid(sensors.column("camera_intrinsic")))
    if sample_tokens is None:
        tokens = pc.unique(cams.column("sample_token")).to_pylist()
    else:
        tokens = list(sample_tokens)
    value_set = pa.array(tokens, type=pa.string())
    cls = _class_names(annotations, taxonomy)
    ann = annotations.append_column("_class", cls).filter(pc.is_valid(cls))
    a_pos = pc.index_in(ann.column("sample_token"), value_set=value_set)
    ann = ann.append_column("_s", a_pos).filter(pc.is_valid(a_pos))
    c_pos = pc.index_in(cams.column("sample_token"), value_set=value_set)
    cams = cams.append_column("_s", c_pos).filter(pc.is_valid(c_pos))

    a_s = ann.column("_s").to_numpy().astype(np.int64)
    a_order = np.lexsort((ann.column("table_index").to_numpy(), a_s))
    ann = ann.take(a_order)
    a_s = a_s[a_order]
    c_s = cams.column("_s").to_numpy().astype(np.int64)
    c_ch = np.asarray(cams.column("channel").to_pylist(), dtype=object)
    c_order = np.lexsort((c_ch.astype(str), c_s))
    cams = cams.take(c_order)
    c_s = c_s[c_order]

    n_s = len(tokens)
    a_start = np.searchsorted(a_s, np.arange(n_s), side="left")
    a_count = np.searchsorted(a_s, np.arange(n_s), side="right") - a_start
    counts = a_count[c_s]
    pair_cam = np.repeat(np.arange(cams.num_rows), counts).astype(np.int64)
    first = np.cumsum(counts) - counts
    pair_ann = (
        np.repeat(a_start[c_s], counts) + np.arange(int(counts.sum())) - np.repeat(first, counts)
    ).astype(np.int64)

    if pair_cam.size == 0:
        return GT_2D.empty_table()
    columns = {c: cams.column(c).to_numpy() for c in (*_POSE, "width_px", "height_px")}
    k = pc.list_flatten(cams.column("camera_intrinsic").combine_chunks()).to_numpy()
    columns["camera_intrinsic"] = np.asarray(k, dtype=np.float64).reshape(-1, 9)
    try:
        batch = CameraBatch.from_columns(columns)
    except ValueError as exc:
        raise InputError(f"bad camera record: {exc}", field="sensors") from exc
    boxes = Boxes3D.from_columns({f: ann.column(f).to_numpy() for f in BOX_FIELDS})
    corners = boxes.corners()

    xyxy = np.full((pair_cam.shape[0], 4), np.nan)
    valid = np.zeros(pair_cam.shape[0], dtype=bool)
    for s in range(0, pair_cam.shape[0], PAIR_CHUNK):
        sl = slice(s, s + PAIR_CHUNK)
        proj = batch.project_pairs(
            corners[pair_ann[sl]],
            pair_cam[sl],
            rule=rule,
            near_m=near_m,
            min_depth_m=min_depth_m,
            truncate=truncate,
            hull=hull,
        )
        xyxy[sl], valid[sl] = proj.xyxy, proj.valid

    keep = np.nonzero(valid)[0]
    pa_ann, pa_cam = pair_ann[keep], pair_cam[keep]
    depth = _centre_depth(batch, boxes.center_m, pa_ann, pa_cam)
    ann_idx = pa.array(pa_ann, type=pa.int64())
    cam_idx = pa.array(pa_cam, type=pa.int64())
    out = {
        "sample_token": cams.column("sample_token").take(cam_idx),
        "sample_data_token": cams.column("sample_data_token").take(cam_idx),
        "channel": cams.column("channel").take(cam_idx),
        "annotation_token": ann.column("annotation_token").take(ann_idx),
        "instance_token": ann.column("instance_token").take(ann_idx),
        "class_name": ann.column("_class").take(ann_idx),
        "x1_px": xyxy[keep, 0],
        "y1_px": xyxy[keep, 1],
        "x2_px": xyxy[keep, 2],
        "y2_px": xyxy[keep, 3],
        "depth_m": depth,
        "visibility_level": ann.column("visibility_level").take(ann_idx),
    }
    return pa.table({f.name: out[f.name] for f in GT_2D}, schema=GT_2D)


def _centre_depth(
    batch: CameraBatch, centers: NDArrayF64, ann: NDArrayI64, cam: NDArrayI64
) -> NDArrayF64:
    """Camera-frame depth (z) of the box centres ``centers[ann]`` in cameras ``cam``."""
    r_z = batch.cam_SE3_global_rotation[cam, 2, :]
    t_z = batch.cam_SE3_global_translation[cam, 2]
    return np.asarray(np.einsum("pj,pj->p", r_z, centers[ann]) + t_z, dtype=np.float64)


def split_gt_2d(
    dataset: Dataset,
    split: str,
    *,
    taxonomy: str = "nuscenes-lt3d",
    rule: ProjectionRule = "clip",
    near_m: float = NEAR_M,
    min_depth_m: float = REFERENCE_MIN_DEPTH_M,
    truncate: bool = False,
    hull: bool = True,
) -> pa.Table:
    """The 2D GT of a split of a dataset in the store (see :func:`project_gt_2d`).

    The split's samples are those whose scene is in the split (the ``splits`` list of the
    ``samples`` table, as the evaluation selects them), in sample-table order.

    Raises:
        InputError: no sample of the dataset is in the split.
    """
    samples = dataset.read("samples", columns=["sample_token", "splits"])
    tokens = samples.column("sample_token").filter(in_split(samples.column("splits"), split))
    if len(tokens) == 0:
        raise InputError(
            f"no sample of dataset {dataset.name!r} is in split {split!r}",
            file=str(dataset.table_path("samples")),
            field="split",
        )
    sensors = dataset.read("sensors")
    sensors = sensors.filter(pc.is_in(sensors.column("sample_token"), value_set=tokens))
    ann = dataset.read("annotations")
    ann = ann.filter(pc.is_in(ann.column("sample_token"), value_set=tokens))
    return project_gt_2d(
        ann,
        sensors,
        taxonomy=taxonomy,
        sample_tokens=tokens.to_pylist(),
        rule=rule,
        near_m=near_m,
        min_depth_m=min_depth_m,
        truncate=truncate,
        hull=hull,
    )
