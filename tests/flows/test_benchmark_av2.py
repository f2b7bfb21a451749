"""``lt3d benchmark synth-av2``: the benchmark on the AV2-format synthetic world (in-process)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow.compute as pc
import pytest

from lt3d.config import BenchmarkConfig, load_config
from lt3d.detections.cache import DetectionCache
from lt3d.errors import InputError
from lt3d.fusion.calibrate import load_calibration
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import BenchmarkRun, plan, run_steps
from lt3d.pipeline.registry import flatten_av2_summary
from lt3d.pipeline.stages import headline
from lt3d.synth.av2 import RING_CAMERAS
from lt3d.taxonomy import load_taxonomy

AV2_CLASSES = set(load_taxonomy("av2-lt3d").classes)
SQL = Path(__file__).resolve().parents[2] / "sql" / "reports"
SMALL = {"dataset.source.scenes": 2, "dataset.source.val_scenes": 1,
         "dataset.source.samples_per_scene": 3}


def small_config() -> BenchmarkConfig:
    return load_config("synth-av2").with_changes(SMALL)


@pytest.fixture(scope="module")
def fused(tmp_path_factory: pytest.TempPathFactory) -> tuple[Store, BenchmarkRun]:
    """The small synth-av2 benchmark run up to its fusion stage (one train, one val log)."""
    store = Store(tmp_path_factory.mktemp("av2_bench") / "store")
    run = BenchmarkRun.start(small_config(), store)
    run_steps(run, [s for s in run.steps()
                    if s.stage in ("ingest", "detect", "calibrate", "fuse")])
    return store, run


def test_ingest_detect_fuse_on_av2(fused: tuple[Store, BenchmarkRun]) -> None:
    store, run = fused
    ds = store.open_dataset("synth-av2")
    assert ds.manifest["kind"] == "av2" and ds.manifest["splits"] == ["train", "val"]
    scenes = ds.read("scenes")
    assert scenes.num_rows == 2 and ds.read("samples").num_rows == 6  # a train and a val log
    assert sorted(s[0] for s in scenes.column("splits").to_pylist()) == ["train", "val"]
    cache = DetectionCache(store)
    keys = {s: r.key for s, r in run.results.items() if r.stage in ("detect", "fuse")}
    assert set(keys) == {"detect:lidar:train", "detect:camera_2d:train", "detect:lidar:val",
                         "detect:camera_2d:val", "detect:camera_3d:val", "fuse:mmf-av2",
                         "fuse:mmlf-av2"}
    tables = {s: cache.open(k) for s, k in keys.items()}
    for slot, key in keys.items():
        assert cache.get(key).taxonomy == "av2-lt3d", slot
        names = set(tables[slot].column("class_name").to_pylist())
        assert names and names <= AV2_CLASSES, slot
    cam2d = tables["detect:camera_2d:val"]
    assert set(cam2d.column("channel").to_pylist()) <= set(RING_CAMERAS)
    # the LiDAR detector sees the AV2 classes of the GT, rare ones included
    gt = set(ds.read("annotations").column("class_nuscenes_lt3d").drop_null().to_pylist())
    lidar = set(tables["detect:lidar:val"].column("class_name").to_pylist())
    assert len(gt & lidar) >= 10
    # MMF-AV2 removes LiDAR boxes of its whitelisted classes only (and keeps the rest as is)
    from lt3d.fusion.params import resolve_params

    filtered = set(resolve_params("mmf-av2").mmf_classes)
    lid, mmf = tables["detect:lidar:val"], tables["fuse:mmf-av2"]
    for t, name in ((lid, "lidar"), (mmf, "mmf")):
        assert t.num_rows > 0, name
    keep = pc.invert(pc.is_in(lid.column("class_name"), pc.cast(list(filtered), "string")))
    other_lid = lid.filter(keep)
    other_mmf = mmf.filter(pc.invert(pc.is_in(mmf.column("class_name"),
                                              pc.cast(list(filtered), "string"))))
    assert other_mmf.num_rows == other_lid.num_rows
    assert sorted(other_mmf.column("score").to_pylist()) == sorted(
        other_lid.column("score").to_pylist())
    assert mmf.num_rows < lid.num_rows
    # MMLF-AV2 keeps every LiDAR box (unmatched ones at score * w)
    assert tables["fuse:mmlf-av2"].num_rows == lid.num_rows


def test_second_run_is_cached(fused: tuple[Store, BenchmarkRun]) -> None:
    store, _ = fused
    again = BenchmarkRun.start(small_config(), store)
    run_steps(again, [s for s in again.steps()
                      if s.stage in ("ingest", "detect", "calibrate", "fuse")])
    assert {r.status for r in again.results.values()} == {"cached"}


def test_av2_profiles_and_overrides(fused: tuple[Store, BenchmarkRun]) -> None:
    from lt3d.detectors.registry import get_detector
    from lt3d.detectors.sim import detector_params, taxonomy_of_dataset

    store, _ = fused
    ds = store.open_dataset("synth-av2")
    assert taxonomy_of_dataset(ds) == "av2-lt3d"
    reg = get_detector("sim-lidar")
    p, version = detector_params(reg, {"confusion": {"SCHOOL_BUS": ["BUS", 0.5]}}, "av2-lt3d")
    assert p["taxonomy"] == "av2-lt3d" and p["confusion"]["SCHOOL_BUS"] == ["BUS", 0.5]
    assert version == "1"
    with pytest.raises(InputError, match="a class of av2-lt3d"):
        detector_params(reg, {"confusion": {"SCHOOL_BUS": ["child", 0.5]}}, "av2-lt3d")
    with pytest.raises(InputError, match="unknown parameter"):
        detector_params(reg, {"taxonomy": "nuscenes-lt3d"}, "av2-lt3d")
    nus, _ = detector_params(reg, None, "nuscenes-lt3d")
    assert "taxonomy" not in nus and nus == reg.params()  # nuScenes: the profile as it was


def test_config_checks() -> None:
    cfg = small_config()
    assert "split" not in plan(load_config("synth"))[0].params
    # every split the config names is ingested into the one dataset; one split stays a name
    assert plan(cfg)[0].params["split"] == ["train", "val"]
    one = cfg.with_changes({"splits.calibrate": "val"})
    assert plan(one)[0].params["split"] == "val"
    assert plan(cfg.with_changes({"splits.train": "test"}))[0].params["split"] == [
        "train", "val", "test"]
    with pytest.raises(ValueError, match=r"splits\.evaluate: expected an AV2 split"):
        cfg.with_changes({"splits.evaluate": "mini_val"})
    with pytest.raises(ValueError, match=r"splits\.calibrate: expected an AV2 split"):
        cfg.with_changes({"splits.calibrate": "mini_train"})
    # MMLF-AV2 is calibrated (on av2's AP); the shipped config does it on the train logs
    assert cfg.fusion.calibrate == ("mmlf-av2",) and cfg.splits.calibrate == "train"
    cal = next(s for s in plan(cfg) if s.stage == "calibrate")
    assert cal.params["split"] == "train" and cal.needs["lidar"] == "detect:lidar:train"
    assert plan(cfg.with_changes({"fusion.calibrate": []}))[0].params["split"] == [
        "train", "val"]
    with pytest.raises(ValueError, match="not an AV2 preset"):
        cfg.with_changes({"evaluation.presets": ["lt3d"]})
    with pytest.raises(ValueError, match="av2-lt3d preset"):
        cfg.with_changes({"fusion.methods": ["lidar-only", "mmf"], "fusion.calibrate": []})
    with pytest.raises(ValueError, match=r"report\.ablation"):
        cfg.with_changes({"report.ablation": True})
    # the nuScenes configs keep their JSON (and so their hashes and ingest keys)
    assert "format" not in load_config("synth").dataset.source.model_dump(mode="json")
    assert cfg.dataset.source.model_dump(mode="json")["format"] == "av2"


def _av2_summary() -> dict[str, Any]:
    cats = {"REGULAR_VEHICLE": {"AP": 0.8, "ATE": 0.2, "ASE": 0.1, "AOE": 0.3, "CDS": 0.7},
            "DOG": {"AP": 0.1, "ATE": 2.0, "ASE": 1.0, "AOE": math.pi, "CDS": 0.0}}
    return {"categories": cats,
            "average": {"AP": 0.45, "ATE": 1.1, "ASE": 0.55, "AOE": 1.72, "CDS": 0.35},
            "hierarchy": {"LCA0": {"label_aps": {"REGULAR_VEHICLE": 0.7, "DOG": 0.1}},
                          "LCA1": {"label_aps": {"REGULAR_VEHICLE": 0.75, "DOG": 0.3}},
                          "LCA2": {"label_aps": {"REGULAR_VEHICLE": 0.8, "DOG": 0.5}}},
            "groups": {"Many": {"classes": ["REGULAR_VEHICLE"], "LCA0": 0.7},
                       "Few": {"classes": ["DOG"], "LCA0": 0.1}}}


def test_av2_summary_headline_and_registry_rows() -> None:
    s = _av2_summary()
    h = headline(s)
    assert h["All"] == 0.45 and h["CDS"] == 0.35 and "NDS" not in h
    assert h["Many"] == 0.7 and h["Few"] == 0.1 and h["Medium"] is None
    assert h["mAP_H LCA1"] == pytest.approx(0.525) and h["mAP_H LCA2"] == pytest.approx(0.65)
    rows = {(r[0], r[1], r[2], r[3]): r[5] for r in flatten_av2_summary(s)}
    assert rows[("ap_mean", "DOG", None, 0)] == 0.1  # av2's AP
    assert rows[("ap_h", "REGULAR_VEHICLE", None, 0)] == 0.7  # the hierarchy's LCA 0
    assert rows[("ap_mean", "DOG", None, 2)] == 0.5
    assert rows[("cds", None, None, 0)] == 0.35 and rows[("map", None, None, 0)] == 0.45
    assert rows[("map", None, None, 1)] == pytest.approx(0.525)
    assert rows[("group_map", None, "Few", 0)] == 0.1
    assert rows[("aoe", "DOG", None, 0)] == math.pi


def test_end_to_end_with_report_and_sql(fused: tuple[Store, BenchmarkRun]) -> None:
    """The whole benchmark: evaluations under av2-lt3d and av2, the report and the SQL views."""
    from lt3d.pipeline.benchmark import run_benchmark
    from lt3d.reports.duck import run_sql

    store, _ = fused
    run = run_benchmark(small_config(), store)
    assert {r.status for s, r in run.results.items() if s.startswith(("ingest", "detect"))} == {
        "cached"}
    table = run.table()
    assert [r["method"] for r in table] == ["lidar-only", "mmf-av2", "mmlf-av2"]
    for row in table:
        assert 0.0 < float(row["All"]) <= 1.0 and 0.0 < float(row["CDS"]) <= float(row["All"])
        assert "NDS" not in row  # an AV2 preset has CDS, no NDS
        # the groups come from the train log's counts: a world this small has only Few ones
        assert row["Few"] is not None and row["Many"] is None and row["Medium"] is None
    summary = json.loads((Path(run.results["evaluate:mmlf-av2:av2-lt3d"].ref["path"])
                          / "metrics_summary.json").read_text())
    assert summary["dataset"]["split"] == "val"
    assert summary["groups_source"].startswith("train-split GT box counts of dataset synth-av2")
    assert set(summary["group_of"].values()) == {"Few"} and len(summary["group_of"]) == 26
    assert summary["groups"]["Few"]["LCA0"] == pytest.approx(
        sum(summary["hierarchy"]["LCA0"]["label_aps"].values()) / 26)
    # MMLF-AV2 was calibrated on the train log with av2's AP, and fused on val with its params
    cal = load_calibration(run.results["calibrate:mmlf-av2"].key, store)
    assert cal.artifact["split"] == "train" and cal.artifact["eval_preset"]["name"] == "av2-lt3d"
    assert cal.after["All"] >= cal.before["All"]
    report = Path(run.results["report"].ref["html"])
    html = report.read_text()
    assert "CDS" in html and "WHEELED_RIDER" in html and "SIMULATED" in html
    md = report.with_name("report.md").read_text()
    assert ("| method | detections | All | Many | Medium | Few | mAP_H LCA1 | mAP_H LCA2 | CDS |"
            in md)
    assert "From eval_gt.parquet of lidar-only (GT kept by the av2-lt3d filters)" in md
    # the report shows the train-count groups: Few figures, the classes' group, n/a for the rest
    row = next(r for r in md.splitlines() if r.startswith("| mmlf-av2 | SIMULATED |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3:5] == ["n/a", "n/a"] and float(cells[5]) > 0
    assert "| REGULAR_VEHICLE | Few |" in md and "no class with GT in the evaluated split" in md
    # SQL: the evaluations carry av2's mean AP and CDS, ap_per_class names AV2 superclasses
    evals = run_sql(store, "select preset, mean_ap, nd_score, cds from evaluations "
                           "order by preset, mean_ap").to_pylist()
    assert {e["preset"] for e in evals} == {"av2", "av2-lt3d"} and len(evals) == 6
    assert all(e["nd_score"] is None and 0 < e["cds"] <= e["mean_ap"] for e in evals)
    rows = run_sql(store, SQL / "ap_per_class.sql", params={
        "run_id": run.run_id, "method": "mmlf-av2", "preset": "av2"}).to_pylist()
    by = {r["class_name"]: r for r in rows if r["lca"] == 0}
    assert set(by) == AV2_CLASSES
    car = by["REGULAR_VEHICLE"]
    assert car["superclass"] == "VEHICLE" and car["num_gt"] > 0
    assert car["ap_2_0m"] is not None and car["ap_mean"] > 0


def test_av2_source_ingests_a_real_split(tmp_path: Path) -> None:
    """``source = { kind = "av2" }``: the real fixture logs' val split, digested and cached."""
    from lt3d.pipeline.stages import run_step

    root = Path(__file__).resolve().parents[1] / "fixtures" / "av2"
    cfg = small_config().with_changes({"dataset.source": {"kind": "av2", "dataroot": str(root)},
                                       "splits.calibrate": "val"})
    step = plan(cfg)[0]
    store = Store(tmp_path / "store")
    first = run_step(step, {}, store)
    again = run_step(step, {}, store)
    assert (first.status, again.status) == ("computed", "cached") and first.key == again.key
    assert first.inputs["split"] == "val" and len(str(first.inputs["files"])) == 16
    ds = store.open_dataset("synth-av2")
    assert ds.manifest["kind"] == "av2"
    assert sorted(ds.read("scenes").column("scene_token").to_pylist()) == sorted(
        p.name for p in (root / "val").iterdir() if p.is_dir())
    one = cfg.with_changes({"dataset.source.logs": ["7fab2350-7eaf-3b7e-a39d-6937a4c1bede"]})
    assert run_step(plan(one)[0], {}, store).key != first.key  # the logs are part of the key
    empty = tmp_path / "no-split"
    (empty / "train").mkdir(parents=True)
    bad = cfg.with_changes({"dataset.source": {"kind": "av2", "dataroot": str(empty)}})
    with pytest.raises(InputError, match="AV2 split folder 'val'") as exc:
        run_step(plan(bad)[0], {}, store)
    assert exc.value.file == str(empty / "val") and exc.value.field == "dataset.source.dataroot"


