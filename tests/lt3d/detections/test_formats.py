from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lt3d.detections.formats import (
    default_categories,
    load_categories,
    load_image_list,
    read_coco,
    read_nusc,
    read_txt,
    write_coco,
    write_nusc,
)
from lt3d.detections.formats.nusc import from_submission
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.errors import InputError, UnknownName
from lt3d.io.submission import read_submission

TAX = "nuscenes-lt3d"


def _write(path: Path, doc: Any, **dump: Any) -> Path:
    path.write_text(json.dumps(doc, **dump))
    return path


# -- nuScenes ------------------------------------------------------------------------------------
def test_nusc_import_maps_fields(tmp_path: Path, world: Any,
                                 submission: Callable[..., dict[str, Any]]) -> None:
    doc = submission()
    p = _write(tmp_path / "s.json", doc, indent=2)  # pretty-printed, with NaN literals
    d = read_nusc(p, world.dataset, "all")
    first = world.samples[0]
    assert len(d) == 2 * (len(world.samples) - 1)
    row = d.to_arrow().to_pylist()[1]
    assert row["sample_token"] == first and row["scene_token"] == world.sample_scene[first]
    assert row["detection_index"] == 1
    assert row["class_name"] == doc["results"][first][1]["detection_name"]
    assert (row["width_m"], row["length_m"], row["height_m"]) == (1.9, 4.5, 1.6)  # size is wlh
    assert (row["qw"], row["qz"]) == (0.0, 1.0)
    assert row["vx_m_per_s"] == 0.5 and math.isnan(row["vy_m_per_s"])
    assert row["attribute_name"] is None  # "" -> null
    assert d.to_arrow().to_pylist()[0]["attribute_name"] == "vehicle.parked"
    assert row["score"] == 0.9 - 0.1 and row["logit"] is None


def test_nusc_fast_and_exact_readers_agree(tmp_path: Path, world: Any,
                                           submission: Callable[..., dict[str, Any]]) -> None:
    p = _write(tmp_path / "s.json", submission(per_sample=4))
    fast = from_submission(read_submission(p), world.dataset, "all", TAX, str(p))
    slow = from_submission(read_submission(p, fast=False), world.dataset, "all", TAX, str(p))
    assert fast.equals(slow) and len(fast) == 4 * (len(world.samples) - 1)


def test_nusc_round_trip_and_deterministic_bytes(
    tmp_path: Path, world: Any, submission: Callable[..., dict[str, Any]],
    make_3d: Callable[..., Detections3D],
) -> None:
    first = read_nusc(_write(tmp_path / "s.json", submission(), indent=1), world.dataset, "all")
    out = write_nusc(first, tmp_path / "out.json", world.dataset, "all")
    second = read_nusc(out, world.dataset, "all")
    assert second.equals(first)
    again = write_nusc(second, tmp_path / "again.json", world.dataset, "all")
    assert again.read_bytes() == out.read_bytes()
    # Random values (shortest round-trip text), NaN velocities, null attributes.
    d = make_3d(per_sample=5, seed=3)
    a = write_nusc(d, tmp_path / "a.json", world.dataset, "all")
    back = read_nusc(a, world.dataset, "all")
    assert back.equals(d)
    assert write_nusc(d.take(np.arange(len(d))[::-1]), tmp_path / "b.json", world.dataset,
                      "all").read_bytes() == a.read_bytes()  # row order does not matter


