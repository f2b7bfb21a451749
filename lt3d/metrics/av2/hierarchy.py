"""Hierarchical AP (mAP_H at LCA 0 / 1 / 2) of the LT3D protocol on Argoverse 2.

This is av2's ``evaluate_hierarchy`` (``av2/evaluation/detection/eval.py``) with
``accumulate_hierarchy`` (``utils.py``), the function LT3D reports its AV2 mAP_H with (shared spec
metrics.md section 3 "AV2"). Only av2 0.3.4 runs it (0.3.5 and 0.3.6 raise on every non-empty
input), so "upstream" means 0.3.4. Its semantics, for the preset's 26 categories C, the LCA
levels k and the thresholds t (0.5, 1, 2, 4 m):

1. Per sweep (``log_id``, ``timestamp_ns``): a detection is evaluated iff it is in the ROI (when ROI
   filtering is on), its ego-frame centre has 3D norm ``< max_range_m`` and it is within the
   100-detection cap (see bug b); a GT iff ROI, range and ``num_interior_pts > 0``.
2. For C at level k: the evaluated detections of C, sorted by score (descending), against the
   evaluated GT whose class is in C's LCA-k set (k=0: C; k=1: C's superclass; k=2: all 26).
   Each detection, per t, takes the nearest untaken GT of class C (3D centre distance, the first
   in sweep order on ties); it is a TP iff that distance is ``< t``. If not, it looks at the other
   untaken GT of the set: a strictly closer one within ``t`` makes it *dropped* (neither TP nor
   FP: upstream's ``filter_dont_care``), otherwise it is an FP. A TP consumes its GT (see bug a).
3. AP per t = ``mean(np.interp(linspace(0, 1, 101), recall, precision, right=0))`` (no precision
   envelope; recall 0 included), rounded to 3 decimals; LCA{k}[C] = the mean over the 4 t,
   rounded to 3 decimals. A class without GT has AP 0.

**The three upstream bugs, fixed by default** (each test in tests/lt3d/metrics/test_av2_hierarchy.py
has the input below and both values):

(a) *The matched GT is not consumed.* Upstream adds ``(log, ts, gt_idx)`` to ``taken``, where
    ``gt_idx`` is the loop variable of the GT loop: the sweep's **last** GT of C's LCA set, not the
    matched one. So two detections of one GT can both be TPs, recall can exceed 1, and a later
    detection of that last GT finds it taken. Input: one sweep, REGULAR_VEHICLE GT at x = 10 and
    x = 30 m, detections at x = 10.1 (score 0.9) and 10.2 (0.8). Upstream: both TP, recall
    0.5 -> 1.0, AP 1.0 at every t and level. Fixed: the second is an FP, AP 0.5.
    Fix: the TP consumes the GT it matched; nothing else changes (the GT loop, its order, ties).
(b) *The 100 cap is per sweep over all classes, in row order.* Upstream's ``is_evaluated`` keeps
    the first 100 in-range detections of a sweep whatever their class and score. Input: one
    sweep, 130 BOLLARD detections (score 0.1, far from any GT) listed before 3 exact STOP_SIGN
    detections (score 0.9) of 3 STOP_SIGN GT. Upstream: the stop signs are capped away, STOP_SIGN
    AP 0.0. Fixed: AP 1.0. Fix: the cap of av2's official ``evaluate``: per (sweep, category), the
    first 100 in-range detections in score order (ties: input row order); detections outside the
    ROI still count toward it, as in ``evaluate``.
(c) *A threshold with no rows zeroes the whole class.* When every detection of C is dropped at
    one t, upstream returns 0.0 for C at that level. Input: one sweep, REGULAR_VEHICLE GT at
    x = 10.7, LARGE_VEHICLE GT at x = 10.3, one REGULAR_VEHICLE detection at x = 10.0. At LCA 1
    and 2, t = 0.5: the REGULAR_VEHICLE GT is 0.7 m away, the LARGE_VEHICLE GT 0.3 m, so the
    detection is dropped and t = 0.5 has no rows; t = 1, 2, 4 give AP 1. Upstream: 0.0. Fixed:
    mean(0, 1, 1, 1) = 0.75 (as at LCA 0, where it is an FP at 0.5 m). Fix: AP 0 for that t only.

**--compat upstream** (``compat=True``) keeps the three bugs, and refuses with
:class:`~lt3d.errors.UpstreamUnsupported` the inputs on which 0.3.4 raises: a sweep with GT but
no detections or the reverse (it concatenates a (0, 10) block with (n, 11) ones: ``ValueError``),
no detections or no GT at all, and no evaluated detection or GT after the filters (an empty float
index array: ``IndexError``).

**Ties.** Upstream orders detections with ``np.argsort(-score)`` (numpy's unstable quicksort,
whose order of equal scores depends on the numpy build and the CPU's SIMD): globally per class for
the matching, and not at all for its cap. The compat mode makes that very call on the same array
(the class's evaluated detections in (log_id, timestamp_ns, input row) order), so it orders ties as
upstream does on the same machine and numpy. The fixed mode is stable: equal scores keep
(log_id, timestamp_ns, input row) order, for the matching and for the per-category cap.

The matching is a compiled loop over each detection's own sweep (``O(sum_sweeps N_s M_s)``, no
Python object per box) instead of upstream's Python loop over every GT of the split; the fixed
matching rule is the nuScenes LT3D one (:func:`lt3d.metrics.matching.match_class`) in 3D.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.errors import InputError, UpstreamUnsupported
from lt3d.jit import njit
from lt3d.metrics.matching import FINE, FP, IGNORED, OTHER, SIBLING, TP
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayBool, NDArrayF64, NDArrayI64

if TYPE_CHECKING:
    from lt3d.metrics.av2.config import Av2Preset

__all__ = [
    "UPSTREAM",
    "HierarchyResult",
    "av2_groups",
    "hierarchy_aps",
    "hierarchy_block",
    "hierarchy_eval",
    "hierarchy_summary",
]

#: The release whose numbers ``compat=True`` reproduces.
UPSTREAM = "av2==0.3.4"
_GEOMETRY = ("tx_m", "ty_m", "tz_m")
_DEFAULT_LEVELS = (0, 1, 2)


@dataclass(frozen=True)
class HierarchyResult:
    """Hierarchical AP of every category.

    Attributes:
        aps: ``{"LCA0": {category: ap}, "LCA1": ..., "LCA2": ...}``, categories in the preset's
            order; each value is the mean over the thresholds, rounded as upstream rounds it.
        threshold_aps: the same keys, per category the AP of each threshold (rounded); ``None``
            where the threshold had no rows (the fixed mode counts it 0, upstream zeroes the
            category).
        num_gts: evaluated GT per category.
        num_dts: evaluated detections per category.
        compat: whether the upstream bugs were kept.
    """

    aps: dict[str, dict[str, float]]
    threshold_aps: dict[str, dict[str, list[float | None]]]
    num_gts: dict[str, int]
    num_dts: dict[str, int]
    compat: bool


# -- inputs ---------------------------------------------------------------------------------------


def _column(table: pa.Table, name: str, what: str) -> pa.Array:
    if name not in table.column_names:
        raise InputError(f"expected a column {name!r}; got {table.column_names}",
                         file=what, field=name)
    col = table.column(name).combine_chunks()
    if col.null_count:
        row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
        raise InputError("expected no nulls", file=what, record=f"row {row}", field=name)
    return col


def _floats(table: pa.Table, name: str, what: str) -> NDArrayF64:
    col = _column(table, name, what)
    return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)


def _strings(col: pa.Array) -> tuple[NDArrayI64, list[str]]:
    """Codes into a list of distinct strings (first-seen order) for a string column."""
    if pa.types.is_dictionary(col.type):
        col = col.cast(pa.string())
    enc = pc.dictionary_encode(col)
    return (np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64),
            [str(v) for v in enc.dictionary.to_pylist()])


@dataclass(frozen=True)
class _Boxes:
    """One box table reduced to what the hierarchy needs (rows in input order)."""

    sweep: NDArrayI64  # index into the sorted (log_id, timestamp_ns) keys of dts and gts
    xyz: NDArrayF64  # (N, 3) C-contiguous
    category: NDArrayI64  # code into `names`
    names: list[str]
    value: NDArrayF64  # score (dts) or num_interior_pts (gts)

    def __len__(self) -> int:
        return int(self.sweep.shape[0])


def _load_pair(dts: pa.Table, gts: pa.Table) -> tuple[_Boxes, _Boxes, list[tuple[str, int]]]:
    """Both tables, with one sweep numbering: upstream's ``sorted(uuids)`` order."""
    parts = []
    logs: list[pa.Array] = []
    stamps: list[NDArrayI64] = []
    for table, what, value in ((dts, "detections", "score"),
                               (gts, "ground truth", "num_interior_pts")):
        xyz = np.column_stack([_floats(table, c, what) for c in _GEOMETRY]) if table.num_rows \
            else np.zeros((0, 3))
        codes, names = _strings(_column(table, "category", what))
        val = _floats(table, value, what)
        logs.append(_column(table, "log_id", what).cast(pa.string()))
        ts = _column(table, "timestamp_ns", what)
        stamps.append(np.asarray(ts.cast(pa.int64()).to_numpy(zero_copy_only=False),
                                 dtype=np.int64))
        parts.append((np.ascontiguousarray(xyz, dtype=np.float64), codes, names, val))
    log_codes, log_names = _strings(pa.concat_arrays(logs))
    names_sorted = sorted(log_names)  # upstream: sorted() of (log_id, timestamp_ns) tuples
    rank = np.array([names_sorted.index(n) for n in log_names], dtype=np.int64)
    log_rank = rank[log_codes] if len(log_codes) else np.zeros(0, dtype=np.int64)
    ts_all = np.concatenate(stamps)
    order = np.lexsort((ts_all, log_rank))
    lr, tt = log_rank[order], ts_all[order]
    new = np.ones(len(order), dtype=np.bool_)
    new[1:] = (lr[1:] != lr[:-1]) | (tt[1:] != tt[:-1])
    sweep = np.empty(len(order), dtype=np.int64)
    sweep[order] = np.cumsum(new) - 1
    keys = [(names_sorted[int(r)], int(t)) for r, t in zip(lr[new], tt[new], strict=True)]
    n_d = dts.num_rows
    boxes = [
        _Boxes(sweep[:n_d], parts[0][0], parts[0][1], parts[0][2], parts[0][3]),
        _Boxes(sweep[n_d:], parts[1][0], parts[1][1], parts[1][2], parts[1][3]),
    ]
    return boxes[0], boxes[1], keys


