from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from lt3d.detections.cache import DetectionCache
from lt3d.detections.stage import export_detections, import_detections
from lt3d.errors import InputError


def _entry_bytes(entry_path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(entry_path)): p.read_bytes()
            for p in sorted(entry_path.glob("scene=*/part.parquet"))}


def test_nusc_import_export_import(tmp_path: Path, world: Any,
                                   submission: Callable[..., dict[str, Any]]) -> None:
    cache = DetectionCache(tmp_path / "store")
    src = tmp_path / "results_nusc.json"
    src.write_text(json.dumps(submission(per_sample=3)))
    a = import_detections(cache, "nusc", src, world.dataset, "all", "centerpoint")
    assert a.status == "computed" and a.rows == 3 * (len(world.samples) - 1)
    assert a.manifest["inputs"]["detector"]["config"]["format"] == "nusc"
    assert a.manifest["notes"]["source"] == str(src.resolve())
    again = import_detections(cache, "nusc", src, world.dataset, "all", "centerpoint")
    assert again.status == "cached" and again.key == a.key
    out = export_detections(cache, a.key, "nusc", tmp_path / "export.json",
                            dataset=world.dataset)
    b = import_detections(cache, "nusc", out, world.dataset, "all", "centerpoint")
    assert b.key != a.key  # another file, another entry ...
    assert _entry_bytes(b.path) == _entry_bytes(a.path)  # ... with the same detections
    out2 = export_detections(cache, b.key, "nusc", tmp_path / "export2.json",
                             dataset=world.dataset)
    assert out2.read_bytes() == out.read_bytes()
    with pytest.raises(InputError, match="expected 2D detections"):
        export_detections(cache, a.key, "coco", tmp_path / "x.json", dataset=world.dataset)


def test_coco_and_txt_import_export(tmp_path: Path, world: Any) -> None:
    cache = DetectionCache(tmp_path / "store")
    coco = [{"image_id": im["file_path"], "category_id": 1 + k % 18,
             "bbox": [10.0 * k, 5.0, 30.25, 40.0], "score": 0.5 + 0.01 * k}
            for k, im in enumerate(world.images)]
    src = tmp_path / "coco.json"
    src.write_text(json.dumps(coco))
    a = import_detections(cache, "coco", src, world.dataset, "all", "dino")
    assert a.table == "detections_2d" and a.rows == len(world.images)
    assert a.manifest["inputs"]["detector"]["modality"] == "camera"
    out = export_detections(cache, a.key, "coco", tmp_path / "out.json", dataset=world.dataset)
    b = import_detections(cache, "coco", out, world.dataset, "all", "dino")
    assert _entry_bytes(b.path) == _entry_bytes(a.path)
    # The same boxes as reference txt files (cls_id 0-based) give the same detections.
    folder = tmp_path / "camera_results"
    folder.mkdir()
    for k, im in enumerate(world.images):
        x1 = 10.0 * k
        (folder / f"{im['sample_token']}@{im['channel']}.txt").write_text(
            f"{k % 18} {x1!r} 5.0 {x1 + 30.25!r} 45.0 {0.5 + 0.01 * k!r}")
    t = import_detections(cache, "txt", folder, world.dataset, "all", "dino")
    assert _entry_bytes(t.path) == _entry_bytes(a.path)
    assert len({a.key, b.key, t.key}) == 3


def _bad_nusc(doc: dict[str, Any], kind: str, world: Any) -> None:
    s0 = world.samples[0]
    if kind == "unknown-sample":
        doc["results"]["0" * 32] = []
    elif kind == "unknown-class":
        doc["results"][s0][0]["detection_name"] = "unicorn"
    elif kind == "nan-score":
        doc["results"][s0][0]["detection_score"] = float("nan")
    elif kind == "nan-translation":
        doc["results"][s0][0]["translation"][0] = float("nan")
    elif kind == "negative-size":
        doc["results"][s0][0]["size"][0] = -1.0


@pytest.mark.parametrize(
    "kind", ["unknown-sample", "unknown-class", "nan-score", "nan-translation", "negative-size"])
def test_bad_file_caches_nothing(kind: str, tmp_path: Path, world: Any,
                                 submission: Callable[..., dict[str, Any]]) -> None:
    cache = DetectionCache(tmp_path / "store")
    doc = submission()
    _bad_nusc(doc, kind, world)
    src = tmp_path / "bad.json"
    src.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        import_detections(cache, "nusc", src, world.dataset, "all", "centerpoint")
    assert exc.value.file == str(src) and exc.value.record and exc.value.field
    assert not cache.root.exists()  # nothing cached, no staging area


def test_bad_2d_files_cache_nothing(tmp_path: Path, world: Any) -> None:
    cache = DetectionCache(tmp_path / "store")
    im = world.images[0]
    src = tmp_path / "coco.json"
    src.write_text(json.dumps([{"image_id": im["file_path"], "category_id": 1,
                                "bbox": [10.0, 5.0, -1.0, 4.0], "score": 0.5}]))
    with pytest.raises(InputError, match="x2_px >= x1_px") as exc:
        import_detections(cache, "coco", src, world.dataset, "all", "dino")
    assert (exc.value.file, exc.value.field) == (str(src), "bbox")
    src.write_text(json.dumps([{"image_id": "CAM_FRONT/unknown.jpg", "category_id": 1,
                                "bbox": [10.0, 5.0, 1.0, 4.0], "score": 0.5}]))
    with pytest.raises(InputError, match="matches no camera record") as exc:
        import_detections(cache, "coco", src, world.dataset, "all", "dino")
    assert (exc.value.file, exc.value.field) == (str(src), "image_id")
    folder = tmp_path / "camera_results"
    folder.mkdir()
    (folder / f"{im['sample_token']}@CAM_NOWHERE.txt").write_text("0 1 2 3 4 0.5\n")
    with pytest.raises(InputError, match="matches no camera record") as exc:
        import_detections(cache, "txt", folder, world.dataset, "all", "dino")
    assert (exc.value.field, exc.value.record) == ("file name", f"{im['sample_token']}@CAM_NOWHERE")
    with pytest.raises(InputError, match="modality 'camera'"):
        import_detections(cache, "coco", src, world.dataset, "all", "dino", modality="lidar")
    with pytest.raises(InputError, match="format"):
        import_detections(cache, "pkl", src, world.dataset, "all", "dino")
    assert not cache.root.exists()
