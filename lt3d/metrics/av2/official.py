"""av2 0.3.6's 3D detection evaluation (``av2.evaluation.detection.eval.evaluate``), vectorised.

Same inputs (ego-frame box tables, :mod:`lt3d.io.av2.boxes`), same numbers (shared spec
metrics.md section 2), one sort instead of a process pool:

1. both tables are ordered by (log_id, timestamp_ns, category) (byte-wise string order, as
   pandas' sort), detections inside each (sweep, category) by score, descending;
2. masks (an excluded box is neither TP, FP nor FN): detections with ``||xyz|| < max_range_m``
   (3D, strict), then only the first ``max_num_dts_per_category`` in-range ones per (sweep,
   category) in score order, then (ROI on) those with any vertex in the map's ROI; so boxes
   outside the ROI use up the cap, as in av2. GT: in range, ``num_interior_pts > 0``, in ROI;
3. assignment per (sweep, category), in one compiled pass: each evaluated detection picks its
   nearest evaluated GT (3D centre distance; equal distances: the first GT in row order), the
   first (highest-scoring) detection that picked a GT is its only candidate, a TP at threshold
   t iff its distance < t; every other detection is an FP at every threshold (no second
   chance). A GT's flags say "picked", as av2's returned table does;
4. TP errors at ``tp_threshold_m``: ATE (3D distance), ASE (``1 - prod(min lwh) / prod(max
   lwh)``), AOE (``wrap_angles`` of the yaw difference, yaws through scipy as av2);
5. per category: detections sorted by score (stable: ties in (log_id, timestamp_ns) order,
   then row order), VOC-envelope AP over ``num_recall_samples`` recalls per threshold, their
   mean, TP errors averaged over the TPs at the middle threshold, CDS; a category without
   evaluated GT keeps the defaults (and still counts in the average); the average row skips
   NaN (pandas' mean); the table rounded to ``num_decimals`` (``np.round``).

**Tied scores inside one (sweep, category).** av2 orders a sweep's detections with numpy's
default (quicksort, not stable, SIMD on x86) ``argsort(-score)``, so which of two equal-score
detections is capped or assigned first is implementation-defined there. Here it is the one that
comes first in the input (a stable sort by score, ties in row order). Where no two detections
of one (sweep, category) share a score, the results are av2's.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from lt3d.metrics.av2.config import Av2Preset
from lt3d.metrics.av2.roi import Av2Roi

GEOMETRY = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
#: The summary columns, in av2's order.
METRICS = ("AP", "ATE", "ASE", "AOE", "CDS")
AVERAGE = "AVERAGE_METRICS"
#: av2's ``EPS`` (``sys.float_info.epsilon``) in the precision's denominator.
EPS = float(np.finfo(np.float64).eps)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass
class Av2Result:
    """An AV2 evaluation.

    Attributes:
        preset: the preset evaluated.
        metrics: ``{category: {AP, ATE, ASE, AOE, CDS}}`` unrounded, categories in the preset's
            order, then ``AVERAGE_METRICS``.
        rounded: the same, rounded as av2 returns it.
        ap_by_threshold: ``{category: {threshold: AP}}`` (unrounded).
        dts: per-detection table in the input's row order: ``row``, ``is_evaluated``,
            ``tp_<t>`` per threshold, ``ATE``, ``ASE``, ``AOE`` (av2's values: 0 where not
            evaluated or where the sweep and category have no evaluated GT), ``gt_row`` (the
            row of the GT it was a candidate for, null if none), ``dist_m``.
        gts: per-GT table in the input's row order: ``row``, ``is_evaluated``, ``picked_<t>``
            per threshold (av2's flags: picked by a detection), ``dt_row`` (the candidate
            detection's row, null if none).
        roi_dts / roi_gts: the ROI masks (None with ROI off).
    """

    preset: Av2Preset
    metrics: dict[str, dict[str, float]]
    rounded: dict[str, dict[str, float]]
    ap_by_threshold: dict[str, dict[str, float]]
    dts: pa.Table
    gts: pa.Table
    roi_dts: BoolArray | None = None
    roi_gts: BoolArray | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def threshold_name(t: float) -> str:
    """A threshold as a column suffix: 0.5 -> ``0.5``."""
    return repr(float(t))


def _codes(*cols: pa.ChunkedArray | pa.Array, names: bool = False) -> Any:
    """Codes of string columns over one shared, sorted (byte-wise) dictionary (and its values)."""
    chunks = [c for col in cols for c in
              (col.chunks if isinstance(col, pa.ChunkedArray) else [col])]
    allv = pa.chunked_array(chunks, type=pa.string())
    uniq = pc.unique(allv)
    uniq = uniq.take(pc.sort_indices(uniq))
    codes = [pc.index_in(col, value_set=uniq).to_numpy(zero_copy_only=False).astype(np.int64)
             for col in cols]
    return (codes, uniq.to_pylist()) if names else codes


def _yaw(q_wxyz: FloatArray) -> FloatArray:
    """The yaw av2 takes: ``from_matrix(from_quat(xyzw).as_matrix()).as_euler('xyz')[2]``.

    That is ``atan2(R10, R00)`` of the rotation (:func:`lt3d.metrics.av2.roi.quat_to_mat`, the
    extrinsic-xyz z angle) to ~1e-14, except where scipy's own path decides: at the +-pi wrap
    (``R10`` ~ 0, ``R00`` < 0), where its sign of pi is not ``R10``'s, and near gimbal lock.
    Those rows (if any) go through scipy itself (imported only then).
    """
    from lt3d.metrics.av2.roi import quat_to_mat

    r = quat_to_mat(q_wxyz)
    yaw: FloatArray = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    edge = np.flatnonzero(((np.abs(r[:, 1, 0]) < 1e-6) & (r[:, 0, 0] < 0))
                          | (np.abs(r[:, 2, 0]) > 1 - 1e-6))
    if len(edge):
        from scipy.spatial.transform import Rotation  # type: ignore[import-untyped,unused-ignore]

        q = np.asarray(q_wxyz, dtype=np.float64)[edge][:, [1, 2, 3, 0]]
        with warnings.catch_warnings():  # gimbal lock: scipy warns, av2 goes on
            warnings.simplefilter("ignore")
            mat = Rotation.from_quat(q).as_matrix()
            yaw[edge] = Rotation.from_matrix(mat).as_euler("xyz", degrees=False)[:, 2]
    return yaw


def wrap_angles(angles: FloatArray, period: float = math.pi) -> FloatArray:
    """av2's ``wrap_angles``: ``|a|``, and ``period - (|a| mod period)`` where ``|a| >= period``."""
    a = np.abs(angles)
    divs, mods = np.divmod(a, period)
    sel = np.nonzero(divs)
    a[sel] = period - mods[sel]
    return a


def _average_precision(tps: BoolArray, num_gts: int, recalls: FloatArray) -> float:
    """av2's ``compute_average_precision`` (same operations, same order)."""
    cum_tps = np.cumsum(tps)
    cum_fps = np.cumsum(~tps)
    cum_fns = num_gts - cum_tps
    precision = cum_tps / (cum_tps + cum_fps + EPS)
    recall = cum_tps / (cum_tps + cum_fns)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    interp = np.interp(recalls, recall, precision, right=0)
    return float(np.mean(interp))


def _column(table: pa.Table, name: str, dtype: type) -> npt.NDArray[Any]:
    col = table.column(name)
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=dtype)


