"""A quick per-class AP for validation during training (numpy; not the benchmark's evaluator).

nuScenes-style centre-distance matching in the BEV of the ego frame: per class, detections by
descending score greedily take the nearest unmatched GT of their frame within ``dist_m``; AP is
the area under the precision envelope over recall (101 points, min recall/precision 0, as the
LT3D preset). Classes without GT in the frames are left out of the mean. The benchmark's numbers
come from ``lt3d evaluate``; this one tracks training.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lt3d.models.centerpoint import Decoded
from lt3d.models.lidar_data import Frame


def class_ap(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """AP of one class from its detections' scores and TP flags."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    t = tp[order].astype(np.float64)
    ctp = np.cumsum(t)
    prec = ctp / np.arange(1, len(t) + 1)
    rec = ctp / n_gt
    env = np.maximum.accumulate(prec[::-1])[::-1]
    grid = np.linspace(0, 1, 101)
    idx = np.searchsorted(rec, grid, side="left")
    vals = np.where(idx < len(env), env[np.minimum(idx, len(env) - 1)], 0.0)
    return float(vals.mean())


def simple_map(decoded: Sequence[Decoded], frames: Sequence[Frame], classes: Sequence[str],
               dist_m: float = 2.0, pc_range: Sequence[float] | None = None
               ) -> dict[str, float]:
    """``mAP`` over the classes with GT, and ``ap/<class>`` for each of them.

    ``pc_range`` (x0, y0, z0, x1, y1, z1): only the GT whose centre is inside it in BEV counts
    (the model cannot see the rest).
    """
    out: dict[str, float] = {}
    aps = []
    for c, name in enumerate(classes):
        scores, tps, n_gt = [], [], 0
        for det, fr in zip(decoded, frames, strict=True):
            sel = fr.labels == c
            if pc_range is not None:
                x, y = fr.boxes[:, 0], fr.boxes[:, 1]
                sel &= (x >= pc_range[0]) & (x < pc_range[3]) & (y >= pc_range[1]) & (
                    y < pc_range[4])
            gt = fr.boxes[sel, :2]
            n_gt += len(gt)
            m = det.labels == c
            s, xy = det.scores[m], det.boxes[m, :2]
            order = np.argsort(-s, kind="stable")
            used = np.zeros(len(gt), dtype=bool)
            tp = np.zeros(len(s), dtype=bool)
            if len(gt):
                d = np.linalg.norm(xy[order, None, :] - gt[None, :, :], axis=-1)
                for r, i in enumerate(order):
                    cand = np.where(used, np.inf, d[r])
                    j = int(np.argmin(cand))
                    if cand[j] < dist_m:
                        used[j] = True
                        tp[i] = True
            scores.append(s)
            tps.append(tp)
        if n_gt == 0:
            continue
        ap = class_ap(np.concatenate(scores), np.concatenate(tps), n_gt)
        out[f"ap/{name}"] = ap
        aps.append(ap)
    out["mAP"] = float(np.mean(aps)) if aps else float("nan")
    return out
