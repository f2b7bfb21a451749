"""Parity with nuscenes-devkit 1.2.0 on its own stored outputs (tests/golden/README.md)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate

GOLDEN = Path(__file__).parents[2] / "golden" / "nuscenes"
INDEX = json.loads((GOLDEN / "index.json").read_text())
CASES = sorted(INDEX["cases"])
TOL = 1e-12
KEYS = ("label_aps", "mean_dist_aps", "mean_ap", "label_tp_errors", "tp_errors", "tp_scores",
        "nd_score", "cfg")


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for case in CASES:
        store = tmp_path_factory.mktemp(case)
        ingest_nuscenes(GOLDEN / case / "dataroot", INDEX["version"], store, name=case)
        out[case] = store
    return out


def _compare(ref: Any, mine: Any, path: str, worst: list[float]) -> None:
    if isinstance(ref, dict):
        assert set(ref) == set(mine), path
        for k in ref:
            _compare(ref[k], mine[k], f"{path}/{k}", worst)
    elif isinstance(ref, list):
        assert len(ref) == len(mine), path
        for i, (a, b) in enumerate(zip(ref, mine, strict=True)):
            _compare(a, b, f"{path}[{i}]", worst)
    elif isinstance(ref, float | int) and not isinstance(ref, bool):
        if math.isnan(ref):
            assert math.isnan(mine), path
            return
        d = abs(ref - mine)
        worst[0] = max(worst[0], d)
        assert d <= TOL, f"{path}: devkit {ref!r}, lt3d {mine!r}"
    else:
        assert ref == mine, path


@pytest.mark.parametrize("case", CASES)
def test_metrics_match_devkit(case: str, stores: dict[str, Path], tmp_path: Path) -> None:
    res = run_evaluate(GOLDEN / case / "submission.json", case, INDEX["eval_set"], "nuscenes",
                       tmp_path / "out", stores[case])
    ref = json.loads((GOLDEN / case / "devkit" / "metrics_summary.json").read_text())
    written = json.loads((tmp_path / "out" / "metrics_summary.json").read_text())
    worst = [0.0]
    for key in KEYS:
        _compare(ref[key], res.summary[key], key, worst)
        _compare(ref[key], written[key], key, worst)  # what the file says, too
    details = json.loads((GOLDEN / case / "devkit" / "metrics_details.json").read_text())
    for key, md in details.items():
        cls, d = key.split(":")
        mine = res.results[(cls, float(d), 0)].md.as_dict()
        for curve, values in md.items():
            a = np.array(values, dtype=float)
            b = np.array(mine[curve], dtype=float)
            assert np.array_equal(np.isnan(a), np.isnan(b)), f"{key}/{curve} NaN pattern"
            diff = np.abs(np.where(np.isnan(a), 0.0, a - b))
            assert diff.max() <= TOL, f"{key}/{curve}: {diff.max()}"
    counts = json.loads((GOLDEN / case / "devkit" / "devkit_counts.json").read_text())
    assert int(res.pred_keep.sum()) == _total(counts, "pred")
    assert int(res.gt_keep.sum()) == _total(counts, "gt")


def _total(counts: dict[str, Any], side: str) -> int:
    """Boxes the devkit kept after its filters: per sample, ``<side>_evaluated``."""
    return int(sum(s[f"{side}_evaluated"] for s in counts["samples"]))


BAD = sorted(p.stem for p in (GOLDEN / "bad").glob("*.json"))


@pytest.mark.parametrize("name", BAD)
def test_bad_submissions(name: str, stores: dict[str, Path], tmp_path: Path) -> None:
    """lt3d refuses what the devkit refuses; what it accepts gives the devkit's numbers.

    One deliberate difference: a zero-norm quaternion is refused (the devkit computes a yaw of
    0 for it).
    """
    text = (GOLDEN / "bad" / f"{name}.devkit_error.txt").read_text()
    dataset = re.search(r"^dataset: (\w+)/dataroot$", text, re.M)
    assert dataset is not None
    case = dataset.group(1)
    sub = GOLDEN / "bad" / f"{name}.json"
    out = tmp_path / "out"
    accepted = "result: ACCEPTED" in text
    if not accepted or name == "zero_norm_quaternion":
        with pytest.raises(InputError) as exc:
            run_evaluate(sub, case, INDEX["eval_set"], "nuscenes", out, stores[case])
        assert exc.value.file == str(sub) and exc.value.field is not None
        assert not out.exists()
        return
    res = run_evaluate(sub, case, INDEX["eval_set"], "nuscenes", out, stores[case])
    for line in text.splitlines():
        m = re.match(r"^(mean_ap|nd_score|tp_errors\.(\w+)): (\S+)$", line)
        if m:
            mine = res.summary["tp_errors"][m.group(2)] if m.group(2) else res.summary[m.group(1)]
            assert abs(float(m.group(3)) - mine) <= TOL, line