def _rows(table: pa.Table, rows: IntArray, names: tuple[str, ...] = GEOMETRY) -> FloatArray:
    """``table``'s float columns ``names`` at ``rows``, as one (len(rows), k) array."""
    out = np.empty((len(rows), len(names)), dtype=np.float64)
    for k, c in enumerate(names):
        out[:, k] = _column(table, c, np.float64)[rows]
    return out


def _stable_order(keys: IntArray) -> IntArray:
    """``np.argsort(keys, kind="stable")``, by numpy's faster default sort plus a fix-up.

    Equal keys (rare here: a sweep's detections of one category with equal scores) come out
    of the unstable sort in any order; only those runs are then put in row order.
    """
    order = np.argsort(keys).astype(np.int64)
    if len(order) < 2:
        return order
    k = keys[order]
    tie = k[1:] == k[:-1]
    if tie.any():
        mark = np.zeros(len(order), dtype=bool)
        mark[1:] |= tie
        mark[:-1] |= tie
        sub = np.flatnonzero(mark)
        order[sub] = order[sub][np.lexsort((order[sub], k[sub]))]
    return order


def _dense_rank(values: IntArray) -> tuple[IntArray, IntArray]:
    """The sorted distinct values and each value's index among them (a hash, then a small sort)."""
    enc = pc.dictionary_encode(pa.array(values, pa.int64()))
    uniq = enc.dictionary.to_numpy()
    order = np.argsort(uniq, kind="stable")
    pos = np.empty(len(uniq), dtype=np.int64)
    pos[order] = np.arange(len(uniq))
    codes = enc.indices.to_numpy(zero_copy_only=False).astype(np.int64)
    return uniq[order], pos[codes]