def _check_mask(mask: NDArrayBool | None, n: int, what: str) -> NDArrayBool | None:
    if mask is None:
        return None
    arr = np.asarray(mask)
    if arr.dtype != np.bool_ or arr.shape != (n,):
        raise ValueError(f"{what}: expected a boolean ROI mask of shape ({n},), "
                         f"got {arr.dtype} {arr.shape}")
    return arr


# -- filters --------------------------------------------------------------------------------------


def _count_within(starts: NDArrayBool, flag: NDArrayBool) -> NDArrayI64:
    """Running count of ``flag`` inside each group of consecutive rows (``starts`` opens one)."""
    c = np.cumsum(flag, dtype=np.int64)
    if not len(c):
        return c
    before = (c - flag)[starts]
    return np.asarray(c - before[np.cumsum(starts) - 1], dtype=np.int64)


def _dts_mask(d: _Boxes, max_range: float, cap: int, roi: NDArrayBool | None,
              compat: bool) -> NDArrayBool:
    """Evaluated detections: ROI, 3D range (strict) and the 100-detection cap.

    The cap counts in-range detections only (ROI-excluded ones included, as av2 does). Only the
    groups with more than ``cap`` in-range rows are sorted.
    """
    in_range = np.asarray(np.linalg.norm(d.xyz, axis=1) < max_range, dtype=np.bool_)
    if compat:  # bug (b): per sweep over all categories, input row order
        group = d.sweep
    else:  # per (sweep, category), score order (descending), ties in row order
        group = d.sweep * max(len(d.names), 1) + d.category
    codes, counts = np.unique(group[in_range], return_counts=True)
    keep = in_range.copy()
    over = codes[counts > cap]
    if len(over):
        rows = np.flatnonzero(in_range & np.isin(group, over))
        if compat:
            order = rows[np.argsort(group[rows], kind="stable")]
        else:
            order = rows[np.lexsort((rows, -d.value[rows], group[rows]))]
        key = group[order]
        starts = np.ones(len(order), dtype=np.bool_)
        starts[1:] = key[1:] != key[:-1]
        keep[order] = _count_within(starts, np.ones(len(order), dtype=np.bool_)) <= cap
    if roi is not None:
        keep &= roi
    return keep


