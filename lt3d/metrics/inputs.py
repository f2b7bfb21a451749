"""Evaluation inputs: the split's GT from the store and a nuScenes submission JSON.

The GT part lives in :mod:`lt3d.metrics.gt` (no compiled kernel), re-exported here.

Both become :class:`~lt3d.metrics.boxes.EvalBoxes` in the devkit's list orders. The submission
is read by the one reader of the format, :func:`lt3d.io.submission.read_submission` (its
docstring holds the rules, shared with ``lt3d detections import nusc``: what nuscenes-devkit
1.2.0 refuses, with errors that name the sample token and field, plus zero-norm quaternions and
non-positive sizes, which the devkit accepts and then crashes or computes on). Evaluation adds
the devkit's rules about the split and the preset: every sample of the split and no other, at
most ``max_boxes_per_sample`` boxes per sample, class and attribute names of the preset. What
the devkit accepts stays accepted with the same numbers: integer and numeric-string scores, a
missing score (-1), NaN velocities, exactly 500 boxes, empty samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.errors import InputError
from lt3d.io.jsonparse.fastjson import SubmissionArrays
from lt3d.io.submission import VALUE_CHECKS, positions_in_lists, read_submission
from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.gt import LazyTokens, SplitGT, load_split_gt
from lt3d.metrics.kernels import CHECKS, check_predictions
from lt3d.metrics.presets import EvalPreset
from lt3d.typing import NDArrayF64, NDArrayI64

__all__ = ["LazyTokens", "SplitGT", "Submission", "boxes_from_detections", "load_split_gt",
           "load_submission"]


@dataclass(frozen=True)
class Submission:
    """Predictions of a submission, in the devkit's concatenation order.

    Attributes:
        meta: the submission's ``meta`` block.
        boxes: the predictions (``sample`` indexes the split's samples).
        sample_order: (S_sub,) split-sample index of each submitted sample, in file order.
    """

    meta: dict[str, Any]
    boxes: EvalBoxes
    sample_order: list[int]


def load_submission(path: str | Path, split: SplitGT, preset: EvalPreset) -> Submission:
    """Read and validate a nuScenes detection submission against the split.

    The file is read by :func:`lt3d.io.submission.read_submission` (the format's rules; the
    one-pass compiled parser, and Python's json for the files it cannot vouch for).

    Raises:
        InputError: a file that breaks the format's rules (malformed, ``results`` not a mapping,
            no ``meta``, a field of the wrong shape, NaN in score/translation/size/rotation, a
            zero-norm quaternion, a non-positive size, a box whose ``sample_token`` is not its
            results key, ...), a split sample missing, a sample not in the split, more than
            ``max_boxes_per_sample`` boxes, an unknown class or attribute. Each names the sample
            token (and the box as ``token[i]``) and the field.
    """
    return _from_arrays(read_submission(path), split, preset, str(path))


def _load_slow(path: str, split: SplitGT, preset: EvalPreset) -> Submission:
    """:func:`load_submission` through the exact reader only (same result, slower)."""
    return _from_arrays(read_submission(path, fast=False), split, preset, str(path))


def _prediction_boxes(
    sample: NDArrayI64,
    index_in_sample: NDArrayI64,
    cls: NDArrayI64,
    score: NDArrayF64,
    xyz: NDArrayF64,
    wlh: NDArrayF64,
    quat: NDArrayF64,
    vel: NDArrayF64,
    attr: NDArrayI64,
    split: SplitGT,
    origin: str,
) -> EvalBoxes:
    """Predictions as EvalBoxes (concatenation order), their values checked."""
    n = len(sample)
    sample = np.ascontiguousarray(sample, dtype=np.int64)
    bad, ego_dist = check_predictions(score, xyz, wlh, quat, vel, sample, split.ego_xyz)
    boxes = EvalBoxes(
        sample=sample,
        order=np.arange(n, dtype=np.int64),
        index_in_sample=index_in_sample,
        cls=cls,
        score=score,
        xyz=xyz,
        wlh=wlh,
        quat=quat,
        vel=vel,
        attr=attr,
        num_pts=np.full(n, -1, dtype=np.int64),
        ego_dist=ego_dist,
    )
    _check_values(boxes, bad, split, origin)
    return boxes


def boxes_from_detections(
    table: pa.Table, split: SplitGT, preset: EvalPreset, taxonomy: str, origin: str
) -> Submission:
    """Predictions from a ``detections_3d`` table (e.g. a cache entry) instead of a JSON file.

    Classes of ``taxonomy`` are translated to the preset's taxonomy through the raw categories
    (:func:`lt3d.taxonomy.class_translation`); boxes of classes without a counterpart are
    dropped. Attributes are the preset's (null is ''), as in a submission: the entry scores as
    its nuScenes export does. Samples of the split without detections are empty; a sample
    outside the split or an attribute the preset does not know is an error.
    """
    from lt3d.taxonomy import class_translation

    names = table.column("class_name").to_pylist()
    if taxonomy != preset.taxonomy:
        tr = class_translation(taxonomy, preset.taxonomy)
        names = [tr.get(c) for c in names]
    index = {t: i for i, t in enumerate(split.sample_tokens)}
    tokens = table.column("sample_token").to_pylist()
    bad = [t for t in tokens if t not in index]
    if bad:
        raise InputError("sample is not in the evaluated split", file=origin, record=bad[0],
                         field="sample_token")
    keep = np.array([c is not None for c in names], dtype=bool)
    classes = {c: i for i, c in enumerate(preset.class_names)}
    cls = np.array([classes.get(c, -1) if c is not None else -1 for c in names], dtype=np.int64)
    unknown = np.nonzero(keep & (cls < 0))[0]
    if len(unknown):
        raise InputError(f"unknown class {names[int(unknown[0])]!r}", file=origin,
                         record=tokens[int(unknown[0])], field="class_name")
    attr = _attribute_codes(table, preset, origin, tokens)
    sample = np.array([index[t] for t in tokens], dtype=np.int64)
    # The devkit's concatenation order: split sample order, then list order.
    order = np.lexsort((table.column("detection_index").to_numpy(), sample))
    order = order[keep[order]]

    def col(*c: str) -> NDArrayF64:
        stacked = np.column_stack(
            [np.asarray(table.column(x).to_numpy(), dtype=np.float64) for x in c]
        )
        return np.asarray(stacked.reshape(table.num_rows, len(c))[order], dtype=np.float64)

    s = sample[order]
    n = len(order)
    first = np.searchsorted(s, s, side="left")
    xyz = col("tx_m", "ty_m", "tz_m")
    boxes = _prediction_boxes(
        s, np.arange(n, dtype=np.int64) - first, cls[order], col("score")[:, 0], xyz,
        col("width_m", "length_m", "height_m"), col("qw", "qx", "qy", "qz"),
        col("vx_m_per_s", "vy_m_per_s"), attr[order], split, origin,
    )
    per = np.bincount(s, minlength=len(split.sample_tokens)) if n else np.zeros(1)
    if per.max(initial=0) > preset.max_boxes_per_sample:
        i = int(np.argmax(per))
        raise InputError(f"expected at most {preset.max_boxes_per_sample} boxes per sample, "
                         f"got {int(per[i])}", file=origin, record=split.sample_tokens[i],
                         field="sample_token")
    return Submission(meta={"source": origin}, boxes=boxes,
                      sample_order=list(range(len(split.sample_tokens))))


def _attribute_codes(
    table: pa.Table, preset: EvalPreset, origin: str, tokens: list[str]
) -> NDArrayI64:
    """(N,) index into the preset's attributes of each row's ``attribute_name`` (-1: none)."""
    if "attribute_name" not in table.column_names:
        return np.full(table.num_rows, -1, dtype=np.int64)
    col = table.column("attribute_name").combine_chunks()
    col = col.cast(pa.string()) if pa.types.is_dictionary(col.type) else col
    enc = col.dictionary_encode()
    lookup = {a: i for i, a in enumerate(preset.attributes)}
    lookup[""] = -1
    words = enc.dictionary.to_pylist()
    codes = np.array([lookup.get(w, -2) for w in words] + [-1], dtype=np.int64)
    idx = enc.indices.fill_null(len(words)).to_numpy(zero_copy_only=False)
    out = np.asarray(codes[idx], dtype=np.int64)
    bad = np.flatnonzero(out == -2)
    if len(bad):
        i = int(bad[0])
        index = table.column("detection_index")[i].as_py()
        raise InputError(
            f"unknown attribute_name {col[i].as_py()!r}; expected '' or one of "
            f"{list(preset.attributes)}",
            file=origin,
            record=f"{tokens[i]}[{index}]",
            field="attribute_name",
        )
    return out


def _check_samples(keys: list[str], split: SplitGT, path: str) -> dict[str, int]:
    index = {t: i for i, t in enumerate(split.sample_tokens)}
    for token in keys:
        if token not in index:
            raise InputError(
                "sample is not in the evaluated split", file=path, record=token, field="results"
            )
    present = set(keys)
    missing = [t for t in split.sample_tokens if t not in present]
    if missing:
        raise InputError(
            f"{len(missing)} sample(s) of the split missing from the submission",
            file=path,
            record=missing[0],
            field="results",
        )
    return index


def _name_codes(names: list[str], vocab: tuple[str, ...], empty: int | None) -> NDArrayI64:
    """Vocabulary code of each interned name (``empty``: the code of ''; -2: not in ``vocab``)."""
    lookup = {v: i for i, v in enumerate(vocab)}
    if empty is not None:
        lookup[""] = empty
    return np.array([lookup.get(w, -2) for w in names], dtype=np.int64)


def _from_arrays(
    a: SubmissionArrays, split: SplitGT, preset: EvalPreset, path: str
) -> Submission:
    """The fast reader's arrays -> validated boxes (no Python object per box)."""
    index = _check_samples(a.sample_keys, split, path)
    keys = a.sample_keys
    n = len(a)
    per_sample = np.bincount(a.box_sample, minlength=len(keys)) if n else np.zeros(len(keys))
    over = np.nonzero(per_sample > preset.max_boxes_per_sample)[0]
    if len(over):
        raise InputError(
            f"expected at most {preset.max_boxes_per_sample} boxes per sample, "
            f"got {int(per_sample[over[0]])}",
            file=path,
            record=keys[int(over[0])],
            field="results",
        )
    iis = positions_in_lists(a)

    def where(i: int) -> str:
        return f"{keys[int(a.box_sample[i])]}[{int(iis[i])}]"

    cls = _name_codes(a.names, preset.class_names, None)[a.name]
    bad = np.flatnonzero(cls == -2)
    if len(bad):
        i = int(bad[0])
        raise InputError(
            f"unknown detection_name {a.names[int(a.name[i])]!r}; expected one of "
            f"{list(preset.class_names)}",
            file=path,
            record=where(i),
            field="detection_name",
        )
    attr = _name_codes(a.names, preset.attributes, -1)[a.attr]
    bad = np.flatnonzero(attr == -2)
    if len(bad):
        i = int(bad[0])
        raise InputError(
            f"unknown attribute_name {a.names[int(a.attr[i])]!r}; expected '' or one of "
            f"{list(preset.attributes)}",
            file=path,
            record=where(i),
            field="attribute_name",
        )
    sample = np.array([index[k] for k in keys], dtype=np.int64)[a.box_sample]
    boxes = _prediction_boxes(
        sample, iis, cls, a.score, a.xyz, a.wlh, a.quat, a.vel, attr, split, path
    )
    meta = a.meta if isinstance(a.meta, dict) else {"meta": a.meta}
    return Submission(meta=meta, boxes=boxes, sample_order=[index[k] for k in keys])


# The same checks as the reader's (a cache entry does not go through it), with its messages.
_CHECK_ERRORS = {name: (field, message) for name, field, message in VALUE_CHECKS}


def _check_values(b: EvalBoxes, bad: NDArrayI64, split: SplitGT, path: str) -> None:
    """Raise for the first failed check of :data:`~lt3d.metrics.kernels.CHECKS` (in order)."""
    for check, first in zip(CHECKS, bad.tolist(), strict=True):
        if first >= 0:
            field, message = _CHECK_ERRORS[check]
            token = split.sample_tokens[int(b.sample[first])]
            raise InputError(
                message, file=path, record=f"{token}[{int(b.index_in_sample[first])}]",
                field=field,
            )
