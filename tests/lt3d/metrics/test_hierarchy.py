"""Hand-computed LCA 1 / 2 cases of the LT3D protocol (shared spec metrics.md section 3)."""

from __future__ import annotations

import numpy as np
import pytest

from lt3d.metrics.boxes import EvalBoxes
from lt3d.metrics.evaluate import evaluate_boxes
from lt3d.metrics.inputs import SplitGT
from lt3d.metrics.presets import load_preset

PRESET = load_preset("lt3d")
NAMES = PRESET.class_names


def _boxes(rows: list[tuple[str, float, float, float]], *, gt: bool) -> EvalBoxes:
    """rows: (class, x, y, score); all in sample 0, 1 m cubes, identity rotation."""
    n = len(rows)
    xyz = np.array([[x, y, 0.0] for _, x, y, _ in rows]).reshape(n, 3)
    return EvalBoxes(
        sample=np.zeros(n, dtype=np.int64),
        order=np.arange(n, dtype=np.int64),
        index_in_sample=np.arange(n, dtype=np.int64),
        cls=np.array([NAMES.index(c) for c, *_ in rows], dtype=np.int64),
        score=np.array([np.nan if gt else s for *_, s in rows]),
        xyz=xyz,
        wlh=np.ones((n, 3)),
        quat=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        vel=np.zeros((n, 2)),
        attr=np.full(n, -1, dtype=np.int64),
        num_pts=np.full(n, 10 if gt else -1, dtype=np.int64),
        ego_dist=np.hypot(xyz[:, 0], xyz[:, 1]),
    )


def _split(gt: EvalBoxes) -> SplitGT:
    return SplitGT(["s0"], np.zeros((1, 3)), gt, [f"g{i}" for i in range(len(gt))],
                   [None] * len(gt), _boxes([], gt=True))


def _ap(res: dict, cls: str, lca: int, d: float = 2.0) -> float:  # type: ignore[type-arg]
    return float(res["hierarchy"][f"LCA{lca}"]["label_aps"][cls][str(d)])


def test_sibling_gt_makes_prediction_ignored_not_fp() -> None:
    gt = _boxes([("car", 10.0, 0.0, 0), ("truck", 20.0, 0.0, 0)], gt=True)
    # A matches the car; B (car) lands on the truck GT.
    pred = _boxes([("car", 10.1, 0.0, 0.9), ("car", 20.1, 0.0, 0.8)], gt=False)
    s = evaluate_boxes(pred, _split(gt), PRESET).summary
    # LCA0: tp = [1, 1], fp = [0, 1], recall [1, 1], precision [1, 0.5]: np.interp gives 1 below
    # recall 1 and 0.5 at recall 1 (the last point with that recall): AP = (99 * 1 + 0.5) / 100.
    assert _ap(s, "car", 0) == pytest.approx(0.995, abs=1e-15)
    # LCA1 and LCA2: B is ignored (removed), so precision is 1 everywhere.
    assert _ap(s, "car", 1) == 1.0 and _ap(s, "car", 2) == 1.0
    # Top-level label_aps are LCA0 with the devkit's keys.
    assert s["label_aps"]["car"]["2.0"] == _ap(s, "car", 0)


def test_ignoring_consumes_no_gt() -> None:
    # One truck GT; two car predictions on it and one truck prediction after them.
    gt = _boxes([("truck", 10.0, 0.0, 0)], gt=True)
    pred = _boxes([("car", 10.1, 0.0, 0.9), ("car", 10.2, 0.0, 0.8),
                   ("truck", 10.3, 0.0, 0.7)], gt=False)
    res = evaluate_boxes(pred, _split(gt), PRESET)
    r = res.results[("car", 2.0, 1)]
    assert r.status.tolist() == [2, 2]  # both ignored at LCA1
    assert res.results[("car", 2.0, 0)].status.tolist() == [0, 0]  # FPs at LCA0
    # The truck still gets its GT: AP 1 at every level.
    for lca in (0, 1, 2):
        assert _ap(res.summary, "truck", lca) == 1.0
    # Car has no GT: AP 0 whatever the level.
    assert _ap(res.summary, "car", 1) == 0.0


def test_lca2_ignores_across_superclasses_lca1_does_not() -> None:
    gt = _boxes([("adult", 5.0, 0.0, 0), ("car", 15.0, 0.0, 0)], gt=True)
    # An adult prediction on the car GT (other superclass), and one on the adult.
    pred = _boxes([("adult", 15.1, 0.0, 0.9), ("adult", 5.1, 0.0, 0.5)], gt=False)
    res = evaluate_boxes(pred, _split(gt), PRESET)
    assert res.results[("adult", 2.0, 1)].status.tolist() == [0, 1]  # FP then TP
    assert res.results[("adult", 2.0, 2)].status.tolist() == [2, 1]  # ignored then TP
    # LCA1: tp [0, 1], fp [1, 1]: recall [0, 1], precision [0, 0.5] -> interp 0.5 * r at r,
    # AP = mean over r = 0.01..1 of 0.5 r = 0.5 * 0.505.
    expected = float(np.mean(np.interp(np.linspace(0, 1, 101), [0, 1], [0, 0.5])[1:]))
    assert _ap(res.summary, "adult", 1) == expected
    assert _ap(res.summary, "adult", 2) == 1.0


def test_beyond_threshold_sibling_is_fp() -> None:
    gt = _boxes([("bus", 10.0, 0.0, 0)], gt=True)
    pred = _boxes([("truck", 11.5, 0.0, 0.9)], gt=False)  # 1.5 m from the bus
    res = evaluate_boxes(pred, _split(gt), PRESET)
    assert res.results[("truck", 1.0, 1)].status.tolist() == [0]
    assert res.results[("truck", 2.0, 1)].status.tolist() == [2]


def test_groups_and_hierarchy_keys() -> None:
    gt = _boxes([("car", 10.0, 0.0, 0), ("child", 5.0, 0.0, 0)], gt=True)
    pred = _boxes([("car", 10.0, 0.0, 0.9), ("child", 5.0, 0.0, 0.9)], gt=False)
    s = evaluate_boxes(pred, _split(gt), PRESET).summary
    assert set(s["hierarchy"]) == {"LCA0", "LCA1", "LCA2"}
    assert s["groups"]["Many"]["LCA0"] == pytest.approx(1.0 / 5)  # car 1, 4 others 0
    assert s["groups"]["Few"]["LCA0"] == pytest.approx(1.0 / 6)  # child 1
    assert s["groups"]["All"]["LCA0"] == pytest.approx(2.0 / 18)
    assert s["hierarchy"]["LCA0"]["mean_ap"] == pytest.approx(s["mean_ap"], abs=1e-16)
    assert s["preset"]["name"] == "lt3d"
