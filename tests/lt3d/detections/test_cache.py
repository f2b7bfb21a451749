from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from lt3d.detections.cache import DetectionCache, DetectorSpec, canonical_json
from lt3d.detections.tables import Detections2D, Detections3D
from lt3d.errors import InputError, SchemaError, UnknownName
from lt3d.io.parquet import read_table
from lt3d.io.schemas import SCHEMA_VERSION

SPEC = DetectorSpec("centerpoint", "1.0", {"score_threshold": 0.01, "nms": {"thr": 0.2}})


class Detector:
    """A fake detector: records the scenes it computes, can crash on one."""

    def __init__(self, world: Any, make: Callable[..., Any], crash_on: int | None = None) -> None:
        self.world = world
        self.all = make()
        self.calls: list[str] = []
        self.crash_on = crash_on

    def __call__(self, scene: str) -> Any:
        if self.crash_on is not None and self.world.scenes.index(scene) == self.crash_on:
            raise RuntimeError(f"detector crashed on {scene}")
        self.calls.append(scene)
        return self.all.subset(pc.equal(self.all.scene_token, scene).to_numpy(
            zero_copy_only=False))


def _bytes(entry_path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(entry_path)): p.read_bytes()
            for p in sorted(entry_path.glob("scene=*/part.parquet"))}


def test_miss_then_hit(tmp_path: Path, world: Any, make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path / "store")
    det = Detector(world, make_3d)
    entry = cache.run(SPEC, world.dataset, "all", det)
    assert entry.status == "computed" and det.calls == world.scenes
    assert entry.key == cache.key(SPEC, world.dataset, "all")
    assert entry.key.startswith("centerpoint-") and len(entry.key) == len("centerpoint-") + 16
    assert entry.path == tmp_path / "store" / "detections" / entry.key
    assert sorted(p.name for p in entry.path.iterdir()) == [".files.json", "_manifest.json"] + [
        f"scene={s}" for s in sorted(world.scenes)]
    m = json.loads((entry.path / "_manifest.json").read_text())
    assert m["status"] == "complete" and m["schema_version"] == SCHEMA_VERSION
    assert m["config_hash"] == SPEC.config_hash() and m["table"] == "detections_3d"
    assert m["inputs"]["detector"]["weights_sha256"] == "none"
    assert m["inputs"]["dataset_fingerprint"] == world.dataset.fingerprint
    assert [s["scene_token"] for s in m["scenes"]] == world.scenes
    assert [s["rows"] for s in m["scenes"]] == [6, 6, 6] and m["rows"] == 18
    assert m["run"] == {"status": "computed", "scenes_reused": 0, "scenes_computed": 3}
    # Hit: nothing computed.
    again = Detector(world, make_3d)
    hit = cache.run(SPEC, world.dataset, "all", again)
    assert hit.status == "cached" and again.calls == [] and hit.manifest == m
    # Reading back.
    assert [e.key for e in cache.entries()] == [entry.key]
    table = cache.open(entry.key)
    assert table.num_rows == 18
    back = cache.detections(entry.key[:15])  # a unique prefix resolves
    order = np.lexsort((det.all.detection_index, [world.samples.index(t) for t in
                                                  det.all.sample_token.to_pylist()]))
    assert isinstance(back, Detections3D) and back.equals(det.all.take(order))


def test_invalidation(tmp_path: Path, world: Any, make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path / "store")
    base = cache.run(SPEC, world.dataset, "all", Detector(world, make_3d)).key
    weights = tmp_path / "w.bin"
    weights.write_bytes(b"weights v1")
    variants = {
        "config": DetectorSpec("centerpoint", "1.0",
                               {"score_threshold": 0.05, "nms": {"thr": 0.2}}),
        "version": DetectorSpec("centerpoint", "1.1", SPEC.config),
        "weights": DetectorSpec("centerpoint", "1.0", SPEC.config, weights=weights),
        "taxonomy": DetectorSpec("centerpoint", "1.0", SPEC.config, taxonomy="nuscenes-detection"),
    }
    keys = {base}
    for what, spec in variants.items():
        det = Detector(world, make_3d)
        if what == "taxonomy":
            det.all = Detections3D.empty("nuscenes-detection")
        entry = cache.run(spec, world.dataset, "all", det)
        assert entry.status == "computed" and len(det.calls) == 3, what
        keys.add(entry.key)
    weights.write_bytes(b"weights v2")
    keys.add(cache.key(variants["weights"], world.dataset, "all"))
    keys.add(cache.key(SPEC, world.dataset, "one"))
    assert len(keys) == 7  # every change gives a new key
    # Key order in the config does not matter (canonical JSON).
    same = DetectorSpec("centerpoint", "1.0", {"nms": {"thr": 0.2}, "score_threshold": 0.01})
    assert cache.key(same, world.dataset, "all") == base
    assert canonical_json({"b": 1, "a": [1.5]}) == '{"a":[1.5],"b":1}'
    with pytest.raises(ValueError, match="JSON"):
        DetectorSpec("x", "1", {"a": float("nan")})
    with pytest.raises(ValueError, match="name"):
        DetectorSpec("../x", "1")


