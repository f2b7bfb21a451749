"""The ``av2`` preset against av2 0.3.6's own outputs (tests/golden/av2, gen_av2_golden.py).

Every unrounded summary value within 1e-9 (NaN where av2 has NaN), the rounded table equal, and
the per-box flags and TP errors equal to those av2 returns; where av2 raises, lt3d refuses the
input with an InputError. The ROI raster of each fixture log is compared with av2's cell by cell
through a digest recorded by the generator.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.feather as feather
import pytest

from lt3d.errors import InputError
from lt3d.io.av2.boxes import read_av2_boxes
from lt3d.metrics.av2.config import Av2Preset, load_av2_preset
from lt3d.metrics.av2.official import AVERAGE, METRICS, Av2Result, evaluate_av2, threshold_name
from lt3d.metrics.av2.roi import Av2Roi, build_roi_raster

GOLDEN = Path(__file__).resolve().parents[2] / "golden" / "av2"
FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "av2" / "val"
#: Every case but the one with tied scores inside a sweep (test_tie_rule).
CASES = sorted(p.name for p in GOLDEN.iterdir() if (p / "case.json").is_file()
               and not json.loads((p / "case.json").read_text()).get("tie"))
VARIANTS = ("noroi", "roi")


@cache
def _roi(logs: tuple[str, ...]) -> Av2Roi:
    return Av2Roi.from_dataset_dir(FIXTURES, logs)


def _cfg(case: dict[str, object], roi: bool) -> Av2Preset:
    cfg = load_av2_preset("av2")
    extra: dict[str, Any] = dict(case.get("cfg", {}))  # type: ignore[call-overload]
    return replace(cfg, **extra).with_roi(roi)


def _run(name: str, variant: str) -> tuple[dict[str, object], Av2Result | InputError]:
    d = GOLDEN / name
    case = json.loads((d / "case.json").read_text())
    dts = read_av2_boxes(d / "dts.feather", "dts")
    gts = read_av2_boxes(d / "gts.feather", "gts")
    roi = None
    if variant == "roi":
        roi = _roi(tuple(sorted(set(gts.column("log_id").to_pylist()))))
    try:
        return case, evaluate_av2(dts, gts, _cfg(case, roi is not None), roi)
    except InputError as exc:
        return case, exc


def _close(a: float, b: float) -> bool:
    if math.isnan(b):
        return math.isnan(a)
    return abs(a - b) <= 1e-9


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("name", CASES)
def test_summary_matches_av2(name: str, variant: str) -> None:
    """Unrounded within 1e-9, rounded equal (NaN as NaN), every category and the average."""
    _, res = _run(name, variant)
    ref = json.loads((GOLDEN / name / f"{variant}_metrics.json").read_text())
    if "error" in ref:
        assert isinstance(res, InputError), f"av2 raised {ref['error']}, lt3d did not"
        assert ref["error"] == "KeyError"
        assert "log_id" in str(res)
        return
    assert isinstance(res, Av2Result), str(res)
    assert list(res.metrics) == list(ref["unrounded"])
    for cat, row in ref["unrounded"].items():
        for k in METRICS:
            assert _close(res.metrics[cat][k], row[k]), (cat, k, res.metrics[cat][k], row[k])
    for cat, row in ref["rounded"].items():
        for k in METRICS:
            got, want = res.rounded[cat][k], row[k]
            assert (math.isnan(got) and math.isnan(want)) or got == want, (cat, k, got, want)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("name", CASES)
def test_per_box_matches_av2(name: str, variant: str) -> None:
    """The per-box flags, TP errors and is_evaluated equal av2's returned tables."""
    _, res = _run(name, variant)
    if not (GOLDEN / name / f"{variant}_dts.feather").is_file():
        assert isinstance(res, InputError)
        return
    assert isinstance(res, Av2Result)
    ref_d = feather.read_table(GOLDEN / name / f"{variant}_dts.feather")
    ref_g = feather.read_table(GOLDEN / name / f"{variant}_gts.feather")
    rows = ref_d.column("row").to_numpy()
    for t in res.preset.affinity_thresholds_m:
        want = ref_d.column(f"t_{t}").to_numpy().astype(bool)
        got = res.dts.column(f"tp_{threshold_name(t)}").to_numpy()[rows]
        assert np.array_equal(got, want), t
    for k in ("ATE", "ASE", "AOE"):
        want = ref_d.column(k).to_numpy()
        got = res.dts.column(k).to_numpy()[rows]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    assert np.array_equal(res.dts.column("is_evaluated").to_numpy()[rows],
                          ref_d.column("is_evaluated").to_numpy().astype(bool))
    grows = ref_g.column("row").to_numpy()
    assert np.array_equal(res.gts.column("is_evaluated").to_numpy()[grows],
                          ref_g.column("is_evaluated").to_numpy().astype(bool))
    for t in res.preset.affinity_thresholds_m:
        want = ref_g.column(f"t_{t}").to_numpy().astype(bool)
        got = res.gts.column(f"picked_{threshold_name(t)}").to_numpy()[grows]
        assert np.array_equal(got, want), t