def _gts_mask(g: _Boxes, max_range: float, min_pts: int, roi: NDArrayBool | None) -> NDArrayBool:
    """Evaluated GT: ROI, 3D range (strict) and at least ``min_pts`` interior points."""
    keep = np.asarray(np.linalg.norm(g.xyz, axis=1) < max_range, dtype=np.bool_)
    keep &= g.value.astype(np.int64) >= min_pts
    if roi is not None:
        keep &= roi
    return keep


def _refuse_like_upstream(d: _Boxes, g: _Boxes, keys: list[tuple[str, int]], roi: bool) -> None:
    """Raise where av2 0.3.4's ``evaluate_hierarchy`` raises on the raw tables."""
    fix = "the default (fixed) evaluation, without --compat upstream, accepts this input"
    if not len(d) and not len(g):
        raise UpstreamUnsupported(
            f"{UPSTREAM} evaluate_hierarchy cannot evaluate this input: there are no detections "
            f"and no ground truth (it concatenates an empty list: ValueError); {fix}")
    if not len(d) or not len(g):
        what = "detections" if not len(d) else "ground-truth boxes"
        raise UpstreamUnsupported(
            f"{UPSTREAM} evaluate_hierarchy cannot evaluate this input: there are no {what} at "
            f"all (it indexes with an empty float array: IndexError); {fix}")
    n = len(keys)
    has_d = np.bincount(d.sweep, minlength=n) > 0
    has_g = np.bincount(g.sweep, minlength=n) > 0
    for lacking, present, absent in ((has_g & ~has_d, "ground-truth boxes", "no detections"),
                                     (has_d & ~has_g, "detections", "no ground truth")):
        bad = np.flatnonzero(lacking)
        if len(bad):
            log_id, ts = keys[int(bad[0])]
            why = ("upstream concatenates its empty (0, 10) block with the (n, 11) blocks of "
                   "the other sweeps: ValueError")
            if roi and not any(has_g[i] for i, key in enumerate(keys) if key[0] == log_id):
                why = "upstream loads maps only for logs with GT: KeyError with ROI filtering on"
            raise UpstreamUnsupported(
                f"{UPSTREAM} evaluate_hierarchy cannot evaluate this input: sweep "
                f"{log_id}:{ts} has {present} but {absent} ({len(bad)} such sweep(s); {why}); "
                f"{fix}")