@pytest.mark.parametrize("crash_on", [1, 2])
def test_interrupted_run_resumes(tmp_path: Path, world: Any, make_3d: Callable[..., Any],
                                 crash_on: int) -> None:
    cache = DetectionCache(tmp_path / "store")
    with pytest.raises(RuntimeError, match="crashed"):
        cache.run(SPEC, world.dataset, "all", Detector(world, make_3d, crash_on=crash_on))
    key = cache.key(SPEC, world.dataset, "all")
    assert cache.entries() == [] and not cache.has(key)
    assert not (cache.root / key).exists()  # no visible partial entry
    with pytest.raises(UnknownName):
        cache.get(key)
    assert cache.partial_keys() == {key: crash_on}
    resumed = Detector(world, make_3d)
    entry = cache.run(SPEC, world.dataset, "all", resumed)
    assert resumed.calls == world.scenes[crash_on:]  # only the missing scenes
    assert entry.status == f"resumed ({crash_on} of 3 scenes reused)"
    assert cache.partial_keys() == {}
    # Same bytes as an uninterrupted run.
    clean = DetectionCache(tmp_path / "other").run(SPEC, world.dataset, "all",
                                                   Detector(world, make_3d))
    assert _bytes(entry.path) == _bytes(clean.path)
    strip = ("created_at", "run")
    assert {k: v for k, v in entry.manifest.items() if k not in strip} == {
        k: v for k, v in clean.manifest.items() if k not in strip}


def test_crash_between_manifest_and_rename(tmp_path: Path, world: Any,
                                           make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path)
    entry = cache.run(SPEC, world.dataset, "all", Detector(world, make_3d))
    entry.path.rename(cache.root / f"{entry.key}.partial")  # as if the rename never happened
    assert cache.entries() == []
    det = Detector(world, make_3d)
    again = cache.run(SPEC, world.dataset, "all", det)
    assert det.calls == [] and again.status == "resumed (3 of 3 scenes reused)"
    assert _bytes(again.path) == _bytes(DetectionCache(tmp_path / "x").run(
        SPEC, world.dataset, "all", Detector(world, make_3d)).path)


def test_unusable_staged_scene_is_recomputed(tmp_path: Path, world: Any,
                                             make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path / "store")
    with pytest.raises(RuntimeError):
        cache.run(SPEC, world.dataset, "all", Detector(world, make_3d, crash_on=2))
    key = cache.key(SPEC, world.dataset, "all")
    staged = cache.root / f"{key}.partial" / f"scene={world.scenes[0]}" / "part.parquet"
    staged.write_bytes(b"not parquet")
    det = Detector(world, make_3d)
    entry = cache.run(SPEC, world.dataset, "all", det)
    assert det.calls == [world.scenes[0], world.scenes[2]]
    assert entry.status == "resumed (1 of 3 scenes reused)"
    assert read_table(entry.path / f"scene={world.scenes[0]}" / "part.parquet",
                      "detections_3d").num_rows == 6


def test_compute_may_return_arrow_tables(tmp_path: Path, world: Any,
                                         make_3d: Callable[..., Any]) -> None:
    det = Detector(world, make_3d)
    a = DetectionCache(tmp_path / "a").run(SPEC, world.dataset, "all", det)
    b = DetectionCache(tmp_path / "b").run(SPEC, world.dataset, "all",
                                           lambda scene: det(scene).to_arrow())
    assert _bytes(a.path) == _bytes(b.path)
    bad = det.all.to_arrow().drop_columns(["logit"])
    with pytest.raises(SchemaError, match="logit"):
        DetectionCache(tmp_path / "c").run(SPEC, world.dataset, "all", lambda scene: bad)


