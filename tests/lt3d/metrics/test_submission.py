from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.store import Store
from lt3d.metrics.fastjson import read_submission_columns
from lt3d.metrics.inputs import _load_slow, load_split_gt, load_submission
from lt3d.metrics.presets import load_preset
from lt3d.metrics.run import run_evaluate

Tables = dict[str, list[dict[str, Any]]]
PRESET = load_preset("nuscenes")


@pytest.fixture
def mini(tmp_path: Path, nusc_tables: Callable[[], Tables]) -> tuple[Path, list[str]]:
    tables = nusc_tables()
    root = tmp_path / "src" / "v1.0-mini"
    root.mkdir(parents=True)
    for name, rows in tables.items():
        (root / f"{name}.json").write_text(json.dumps(rows))
    ingest_nuscenes(tmp_path / "src", "v1.0-mini", tmp_path / "store", name="mini")
    ds = Store(tmp_path / "store").open_dataset("mini")
    samples = [s["sample_token"] for s in ds.read("samples").to_pylist()
               if s["split"] == "mini_val"]
    return tmp_path / "store", samples


def _box(token: str, **kw: Any) -> dict[str, Any]:
    b = {"sample_token": token, "translation": [110.0, 205.0, 1.0], "size": [1.9, 4.5, 1.6],
         "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [10.0, 0.0], "detection_name": "car",
         "detection_score": 0.5, "attribute_name": "vehicle.moving"}
    b.update(kw)
    return b


def _sub(samples: list[str], per: int = 2, **kw: Any) -> dict[str, Any]:
    return {"meta": {"use_lidar": True},
            "results": {t: [_box(t, detection_score=0.1 * (i + 1), **kw) for i in range(per)]
                        for t in samples}}


def _write(path: Path, doc: Any, **dump: Any) -> Path:
    path.write_text(json.dumps(doc, **dump))
    return path


def test_fast_and_exact_readers_agree(tmp_path: Path, mini: tuple[Path, list[str]]) -> None:
    store, samples = mini
    doc = _sub(samples, per=3)
    doc["results"][samples[0]][1]["velocity"] = [float("nan"), float("nan")]
    doc["results"][samples[1]] = []
    doc["results"][samples[2]][0]["detection_score"] = 1  # an integer score
    doc["results"][samples[2]][2]["attribute_name"] = ""
    p = _write(tmp_path / "s.json", doc, indent=2)  # pretty-printed, with NaN literals
    raw = read_submission_columns(p)
    assert raw.sample_keys == samples and raw.boxes.num_rows == 6
    ds = Store(store).open_dataset("mini")
    split = load_split_gt(ds, "mini_val", PRESET)
    fast = load_submission(p, split, PRESET).boxes
    slow = _load_slow(str(p), split, PRESET).boxes
    for field in ("sample", "index_in_sample", "cls", "attr"):
        assert np.array_equal(getattr(fast, field), getattr(slow, field)), field
    for field in ("score", "xyz", "wlh", "quat", "vel", "ego_dist"):
        assert np.array_equal(getattr(fast, field), getattr(slow, field), equal_nan=True), field
    assert np.isnan(fast.vel[1]).all() and fast.score[3] == 1.0 and fast.attr[5] == -1


def test_accepted_like_the_devkit(tmp_path: Path, mini: tuple[Path, list[str]]) -> None:
    store, samples = mini
    doc = _sub(samples, per=1)
    doc["results"][samples[0]] = [_box(samples[0], detection_score=0.3) for _ in range(500)]
    doc["results"][samples[1]] = []
    doc["results"][samples[2]][0]["velocity"] = [float("nan"), 0.0]
    res = run_evaluate(_write(tmp_path / "s.json", doc), "mini", "mini_val", "nuscenes",
                       tmp_path / "out", store)
    assert math.isfinite(res.summary["nd_score"])
    assert sorted(p.name for p in (tmp_path / "out").iterdir()
                  if not p.name.startswith(".")) == [
        "eval_detections.parquet", "eval_gt.parquet", "metrics_details.parquet",
        "metrics_summary.json"]