def test_nusc_export_lists_every_split_sample(tmp_path: Path, world: Any,
                                              make_3d: Callable[..., Detections3D]) -> None:
    d = make_3d(samples=world.samples[:1], per_sample=2)
    out = write_nusc(d, tmp_path / "o.json", world.dataset, "all")
    doc = json.loads(out.read_text())  # Python's json reads it (NaN literals included)
    assert list(doc["results"]) == world.samples
    assert [len(v) for v in doc["results"].values()] == [2] + [0] * (len(world.samples) - 1)
    box = doc["results"][world.samples[0]][1]
    assert box["size"] == [d.width_m[1], d.length_m[1], d.height_m[1]]
    assert box["translation"] == [d.tx_m[1], d.ty_m[1], d.tz_m[1]]
    assert box["rotation"] == [d.qw[1], d.qx[1], d.qy[1], d.qz[1]]
    assert box["attribute_name"] == "" and box["detection_name"] == "adult"
    assert doc["meta"] == {"use_camera": False, "use_external": False, "use_lidar": True,
                           "use_map": False, "use_radar": False}
    with pytest.raises(InputError, match="listed sample"):
        write_nusc(make_3d(), tmp_path / "x.json", world.dataset, "one")


def test_nusc_empty_results(tmp_path: Path, world: Any) -> None:
    p = _write(tmp_path / "e.json", {"meta": {}, "results": {}})
    assert len(read_nusc(p, world.dataset, "all")) == 0


# -- COCO ----------------------------------------------------------------------------------------
def _coco(world: Any, key: str = "file_path", n_images: int = 4) -> list[dict[str, Any]]:
    out = []
    for k, im in enumerate(world.images[:n_images]):
        for i in range(3):
            out.append({"image_id": im[key] if key else k, "category_id": 1 + (k + i) % 18,
                        "bbox": [100.25 * i, 50.0 + k, 20.5, 30.0 + i], "score": 0.9 - 0.2 * i})
    return out


def test_coco_import_by_file_name(tmp_path: Path, world: Any) -> None:
    doc = _coco(world)
    doc[0]["image_id"] = doc[0]["image_id"].rsplit("/", 1)[-1]  # a base name matches too
    d = read_coco(_write(tmp_path / "c.json", doc), world.dataset, "all")
    rows = d.to_arrow().to_pylist()
    im = world.images[0]
    assert len(rows) == 12
    assert (rows[0]["sample_data_token"], rows[0]["channel"]) == (im["sample_data_token"],
                                                                  im["channel"])
    assert rows[0]["scene_token"] == world.sample_scene[im["sample_token"]]
    assert [r["detection_index"] for r in rows[:4]] == [0, 1, 2, 0]
    assert rows[1]["class_name"] == "truck"  # category 2: default ids are taxonomy order from 1
    assert (rows[1]["x1_px"], rows[1]["y1_px"], rows[1]["x2_px"], rows[1]["y2_px"]) == (
        100.25, 50.0, 120.75, 81.0)


def test_coco_import_by_image_list_and_categories(tmp_path: Path, world: Any) -> None:
    ref = read_coco(_write(tmp_path / "c.json", _coco(world)), world.dataset, "all")
    doc = _coco(world, key="")
    as_list = {"images": [{"id": k, "sample_token": im["sample_token"], "channel": im["channel"]}
                          for k, im in enumerate(world.images[:4])]}
    as_map = {str(k): {"file_name": im["file_path"]} for k, im in enumerate(world.images[:4])}
    for i, il in enumerate((as_list, as_map)):
        path = _write(tmp_path / f"il{i}.json", il)
        assert len(load_image_list(path, world.dataset)) == 4
        d = read_coco(_write(tmp_path / "ids.json", doc), world.dataset, "all", image_list=path)
        assert d.equals(ref)
    cats = {c: n for c, n in default_categories(TAX).items()}
    cats_path = _write(tmp_path / "cats.json",
                       {"categories": [{"id": c + 100, "name": n} for c, n in cats.items()]})
    shifted = [{**r, "category_id": r["category_id"] + 100} for r in _coco(world)]
    d = read_coco(_write(tmp_path / "s.json", shifted), world.dataset, "all",
                  categories=load_categories(cats_path))
    assert d.equals(ref)
    assert load_categories(_write(tmp_path / "m.json", {"3": "car"})) == {3: "car"}