def test_av2_source_ingests_the_train_and_val_splits(tmp_path: Path) -> None:
    """``calibrate = "train"``, ``evaluate = "val"``: both splits' logs in one dataset."""
    from lt3d.pipeline.stages import run_step

    fixtures = Path(__file__).resolve().parents[1] / "fixtures" / "av2" / "val"
    logs = sorted(p.name for p in fixtures.iterdir() if p.is_dir())
    root = tmp_path / "av2"
    for split, log_id in zip(("train", "val"), logs, strict=False):
        (root / split).mkdir(parents=True)
        (root / split / log_id).symlink_to(fixtures / log_id, target_is_directory=True)
    cfg = small_config().with_changes({"dataset.source": {"kind": "av2", "dataroot": str(root)}})
    store = Store(tmp_path / "store")
    res = run_step(plan(cfg)[0], {}, store)
    assert res.inputs["split"] == ["train", "val"]
    ds = store.open_dataset("synth-av2")
    splits = dict(zip(ds.read("scenes").column("scene_token").to_pylist(),
                      ds.read("scenes").column("splits").to_pylist(), strict=True))
    assert splits == {logs[0]: ["train"], logs[1]: ["val"]}
    val_only = run_step(plan(cfg.with_changes({"splits.calibrate": "val"}))[0], {}, store)
    assert val_only.inputs["split"] == "val" and val_only.key != res.key
    assert val_only.inputs["files"] != res.inputs["files"]  # the train log's files are digested