def test_rows_are_stored_in_canonical_order(tmp_path: Path, world: Any,
                                            make_3d: Callable[..., Any]) -> None:
    det = Detector(world, make_3d)
    a = DetectionCache(tmp_path / "a").run(SPEC, world.dataset, "all", det)
    shuffled = Detector(world, make_3d)
    shuffled.all = shuffled.all.take(np.random.default_rng(1).permutation(len(shuffled.all)))
    b = DetectionCache(tmp_path / "b").run(SPEC, world.dataset, "all", shuffled)
    assert _bytes(a.path) == _bytes(b.path)


def test_empty_scenes_and_2d(tmp_path: Path, world: Any, make_2d: Callable[..., Any]) -> None:
    spec = DetectorSpec("dino", "1", {}, kind="2d", modality="camera")
    det = Detector(world, make_2d)
    det.all = det.all.subset(pc.equal(det.all.scene_token, world.scenes[0]).to_numpy(
        zero_copy_only=False))
    entry = DetectionCache(tmp_path).run(spec, world.dataset, "all", det)
    assert [s["rows"] for s in entry.scenes] == [24, 0, 0]
    back = DetectionCache(tmp_path).detections(entry.key)
    assert isinstance(back, Detections2D) and len(back) == 24
    with pytest.raises(ValueError, match="camera"):
        DetectorSpec("dino", "1", kind="2d", modality="lidar")


def _bad_3d(kind: str, world: Any, make_3d: Callable[..., Any]) -> Callable[[str], Any]:
    other = make_3d(samples=[s for s in world.samples if world.sample_scene[s] != world.scenes[0]])

    def compute(scene: str) -> Any:
        if kind == "type":
            return Detections2D.empty("nuscenes-lt3d")
        if kind == "taxonomy":
            return Detections3D.empty("nuscenes-detection")
        d = other.subset(pc.equal(other.scene_token, world.scenes[1]).to_numpy(
            zero_copy_only=False))
        if kind == "other-scene":  # detections of another scene's samples
            return d
        # scene_token claims this scene, but the samples are another scene's
        return Detections3D(**{**d.__dict__, "scene_token": pa.array([scene] * len(d))})

    return compute


@pytest.mark.parametrize(
    ("kind", "match"),
    [("type", "expected Detections3D"), ("taxonomy", "taxonomy 'nuscenes-lt3d'"),
     ("other-scene", "expected scene"), ("sample-of-other-scene", "one of another scene")],
)
def test_bad_detector_output_is_refused(kind: str, match: str, tmp_path: Path, world: Any,
                                        make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path)
    with pytest.raises(InputError, match=match) as exc:
        cache.run(SPEC, world.dataset, "all", _bad_3d(kind, world, make_3d))
    assert exc.value.file == "detector centerpoint 1.0"
    assert cache.entries() == []


def test_2d_image_must_match_the_dataset(tmp_path: Path, world: Any,
                                         make_2d: Callable[..., Any]) -> None:
    spec = DetectorSpec("dino", "1", {}, kind="2d", modality="camera")
    d = make_2d(images=[im for im in world.images
                        if world.sample_scene[im["sample_token"]] == world.scenes[0]][:2])
    wrong = Detections2D(**{**d.__dict__, "sample_data_token": d.sample_data_token[::-1]})
    with pytest.raises(InputError, match="sample_data token") as exc:
        DetectionCache(tmp_path).run(spec, world.dataset, "one", lambda scene: wrong)
    assert exc.value.field == "sample_data_token"


def test_remove_and_unknown_keys(tmp_path: Path, world: Any, make_3d: Callable[..., Any]) -> None:
    cache = DetectionCache(tmp_path)
    entry = cache.run(SPEC, world.dataset, "one", Detector(world, make_3d))
    other = cache.run(DetectorSpec("centerpoint", "2"), world.dataset, "one",
                      Detector(world, make_3d))
    with pytest.raises(UnknownName, match="several"):
        cache.get("centerpoint-")
    with pytest.raises(UnknownName, match="no detections"):
        cache.get("nope")
    assert cache.remove(entry.key) == entry.key
    assert [e.key for e in cache.entries()] == [other.key] and not entry.path.exists()
    with pytest.raises(UnknownName):
        cache.remove(entry.key)
    with pytest.raises(RuntimeError):
        cache.run(SPEC, world.dataset, "all", Detector(world, make_3d, crash_on=1))
    key = cache.key(SPEC, world.dataset, "all")
    assert cache.remove(key) == key and cache.partial_keys() == {}
    with pytest.raises(InputError, match="no scene in it"):
        cache.run(SPEC, world.dataset, "nope", Detector(world, make_3d))