def test_coco_round_trip(tmp_path: Path, world: Any, make_2d: Callable[..., Detections2D]) -> None:
    first = read_coco(_write(tmp_path / "c.json", _coco(world, n_images=10)), world.dataset, "all")
    out = write_coco(first, tmp_path / "out.json", world.dataset)
    second = read_coco(out, world.dataset, "all")
    assert second.equals(first)
    assert write_coco(second, tmp_path / "again.json", world.dataset).read_bytes() == \
        out.read_bytes()
    d = make_2d(per_image=3, seed=5)  # random coordinates: x1 + (x2 - x1) == x2 still holds
    back = read_coco(write_coco(d, tmp_path / "r.json", world.dataset), world.dataset, "all")
    assert np.array_equal(back.x2_px, d.x2_px) and back.equals(d)
    # Boxes starting left of the image: x2 comes back within one ulp ([x, y, w, h] is lossy).
    left = Detections2D(**{**d.__dict__, "x1_px": -d.x1_px / 1000.0})
    back = read_coco(write_coco(left, tmp_path / "l.json", world.dataset), world.dataset, "all")
    assert np.all(np.abs(back.x2_px - left.x2_px) <= np.spacing(left.x2_px))
    assert np.array_equal(back.x1_px, left.x1_px)
    rec = json.loads(out.read_text())[0]
    assert set(rec) == {"image_id", "category_id", "bbox", "score"}
    assert rec["image_id"] == world.images[0]["file_path"]  # rows in the given order
    assert rec["bbox"] == [0.0, 50.0, 20.5, 30.0] and rec["category_id"] == 1


# -- reference txt -------------------------------------------------------------------------------
def test_txt_import(tmp_path: Path, world: Any) -> None:
    folder = tmp_path / "camera_results"
    folder.mkdir()
    im0, im1 = world.images[0], world.images[1]
    (folder / f"{im0['sample_token']}@{im0['channel']}.txt").write_text(
        "0 10.5 20 110.5 220 0.95\n17 1 2 3 4 0.5\n\n8 5 6 7 8 0.25"  # last line: no newline
    )
    (folder / f"{im1['sample_token']}@{im1['channel']}.txt").write_text("3 1 1 2 2 0.125\r\n")
    (folder / "README.md").write_text("not a detections file")
    d = read_txt(folder, world.dataset, "all")
    rows = sorted(d.to_arrow().to_pylist(), key=lambda r: (r["sample_data_token"] != im0[
        "sample_data_token"], r["detection_index"]))
    first = [r for r in rows if r["sample_data_token"] == im0["sample_data_token"]]
    assert [r["class_name"] for r in first] == ["car", "barrier", "adult"]  # LT3D order
    assert first[-1]["score"] == 0.25  # the last character is not dropped
    assert (first[0]["x1_px"], first[0]["y2_px"]) == (10.5, 220.0)
    assert [r["detection_index"] for r in first] == [0, 1, 2]
    other = [r for r in rows if r["sample_data_token"] == im1["sample_data_token"]]
    assert [(r["class_name"], r["score"]) for r in other] == [("bus", 0.125)]


# -- bad input -----------------------------------------------------------------------------------
def _nusc_bad(kind: str, doc: dict[str, Any], world: Any) -> tuple[str, str]:
    """Mutate ``doc``; return (record, field) the error must name."""
    s0, s1 = world.samples[0], world.samples[1]
    res = doc["results"]
    if kind == "unknown-sample":
        res["feedc0de" * 4] = []
        return "feedc0de" * 4, "results"
    if kind == "unknown-class":
        res[s1][1]["detection_name"] = "pedestrian"
        return f"{s1}[1]", "detection_name"
    if kind == "nan-score":
        res[s0][1]["detection_score"] = float("nan")
        return f"{s0}[1]", "detection_score"
    if kind == "list-score":
        res[s0][0]["detection_score"] = [0.5]
        return f"{s0}[0]", "detection_score"
    if kind == "null-velocity":
        res[s1][1]["velocity"] = [None, 0.5]
        return f"{s1}[1]", "velocity"
    if kind == "null-attribute":
        res[s1][1]["attribute_name"] = None
        return f"{s1}[1]", "attribute_name"
    if kind == "duplicate-sample":  # written as a repeated key by the test
        return s1, "results"
    if kind == "nan-translation":
        res[s1][0]["translation"][2] = float("nan")
        return f"{s1}[0]", "translation"
    if kind == "negative-size":
        res[s1][0]["size"][1] = -4.5
        return f"{s1}[0]", "size"
    if kind == "short-rotation":
        res[s0][1]["rotation"] = [1.0, 0.0, 0.0]
        return f"{s0}[1]", "rotation"
    raise AssertionError(kind)