def _mutate(kind: str, samples: list[str]) -> tuple[Any, str | None, str]:
    doc = _sub(samples)
    t0 = samples[0]
    box = doc["results"][t0][1]
    if kind == "missing-sample":
        del doc["results"][samples[1]]
        return doc, samples[1], "results"
    if kind == "extra-sample":
        doc["results"]["f" * 32] = []
        return doc, "f" * 32, "results"
    if kind == "501-boxes":
        doc["results"][t0] = [_box(t0) for _ in range(501)]
        return doc, t0, "results"
    if kind == "unknown-class":
        box["detection_name"] = "spaceship"
        return doc, f"{t0}[1]", "detection_name"
    if kind == "unknown-attribute":
        box["attribute_name"] = "vehicle.flying"
        return doc, f"{t0}[1]", "attribute_name"
    if kind == "nan-score":
        box["detection_score"] = float("nan")
        return doc, f"{t0}[1]", "detection_score"
    if kind == "nan-translation":
        box["translation"] = [1.0, float("nan"), 0.0]
        return doc, f"{t0}[1]", "translation"
    if kind == "nan-size":
        box["size"] = [float("nan"), 1.0, 1.0]
        return doc, f"{t0}[1]", "size"
    if kind == "nan-rotation":
        box["rotation"] = [float("nan"), 0.0, 0.0, 0.0]
        return doc, f"{t0}[1]", "rotation"
    if kind == "zero-quaternion":
        box["rotation"] = [0.0, 0.0, 0.0, 0.0]
        return doc, f"{t0}[1]", "rotation"
    if kind == "short-velocity":
        box["velocity"] = [1.0]
        return doc, f"{t0}[1]", "velocity"
    if kind == "results-not-mapping":
        doc["results"] = list(doc["results"].values())
        return doc, None, "results"
    if kind == "no-meta":
        del doc["meta"]
        return doc, None, "meta"
    raise AssertionError(kind)


KINDS = ["missing-sample", "extra-sample", "501-boxes", "unknown-class", "unknown-attribute",
         "nan-score", "nan-translation", "nan-size", "nan-rotation", "zero-quaternion",
         "short-velocity", "results-not-mapping", "no-meta"]


@pytest.mark.parametrize("kind", KINDS)
def test_refused_with_location(tmp_path: Path, mini: tuple[Path, list[str]], kind: str) -> None:
    store, samples = mini
    doc, record, field = _mutate(kind, samples)
    p = _write(tmp_path / "s.json", doc)
    out = tmp_path / "out"
    with pytest.raises(InputError) as exc:
        run_evaluate(p, "mini", "mini_val", "nuscenes", out, store)
    err = exc.value
    assert err.file == str(p) and err.record == record and err.field == field
    assert not out.exists()  # nothing written unless evaluation succeeds


def test_malformed_file(tmp_path: Path, mini: tuple[Path, list[str]]) -> None:
    store, samples = mini
    p = tmp_path / "s.json"
    p.write_text(json.dumps(_sub(samples))[:-30])
    with pytest.raises(InputError, match="malformed JSON"):
        run_evaluate(p, "mini", "mini_val", "nuscenes", None, store)
    with pytest.raises(InputError, match="cannot read submission"):
        run_evaluate(tmp_path / "nope.json", "mini", "mini_val", "nuscenes", None, store)


def test_gt_tokens_and_several_attributes(
    tmp_path: Path, mini: tuple[Path, list[str]], nusc_tables: Callable[[], Tables]
) -> None:
    import pyarrow.parquet as pq

    store, samples = mini
    run_evaluate(_write(tmp_path / "s.json", _sub(samples)), "mini", "mini_val", "nuscenes",
                 tmp_path / "out", store)
    ds = Store(store).open_dataset("mini")
    ann = ds.read("annotations").to_pylist()
    expected = [a["annotation_token"] for a in ann if a["sample_token"] in set(samples)
                and a["class_nuscenes_detection"] is not None]
    got = pq.read_table(tmp_path / "out" / "eval_gt.parquet").column("annotation_token")
    assert sorted(got.to_pylist()) == sorted(expected)
    # A GT annotation with two attributes is refused, naming it (the devkit raises too).
    tables = nusc_tables()
    tables["sample_annotation"][5]["attribute_tokens"] = [  # a car of mini_val
        tables["attribute"][0]["token"], tables["attribute"][1]["token"]]
    root = tmp_path / "src2" / "v1.0-mini"
    root.mkdir(parents=True)
    for name, rows in tables.items():
        (root / f"{name}.json").write_text(json.dumps(rows))
    ingest_nuscenes(tmp_path / "src2", "v1.0-mini", tmp_path / "st2", name="two")
    with pytest.raises(InputError, match="more than one attribute") as exc:
        load_split_gt(Store(tmp_path / "st2").open_dataset("two"), "mini_val", PRESET)
    assert exc.value.record == tables["sample_annotation"][5]["token"]
