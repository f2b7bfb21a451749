"""The nuScenes detection submission reader: one set of rules, for evaluation and import.

A submission is one JSON object ``{"meta": {...}, "results": {sample_token: [box, ...]}}``, a box
``{"sample_token", "translation": [x, y, z], "size": [w, l, h], "rotation": [w, x, y, z],
"velocity": [vx, vy], "detection_name", "detection_score", "attribute_name"}``.
:func:`read_submission` is the only reader of this format: ``lt3d evaluate`` (through
:func:`lt3d.metrics.inputs.load_submission`) and ``lt3d detections import nusc`` (through
:func:`lt3d.detections.formats.read_nusc`) both use it, so a file one accepts the other accepts
too. The rules follow nuscenes-devkit 1.2.0 (``load_prediction``, ``EvalBoxes.deserialize``,
``DetectionBox``), refusing where the devkit would crash or silently compute something else.

Refused, with an :class:`~lt3d.errors.InputError` naming the file, the record (the sample
token, or a box as ``<sample_token>[<i>]``, its position in the list) and the field:

1. a file that cannot be read, or that is not JSON (Python's ``json``: the ``NaN``,
   ``Infinity`` and ``-Infinity`` literals are numbers);
2. a document that is not an object; no ``meta`` (any value; the devkit reads it); no
   ``results``, or ``results`` that is not a mapping of sample tokens to lists of boxes;
3. a key given twice where it matters (Python's ``json`` would silently keep the last one, and
   with it drop boxes): ``meta`` or ``results``, a sample token of ``results``, a box field
   this reader uses (repeats elsewhere, inside ``meta`` or in ignored box fields, keep the last
   one, as ``json`` does);
4. a box that is not an object; a box whose own ``sample_token`` (optional) is not its
   ``results`` key (the devkit would score it against that other sample's GT);
5. ``translation``, ``size``, ``rotation``, ``velocity`` missing, or not lists of exactly 3, 3,
   4, 2 numbers (a JSON number or literal; a string, boolean or ``null`` is refused: write
   ``NaN`` for an unknown velocity, the devkit crashes on ``null``);
6. ``detection_name`` missing or not a string; ``attribute_name`` (optional) not a string;
   ``detection_score`` (optional) that Python's ``float()`` cannot convert;
7. values: a score, translation, size or rotation that is NaN or infinite; a size that is not
   positive; a rotation of norm 0 (the sum of the squares is 0: the devkit computes a yaw of 0
   for it); an infinite velocity.

Accepted as the devkit accepts them: a missing ``detection_score`` (-1.0), a score given as an
integer, a numeric string or a boolean (``float()``), integer numbers anywhere, NaN velocities,
a missing ``attribute_name`` ('') or ``sample_token``, extra fields (ignored), an empty
``results`` and empty lists.

What the callers add (not rules of the file): evaluation requires every sample of the split and
no other, at most ``max_boxes_per_sample`` boxes per sample, and class and attribute names of the
preset; import requires samples of the dataset in the split (samples without boxes may be
absent) and classes of the taxonomy.

The file is read in one pass by the compiled columnar parser (:mod:`lt3d.io.jsonparse.fastjson`,
no Python object per box); a file it cannot vouch for is read again by the exact reader here
(Python's ``json``), which applies the same rules box by box and names the first problem. Both
give the same :class:`~lt3d.io.jsonparse.fastjson.SubmissionArrays` for a file they accept.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lt3d.errors import InputError
from lt3d.io.jsonparse.fastjson import FastPathError, SubmissionArrays, read_submission_arrays
from lt3d.jit import njit
from lt3d.typing import NDArrayF64, NDArrayI64

#: Box fields that hold numbers: (field, count, first column of the (N, 13) value table).
VECTORS = (("translation", 3, 0), ("size", 3, 3), ("rotation", 4, 6), ("velocity", 2, 10))
#: The box fields this reader uses (a repeat of one is refused).
BOX_FIELDS = ("sample_token", *(f for f, _, _ in VECTORS), "detection_name", "detection_score",
              "attribute_name")
#: The value checks of rule 7, in the order they are reported: (name, field, message).
VALUE_CHECKS = (
    ("score", "detection_score", "expected a finite score, got NaN or inf"),
    ("translation", "translation", "expected finite numbers, got NaN/inf"),
    ("size", "size", "expected finite numbers, got NaN/inf"),
    ("size_positive", "size", "expected positive sizes"),
    ("rotation", "rotation", "expected finite numbers, got NaN/inf"),
    ("rotation_norm", "rotation", "expected a non-zero quaternion, got norm 0"),
    ("velocity", "velocity", "expected finite numbers or NaN, got inf"),
)
#: The score of a box without ``detection_score`` (the devkit's ``deserialize``).
MISSING_SCORE = -1.0


def read_submission(path: str | Path, *, fast: bool = True) -> SubmissionArrays:
    """Read and check a nuScenes detection submission (the rules of the module docstring).

    Args:
        path: the submission file.
        fast: try the compiled parser first (``False``: the exact reader only; same result).

    Returns:
        The boxes in file order (``box_sample`` indexes ``sample_keys``), ``meta`` as read.

    Raises:
        InputError: the file breaks a rule; names the file, the record and the field.
    """
    origin = str(path)
    if fast:
        try:
            arrays = read_submission_arrays(path)
        except FastPathError:
            pass
        except OSError as exc:
            raise _unreadable(origin, exc) from None
        else:
            if not arrays.has_meta:
                raise _no_meta(origin)
            _check_unique_keys(arrays.sample_keys, origin)
            if not arrays.nulls:  # a null in a vector: the exact reader names the box
                check_values(arrays, origin)
                return arrays
    arrays = _read_exact(Path(path))
    check_values(arrays, origin)
    return arrays


# -- errors shared by both paths -----------------------------------------------------------------
def _unreadable(origin: str, exc: OSError) -> InputError:
    return InputError(f"cannot read submission: {exc.strerror}", file=origin)


def _no_meta(origin: str) -> InputError:
    return InputError("submission has no 'meta'", file=origin, field="meta")


def _check_unique_keys(keys: Sequence[str], origin: str) -> None:
    if len(set(keys)) == len(keys):
        return
    seen: set[str] = set()
    for k in keys:
        if k in seen:
            raise InputError("expected unique sample tokens, got this one twice", file=origin,
                             record=k, field="results")
        seen.add(k)


def box_record(arrays: SubmissionArrays, row: int) -> str:
    """The record name of a box: ``<sample_token>[<position in its list>]``."""
    s = int(arrays.box_sample[row])
    first = int(np.searchsorted(arrays.box_sample, s, side="left"))
    return f"{arrays.sample_keys[s]}[{row - first}]"


def positions_in_lists(arrays: SubmissionArrays) -> NDArrayI64:
    """(N,) position of each box in its sample's list (boxes are grouped by sample, in order)."""
    n = len(arrays)
    sample = np.asarray(arrays.box_sample, dtype=np.int64)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    counts = np.bincount(sample, minlength=len(arrays.sample_keys))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return np.asarray(np.arange(n, dtype=np.int64) - starts[sample], dtype=np.int64)