def _refuse_empty_after_filters(n_dts: int, n_gts: int) -> None:
    fix = "the default (fixed) evaluation, without --compat upstream, accepts this input"
    for n, what in ((n_dts, "detection"), (n_gts, "ground-truth box")):
        if n == 0:
            raise UpstreamUnsupported(
                f"{UPSTREAM} evaluate_hierarchy cannot evaluate this input: no {what} is left "
                f"after the range / ROI / cap / interior-point filters (it indexes with an empty "
                f"float array: IndexError); {fix}")


# -- matching -------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _match(  # pragma: no cover - compiled
    pred_sweep: NDArrayI64,
    pred_xyz: NDArrayF64,
    gt_xyz: NDArrayF64,
    role: npt.NDArray[np.int8],
    gt_start: NDArrayI64,
    gt_end: NDArrayI64,
    ths: NDArrayF64,
    consume_last: bool,
    status: npt.NDArray[np.int8],
) -> None:
    n = pred_sweep.shape[0]
    nk = ths.shape[0]
    taken = np.zeros((nk, gt_xyz.shape[0]), dtype=np.bool_)
    mind = np.empty(nk)
    best = np.empty(nk, dtype=np.int64)
    matched = np.empty(nk, dtype=np.bool_)
    for p in range(n):
        s = pred_sweep[p]
        x, y, z = pred_xyz[p, 0], pred_xyz[p, 1], pred_xyz[p, 2]
        for k in range(nk):
            mind[k] = np.inf
            best[k] = -1
        last = -1
        for g in range(gt_start[s], gt_end[s]):
            r = role[g]
            if r == OTHER:
                continue
            last = g
            if r == FINE:
                dx, dy, dz = x - gt_xyz[g, 0], y - gt_xyz[g, 1], z - gt_xyz[g, 2]
                d = np.sqrt(dx * dx + dy * dy + dz * dz)  # scipy cdist's order of operations
                for k in range(nk):
                    if d < mind[k] and not taken[k, g]:
                        mind[k] = d
                        best[k] = g
        unmatched = False
        for k in range(nk):
            matched[k] = mind[k] < ths[k]
            unmatched |= not matched[k]
        if unmatched:  # an untaken fine GT never beats the fine minimum: scan the others
            for g in range(gt_start[s], gt_end[s]):
                if role[g] != SIBLING:
                    continue
                dx, dy, dz = x - gt_xyz[g, 0], y - gt_xyz[g, 1], z - gt_xyz[g, 2]
                d = np.sqrt(dx * dx + dy * dy + dz * dz)
                for k in range(nk):
                    if not matched[k] and d < mind[k] and not taken[k, g]:
                        mind[k] = d
                        best[k] = g
        for k in range(nk):
            if mind[k] < ths[k]:
                if role[best[k]] == FINE:
                    status[k, p] = TP
                    taken[k, last if consume_last else best[k]] = True
                else:
                    status[k, p] = IGNORED
            else:
                status[k, p] = FP


