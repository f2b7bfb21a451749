"""AV2 hierarchical AP (mAP_H at LCA 0/1/2): av2 0.3.4 parity and the three upstream-bug fixes.

Goldens: tests/golden/av2_hierarchy/ (gen_av2_hierarchy_golden.py runs av2 0.3.4's
``evaluate_hierarchy`` in bench/.venv-av2-0.3.4). Spec: metrics.md section 3 "AV2".
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pytest

from lt3d.errors import InputError, UpstreamUnsupported
from lt3d.metrics.av2.config import load_av2_preset
from lt3d.metrics.av2.hierarchy import (
    _lca_sets,
    _match,
    av2_groups,
    hierarchy_aps,
    hierarchy_block,
    hierarchy_eval,
    hierarchy_summary,
)
from lt3d.metrics.matching import DISTANT, FINE, OTHER, SIBLING, match_class
from lt3d.taxonomy import load_taxonomy

GOLDEN = Path(__file__).resolve().parents[2] / "golden" / "av2_hierarchy"
FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "av2" / "val"
PRESET = load_av2_preset("av2-lt3d")
NOROI = PRESET.with_roi(False)
GEOM = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
LEVELS = ("LCA0", "LCA1", "LCA2")
CASES = sorted(p.name for p in GOLDEN.iterdir() if (p / "case.json").is_file())


def _boxes(rows: list[dict[str, Any]], kind: str) -> pa.Table:
    """rows: x, y, z, cat, log, ts, score (dts) / pts (gts); 1 m cubes, identity rotation."""
    n = len(rows)
    cols: dict[str, pa.Array] = {
        "tx_m": pa.array([float(r["x"]) for r in rows], pa.float64()),
        "ty_m": pa.array([float(r.get("y", 0.0)) for r in rows], pa.float64()),
        "tz_m": pa.array([float(r.get("z", 0.0)) for r in rows], pa.float64()),
    }
    for c, v in zip(GEOM[3:], (1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0), strict=True):
        cols[c] = pa.array([v] * n, pa.float64())
    if kind == "dts":
        cols["score"] = pa.array([float(r.get("score", 0.5)) for r in rows], pa.float64())
    else:
        cols["num_interior_pts"] = pa.array([int(r.get("pts", 10)) for r in rows], pa.int64())
    cols["log_id"] = pa.array([str(r.get("log", "log-a")) for r in rows], pa.string())
    cols["timestamp_ns"] = pa.array([int(r.get("ts", 1)) for r in rows], pa.int64())
    cols["category"] = pa.array([str(r.get("cat", "REGULAR_VEHICLE")) for r in rows],
                                pa.string())
    return pa.table(cols)


def _both(dts: list[dict[str, Any]], gts: list[dict[str, Any]], cat: str,
          level: str) -> tuple[float, float]:
    """(fixed, upstream) value of one category and level, ROI off."""
    d, g = _boxes(dts, "dts"), _boxes(gts, "gts")
    fixed = hierarchy_aps(d, g, NOROI, compat=False)[level][cat]
    upstream = hierarchy_aps(d, g, NOROI, compat=True)[level][cat]
    return fixed, upstream


def _golden(name: str) -> tuple[pa.Table, pa.Table, dict[str, Any], dict[str, Any]]:
    case = json.loads((GOLDEN / name / "case.json").read_text())
    inputs = GOLDEN / name / case["inputs"]
    up = json.loads((GOLDEN / name / "upstream.json").read_text())
    return (feather.read_table(inputs / "dts.feather"), feather.read_table(inputs / "gts.feather"),
            case, up)


def _roi_kwargs(name: str, case: dict[str, Any]) -> dict[str, Any]:
    if not case["roi"]:
        return {}
    roi = json.loads((GOLDEN / name / "upstream_roi.json").read_text())
    return {"roi_dts": np.array(roi["dts"], dtype=bool),
            "roi_gts": np.array(roi["gts"], dtype=bool)}


def _argsort_digest(n: int) -> str:
    perm = np.argsort(-np.ones(n)).astype(np.int64)
    return hashlib.sha256(perm.tobytes()).hexdigest()


# -- parity with av2 0.3.4 ------------------------------------------------------------------------


@pytest.mark.parametrize("name", [c for c in CASES if not c.startswith("raise_")])
def test_compat_equals_av2_0_3_4(name: str) -> None:
    dts, gts, case, up = _golden(name)
    cfg = PRESET.with_roi(case["roi"])
    res = hierarchy_eval(dts, gts, cfg, compat=True, **_roi_kwargs(name, case))
    # The same detections reach each category's accumulate_hierarchy as upstream's.
    for cat, (n, digest) in up["argsort"].items():
        assert res.num_dts[cat] == n, cat
        if case.get("tie") and name == "fixture_identity" and _argsort_digest(n) != digest:
            pytest.skip("numpy's unstable argsort orders ties differently on this CPU / numpy "
                        "than where the golden was made; upstream's own numbers would differ too")
    assert list(res.aps) == list(LEVELS)
    for level in LEVELS:
        assert list(res.aps[level]) == list(PRESET.categories)
        for cat, value in res.aps[level].items():
            assert abs(value - up[level][cat]) <= 1e-9, (level, cat, value, up[level][cat])


def test_golden_cases_exercise_the_bugs() -> None:
    """The fixture goldens are not degenerate: fixed and upstream differ there, and AP > 0."""
    for name in ("fixture", "fixture_roi", "fixture_identity", "dense"):
        dts, gts, case, up = _golden(name)
        fixed = hierarchy_aps(dts, gts, PRESET.with_roi(case["roi"]), compat=False,
                              **_roi_kwargs(name, case))
        diffs = sum(fixed[lv][c] != up[lv][c] for lv in LEVELS for c in PRESET.categories)
        assert diffs > 0, name
        assert max(up["LCA0"].values()) > 0.1, name


@pytest.mark.parametrize("name", [c for c in CASES if c.startswith("raise_")])
def test_compat_refuses_what_av2_0_3_4_cannot_evaluate(name: str) -> None:
    dts, gts, _, up = _golden(name)
    assert up["error"] in ("ValueError", "IndexError")
    with pytest.raises(UpstreamUnsupported,
                       match=r"av2==0\.3\.4 evaluate_hierarchy cannot evaluate") as info:
        hierarchy_aps(dts, gts, NOROI, compat=True)
    assert up["error"] in str(info.value)
    assert "without --compat upstream" in str(info.value)
    # The fixed evaluation accepts the same input.
    fixed = hierarchy_aps(dts, gts, NOROI, compat=False)
    assert all(math.isfinite(v) for lv in LEVELS for v in fixed[lv].values())


def test_refusal_names_the_sweep() -> None:
    dts = _boxes([{"ts": 1, "x": 5.0}], "dts")
    gts = _boxes([{"ts": 1, "x": 5.0}, {"ts": 7, "x": 5.0}, {"ts": 9, "x": 1.0}], "gts")
    with pytest.raises(UpstreamUnsupported, match=r"sweep log-a:7 has ground-truth boxes but no "
                       r"detections \(2 such sweep"):
        hierarchy_aps(dts, gts, NOROI, compat=True)
    # Fixed: the undetected GT count as misses: 1 TP of 3 GT -> recall 1/3 at precision 1;
    # np.interp gives 1 up to recall 1/3 (34 of the 101 points) and 0 beyond: 34 / 101.
    assert hierarchy_aps(dts, gts, NOROI)["LCA0"]["REGULAR_VEHICLE"] == round(34 / 101, 3)


def test_lca_sets_equal_av2_constants() -> None:
    """The taxonomy's LCA sets are av2's HIERARCHY / LCA constants (recorded from av2 0.3.4)."""
    recorded = json.loads((GOLDEN / "lca_sets.json").read_text())
    ours = _lca_sets(PRESET.categories, PRESET.taxonomy, (0, 1, 2))
    assert set(recorded) == set(PRESET.categories)
    for cat, sets in recorded.items():
        for k in range(3):
            assert sorted(ours[(cat, k)]) == sets[f"LCA{k}"], (cat, k)


def test_roi_masks_from_lt3d_roi_equal_av2s() -> None:
    """With lt3d's ROI (roi.py) instead of av2's masks, the ROI golden still matches."""
    from lt3d.metrics.av2.roi import Av2Roi

    dts, gts, _, up = _golden("fixture_roi")
    logs = sorted(set(gts.column("log_id").to_pylist()))
    roi = Av2Roi.from_dataset_dir(FIXTURES, logs)
    masks = {}
    for key, t in (("dts", dts), ("gts", gts)):
        geom = np.column_stack([t.column(c).to_numpy() for c in GEOM])
        masks[key] = roi.mask(t.column("log_id"), t.column("timestamp_ns").to_numpy(), geom, key)
    res = hierarchy_aps(dts, gts, PRESET, roi_dts=masks["dts"], roi_gts=masks["gts"], compat=True)
    assert all(abs(res[lv][c] - up[lv][c]) <= 1e-9 for lv in LEVELS for c in PRESET.categories)


# -- the three fixes, each with its own input -----------------------------------------------------


def test_bug_a_matched_gt_is_consumed() -> None:
    """REGULAR_VEHICLE GT at x = 10 and 30; detections at 10.1 (0.9) and 10.2 (0.8).

    Fixed: the first is a TP and consumes GT 10; the second finds only GT 30 (19.8 m): FP.
    recall [0.5, 0.5], precision [1, 0.5]: np.interp gives 1 for recall < 0.5 (50 points),
    0.5 at recall 0.5 (the last xp of that value), 0 beyond (right=0): 50.5 / 101 = 0.5 at every
    threshold -> 0.5. Upstream marks the sweep's last GT (30) taken instead, so the second
    detection also matches GT 10: recall [0.5, 1.0], precision [1, 1] -> AP 1.0.
    """
    dts = [{"x": 10.1, "score": 0.9}, {"x": 10.2, "score": 0.8}]
    gts = [{"x": 10.0}, {"x": 30.0}]
    for level in LEVELS:
        assert _both(dts, gts, "REGULAR_VEHICLE", level) == (0.5, 1.0)
    assert json.loads((GOLDEN / "bug_a" / "upstream.json").read_text())["LCA0"][
        "REGULAR_VEHICLE"] == 1.0


def test_bug_a_last_gt_taken_before_its_detection() -> None:
    """Exact detections of GT at x = 10, 10.4, 20 with scores 0.9, 0.8, 0.7.

    Fixed: three TPs of three GT: precision 1 at every recall -> 1.0. Upstream: the first TP
    marks GT 20 (the sweep's last) taken, so the third detection finds GT 10 and 10.4 at 10 m
    and 9.6 m: FP at every threshold. recall [1/3, 2/3, 2/3], precision [1, 1, 2/3]: 1 up to
    recall 2/3 (points 0..66, 67 of them), 0 beyond: 67 / 101 = 0.663.
    """
    dts = [{"x": 10.0, "score": 0.9}, {"x": 10.4, "score": 0.8}, {"x": 20.0, "score": 0.7}]
    gts = [{"x": 10.0}, {"x": 10.4}, {"x": 20.0}]
    assert _both(dts, gts, "REGULAR_VEHICLE", "LCA0") == (1.0, round(67 / 101, 3))


def test_bug_b_cap_is_per_category_by_score() -> None:
    """One sweep: 130 BOLLARD detections (score 0.1, far from everything) listed before 3
    exact STOP_SIGN detections (0.9) of 3 STOP_SIGN GT.

    Fixed (per (sweep, category), by score): the stop signs are 3 of at most 100: three TPs of
    three GT -> precision 1 at every recall -> 1.0. Upstream keeps the sweep's first 100 rows
    (all bollards): no STOP_SIGN detection is evaluated -> 0.0. BOLLARD has no GT: 0 both ways.
    """
    dts = [{"x": -40.0 + 0.5 * i, "y": 20.0, "cat": "BOLLARD", "score": 0.1} for i in range(130)]
    dts += [{"x": 5.0 * (i + 1), "y": -5.0, "cat": "STOP_SIGN", "score": 0.9} for i in range(3)]
    gts = [{"x": 5.0 * (i + 1), "y": -5.0, "cat": "STOP_SIGN"} for i in range(3)]
    for level in LEVELS:
        assert _both(dts, gts, "STOP_SIGN", level) == (1.0, 0.0)
        assert _both(dts, gts, "BOLLARD", level) == (0.0, 0.0)


def test_bug_b_fixed_cap_keeps_the_best_100_per_category() -> None:
    """150 REGULAR_VEHICLE detections in one sweep, the one on the only GT scored lowest.

    Fixed: av2 evaluate's cap keeps the 100 best of the category: the true detection (rank 150)
    is cut, 100 FPs, AP 0. Upstream's cap keeps the sweep's first 100 rows: the true detection
    (listed first) and 99 FPs, which outrank it: recall [0 x 99, 1], precision [0 x 99, 1/100].
    np.interp rises linearly from 0 at recall 0 to 0.01 at recall 1: mean 0.01 * 0.5 = 0.005.
    """
    dts = [{"x": 10.0, "score": 0.01}]
    dts += [{"x": -40.0 + 0.5 * i, "y": 20.0, "score": 0.5 + 0.001 * i} for i in range(149)]
    gts = [{"x": 10.0}]
    assert _both(dts, gts, "REGULAR_VEHICLE", "LCA0") == (0.0, 0.005)


def test_fixed_cap_counts_detections_outside_the_roi() -> None:
    """As av2's evaluate: the cap counts in-range detections before the ROI removes some.

    One sweep, GT at x = 10 (in the ROI); detections: the true one at 10 (score 0.01, row 0),
    99 FPs (0.5..0.598) and one FP outside the ROI (0.99). Fixed: 101 in range, the true one
    ranks 101st and is cut although the best is then removed by the ROI: 99 FPs, AP 0.
    Upstream caps the first 100 rows (the true one and the 99 FPs; the ROI one is the 101st):
    the true one ranks last: recall [0 x 99, 1], precision [0 x 99, 1/100]: np.interp rises
    linearly to 0.01: mean 0.005.
    """
    dts = [{"x": 10.0, "score": 0.01}]
    dts += [{"x": -40.0 + 0.5 * i, "y": 20.0, "score": 0.5 + 0.001 * i} for i in range(99)]
    dts += [{"x": 0.0, "y": -20.0, "score": 0.99}]
    gts = [{"x": 10.0}]
    roi_d = np.ones(len(dts), dtype=bool)
    roi_d[-1] = False
    kw = {"roi_dts": roi_d, "roi_gts": np.ones(1, dtype=bool)}
    d, g = _boxes(dts, "dts"), _boxes(gts, "gts")
    assert hierarchy_aps(d, g, PRESET, **kw)["LCA0"]["REGULAR_VEHICLE"] == 0.0
    assert hierarchy_aps(d, g, PRESET, compat=True, **kw)["LCA0"]["REGULAR_VEHICLE"] == 0.005
    # Without the ROI-excluded detection the true one is within the 100 and AP > 0.
    d100 = _boxes(dts[:-1], "dts")
    res = hierarchy_aps(d100, g, PRESET, roi_dts=roi_d[:-1], roi_gts=kw["roi_gts"])
    assert res["LCA0"]["REGULAR_VEHICLE"] == 0.005


def test_bug_c_empty_threshold_counts_zero_only_there() -> None:
    """REGULAR_VEHICLE GT at x = 10.7, LARGE_VEHICLE GT at 10.3, one REGULAR_VEHICLE detection
    at 10.0.

    LCA 1 and 2, t = 0.5: the class's GT is 0.7 m away (no match) and the sibling 0.3 m: the
    detection is dropped, t = 0.5 has no rows. t = 1, 2, 4: a TP of the only GT -> AP 1.
    Fixed: mean(0, 1, 1, 1) = 0.75. Upstream returns 0.0 for the whole class. LCA 0 (siblings
    ignored): an FP at 0.5 m (AP 0), TPs beyond -> 0.75 in both.
    """
    dts = [{"x": 10.0, "score": 0.9}]
    gts = [{"x": 10.7}, {"x": 10.3, "cat": "LARGE_VEHICLE"}]
    assert _both(dts, gts, "REGULAR_VEHICLE", "LCA0") == (0.75, 0.75)
    assert _both(dts, gts, "REGULAR_VEHICLE", "LCA1") == (0.75, 0.0)
    assert _both(dts, gts, "REGULAR_VEHICLE", "LCA2") == (0.75, 0.0)
    res = hierarchy_eval(_boxes(dts, "dts"), _boxes(gts, "gts"), NOROI)
    assert res.threshold_aps["LCA1"]["REGULAR_VEHICLE"] == [None, 1.0, 1.0, 1.0]


# -- identity, semantics, ties --------------------------------------------------------------------


def test_identity_is_one_at_every_lca_fixture_logs() -> None:
    """Perfect detections (the evaluated GT of the fixture sweeps, score 1.0): AP 1.0 at every
    LCA for every class with GT, 0.0 for the others (upstream gives less: bug a)."""
    _, gts, _, up = _golden("fixture_identity")
    xyz = np.column_stack([gts.column(c).to_numpy() for c in GEOM[:3]])
    keep = (np.linalg.norm(xyz, axis=1) < 50.0) & (gts.column("num_interior_pts").to_numpy() > 0)
    dts = gts.filter(pa.array(keep)).drop_columns(["num_interior_pts"])
    dts = dts.append_column("score", pa.array(np.ones(dts.num_rows)))
    res = hierarchy_eval(dts, gts, NOROI)
    present = {c for c in PRESET.categories if res.num_gts[c] > 0}
    assert len(present) >= 10
    for level in LEVELS:
        for cat in PRESET.categories:
            assert res.aps[level][cat] == (1.0 if cat in present else 0.0), (level, cat)
    assert min(up["LCA0"][c] for c in present) < 1.0


def test_identity_is_one_nuscenes_like_world() -> None:
    """Perfect detections of all 26 classes over 3 sweeps of 2 logs, within 50 m: classes 3 m
    apart, boxes of one class 0.7 m apart, so GT of the same class, of siblings and of other
    superclasses lie within the thresholds: AP 1.0 at every LCA."""
    rng = np.random.default_rng(7)
    gts: list[dict[str, Any]] = []
    for s in range(3):
        for i, cat in enumerate(PRESET.categories):
            for j in range(int(rng.integers(1, 4))):
                gts.append({"log": ("b", "a")[s % 2], "ts": 10 + s, "cat": cat,
                            "x": -36.0 + 3.0 * i + 0.7 * j, "y": 1.5 * j + rng.normal(0, 0.05)})
    dts = [{**g, "score": 1.0} for g in gts]
    res = hierarchy_aps(_boxes(dts, "dts"), _boxes(gts, "gts"), NOROI)
    assert all(res[lv][c] == 1.0 for lv in LEVELS for c in PRESET.categories)


def test_fixed_matching_is_the_nuscenes_lt3d_rule_in_3d() -> None:
    """With z = 0, the fixed AV2 matching equals lt3d's nuScenes LT3D matching (match_class)."""
    rng = np.random.default_rng(3)
    n_s, tax = 4, load_taxonomy("av2-lt3d")
    cls = np.array(tax.classes)
    gt_sweep = np.sort(rng.integers(0, n_s, 120))
    gt_xy = rng.uniform(-8, 8, (120, 2))
    gt_cls = rng.choice(cls[:12], 120)  # classes of all three superclasses
    p_sweep = rng.integers(0, n_s, 200)
    p_xy = rng.uniform(-8, 8, (200, 2))
    start = np.searchsorted(gt_sweep, np.arange(n_s)).astype(np.int64)
    end = np.searchsorted(gt_sweep, np.arange(n_s), side="right").astype(np.int64)
    ths = (0.5, 1.0, 2.0, 4.0)
    for cat in ("REGULAR_VEHICLE", "PEDESTRIAN", "BUS"):
        sib = np.array([tax.lca_distance(cat, c) == 1 for c in gt_cls])
        fine = gt_cls == cat
        role_nus = np.where(fine, FINE, np.where(sib, SIBLING, DISTANT)).astype(np.int8)
        status_nus, _, _ = match_class(p_sweep, p_xy, gt_xy, role_nus, start, end, ths, (0, 1, 2))
        for li, in_set in enumerate((fine, fine | sib, np.ones(120, bool))):
            role = np.where(fine, FINE, np.where(in_set, SIBLING, OTHER)).astype(np.int8)
            status = np.empty((4, 200), dtype=np.int8)
            _match(p_sweep.astype(np.int64), np.column_stack([p_xy, np.zeros(200)]),
                   np.column_stack([gt_xy, np.zeros(120)]), role, start, end,
                   np.array(ths), False, status)
            np.testing.assert_array_equal(status, status_nus[li])


def test_tied_scores_follow_input_row_order() -> None:
    """GT at x = 0; detections A at 0.6 (row 0) and B at 0.1 (row 1), both score 0.5.

    Fixed (stable): A first. t = 0.5: A misses (0.6 m) -> FP, B TP: recall [0, 1], precision
    [0, 0.5] -> np.interp rises linearly from 0 to 0.5: mean 0.25. t >= 1: A takes the GT, B is
    an FP: (100 + 0.5) / 101 = 0.995. Mean (0.25 + 3 * 0.995) / 4 = 0.80875 -> 0.809.
    Rows swapped: B first, TP at every t, A an FP: 0.995.
    """
    gts = [{"x": 0.0}]
    a, b = {"x": 0.6, "score": 0.5}, {"x": 0.1, "score": 0.5}
    first = hierarchy_aps(_boxes([a, b], "dts"), _boxes(gts, "gts"), NOROI)
    assert first["LCA0"]["REGULAR_VEHICLE"] == 0.809
    swapped = hierarchy_aps(_boxes([b, a], "dts"), _boxes(gts, "gts"), NOROI)
    assert swapped["LCA0"]["REGULAR_VEHICLE"] == 0.995


def test_sweep_order_of_the_input_does_not_matter() -> None:
    dts, gts, _, _ = _golden("dense")
    ref = hierarchy_aps(dts, gts, NOROI)
    # Reverse the sweeps but keep the row order inside each sweep.
    key = pc.binary_join_element_wise(dts.column("log_id"),
                                      pc.cast(dts.column("timestamp_ns"), pa.string()), ":")
    order = np.lexsort((np.arange(dts.num_rows), -np.unique(key.to_numpy(zero_copy_only=False),
                                                            return_inverse=True)[1]))
    assert hierarchy_aps(dts.take(pa.array(order)), gts, NOROI) == ref


# -- configuration, groups, bad input -------------------------------------------------------------


def test_preset_is_lt3d_av2() -> None:
    assert PRESET.max_range_m == 50.0 and PRESET.eval_only_roi_instances
    assert PRESET.affinity_thresholds_m == (0.5, 1.0, 2.0, 4.0)
    assert sorted(PRESET.categories) == sorted(load_taxonomy("av2-lt3d").classes)
    assert len(PRESET.categories) == 26
    assert PRESET.extra["hierarchy"]["lca_levels"] == [0, 1, 2]
    assert PRESET.extra["hierarchy"]["upstream"] == "av2==0.3.4"


def test_range_is_strict_3d_and_gt_needs_points() -> None:
    """GT at (30, 40, 0) (norm exactly 50) and a pointless GT are not evaluated; the detection
    on the first is not evaluated either, the one on the pointless GT is an FP."""
    dts = [{"x": 30.0, "y": 40.0, "score": 0.9}, {"x": 10.0, "score": 0.8},
           {"x": 30.0, "y": 39.0, "z": 1.0, "score": 0.7}]
    gts = [{"x": 30.0, "y": 40.0}, {"x": 10.0, "pts": 0}, {"x": 30.0, "y": 39.0, "z": 1.0}]
    res = hierarchy_eval(_boxes(dts, "dts"), _boxes(gts, "gts"), NOROI)
    assert res.num_gts["REGULAR_VEHICLE"] == 1 and res.num_dts["REGULAR_VEHICLE"] == 2
    # FP (0.8) then TP (0.7): recall [0, 1], precision [0, 0.5]: linear, mean 0.25.
    assert res.aps["LCA0"]["REGULAR_VEHICLE"] == 0.25


def test_av2_groups_from_train_counts() -> None:
    counts = {"REGULAR_VEHICLE": 50001, "PEDESTRIAN": 50000, "BOLLARD": 5000, "DOG": 4999}
    groups = av2_groups(counts)
    assert groups["REGULAR_VEHICLE"] == "Many"
    assert groups["PEDESTRIAN"] == "Medium" and groups["BOLLARD"] == "Medium"
    assert groups["DOG"] == "Few" and groups["WHEELCHAIR"] == "Few"  # missing: 0
    assert set(groups) == set(PRESET.categories)


def test_hierarchy_summary_means() -> None:
    aps = {"LCA0": {"A": 1.0, "B": 0.5, "C": 0.0}}
    out = hierarchy_summary(aps, {"A": "Many", "B": "Many", "C": "Few"})
    assert out == {"LCA0": {"All": 0.5, "Many": 0.75, "Few": 0.0}}
    assert hierarchy_summary(aps) == {"LCA0": {"All": 0.5}}


def test_hierarchy_block_for_metrics_summary() -> None:
    dts = [{"x": 10.0, "score": 0.9}]
    gts = [{"x": 10.7}, {"x": 10.3, "cat": "LARGE_VEHICLE"}]
    res = hierarchy_eval(_boxes(dts, "dts"), _boxes(gts, "gts"), NOROI, compat=True)
    block = hierarchy_block(res, {"REGULAR_VEHICLE": "Many"})
    assert block["mode"] == "upstream" and "0.3.4" in block["reference"]
    assert block["LCA1"]["label_aps"]["REGULAR_VEHICLE"] == 0.0
    assert block["LCA1"]["threshold_aps"]["REGULAR_VEHICLE"] == [None, 1.0, 1.0, 1.0]
    assert block["LCA0"]["groups"] == {"Many": 0.75}
    assert block["LCA0"]["mAP_H"] == pytest.approx(0.75 / 26, abs=1e-15)
    assert json.loads(json.dumps(block)) == block


def test_bad_input() -> None:
    dts = _boxes([{"x": 1.0}], "dts")
    gts = _boxes([{"x": 1.0}], "gts")
    with pytest.raises(InputError, match="'score'"):
        hierarchy_aps(dts.drop_columns(["score"]), gts, NOROI)
    with pytest.raises(ValueError, match="ROI filtering is on"):
        hierarchy_aps(dts, gts, PRESET)
    with pytest.raises(ValueError, match="boolean ROI mask"):
        hierarchy_aps(dts, gts, PRESET, roi_dts=np.ones(2, bool), roi_gts=np.ones(1, bool))
    null_cat = dts.set_column(dts.schema.get_field_index("category"), "category",
                              pa.array([None], pa.string()))
    with pytest.raises(InputError, match="row 0"):
        hierarchy_aps(null_cat, gts, NOROI)


def test_deterministic() -> None:
    dts, gts, _, _ = _golden("fixture")
    a = hierarchy_eval(dts, gts, NOROI)
    b = hierarchy_eval(dts, gts, NOROI)
    assert json.dumps(a.aps) == json.dumps(b.aps)
    assert json.dumps(a.threshold_aps) == json.dumps(b.threshold_aps)