@njit(cache=True, nogil=True)
def _first_failures(
    score: NDArrayF64, xyz: NDArrayF64, wlh: NDArrayF64, quat: NDArrayF64, vel: NDArrayF64,
    bad: NDArrayI64,
) -> None:  # pragma: no cover - compiled
    for c in range(bad.shape[0]):
        bad[c] = -1
    for i in range(score.shape[0]):
        if not box_passes(i, score, xyz, wlh, quat, vel):
            box_failures(i, score, xyz, wlh, quat, vel, bad)


@njit(cache=True, nogil=True, inline="always")
def box_passes(
    i: int, score: NDArrayF64, xyz: NDArrayF64, wlh: NDArrayF64, quat: NDArrayF64,
    vel: NDArrayF64,
) -> bool:  # pragma: no cover - compiled
    """Whether box ``i`` passes every check of :func:`box_failures` (one test, compiled inline).

    The common case in a few operations: ``x - x`` is 0 iff ``x`` is finite, so one sum says
    whether all eleven of score, translation, size and rotation are; then the sizes' signs,
    the quaternion's sum of squares and the velocity's infinities.
    """
    s = score[i]
    x0, x1, x2 = xyz[i, 0], xyz[i, 1], xyz[i, 2]
    w0, w1, w2 = wlh[i, 0], wlh[i, 1], wlh[i, 2]
    r0, r1, r2, r3 = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
    v0, v1 = vel[i, 0], vel[i, 1]
    finite = (s - s) + (x0 - x0) + (x1 - x1) + (x2 - x2) + (w0 - w0) + (w1 - w1) + (w2 - w2)
    finite += (r0 - r0) + (r1 - r1) + (r2 - r2) + (r3 - r3)
    return bool(finite == 0 and w0 > 0 and w1 > 0 and w2 > 0
                and r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3 != 0
                and abs(v0) != np.inf and abs(v1) != np.inf)