def _score_rank(score: FloatArray) -> IntArray:
    """Dense rank of each score in descending order (equal scores, equal ranks)."""
    order = np.argsort(-score)
    s = score[order]
    step = np.zeros(len(s), dtype=np.int64)
    step[1:] = s[1:] != s[:-1]
    rank = np.empty(len(s), dtype=np.int64)
    rank[order] = np.cumsum(step)
    return rank


def _nearest(gd: IntArray, xd: tuple[FloatArray, ...], gg: IntArray,
             xg: tuple[FloatArray, ...]) -> tuple[IntArray, FloatArray]:
    """For each detection, the nearest GT of its group (first on equal distance) and the distance.

    ``gd``/``gg`` are the group keys (sorted), ``xd``/``xg`` the x, y, z columns; -1 (and
    distance 0) where the group has no GT.
    The (detection, GT) pairs of each group are enumerated in blocks of about :data:`_PAIRS`.
    """
    n = len(gd)
    match = np.full(n, -1, dtype=np.int64)
    dist = np.zeros(n)
    j0 = np.searchsorted(gg, gd, side="left")
    cnt = np.searchsorted(gg, gd, side="right") - j0
    ends = np.cumsum(cnt)
    i = 0
    while i < n:
        # detections [i, i1) with about _PAIRS pairs
        base = ends[i - 1] if i else 0
        i1 = max(int(np.searchsorted(ends, base + _PAIRS, side="right")), i + 1)
        c = cnt[i:i1]
        has = np.flatnonzero(c > 0)
        if len(has):
            c = c[has]
            rows = i + has
            offs = np.concatenate(([0], np.cumsum(c)[:-1]))
            rep = np.repeat(rows, c)
            gi = np.repeat(j0[rows] - offs, c) + np.arange(len(rep))
            acc = None
            for k in range(3):  # ((dx^2 + dy^2) + dz^2), as scipy's cdist sums
                dk = xd[k][rep] - xg[k][gi]
                dk *= dk
                acc = dk if acc is None else np.add(acc, dk, out=acc)
            assert acc is not None
            d = np.sqrt(acc, out=acc)
            best = np.minimum.reduceat(d, offs)
            hit = np.flatnonzero(d == np.repeat(best, c))
            first = hit[np.searchsorted(hit, offs)]
            match[rows] = gi[first]
            dist[rows] = d[first]
        i = i1
    return match, dist


#: (detection, GT) pairs enumerated at once by :func:`_nearest` (bounds its temporaries).
_PAIRS = 1 << 20


