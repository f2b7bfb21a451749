"""Score domains in cache manifests (issue 16 item 2): recorded per entry, [0, 1] by default."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from lt3d.detections.cache import (
    DEFAULT_SCORE_DOMAIN,
    SCORE_DOMAINS,
    DetectionCache,
    DetectorSpec,
    score_domain,
)
from lt3d.detections.stage import FORMAT_SCORE_DOMAINS, import_detections
from lt3d.errors import InputError
from lt3d.reports.duck import run_checks


def _coco(world: Any, tmp_path: Path, scores: list[float]) -> Path:
    rows = [{"image_id": im["file_path"], "category_id": 1, "bbox": [10.0, 5.0, 30.0, 40.0],
             "score": scores[k % len(scores)]} for k, im in enumerate(world.images)]
    src = tmp_path / "margins.json"
    src.write_text(json.dumps(rows))
    return src


def _scores_check(store: Path) -> Any:
    return next(r for r in run_checks(store) if r.name == "scores_in_domain")


def test_imports_record_their_format_domain(tmp_path: Path, world: Any,
                                            submission: Callable[..., dict[str, Any]]) -> None:
    assert FORMAT_SCORE_DOMAINS == {"nusc": "[0, 1]", "coco": "real", "txt": "[0, 1]",
                                    "av2": "[0, 1]"}
    store = world.copy_into(tmp_path / "store").root
    cache = DetectionCache(store)
    src = tmp_path / "nusc.json"
    src.write_text(json.dumps(submission()))
    nusc = import_detections(cache, "nusc", src, world.dataset, "all", "centerpoint")
    assert nusc.manifest["score_domain"] == "[0, 1]" == nusc.score_domain
    assert "score_domain" not in nusc.manifest["notes"]  # a manifest field, not a note
    # COCO results put no bound on a score: raw margins import and pass the checks
    margins = import_detections(cache, "coco", _coco(world, tmp_path, [-2.5, 0.3, 7.0]),
                                world.dataset, "all", "svm")
    assert margins.score_domain == "real"
    check = _scores_check(store)
    assert check.passed, check.rows.to_pylist()[:3]


def test_a_declared_domain_is_checked_and_keyed(tmp_path: Path, world: Any) -> None:
    store = world.copy_into(tmp_path / "store").root
    cache = DetectionCache(store)
    src = _coco(world, tmp_path, [-2.5, 0.3, 7.0])
    declared = import_detections(cache, "coco", src, world.dataset, "all", "svm",
                                 score_domain="[0, 1]")
    default = import_detections(cache, "coco", src, world.dataset, "all", "svm")
    assert declared.key != default.key  # a declared domain is part of the key
    assert declared.score_domain == "[0, 1]"
    check = _scores_check(store)
    assert {r["detector_key"] for r in check.rows.to_pylist()} == {declared.key}
    assert sorted({r["score"] for r in check.rows.to_pylist()}) == [-2.5, 7.0]
    fix = check.rows.to_pylist()[0]["fix"]
    assert fix.startswith(f"lt3d detections rm {declared.key}, then import the file again")
    with pytest.raises(InputError, match="score domain"):
        import_detections(cache, "coco", src, world.dataset, "all", "svm", score_domain="0-1")


def test_cache_run_records_the_domain(tmp_path: Path, world: Any,
                                      make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path / "store")
    dets = make_3d()

    def compute(scene: str) -> Any:
        return dets.take([i for i, s in enumerate(dets.scene_token.to_pylist()) if s == scene])

    plain = cache.run(DetectorSpec("a", "1"), world.dataset, "all", compute)
    assert plain.manifest["score_domain"] == DEFAULT_SCORE_DOMAIN == "[0, 1]"
    wide = cache.run(DetectorSpec("b", "1"), world.dataset, "all", compute,
                     notes={"score_domain": "[0, inf)", "other": 1})
    assert wide.manifest["score_domain"] == "[0, inf)"
    assert wide.manifest["notes"] == {"other": 1}
    with pytest.raises(InputError, match="score domain"):
        cache.run(DetectorSpec("c", "1"), world.dataset, "all", compute,
                  notes={"score_domain": "[0, 2]"})
    # a manifest made before the field, or with a value lt3d does not know: [0, 1]
    assert score_domain({}) == "[0, 1]"
    assert score_domain({"score_domain": "weird"}) == "[0, 1]"
    assert all(score_domain({"score_domain": d}) == d for d in SCORE_DOMAINS)