@njit(cache=True, nogil=True)
def box_failures(
    i: int, score: NDArrayF64, xyz: NDArrayF64, wlh: NDArrayF64, quat: NDArrayF64,
    vel: NDArrayF64, bad: NDArrayI64,
) -> None:  # pragma: no cover - compiled
    """Record box ``i`` in ``bad[check]`` for each value check it fails first (compiled).

    Checks, in order: score finite, translation finite, size finite, size positive, rotation
    finite, rotation of non-zero norm, velocity not infinite (NaN allowed, as the devkit does).
    Callers test :func:`box_passes` first: only a failing box comes here.
    """
    if not np.isfinite(score[i]) and bad[0] < 0:
        bad[0] = i
    if not (np.isfinite(xyz[i, 0]) and np.isfinite(xyz[i, 1]) and np.isfinite(xyz[i, 2])):
        if bad[1] < 0:
            bad[1] = i
    w, ln, h = wlh[i, 0], wlh[i, 1], wlh[i, 2]
    if not (np.isfinite(w) and np.isfinite(ln) and np.isfinite(h)) and bad[2] < 0:
        bad[2] = i
    if (w <= 0 or ln <= 0 or h <= 0) and bad[3] < 0:
        bad[3] = i
    q0, q1, q2, q3 = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
    if not (np.isfinite(q0) and np.isfinite(q1) and np.isfinite(q2) and np.isfinite(q3)):
        if bad[4] < 0:
            bad[4] = i
    # The norm the devkit computes is 0 iff the sum of squares is (every term 0 or tiny).
    if q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3 == 0 and bad[5] < 0:
        bad[5] = i
    if (np.isinf(vel[i, 0]) or np.isinf(vel[i, 1])) and bad[6] < 0:
        bad[6] = i


def failed_value_checks(
    score: NDArrayF64, xyz: NDArrayF64, wlh: NDArrayF64, quat: NDArrayF64, vel: NDArrayF64
) -> list[int]:
    """The first failing row of each check of :data:`VALUE_CHECKS` (-1 where none fails)."""
    bad = np.empty(len(VALUE_CHECKS), dtype=np.int64)
    _first_failures(score, xyz, wlh, quat, vel, bad)
    return [int(b) for b in bad]


def check_values(arrays: SubmissionArrays, origin: str) -> None:
    """Rule 7: raise for the first failed check of :data:`VALUE_CHECKS`.

    Raises:
        InputError: naming the box and the field.
    """
    bad = failed_value_checks(arrays.score, arrays.xyz, arrays.wlh, arrays.quat, arrays.vel)
    for (_, field, message), row in zip(VALUE_CHECKS, bad, strict=True):
        if row >= 0:
            raise InputError(message, file=origin, record=box_record(arrays, row), field=field)


# -- the exact reader ----------------------------------------------------------------------------
class _Object(dict[str, Any]):
    """A JSON object as Python's json builds it (a repeated key keeps its last value)."""

    __slots__ = ("repeated",)
    repeated: tuple[str, ...]


def _object(pairs: list[tuple[str, Any]]) -> _Object:
    obj = _Object(pairs)
    obj.repeated = ()
    if len(obj) != len(pairs):
        seen: set[str] = set()
        rep: list[str] = []
        for k, _ in pairs:
            if k in seen:
                rep.append(k)
            seen.add(k)
        obj.repeated = tuple(rep)
    return obj