def evaluate_av2(dts: pa.Table, gts: pa.Table, cfg: Av2Preset, roi: Av2Roi | None = None,
                 *, dts_origin: str = "detections", gts_origin: str = "ground truth",
                 roi_all: bool = False, per_box: bool = True) -> Av2Result:
    """Evaluate AV2 detections against GT as av2 0.3.6's ``evaluate`` (module docstring).

    ``dts``/``gts`` are validated box tables (:func:`lt3d.io.av2.boxes.read_av2_boxes`);
    ``roi`` (the logs' maps and poses) filters by the ROI, None evaluates every box in range.
    The ROI is tested only on the boxes the other filters keep (the masks in the result are
    False elsewhere) unless ``roi_all``. ``per_box=False`` leaves the per-box tables empty
    (zero rows).

    Raises:
        InputError: ROI on and a box of a log or sweep that ``roi`` has no map or pose for.
    """
    thresholds = tuple(float(t) for t in cfg.affinity_thresholds_m)
    n_t = len(thresholds)
    n, m = dts.num_rows, gts.num_rows
    log_d, log_g = _codes(dts.column("log_id"), gts.column("log_id"))
    (cat_d, cat_g), cat_names = _codes(dts.column("category"), gts.column("category"),
                                       names=True)
    ts_d = _column(dts, "timestamp_ns", np.int64)
    ts_g = _column(gts, "timestamp_ns", np.int64)
    score = _column(dts, "score", np.float64)
    pts = _column(gts, "num_interior_pts", np.int64)

    # 1. one int64 key per (log, timestamp, category), increasing in av2's key order; the
    #    detections by key, then score (descending), then row; the GT by key, then row
    uts, ts_rank = _dense_rank(np.concatenate([ts_d, ts_g]))
    n_cat = max(len(cat_names), 1)
    key = ((np.concatenate([log_d, log_g]) * len(uts) + ts_rank.reshape(-1)) * n_cat
           + np.concatenate([cat_d, cat_g]))
    srank = _score_rank(score)
    if key.size and int(key.max()) + 1 > (1 << 62) // max(n, 1):
        key = np.unique(key, return_inverse=True)[1].reshape(-1)  # dense, no overflow below
    od = _stable_order(key[:n] * max(n, 1) + srank)
    og = _stable_order(key[n:])
    gd, gg = key[:n][od], key[n:][og]
    del key, ts_rank
    xd = _rows(dts, od, GEOMETRY[:3])
    xg = _rows(gts, og, GEOMETRY[:3])

    # 2. masks, in sorted order
    in_range_d = np.linalg.norm(xd, axis=1) < cfg.max_range_m
    csum = np.cumsum(in_range_d)
    start = np.ones(n, dtype=bool)
    start[1:] = gd[1:] != gd[:-1]
    first = np.flatnonzero(start)
    before = np.where(first > 0, csum[np.maximum(first - 1, 0)], 0)
    seg = np.cumsum(start) - 1
    rank = csum - before[seg] if n else csum
    eval_d = in_range_d & (rank <= cfg.max_num_dts_per_category)
    del csum, start, seg, rank, in_range_d
    eval_g = (np.linalg.norm(xg, axis=1) < cfg.max_range_m) & (pts[og] > 0)
    roi_d: BoolArray | None = None
    roi_g: BoolArray | None = None
    if roi is not None:
        # av2 looks every sweep's pose up (KeyError): every box, not only the evaluated ones
        roi_d = np.zeros(n, dtype=bool)
        roi_g = np.zeros(m, dtype=bool)
        roi_d[od] = roi.mask(dts.column("log_id").take(pa.array(od)), ts_d[od],
                             _rows(dts, od), dts_origin, rows=od,
                             need=None if roi_all else eval_d)
        roi_g[og] = roi.mask(gts.column("log_id").take(pa.array(og)), ts_g[og],
                             _rows(gts, og), gts_origin, rows=og,
                             need=None if roi_all else eval_g)
        eval_d &= roi_d[od]
        eval_g &= roi_g[og]

    # 3. assignment on the evaluated boxes: nearest GT, first picker only
    ed, eg = np.flatnonzero(eval_d), np.flatnonzero(eval_g)
    match, dist = _nearest(gd[ed], tuple(np.ascontiguousarray(xd[ed, k]) for k in range(3)),
                           gg[eg], tuple(np.ascontiguousarray(xg[eg, k]) for k in range(3)))
    del xd, xg
    picked = np.flatnonzero(match >= 0)
    first_pick = np.full(len(eg), len(ed), dtype=np.int64)
    np.minimum.at(first_pick, match[picked], picked)  # each GT's first (best) picker
    uniq = np.flatnonzero(first_pick < len(ed))
    cand = np.zeros(len(ed), dtype=bool)
    cand[first_pick[uniq]] = True
    picked_by = np.full(len(eg), -1, dtype=np.int64)
    picked_by[uniq] = first_pick[uniq]
    tp = np.zeros((len(ed), n_t), dtype=bool)
    for k, t in enumerate(thresholds):
        tp[:, k] = cand & (-dist > -t)

    # 4. TP errors (av2: defaults where assigned, 0 where the group has no evaluated GT)
    defaults = cfg.metrics_defaults[1:4]
    err = np.zeros((len(ed), 3))
    err[match >= 0] = defaults
    if thresholds.count(cfg.tp_threshold_m):
        k_tp = thresholds.index(cfg.tp_threshold_m)
        sel = np.flatnonzero(tp[:, k_tp])
        if len(sel):
            a, b = _rows(dts, od[ed[sel]]), _rows(gts, og[eg[match[sel]]])
            ate = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                ase = 1 - np.divide(np.minimum(a[:, 3:6], b[:, 3:6]).prod(axis=1),
                                    np.maximum(a[:, 3:6], b[:, 3:6]).prod(axis=1))
            aoe = wrap_angles(_yaw(a[:, 6:10]) - _yaw(b[:, 6:10]))
            err[sel] = np.stack((ate, ase, aoe), axis=-1)

    # 5. summary per category
    to_preset = np.array([cfg.categories.index(c) if c in cfg.categories else -1
                          for c in cat_names] + [-1], dtype=np.int64)
    metrics, aps = _summarize(cfg, thresholds, to_preset[cat_d[od[ed]]], srank[od[ed]], tp,
                              err, to_preset[cat_g[og[eg]]])
    avg: dict[str, float] = {}
    for key in METRICS:  # pandas' mean: NaN skipped
        col = np.array([metrics[c][key] for c in cfg.categories], dtype=np.float64)
        ok = ~np.isnan(col)
        avg[key] = float(np.where(ok, col, 0.0).sum() / ok.sum()) if ok.any() else math.nan
    metrics[AVERAGE] = avg
    rounded = {c: {k: float(np.round(v, cfg.num_decimals)) for k, v in row.items()}
               for c, row in metrics.items()}

    if per_box:
        dts_table, gts_table = _per_box(thresholds, n, m, od, og, ed, eg, match, dist, cand,
                                        tp, err, picked_by)
    else:
        dts_table, gts_table = pa.table({"row": pa.array([], pa.int64())}), pa.table(
            {"row": pa.array([], pa.int64())})
    return Av2Result(cfg, metrics, rounded, aps, dts_table, gts_table, roi_d, roi_g)