NUSC_BAD = ["unknown-sample", "unknown-class", "nan-score", "list-score", "null-velocity",
            "null-attribute", "duplicate-sample", "nan-translation", "negative-size",
            "short-rotation"]


@pytest.mark.parametrize("kind", NUSC_BAD)
def test_nusc_bad_input(kind: str, tmp_path: Path, world: Any,
                        submission: Callable[..., dict[str, Any]]) -> None:
    doc = submission()
    record, field = _nusc_bad(kind, doc, world)
    p = _write(tmp_path / "bad.json", doc)
    if kind == "duplicate-sample":  # json would keep the later list and drop the earlier
        p.write_text(p.read_text().replace('"results": {', f'"results": {{"{record}": [], ', 1))
    with pytest.raises(InputError) as exc:
        read_nusc(p, world.dataset, "all")
    assert (exc.value.file, exc.value.record, exc.value.field) == (str(p), record, field), exc.value
    assert str(p) in str(exc.value) and record in str(exc.value)


def test_nusc_accepted_like_the_devkit(tmp_path: Path, world: Any,
                                      submission: Callable[..., dict[str, Any]]) -> None:
    """The rules of lt3d evaluate: a missing score is -1, a numeric string is float()."""
    doc = submission()
    s0 = world.samples[0]
    del doc["results"][s0][0]["detection_score"]
    doc["results"][s0][1]["detection_score"] = "0.25"
    del doc["results"][s0][1]["attribute_name"]
    d = read_nusc(_write(tmp_path / "s.json", doc), world.dataset, "all")
    rows = [r for r in d.to_arrow().to_pylist() if r["sample_token"] == s0]
    assert [r["score"] for r in rows] == [-1.0, 0.25]
    assert rows[1]["attribute_name"] is None


def test_nusc_without_meta_refused(tmp_path: Path, world: Any,
                                   submission: Callable[..., dict[str, Any]]) -> None:
    """As the devkit (and lt3d evaluate): a submission needs its meta block."""
    doc = submission()
    del doc["meta"]
    p = _write(tmp_path / "s.json", doc)
    with pytest.raises(InputError, match="no 'meta'") as exc:
        read_nusc(p, world.dataset, "all")
    assert (exc.value.file, exc.value.field) == (str(p), "meta")


def test_nusc_sample_not_in_split_and_malformed(tmp_path: Path, world: Any,
                                                submission: Callable[..., dict[str, Any]]) -> None:
    p = _write(tmp_path / "s.json", submission())
    with pytest.raises(InputError, match="expected a sample of split 'one'") as exc:
        read_nusc(p, world.dataset, "one")
    assert exc.value.field == "results"
    bad = tmp_path / "m.json"
    bad.write_text('{"meta": {}, "results": {"a": [')
    with pytest.raises(InputError, match="malformed JSON") as exc:
        read_nusc(bad, world.dataset, "all")
    assert exc.value.file == str(bad)
    with pytest.raises(UnknownName, match="taxonomies"):
        read_nusc(p, world.dataset, "all", taxonomy="av2-lt3d")


