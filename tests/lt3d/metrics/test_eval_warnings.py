"""Evaluating on the real Lyft fixture: its real predictions, and the no-GT warning."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest

from lt3d.data import SplitLists
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.metrics.run import run_evaluate

LYFT = Path(__file__).parents[2] / "fixtures" / "lyft_v1.01"
# Real PointPillars-style predictions of the fixture's sample (tests/fixtures/README.md).
SUBMISSION = LYFT / "sample_results.nusc_submission.json"
SPLITS = SplitLists.from_doc({"splits": {"val": (LYFT / "val.txt").read_text().split()}})


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("lyft_store")
    ingest_nuscenes(LYFT, "v1.01-train", root, name="lyft", splits=SPLITS)  # lyft map
    # The same tables read as nuScenes categories (no Lyft name is one): no class at all.
    ingest_nuscenes(LYFT, "v1.01-train", root, name="unmapped", splits=SPLITS,
                    taxonomy="nuscenes")
    return root


def test_real_predictions_on_mapped_lyft(store: Path, tmp_path: Path,
                                         caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="lt3d.metrics"):
        res = run_evaluate(SUBMISSION, "lyft", "val", "nuscenes", tmp_path / "out", store)
    s = res.summary
    # 4 GT cars; two are within the 50 m car range (37.1 and 49.9 m from the ego). Of the 4 car
    # predictions only the best (score 0.97, < 0.5 m from the GT car at 37 m) is within range.
    # One TP for 2 GT: precision 1 up to recall 0.5, so the devkit's AP (101 recall points,
    # those above min_recall 0.1, precision less min_precision 0.1, normalised) is
    # 40 * 0.9 / 90 / 0.9 = 4/9 at every threshold; the 9 other classes have no GT (AP 0).
    assert int(res.gt_keep.sum()) == 2
    assert s["label_aps"]["car"] == {k: pytest.approx(4 / 9, abs=1e-12)
                                     for k in ("0.5", "1.0", "2.0", "4.0")}
    assert s["mean_ap"] == pytest.approx(4 / 90, abs=1e-12)
    assert "warnings" not in s and caplog.text == ""
    assert "warnings" not in json.loads((tmp_path / "out" / "metrics_summary.json").read_text())


def test_no_gt_of_the_evaluated_classes_warns(store: Path, tmp_path: Path,
                                              caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="lt3d.metrics"):
        res = run_evaluate(SUBMISSION, "unmapped", "val", "nuscenes", tmp_path / "out", store)
    assert res.summary["mean_ap"] == 0.0
    (warning,) = res.summary["warnings"]
    assert "split 'val' of dataset 'unmapped' has no GT box of the 10 classes" in warning
    assert "every AP is 0" in warning and "--taxonomy" in warning
    assert warning in caplog.text
    written = json.loads((tmp_path / "out" / "metrics_summary.json").read_text())
    assert written["warnings"] == [warning]


def test_no_gt_kept_by_the_filters_warns(tmp_path: Path) -> None:
    # The fixture with every annotation's point counts set to 0: the devkit's filter drops GT
    # without LiDAR and radar points, so the 4 GT cars are there but none is evaluated.
    src = tmp_path / "lyft"
    shutil.copytree(LYFT, src)
    path = src / "v1.01-train" / "sample_annotation.json"
    anns = json.loads(path.read_text())
    for a in anns:
        a["num_lidar_pts"] = a["num_radar_pts"] = 0
    path.write_text(json.dumps(anns))
    ingest_nuscenes(src, "v1.01-train", tmp_path / "s", name="nopts", splits=SPLITS)
    res = run_evaluate(SUBMISSION, "nopts", "val", "nuscenes", None, tmp_path / "s")
    assert len(res.gt_keep) == 4 and not res.gt_keep.any()
    (warning,) = res.summary["warnings"]
    assert "none of its 4 GT boxes of the evaluated classes is kept by the filters" in warning
    assert res.summary["mean_ap"] == 0.0