def test_tie_rule() -> None:
    """Equal scores in one (sweep, category): lt3d's candidate is the first in row order.

    Row 0 (0.1 m from the GT) and row 1 (0.9 m) share score 0.5: lt3d makes row 0 the GT's
    candidate (TP at every threshold) and row 1 an FP. av2 orders them with numpy's unstable
    argsort; its choice on the generating machine is recorded in the golden file and compared
    only if it is the same choice.
    """
    for variant in VARIANTS:
        _, res = _run("tie_in_group", variant)
        assert isinstance(res, Av2Result)
        tp = {t: res.dts.column(f"tp_{threshold_name(t)}").to_numpy().tolist()
              for t in res.preset.affinity_thresholds_m}
        assert tp == {0.5: [True, False], 1.0: [True, False], 2.0: [True, False],
                      4.0: [True, False]}
        ref_d = feather.read_table(GOLDEN / "tie_in_group" / f"{variant}_dts.feather")
        av2_first = ref_d.column("t_0.5").to_numpy()[np.argsort(ref_d.column("row").to_numpy())]
        if av2_first.tolist() == [1.0, 0.0]:  # av2 took row 0 first too: same numbers
            ref = json.loads((GOLDEN / "tie_in_group" / f"{variant}_metrics.json").read_text())
            for k in METRICS:
                assert _close(res.metrics[AVERAGE][k], ref["unrounded"][AVERAGE][k])


def test_zero_size_nan_is_skipped_by_the_average() -> None:
    """SIGN's CDS is NaN (ASE 0/0) and the average divides by the 25 others."""
    _, res = _run("zero_size", "noroi")
    assert isinstance(res, Av2Result)
    assert math.isnan(res.metrics["SIGN"]["ASE"]) and math.isnan(res.metrics["SIGN"]["CDS"])
    others = [res.metrics[c]["CDS"] for c in res.preset.categories if c != "SIGN"]
    assert res.metrics[AVERAGE]["CDS"] == pytest.approx(sum(others) / 25, abs=1e-15)


def test_first_picker_has_no_second_chance() -> None:
    """GT at x = 10 and 11; detections at 10.4 (0.9), 10.45 (0.8): the second is an FP."""
    _, res = _run("first_picker", "noroi")
    assert isinstance(res, Av2Result)
    assert res.dts.column("tp_1.0").to_pylist()[:2] == [True, False]
    assert res.dts.column("tp_4.0").to_pylist()[:2] == [True, False]


@pytest.mark.parametrize("log", sorted(p.name for p in FIXTURES.iterdir() if p.is_dir()))
def test_roi_raster_matches_av2(log: str) -> None:
    """The ROI raster of each fixture log equals av2's (shape, origin, SHA-256 of the cells)."""
    import hashlib

    ref = json.loads((GOLDEN / "roi_rasters.json").read_text())[log]
    r = build_roi_raster(FIXTURES / log / "map", log)
    assert list(r.array.shape) == ref["shape"]
    assert [-r.origin[0], -r.origin[1]] == ref["sim2_t"]
    assert int(r.array.sum()) == ref["cells_in_roi"]
    assert hashlib.sha256(np.ascontiguousarray(r.array).tobytes()).hexdigest() == ref["sha256"]