@pytest.mark.parametrize(
    ("mutate", "field", "message"),
    [
        (lambda d: d[4].update(bbox=[10.0, 10.0, -5.0, 3.0]), "bbox", "x2_px >= x1_px"),
        (lambda d: d[4].update(bbox=[10.0, 10.0, 5.0, -3.0]), "bbox", "y2_px >= y1_px"),
        (lambda d: d[4].update(score=float("nan")), "score", "finite score"),
        (lambda d: d[4].update(image_id="samples/CAM_FRONT/nope.jpg"), "image_id",
         "matches no camera record"),
        (lambda d: d[4].update(image_id=17), "image_id", "expected a file name"),
        (lambda d: d[4].update(category_id=99), "category_id", "expected a category id"),
        (lambda d: d[4].update(bbox=[1, 2, 3]), "bbox", "expected 4 numbers"),
    ],
    ids=["x2<x1", "y2<y1", "nan-score", "unknown-image", "int-id-without-list",
         "unknown-category", "short-bbox"],
)
def test_coco_bad_input(mutate: Callable[[list[dict[str, Any]]], None], field: str,
                        message: str, tmp_path: Path, world: Any) -> None:
    doc = _coco(world)
    mutate(doc)
    p = _write(tmp_path / "bad.json", doc)
    with pytest.raises(InputError, match=message) as exc:
        read_coco(p, world.dataset, "all")
    assert (exc.value.file, exc.value.field) == (str(p), field)
    assert exc.value.record is not None and exc.value.record.startswith("[4] (image_id ")


def test_coco_category_outside_taxonomy(tmp_path: Path, world: Any) -> None:
    p = _write(tmp_path / "c.json", _coco(world))
    with pytest.raises(InputError, match="got 'bicycle_rack'") as exc:
        read_coco(p, world.dataset, "all", categories={**default_categories(TAX),
                                                        5: "bicycle_rack"})
    assert exc.value.field == "category_id"
    il = _write(tmp_path / "il.json", [{"id": 1, "sample_token": "nope", "channel": "CAM_FRONT"}])
    with pytest.raises(InputError, match="matches no camera record") as exc:
        load_image_list(il, world.dataset)
    assert exc.value.file == str(il) and exc.value.record == "image 1"


@pytest.mark.parametrize(
    ("content", "field", "message"),
    [
        ("0 1 2 3 4 0.5\n0 30 2 10 4 0.5\n", "x2", "x2_px >= x1_px"),
        ("0 1 2 3 4 0.5\n0 1 2 3 4 nan\n", "score", "finite score"),
        ("0 1 2 3 4 0.5\n18 1 2 3 4 0.5\n", "cls_id", "expected a class id"),
        ("0 1 2 3 4 0.5\n0 1 2 3 0.5\n", None, "expected 6 fields"),
        ("0 1 2 3 4 0.5\n0 1 2 x 4 0.5\n", "x2", "expected a number"),
    ],
    ids=["x2<x1", "nan-score", "unknown-class-id", "five-fields", "not-a-number"],
)
def test_txt_bad_input(content: str, field: str | None, message: str, tmp_path: Path,
                       world: Any) -> None:
    im = world.images[0]
    f = tmp_path / f"{im['sample_token']}@{im['channel']}.txt"
    f.write_text(content)
    with pytest.raises(InputError, match=message) as exc:
        read_txt(tmp_path, world.dataset, "all")
    assert (exc.value.file, exc.value.record, exc.value.field) == (str(f), "line 2", field)


def test_txt_image_name_matching_no_camera(tmp_path: Path, world: Any) -> None:
    f = tmp_path / f"{world.samples[0]}@CAM_TOP.txt"
    f.write_text("0 1 2 3 4 0.5\n")
    with pytest.raises(InputError, match="matches no camera record") as exc:
        read_txt(tmp_path, world.dataset, "all")
    assert (exc.value.file, exc.value.record, exc.value.field) == (
        str(f), f.stem, "file name")
    f.unlink()
    lidar = tmp_path / f"{world.samples[0]}@LIDAR_TOP.txt"  # a sensor, but not a camera
    lidar.write_text("0 1 2 3 4 0.5\n")
    with pytest.raises(InputError, match="matches no camera record"):
        read_txt(tmp_path, world.dataset, "all")
    lidar.unlink()
    with pytest.raises(InputError, match="got none"):
        read_txt(tmp_path, world.dataset, "all")
