"""The score domain of a fused entry, from its parameters and its inputs' domains.

Domains (:data:`lt3d.detections.cache.SCORE_DOMAINS`) are ordered ``[0, 1]`` < ``[0, inf)`` <
``real``; a fused entry's is the widest its rules can give, over every outcome:

* kept scores (``mmf``, ``lidar-only``, a box projecting into no camera with ``not_projected =
  "keep"``): the LiDAR domain;
* ``unmatched_lidar`` (and ``not_projected = "unmatched"``): the LiDAR score times ``w``, so
  ``[0, 1]`` becomes ``[0, inf)`` when ``w > 1``;
* ``relabelled``: the raw 2D score (``relabel_raw``: the camera domain) or the calibrated one
  (temperature: ``[0, 1]``; linear: ``factor * s2``, ``[0, inf)`` once a factor exceeds 1);
* ``fused``, temperature calibration: a sigmoid, ``[0, 1]``;
* ``fused``, linear calibration (the reference): ``s = (a b / p) / (a b / p + (1 - a)(1 - b) /
  (1 - p))`` with ``a = factor * s2``. With a, b in [0, 1] it lies in [0, 1]. With ``a > 1``
  (a factor above 1) it exceeds 1, and its denominator is positive as long as ``b > p``: then
  ``(1 - b) / (1 - p) < 1 < b / p``, so ``|(1 - a)(1 - b) / (1 - p)| < a b / p``. So it is
  ``[0, inf)`` when the LiDAR score gate keeps only scores above every prior (``mmlf-reference``:
  ``score > 0.1``, p = 0.1) and ``real`` otherwise (a small LiDAR score gives a negative one).
"""

from __future__ import annotations

from lt3d.detections.cache import widest_domain
from lt3d.fusion.params import FusionParams

UNIT, NON_NEGATIVE, REAL = "[0, 1]", "[0, inf)", "real"


def _scaled(domain: str, factor: float) -> str:
    """The domain of scores of ``domain`` times a factor >= 0."""
    return NON_NEGATIVE if domain == UNIT and factor > 1 else domain


def _gate_above(params: FusionParams, bound: float) -> bool:
    """Whether the LiDAR gate keeps only scores strictly above ``bound``."""
    t = params.lidar_score_threshold
    return (params.lidar_score_gate == "gt" and t >= bound) or (
        params.lidar_score_gate == "ge" and t > bound)


def fused_score_domain(params: FusionParams, lidar: str = UNIT, camera: str = UNIT) -> str:
    """The score domain of a fusion's output (module docstring).

    Args:
        params: the resolved fusion parameters.
        lidar: the LiDAR entry's score domain.
        camera: the camera entry's (2D detections for late fusion).
    """
    if params.method != "late":
        return lidar  # mmf and identity keep the LiDAR scores
    out = [_scaled(lidar, params.w)]
    if params.not_projected == "keep":
        out.append(lidar)
    max_factor = max([params.default_factor, *params.factor.values()])
    if params.calibration == "temperature":
        calibrated_2d = UNIT
        fused = UNIT
    else:
        calibrated_2d = _scaled(camera, max_factor)
        max_prior = max([params.default_prior, *params.prior.values()])
        if lidar == UNIT and calibrated_2d == UNIT:
            fused = UNIT
        elif lidar == UNIT and calibrated_2d == NON_NEGATIVE and _gate_above(params, max_prior):
            fused = NON_NEGATIVE
        else:
            fused = REAL
    out.append(fused)
    out.append(camera if params.disagreement == "relabel_raw" else calibrated_2d)  # relabelled
    return widest_domain(*out)
