"""Precision/recall and TP-error curves, AP and TP metrics, exactly as nuscenes-devkit 1.2.0.

Shared spec metrics.md 1.3 (steps 6-9) and 1.4. Reductions use numpy on arrays laid out as the
devkit lays them out, so that sums and means round the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lt3d.typing import NDArrayF64

NELEM = 101
TP_METRICS = ("trans_err", "vel_err", "scale_err", "orient_err", "attr_err")


@dataclass(frozen=True)
class MetricData:
    """The 101-point curves of one (class, threshold): the devkit's DetectionMetricData."""

    recall: NDArrayF64
    precision: NDArrayF64
    confidence: NDArrayF64
    trans_err: NDArrayF64
    vel_err: NDArrayF64
    scale_err: NDArrayF64
    orient_err: NDArrayF64
    attr_err: NDArrayF64

    @property
    def max_recall_ind(self) -> int:
        """Index of the last recall point with non-zero confidence (0 if none)."""
        nz = np.nonzero(self.confidence)[0]
        return int(nz[-1]) if len(nz) else 0

    @staticmethod
    def no_predictions() -> MetricData:
        """Curves of a (class, threshold) without GT or without any match."""
        return MetricData(
            recall=np.linspace(0, 1, NELEM),
            precision=np.zeros(NELEM),
            confidence=np.zeros(NELEM),
            trans_err=np.ones(NELEM),
            vel_err=np.ones(NELEM),
            scale_err=np.ones(NELEM),
            orient_err=np.ones(NELEM),
            attr_err=np.ones(NELEM),
        )

    def as_dict(self) -> dict[str, list[float]]:
        """The devkit's serialisation (lists of floats)."""
        return {
            "recall": self.recall.tolist(),
            "precision": self.precision.tolist(),
            "confidence": self.confidence.tolist(),
            "trans_err": self.trans_err.tolist(),
            "vel_err": self.vel_err.tolist(),
            "scale_err": self.scale_err.tolist(),
            "orient_err": self.orient_err.tolist(),
            "attr_err": self.attr_err.tolist(),
        }


def cummean(x: NDArrayF64) -> NDArrayF64:
    """NaN-aware cumulative mean: 0 before the first non-NaN value, all 1.0 if all are NaN."""
    if int(np.sum(np.isnan(x))) == len(x):
        return np.ones(len(x))
    sum_vals = np.nancumsum(x.astype(float))
    count_vals = np.cumsum(~np.isnan(x))
    return np.asarray(
        np.divide(sum_vals, count_vals, out=np.zeros_like(sum_vals), where=count_vals != 0),
        dtype=np.float64,
    )


def metric_data(
    is_tp: NDArrayF64,
    conf: NDArrayF64,
    npos: int,
    tp_errors: dict[str, NDArrayF64],
    tp_conf: NDArrayF64,
) -> MetricData:
    """Build the curves from the matched predictions of one (class, threshold).

    Args:
        is_tp: (P,) 1.0 for TP, 0.0 for FP, in processing order (ignored rows removed).
        conf: (P,) scores in the same order.
        npos: number of GT of the class.
        tp_errors: per TP metric, (T,) errors of the TPs in match order.
        tp_conf: (T,) scores of the TPs in match order.
    """
    tp = np.cumsum(is_tp).astype(float)
    fp = np.cumsum(1.0 - is_tp).astype(float)
    prec = tp / (fp + tp)
    rec = tp / float(npos)
    rec_interp = np.linspace(0, 1, NELEM)
    precision = np.interp(rec_interp, rec, prec, right=0)
    confidence = np.interp(rec_interp, rec, conf, right=0)
    curves: dict[str, NDArrayF64] = {}
    for key in TP_METRICS:
        tmp = cummean(tp_errors[key])
        curves[key] = np.interp(confidence[::-1], tp_conf[::-1], tmp[::-1])[::-1]
    return MetricData(recall=rec_interp, precision=precision, confidence=confidence, **curves)


def calc_ap(md: MetricData, min_recall: float, min_precision: float) -> float:
    """AP: mean precision over recall bins above ``min_recall``, minus ``min_precision``."""
    prec = np.copy(md.precision)
    prec = prec[round(100 * min_recall) + 1 :]
    prec -= min_precision
    prec[prec < 0] = 0
    return float(np.mean(prec)) / (1.0 - min_precision)


def calc_tp(md: MetricData, min_recall: float, metric_name: str) -> float:
    """Mean of a TP-error curve from ``min_recall`` to the maximum recall (1.0 if empty)."""
    first_ind = round(100 * min_recall) + 1
    last_ind = md.max_recall_ind
    if last_ind < first_ind:
        return 1.0
    curve: NDArrayF64 = getattr(md, metric_name)
    return float(np.mean(curve[first_ind : last_ind + 1]))