def _threshold_ap(status: npt.NDArray[np.int8], npos: int, samples: int,
                  decimals: int) -> float | None:
    """Upstream's AP of one threshold (``None``: no row left after dropping)."""
    kept = status[status != IGNORED]
    if not len(kept):
        return None
    if npos == 0:  # upstream: precision 0 everywhere, np.interp over NaN recall gives 0
        return 0.0
    is_tp = kept == TP
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(~is_tp).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    ap = np.mean(np.interp(np.linspace(0, 1, samples), rec, prec, right=0))
    return float(round(ap, decimals))  # numpy's rounding of a float64, as upstream


def _lca_sets(categories: Sequence[str], taxonomy: str,
              levels: Sequence[int]) -> dict[tuple[str, int], list[str]]:
    tax = load_taxonomy(taxonomy)
    return {(c, k): [o for o in tax.classes if tax.lca_distance(c, o) <= k]
            for c in categories for k in levels}


# -- entry points ---------------------------------------------------------------------------------


def hierarchy_eval(
    dts: pa.Table,
    gts: pa.Table,
    cfg: Av2Preset,
    *,
    roi_dts: NDArrayBool | None = None,
    roi_gts: NDArrayBool | None = None,
    compat: bool = False,
) -> HierarchyResult:
    """Hierarchical AP at every LCA level with the details (see the module docstring).

    Args:
        dts: detections with av2's columns (``tx_m, ty_m, tz_m, ..., score, log_id,
            timestamp_ns, category``; :func:`lt3d.io.av2.boxes.read_av2_boxes`), ego frame.
        gts: GT with av2's columns (``num_interior_pts`` instead of ``score``).
        cfg: the AV2 preset (``av2-lt3d``): categories, thresholds, range, cap, rounding,
            taxonomy, and its ``[hierarchy]`` table (LCA levels, GT interior-point minimum).
        roi_dts: per detection row, whether it is in the ROI (lt3d.metrics.av2.roi); ``None``
            when ROI filtering is off (``cfg.eval_only_roi_instances`` decides: with it off,
            masks are not used).
        roi_gts: the same for the GT rows.
        compat: keep upstream's three bugs and refuse what av2 0.3.4 cannot evaluate.

    Raises:
        InputError: a missing column or a null value.
        UpstreamUnsupported: ``compat`` and an input on which av2 0.3.4 raises.
        ValueError: ROI filtering on in ``cfg`` but no masks, or a mask of the wrong shape.
    """
    hcfg = cfg.extra.get("hierarchy", {}) if isinstance(cfg.extra, Mapping) else {}
    levels = tuple(int(k) for k in hcfg.get("lca_levels", _DEFAULT_LEVELS))
    min_pts = int(hcfg.get("gt_min_num_interior_pts", 1))
    if cfg.eval_only_roi_instances and (roi_dts is None or roi_gts is None):
        raise ValueError(f"preset {cfg.name}: ROI filtering is on (eval_only_roi_instances) but "
                         "no ROI masks were given; compute them with lt3d.metrics.av2.roi")
    d, g, keys = _load_pair(dts, gts)
    rd = _check_mask(roi_dts, len(d), "detections") if cfg.eval_only_roi_instances else None
    rg = _check_mask(roi_gts, len(g), "ground truth") if cfg.eval_only_roi_instances else None
    if compat:
        _refuse_like_upstream(d, g, keys, cfg.eval_only_roi_instances)
    dmask = _dts_mask(d, cfg.max_range_m, cfg.max_num_dts_per_category, rd, compat)
    gmask = _gts_mask(g, cfg.max_range_m, min_pts, rg)
    if compat:
        _refuse_empty_after_filters(int(dmask.sum()), int(gmask.sum()))

    # Evaluated rows in upstream's concatenation order: sweep order, then input row order.
    di = np.flatnonzero(dmask)
    di = di[np.argsort(d.sweep[di], kind="stable")]
    gi = np.flatnonzero(gmask)
    gi = gi[np.argsort(g.sweep[gi], kind="stable")]
    g_sweep = g.sweep[gi]
    g_xyz = np.ascontiguousarray(g.xyz[gi])
    n_sweeps = len(keys)
    g_start = np.searchsorted(g_sweep, np.arange(n_sweeps), side="left").astype(np.int64)
    g_end = np.searchsorted(g_sweep, np.arange(n_sweeps), side="right").astype(np.int64)
    g_code = g.category[gi]
    d_code = d.category[di]
    ths = np.asarray(cfg.affinity_thresholds_m, dtype=np.float64)
    sets = {key: set(v) for key, v in _lca_sets(cfg.categories, cfg.taxonomy, levels).items()}

    aps: dict[str, dict[str, float]] = {f"LCA{k}": {} for k in levels}
    per_t: dict[str, dict[str, list[float | None]]] = {f"LCA{k}": {} for k in levels}
    num_gts: dict[str, int] = {}
    num_dts: dict[str, int] = {}
    by_code = np.argsort(d_code, kind="stable")  # each category's rows, still in sweep order
    code_start = np.searchsorted(d_code[by_code], np.arange(len(d.names) + 1))
    for cat in cfg.categories:
        code = d.names.index(cat) if cat in d.names else -1
        rows = di[by_code[code_start[code]:code_start[code + 1]]] if code >= 0 else di[:0]
        scores = d.value[rows]
        # Upstream: np.argsort(-scores), numpy's default (unstable) kind; fixed: stable.
        order = np.argsort(-scores) if compat else np.argsort(-scores, kind="stable")
        rows = rows[order]
        p_sweep = np.ascontiguousarray(d.sweep[rows])
        p_xyz = np.ascontiguousarray(d.xyz[rows])
        fine = g_code == g.names.index(cat) if cat in g.names else np.zeros(len(gi), np.bool_)
        npos = int(fine.sum())
        num_gts[cat], num_dts[cat] = npos, len(rows)
        for k in levels:
            in_set = np.array([SIBLING if n in sets[(cat, k)] else OTHER for n in g.names],
                              dtype=np.int8)
            role = np.where(fine, np.int8(FINE), in_set[g_code]).astype(np.int8)
            status = np.empty((len(ths), len(rows)), dtype=np.int8)
            if len(rows):
                _match(p_sweep, p_xyz, g_xyz, role, g_start, g_end, ths,
                       compat, status)
            values = [_threshold_ap(status[t], npos, cfg.num_recall_samples, cfg.num_decimals)
                      for t in range(len(ths))]
            per_t[f"LCA{k}"][cat] = values
            if compat and any(v is None for v in values):  # bug (c)
                value = 0.0
            else:
                value = round(float(np.mean([0.0 if v is None else v for v in values])),
                              cfg.num_decimals)
            aps[f"LCA{k}"][cat] = value
    return HierarchyResult(aps=aps, threshold_aps=per_t, num_gts=num_gts, num_dts=num_dts,
                           compat=compat)