def _summarize(cfg: Av2Preset, thresholds: tuple[float, ...], cd_np: IntArray,
               rank_e: IntArray, tp: BoolArray, err: FloatArray, cg_np: IntArray
               ) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
    """av2's ``summarize_metrics`` on the evaluated boxes, in key order.

    ``cd_np``/``cg_np``: their preset category indices (-1: a category not evaluated);
    ``rank_e``: the detections' score ranks (:func:`_score_rank`). One stable sort by
    (category, rank) puts each category's detections in av2's order: score descending, equal
    scores in (log_id, timestamp_ns) order, then row order.
    """
    recalls = np.linspace(0, 1, cfg.num_recall_samples, endpoint=True)
    names = cfg.categories
    num_gts = np.bincount(cg_np[cg_np >= 0], minlength=len(names))
    by_cat = _stable_order(cd_np * (int(rank_e.max()) + 1 if len(rank_e) else 1) + rank_e)
    bounds = np.searchsorted(cd_np[by_cat], np.arange(len(names) + 1))
    middle = len(thresholds) // 2
    metrics: dict[str, dict[str, float]] = {}
    aps: dict[str, dict[str, float]] = {}
    for k, c in enumerate(cfg.categories):
        row = dict(zip(METRICS, cfg.metrics_defaults, strict=True))
        ap_t = np.zeros(len(thresholds))
        if num_gts[k] > 0:
            sel = by_cat[bounds[k]:bounds[k + 1]]
            tps = tp[sel].T.copy()  # one gather, then a contiguous row per threshold
            if len(sel):
                for i in range(len(thresholds)):
                    ap_t[i] = _average_precision(tps[i], int(num_gts[k]), recalls)
            mean_ap = ap_t.mean()
            is_tp = tps[middle]
            tp_errors = np.array(cfg.tp_normalization_terms)
            if np.any(is_tp):
                tp_errors = err[sel][is_tp].mean(axis=0)
            tp_scores = 1 - np.divide(tp_errors, cfg.tp_normalization_terms)
            cds = mean_ap * np.mean(tp_scores)
            row = dict(zip(METRICS, (float(mean_ap), *map(float, tp_errors), float(cds)),
                           strict=True))
        metrics[c] = row
        aps[c] = {threshold_name(t): float(ap_t[i]) for i, t in enumerate(thresholds)}
    return metrics, aps