def _plain(v: Any) -> Any:
    """``v`` with plain dicts (the ``meta`` value leaves the reader as json would give it)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _read_exact(path: Path) -> SubmissionArrays:
    """Python's json, one object per box (odd files only): the rules, the first problem named."""
    origin = str(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _unreadable(origin, exc) from None
    try:
        doc = json.loads(data, object_pairs_hook=_object)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"malformed JSON: {exc}", file=origin) from None
    del data
    if not isinstance(doc, _Object):
        raise InputError(f"expected a JSON object, got {type(doc).__name__}", file=origin)
    if "meta" not in doc:
        raise _no_meta(origin)
    results = doc.get("results")
    if not isinstance(results, _Object):
        got = "no 'results'" if "results" not in doc else type(results).__name__
        raise InputError(
            f"expected 'results' to map sample tokens to box lists, got {got}",
            file=origin,
            field="results",
        )
    for key in ("meta", "results"):
        if key in doc.repeated:
            raise InputError(f"expected one {key!r}, got it twice", file=origin, field=key)
    if results.repeated:
        raise InputError("expected unique sample tokens, got this one twice", file=origin,
                         record=results.repeated[0], field="results")
    n = sum(len(v) if isinstance(v, list) else 0 for v in results.values())
    vals = np.empty((n, 13))
    ints = np.zeros((n, 3), dtype=np.int32)
    names: dict[str, int] = {"": 0}
    row = 0
    for k, (token, boxes) in enumerate(results.items()):
        if not isinstance(boxes, list):
            raise InputError(f"expected a list of boxes, got {type(boxes).__name__}",
                             file=origin, record=token, field="results")
        for i, box in enumerate(boxes):
            _read_box(box, f"{token}[{i}]", token, origin, vals[row], ints[row], names)
            ints[row, 2] = k
            row += 1
    return SubmissionArrays.from_rows(_plain(doc["meta"]), list(results), vals, ints,
                                      list(names), has_meta=True, nulls=0)


def _read_box(box: Any, where: str, token: str, origin: str, vals: NDArrayF64, ints: Any,
              names: dict[str, int]) -> None:
    """One box into its row of the value table and of the (name, attribute) codes."""
    if not isinstance(box, _Object):
        raise InputError(f"expected a box object, got {type(box).__name__}", file=origin,
                         record=where)
    for field in box.repeated:
        if field in BOX_FIELDS:
            raise InputError(f"expected one {field!r} per box, got it twice", file=origin,
                             record=where, field=field)
    if "sample_token" in box and box["sample_token"] != token:
        raise InputError(
            f"expected the box's results key {token!r}, got {box['sample_token']!r:.80} "
            "(the devkit would score the box against that sample's GT)",
            file=origin,
            record=where,
            field="sample_token",
        )
    for field, count, col in VECTORS:
        v = box.get(field)
        if not isinstance(v, list) or len(v) != count:
            raise InputError(f"expected {count} numbers, got {v!r:.60}", file=origin,
                             record=where, field=field)
        for j, x in enumerate(v):
            if not _is_number(x):
                raise InputError(f"expected a number, got {x!r:.40}", file=origin,
                                 record=where, field=field)
            try:
                vals[col + j] = float(x)
            except OverflowError:  # an integer beyond the doubles: Python's float() refuses it
                raise InputError(f"expected a number a double can hold, got {x!r:.40}",
                                 file=origin, record=where, field=field) from None
    name = box.get("detection_name")
    if not isinstance(name, str):
        raise InputError(f"expected a class name, got {name!r:.60}", file=origin, record=where,
                         field="detection_name")
    attr = box.get("attribute_name", "")
    if not isinstance(attr, str):
        raise InputError(f"expected a string, got {attr!r:.60}", file=origin, record=where,
                         field="attribute_name")
    if "detection_score" in box:
        score = box["detection_score"]
        try:
            vals[12] = float(score)
        except (TypeError, ValueError, OverflowError):
            raise InputError(f"expected a number, got {score!r:.40}", file=origin,
                             record=where, field="detection_score") from None
    else:
        vals[12] = MISSING_SCORE
    ints[0] = names.setdefault(name, len(names))
    ints[1] = names.setdefault(attr, len(names))