def hierarchy_aps(
    dts: pa.Table,
    gts: pa.Table,
    cfg: Av2Preset,
    *,
    roi_dts: NDArrayBool | None = None,
    roi_gts: NDArrayBool | None = None,
    compat: bool = False,
) -> dict[str, dict[str, float]]:
    """``{"LCA0": {category: ap}, "LCA1": ..., "LCA2": ...}``: :func:`hierarchy_eval`'s ``aps``.

    With ``compat=True`` these are av2 0.3.4's ``evaluate_hierarchy`` numbers (its ``LCA=0``,
    ``LCA=1``, ``LCA=2`` columns); otherwise the three upstream bugs are fixed (module
    docstring). The arguments and errors are :func:`hierarchy_eval`'s.
    """
    return hierarchy_eval(dts, gts, cfg, roi_dts=roi_dts, roi_gts=roi_gts, compat=compat).aps


def av2_groups(train_counts: Mapping[str, int], taxonomy: str = "av2-lt3d") -> dict[str, str]:
    """Many / Medium / Few of each class from train-split instance counts.

    The taxonomy's rule (:meth:`lt3d.taxonomy.Taxonomy.with_groups_from_counts`): Many iff
    ``count > 50000``, Few iff ``count < 5000``, else Medium; a class missing from
    ``train_counts`` counts 0.
    """
    groups = load_taxonomy(taxonomy).with_groups_from_counts(train_counts).groups
    return dict(groups)


