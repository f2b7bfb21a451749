from __future__ import annotations

import numpy as np

from lt3d.metrics.curves import MetricData, calc_ap, calc_tp, cummean, metric_data


def test_cummean_rules() -> None:
    assert cummean(np.array([np.nan, np.nan])).tolist() == [1.0, 1.0]
    assert cummean(np.array([np.nan, 2.0, 4.0])).tolist() == [0.0, 2.0, 3.0]
    assert cummean(np.array([1.0, np.nan, 3.0])).tolist() == [1.0, 1.0, 2.0]


def test_ap_hand_computed() -> None:
    # npos = 2; processing order: TP (0.9), FP (0.8), TP (0.7).
    errs = {k: np.array([0.1, 0.3]) for k in
            ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")}
    md = metric_data(np.array([1.0, 0.0, 1.0]), np.array([0.9, 0.8, 0.7]), 2, errs,
                     np.array([0.9, 0.7]))
    # rec = [0.5, 0.5, 1.0], prec = [1, 0.5, 2/3]; at recall 0.5 np.interp takes the LAST point
    # with that recall (prec 0.5); between 0.5 and 1 it interpolates 0.5 -> 2/3.
    assert md.precision[0] == 1.0 and md.precision[50] == 0.5 and md.precision[100] == 2 / 3
    assert md.precision[75] == np.interp(0.75, [0.5, 1.0], [0.5, 2 / 3])
    # LT3D (min_recall = min_precision = 0): mean of bins 1..100.
    assert calc_ap(md, 0.0, 0.0) == float(np.mean(md.precision[1:]))
    # nuScenes: bins 11..100, minus 0.1, clipped, / 0.9.
    assert calc_ap(md, 0.1, 0.1) == float(np.mean(np.maximum(md.precision[11:] - 0.1, 0))) / 0.9
    assert md.max_recall_ind == 100
    # TP error: cummean over matches [0.1, 0.2] read at each recall point's confidence.
    assert md.trans_err[0] == 0.1 and md.trans_err[100] == np.float64(0.1 + 0.3) / 2
    assert calc_tp(md, 0.1, "trans_err") == float(np.mean(md.trans_err[11:101]))


def test_no_predictions() -> None:
    md = MetricData.no_predictions()
    assert calc_ap(md, 0.1, 0.1) == 0.0 and calc_ap(md, 0.0, 0.0) == 0.0
    assert calc_tp(md, 0.1, "trans_err") == 1.0 and calc_tp(md, 0.0, "vel_err") == 1.0
