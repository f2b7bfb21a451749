"""Breakdowns of an evaluation, as the paper reports them (shared spec lt3d_reference.md 8).

* confusion within each superclass: each prediction is matched (greedy by score, as the
  evaluator matches) to the nearest untaken GT of its superclass within 2 m; unmatched
  predictions are ignored; rows (GT class) are normalised;
* AP per ego-distance bin: GT and predictions both restricted to the bin, then evaluated; the
  bins are 10 m wide and run, per class, over the class's whole evaluation range (the preset's
  class range: 0-10, ..., 40-50 m for a 50 m class, 0-10, 10-20, 20-30 m for a 30 m one; the last
  bin ends at the range), plus the full range (0-inf);
* recall per visibility level and per superclass, at the TP threshold (2 m, LCA 0).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from lt3d.metrics.evaluate import EvalResult, evaluate_boxes
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.matching import TP, greedy_match, processing_order

#: The width of the ego-distance bins (metres).
DISTANCE_STEP_M = 10.0
#: The full-range bin (every box the evaluation kept).
FULL_RANGE_M = (0.0, float("inf"))
VISIBILITY_LEVELS = ("v0-40", "v40-60", "v60-80", "v80-100")


def confusion(res: EvalResult, dist_th: float = 2.0) -> pa.Table:
    """Confusion counts and row-normalised fractions within each superclass.

    Returns rows (superclass, gt_class, pred_class, count, fraction), every class pair of each
    superclass included (count 0 where nothing matched).
    """
    tax = res.preset.tax
    names = res.preset.class_names
    pred = res.pred
    gt = res.gt
    n_samples = int(max(pred.sample.max(initial=-1), gt.sample.max(initial=-1)) + 1)
    gt_start = np.searchsorted(gt.sample, np.arange(n_samples), side="left").astype(np.int64)
    gt_end = np.searchsorted(gt.sample, np.arange(n_samples), side="right").astype(np.int64)
    parent = np.array([str(tax.parent(c)) for c in names], dtype=object)
    rows: dict[str, list[object]] = {
        k: [] for k in ("superclass", "gt_class", "pred_class", "count", "fraction")
    }
    for sup in tax.superclasses:
        members = [i for i, c in enumerate(names) if parent[i] == sup]
        counts = np.zeros((len(names), len(names)), dtype=np.int64)
        if members:
            p_rows = np.nonzero(np.isin(pred.cls, members))[0]
            p_rows = p_rows[processing_order(pred.score[p_rows])]
            in_group = np.isin(gt.cls, members)
            status, match, _ = greedy_match(
                pred.sample[p_rows],
                pred.xyz[p_rows, :2],
                gt.xyz[:, :2],
                in_group,
                None,
                gt_start,
                gt_end,
                dist_th,
            )
            hit = status == TP
            np.add.at(counts, (gt.cls[match[hit]], pred.cls[p_rows[hit]]), 1)
        for g in members:
            total = counts[g, members].sum()
            for p in members:
                rows["superclass"].append(sup)
                rows["gt_class"].append(names[g])
                rows["pred_class"].append(names[p])
                rows["count"].append(int(counts[g, p]))
                rows["fraction"].append(float(counts[g, p] / total) if total else float("nan"))
    return pa.table(rows)


def distance_bins(range_m: float, step_m: float = DISTANCE_STEP_M
                  ) -> tuple[tuple[float, float], ...]:
    """The bins ``[lo, hi)`` of a class evaluated up to ``range_m``, then the full range.

    The bins are ``step_m`` wide, the last one ending at the range; :data:`FULL_RANGE_M` last.
    """
    if not (range_m > 0 and step_m > 0):
        raise ValueError(f"expected a positive range and step, got {range_m} and {step_m}")
    bins: list[tuple[float, float]] = []
    k = 0
    while k * step_m < range_m:
        bins.append((k * step_m, min((k + 1) * step_m, range_m)))
        k += 1
    return (*bins, FULL_RANGE_M)


def ap_by_distance(
    res: EvalResult, split: SplitGT, bins: tuple[tuple[float, float], ...] | None = None
) -> pa.Table:
    """Per-class mean AP over the thresholds (LCA 0) in each ego-distance bin ``[lo, hi)``.

    GT and predictions are both restricted to the bin, then evaluated. By default each class
    gets :func:`distance_bins` of its evaluation range (the preset's class range, beyond which
    the evaluation keeps no box), so every kept GT box lies in one finite bin of its class; each
    distinct bin is evaluated once, for the classes whose range reaches into it. With ``bins``
    given, every class gets those bins. Rows (bin_lo_m, bin_hi_m, class_name, num_gt, ap), by
    bin (the full range last), then in the preset's class order.
    """
    names = res.preset.class_names
    if bins is None:
        ranges = res.preset.class_range()
        per_class = {c: set(distance_bins(ranges[c])) for c in names}
    else:
        per_class = {c: set(bins) for c in names}
    every = sorted({b for bs in per_class.values() for b in bs},
                   key=lambda b: (b == FULL_RANGE_M, b[0], b[1]))
    rows: dict[str, list[object]] = {
        k: [] for k in ("bin_lo_m", "bin_hi_m", "class_name", "num_gt", "ap")
    }
    for lo, hi in every:
        p_in = (res.pred.ego_dist >= lo) & (res.pred.ego_dist < hi)
        g_in = (split.gt.ego_dist >= lo) & (split.gt.ego_dist < hi)
        sub_split = SplitGT(
            split.sample_tokens,
            split.ego_xyz,
            split.gt.subset(g_in),
            [t for t, k in zip(split.gt_tokens, g_in, strict=True) if k],
            [v for v, k in zip(split.gt_visibility, g_in, strict=True) if k],
            split.racks,
        )
        r = evaluate_boxes(res.pred.subset(p_in), sub_split, res.preset)
        kept_gt = r.gt  # already the GT kept by the filters
        for i, c in enumerate(names):
            if (lo, hi) not in per_class[c]:
                continue
            rows["bin_lo_m"].append(lo)
            rows["bin_hi_m"].append(hi)
            rows["class_name"].append(c)
            rows["num_gt"].append(int((kept_gt.cls == i).sum()))
            rows["ap"].append(float(r.summary["mean_dist_aps"][c]))
    return pa.table(rows)


def recall_by_visibility(eval_gt: pa.Table, dist_sfx: str = "2_0m") -> pa.Table:
    """Recall per visibility level and class (and ``(all)``) from ``eval_gt``."""
    vis = np.array(eval_gt.column("visibility_level").to_pylist(), dtype=object)
    cls = np.array(eval_gt.column("class_name").to_pylist(), dtype=object)
    matched = eval_gt.column(f"matched_{dist_sfx}").to_numpy(zero_copy_only=False)
    rows: dict[str, list[object]] = {
        k: [] for k in ("visibility_level", "class_name", "num_gt", "num_matched", "recall")
    }
    for level in VISIBILITY_LEVELS:
        for c in ["(all)", *sorted(set(cls.tolist()))]:
            m = (vis == level) & ((cls == c) if c != "(all)" else True)
            n, k = int(m.sum()), int(matched[m].sum())
            rows["visibility_level"].append(level)
            rows["class_name"].append(c)
            rows["num_gt"].append(n)
            rows["num_matched"].append(k)
            rows["recall"].append(k / n if n else float("nan"))
    return pa.table(rows)


def recall_by_superclass(res: EvalResult, eval_gt: pa.Table, dist_sfx: str = "2_0m") -> pa.Table:
    """Recall per superclass (GT matched by a prediction of its own class)."""
    tax = res.preset.tax
    cls = eval_gt.column("class_name").to_pylist()
    matched = eval_gt.column(f"matched_{dist_sfx}").to_numpy(zero_copy_only=False)
    sup = np.array([str(tax.parent(c)) for c in cls], dtype=object)
    rows: dict[str, list[object]] = {
        k: [] for k in ("superclass", "num_gt", "num_matched", "recall")
    }
    for s in tax.superclasses:
        m = sup == s
        n, k = int(m.sum()), int(matched[m].sum())
        rows["superclass"].append(s)
        rows["num_gt"].append(n)
        rows["num_matched"].append(k)
        rows["recall"].append(k / n if n else float("nan"))
    return pa.table(rows)