def hierarchy_summary(
    aps: Mapping[str, Mapping[str, float]],
    groups: Mapping[str, str] | None = None,
) -> dict[str, dict[str, float]]:
    """mAP_H per level: ``{"LCA0": {"All": m, "Many": m, "Medium": m, "Few": m}, ...}``.

    ``All`` is the plain mean over the categories of ``aps`` (in their order); a group's is the
    mean over its categories, left out when it has none (or ``groups`` is ``None``).
    """
    out: dict[str, dict[str, float]] = {}
    for level, per_cat in aps.items():
        row = {"All": float(np.mean(list(per_cat.values())))} if per_cat else {}
        for grp in ("Many", "Medium", "Few"):
            vals = [v for c, v in per_cat.items() if groups is not None and groups.get(c) == grp]
            if vals:
                row[grp] = float(np.mean(vals))
        out[level] = row
    return out


def hierarchy_block(res: HierarchyResult,
                    groups: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The ``hierarchy`` block of an ``av2-lt3d`` metrics_summary.json.

    ``{"LCA0": {"label_aps": {cat: ap}, "threshold_aps": {cat: [ap per threshold, null where
    the threshold had no rows]}, "mAP_H": m, "groups": {"Many": m, ...}}, "LCA1": ...,
    "LCA2": ..., "mode": "fixed" | "upstream", "reference": ...}``.
    """
    means = hierarchy_summary(res.aps, groups)
    out: dict[str, Any] = {}
    for level, per_cat in res.aps.items():
        out[level] = {
            "label_aps": dict(per_cat),
            "threshold_aps": {c: list(v) for c, v in res.threshold_aps[level].items()},
            "mAP_H": means[level].get("All", 0.0),
            "groups": {g: m for g, m in means[level].items() if g != "All"},
        }
    out["mode"] = "upstream" if res.compat else "fixed"
    out["reference"] = (f"{UPSTREAM} evaluate_hierarchy, bugs included" if res.compat else
                        f"{UPSTREAM} evaluate_hierarchy with bugs (a) (b) (c) fixed")
    return out