def _per_box(thresholds: tuple[float, ...], n: int, m: int, od: IntArray, og: IntArray,
             ed: IntArray, eg: IntArray, match: IntArray, dist: FloatArray, cand: BoolArray,
             tp: BoolArray, err: FloatArray, picked_by: IntArray) -> tuple[pa.Table, pa.Table]:
    """The per-box tables, in the inputs' row order."""
    rd, rg = od[ed], og[eg]  # input rows of the evaluated boxes
    is_eval_d = np.zeros(n, dtype=bool)
    is_eval_d[rd] = True
    det: dict[str, Any] = {"row": np.arange(n, dtype=np.int64), "is_evaluated": is_eval_d}
    for k, t in enumerate(thresholds):
        col = np.zeros(n, dtype=bool)
        col[rd] = tp[:, k]
        det[f"tp_{threshold_name(t)}"] = col
    for k, name in enumerate(("ATE", "ASE", "AOE")):
        col = np.zeros(n)
        col[rd] = err[:, k]
        det[name] = col
    gt_row = np.full(n, -1, dtype=np.int64)
    gt_row[rd[cand]] = rg[match[cand]]
    det["gt_row"] = pa.array(gt_row, mask=gt_row < 0)
    d = np.full(n, np.nan)
    d[rd] = np.where(match >= 0, dist, np.nan)
    det["dist_m"] = pa.array(d, mask=np.isnan(d))
    is_eval_g = np.zeros(m, dtype=bool)
    is_eval_g[rg] = True
    picked = np.zeros(m, dtype=bool)
    picked[rg] = picked_by >= 0
    gtd: dict[str, Any] = {"row": np.arange(m, dtype=np.int64), "is_evaluated": is_eval_g}
    for t in thresholds:
        gtd[f"picked_{threshold_name(t)}"] = picked
    dt_row = np.full(m, -1, dtype=np.int64)
    dt_row[rg[picked_by >= 0]] = rd[picked_by[picked_by >= 0]]
    gtd["dt_row"] = pa.array(dt_row, mask=dt_row < 0)
    return pa.table(det), pa.table(gtd)
