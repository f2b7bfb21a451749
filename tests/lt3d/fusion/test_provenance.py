"""Fusion provenance stored beside each fused scene, score domains, and ``lt3d fuse`` parameters.

Issue 16 items 2 and 4: a fused entry stores, per scene, the provenance of every LiDAR detection
(``scene=<token>/provenance.parquet``, committed and recorded with the scene), fused boxes keep
their LiDAR ``detection_index``, the manifest records the score domain the method can give,
and ``lt3d fuse`` takes ``--set`` / ``--params`` / ``--calibration`` checked against the preset's
parameter schema.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from lt3d.cli import app as main_app
from lt3d.detections.cache import DetectionCache, DetectorSpec, SceneOutput, widest_domain
from lt3d.detections.lookup import split_scenes
from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.fusion.api import FusionResult, fuse
from lt3d.fusion.calibrate import calibrate
from lt3d.fusion.domain import fused_score_domain
from lt3d.fusion.late_fusion import bayes_fuse
from lt3d.fusion.params import (
    check_overrides,
    load_params_file,
    merge_overrides,
    parse_set,
    resolve_params,
)
from lt3d.fusion.provenance import OUTCOMES, PROVENANCE
from lt3d.fusion.run import run_fuse
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.integrity import verify
from lt3d.io.store import Store
from lt3d.synth import generate

SPLIT = "mini_val"
runner = CliRunner()


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("provenance_world")
    summary = generate(tmp / "world", scenes=10, samples_per_scene=2, seed=3)
    store = tmp / "store"
    ingest_nuscenes(tmp / "world", summary["version"], store, name="synth")
    keys = {name: run_detector(f"sim-{name}", "synth", SPLIT, store).key
            for name in ("lidar", "camera-2d", "camera-3d")}
    return {"store": store, **keys}


def _fused(world: dict[str, Any], method: str, **kw: Any) -> Any:
    camera = world["camera-3d" if method.startswith("mmf") else "camera-2d"]
    return run_fuse(method, "synth", SPLIT, world["lidar"], camera, world["store"], **kw)


@pytest.mark.parametrize("method", ["mmlf", "mmlf-reference", "mmf"])
def test_provenance_is_stored_with_each_scene(world: dict[str, Any], method: str) -> None:
    entry = _fused(world, method)
    cache = DetectionCache(world["store"])
    lidar = cache.open(world["lidar"])
    fused = cache.open(entry.key)
    prov = cache.open_side(entry.key, "provenance")
    assert prov is not None and prov.schema.equals(PROVENANCE, check_metadata=False)
    # one row per LiDAR detection, in the LiDAR entry's (canonical) order
    assert prov.num_rows == lidar.num_rows
    assert prov.column("sample_token").equals(lidar.column("sample_token"))
    assert prov.column("detection_index").equals(lidar.column("detection_index"))
    assert set(prov.column("outcome").to_pylist()) <= set(OUTCOMES)
    # the fused boxes are the non-suppressed rows, with their LiDAR detection_index
    kept = prov.filter(pc.field("outcome") != "suppressed")
    assert kept.num_rows == fused.num_rows
    assert fused.column("detection_index").equals(kept.column("detection_index"))
    assert fused.column("sample_token").equals(kept.column("sample_token"))
    by_key = {(t, i): r for t, i, r in zip(lidar.column("sample_token").to_pylist(),
                                             lidar.column("detection_index").to_pylist(),
                                             range(lidar.num_rows), strict=True)}
    rows = [by_key[(t, i)] for t, i in zip(fused.column("sample_token").to_pylist(),
                                           fused.column("detection_index").to_pylist(),
                                           strict=True)]
    for col in ("tx_m", "ty_m", "length_m"):  # the same LiDAR box
        assert fused.column(col).to_pylist() == lidar.column(col).take(rows).to_pylist()
    # files: one provenance file per scene, in the manifest and in the file record
    records = json.loads((entry.path / ".files.json").read_text())
    recorded = json.dumps(records)
    for scene in entry.scenes:
        side = scene["side"]["provenance"]
        assert (entry.path / side["file"]).is_file() and side["file"] in recorded
        assert side["file"] == f"scene={scene['scene_token']}/provenance.parquet"
    assert entry.manifest["side_tables"] == {"provenance": "fusion_provenance"}
    assert sum(s["side"]["provenance"]["rows"] for s in entry.scenes) == lidar.num_rows
    outcomes = set(prov.column("outcome").to_pylist())
    if method == "mmf":
        assert outcomes == {"passthrough", "suppressed"}
        near = kept.filter(pc.is_valid(pc.field("camera_detection_index")))
        assert near.num_rows and pc.max(near.column("center_dist_m")).as_py() < 8.0
    else:
        assert {"fused", "relabelled", "unmatched"} <= outcomes
        matched = prov.filter(pc.field("outcome") == "fused")
        assert pc.min(matched.column("iou")).as_py() > 0.5
        assert matched.column("sample_data_token").null_count == 0
        assert matched.column("channel").null_count == 0
    if method == "mmlf-reference":  # its LiDAR gate (score > 0.1) deletes detections
        gone = prov.filter(pc.field("outcome") == "suppressed")
        assert gone.num_rows > 0 and pc.max(gone.column("lidar_score")).as_py() <= 0.1


def test_a_damaged_provenance_file_is_recomputed(world: dict[str, Any], tmp_path: Path) -> None:
    store = tmp_path / "store"
    shutil.copytree(world["store"], store)
    local = {**world, "store": store}
    entry = _fused(local, "mmlf")
    path = entry.path / entry.scenes[0]["side"]["provenance"]["file"]
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    assert verify(entry.path)  # the file record covers the provenance file
    again = _fused(local, "mmlf")
    assert again.status == "computed" and path.read_bytes() == good


def test_a_staged_scene_without_its_side_table_is_computed_again(
    world: dict[str, Any], tmp_path: Path
) -> None:
    store = Store(tmp_path / "store")
    shutil.copytree(world["store"] / "datasets", store.root / "datasets")
    ds = store.open_dataset("synth")
    cache = DetectionCache(store)
    lidar = DetectionCache(world["store"]).open(world["lidar"])
    spec = DetectorSpec("side-test", "1", {"x": 1}, side_tables={"provenance":
                                                                 "fusion_provenance"})
    calls: list[str] = []
    fail_on: set[str] = set()

    def compute(scene: str) -> SceneOutput:
        calls.append(scene)
        if scene in fail_on:
            raise RuntimeError("stop")
        res = fuse("lidar-only", lidar.filter(pc.field("scene_token") == scene))
        return SceneOutput(res.detections, {"provenance": res.provenance})

    order = split_scenes(ds, SPLIT)
    assert len(order) >= 2
    fail_on.add(order[1])
    with pytest.raises(RuntimeError):
        cache.run(spec, ds, SPLIT, compute)
    key = cache.key(spec, ds, SPLIT)
    staged = cache.root / f"{key}.partial" / f"scene={order[0]}"
    assert (staged / "part.parquet").is_file() and (staged / "provenance.parquet").is_file()
    (staged / "provenance.parquet").unlink()  # as if killed between the two files
    fail_on.clear()
    calls.clear()
    entry = cache.run(spec, ds, SPLIT, compute)
    assert calls == order  # the first scene too: its side table was missing
    assert entry.status == "computed"
    assert "side_tables" in entry.manifest["inputs"]["detector"]  # part of the key


def test_side_tables_are_checked(world: dict[str, Any], tmp_path: Path) -> None:
    store = Store(tmp_path / "store")
    shutil.copytree(world["store"] / "datasets", store.root / "datasets")
    ds = store.open_dataset("synth")
    lidar = DetectionCache(world["store"]).open(world["lidar"])
    spec = DetectorSpec("side-check", "1", side_tables={"provenance": "fusion_provenance"})

    def run(make: Callable[[FusionResult], Any]) -> None:
        def compute(scene: str) -> Any:
            res = fuse("lidar-only", lidar.filter(pc.field("scene_token") == scene))
            return make(res)
        DetectionCache(store).run(spec, ds, SPLIT, compute)

    with pytest.raises(InputError, match="expected the side tables"):
        run(lambda r: SceneOutput(r.detections, {}))
    with pytest.raises(InputError, match="expected the side tables"):
        run(lambda r: r.detections)
    with pytest.raises(InputError, match="twice"):
        run(lambda r: SceneOutput(r.detections, {"provenance": pa.concat_tables(
            [r.provenance, r.provenance])}))
    with pytest.raises(ValueError, match="side_tables"):
        DetectorSpec("x", "1", side_tables={"part": "fusion_provenance"})
    with pytest.raises(ValueError, match="side_tables"):
        DetectorSpec("x", "1", side_tables={"provenance": "no_such_table"})


# -- score domains ---------------------------------------------------------------------------
def test_manifest_score_domains(world: dict[str, Any]) -> None:
    cache = DetectionCache(world["store"])
    for key in ("lidar", "camera-2d", "camera-3d"):
        assert cache.get(world[key]).manifest["score_domain"] == "[0, 1]"
    for method, domain in (("mmlf", "[0, 1]"), ("mmf", "[0, 1]"),
                           ("mmlf-reference", "[0, inf)")):
        entry = _fused(world, method)
        assert entry.manifest["score_domain"] == domain == entry.score_domain
        scores = cache.open(entry.key).column("score")
        assert pc.min(scores).as_py() >= 0
        if domain == "[0, 1]":
            assert pc.max(scores).as_py() <= 1


def test_reference_scores_leave_the_unit_interval(world: dict[str, Any]) -> None:
    """Why mmlf-reference is [0, inf): its linear factors above 1 give fused scores above 1."""
    entry = _fused(world, "mmlf-reference", params={"factor": {"car": 4.0, "adult": 4.0}})
    scores = DetectionCache(world["store"]).open(entry.key).column("score")
    assert pc.max(scores).as_py() > 1 and pc.min(scores).as_py() >= 0
    assert entry.score_domain == "[0, inf)"


def test_fused_score_domain_rules() -> None:
    assert [fused_score_domain(resolve_params(m)) for m in
            ("mmlf", "agreement-only", "mmlf-3d", "mmf", "mmf-av2", "lidar-only",
             "mmlf-reference")] == ["[0, 1]"] * 6 + ["[0, inf)"]
    ref = "mmlf-reference"
    # factors at most 1: [0, 1]
    unit = {"factor": {c: 1.0 for c in resolve_params(ref).factor}}
    assert fused_score_domain(resolve_params(ref, unit)) == "[0, 1]"
    # no LiDAR gate above the prior: the fused score can be negative
    assert fused_score_domain(resolve_params(ref, {"lidar_score_gate": "none"})) == "real"
    assert fused_score_domain(resolve_params(ref, {"lidar_score_threshold": 0.05})) == "real"
    # w above 1 scales unmatched scores above 1
    assert fused_score_domain(resolve_params("mmlf", {"w": 1.5})) == "[0, inf)"
    # the inputs' domains carry through
    assert fused_score_domain(resolve_params("mmf"), lidar="real") == "real"
    assert fused_score_domain(resolve_params(ref), camera="real") == "real"
    assert fused_score_domain(resolve_params("mmlf"), camera="real") == "[0, 1]"  # sigmoids
    assert widest_domain() == "[0, 1]" and widest_domain("[0, 1]", "real") == "real"


def test_the_linear_rule_bounds_hold() -> None:
    """The arithmetic behind the domains (lt3d.fusion.domain): a > 1 and b > p give s >= 0;
    b below p can give s < 0."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 4.1 * 1.0, 200_000)
    p = 0.1
    b = rng.uniform(np.nextafter(p, 1.0), 1.0, a.size)
    s = bayes_fuse(a, b, p)
    assert np.all(np.isfinite(s)) and s.min() >= 0 and s.max() > 1
    b_low = rng.uniform(0.0, p, a.size)
    assert (bayes_fuse(a, b_low, p) < 0).any()
    a_unit = rng.uniform(0.0, 1.0, a.size)
    s_unit = bayes_fuse(a_unit, rng.uniform(0.001, 1.0, a.size), p)
    assert s_unit.min() >= 0 and s_unit.max() <= 1


# -- parameters from the command line --------------------------------------------------------
def test_parse_set_and_params_file(tmp_path: Path) -> None:
    got = parse_set(["w=0.35", "factor.child=3", "factor.adult=0.5",
                     "disagreement=relabel_raw", 'tau_2d={"car": 2.0}', "w=0.3"])
    assert got == {"w": 0.3, "factor": {"child": 3, "adult": 0.5},
                   "disagreement": "relabel_raw", "tau_2d": {"car": 2.0}}
    f = tmp_path / "p.toml"
    f.write_text('w = 0.5\n[factor]\nchild = 2.0\ncar = 0.7\n')
    merged = merge_overrides(load_params_file(f), parse_set(["factor.child=3.0"]))
    assert merged == {"w": 0.5, "factor": {"child": 3.0, "car": 0.7}}
    p = check_overrides("mmlf-reference", merged)
    assert p.w == 0.5 and p.factor["child"] == 3.0 and p.factor["car"] == 0.7
    assert p.factor["bus"] == resolve_params("mmlf-reference").factor["bus"]  # merged by class


@pytest.mark.parametrize(("items", "field"), [
    (["bogus=1"], "bogus"),
    (["name=x"], "name"),
    (["method=mmf"], "method"),
    (["w=abc"], "w"),
    (["w=-1"], "w"),
    (["factor.unicorn=2"], "factor.unicorn"),
    (["prior.car=1.5"], "prior.car"),
    (["assignment_objective=best"], "assignment_objective"),
    (["w.car=1"], "w.car"),
    (["novalue"], None),
])
def test_bad_overrides_name_the_key(items: list[str], field: str | None) -> None:
    with pytest.raises(InputError) as info:
        check_overrides("mmlf", parse_set(items))
    assert info.value.field == field
    assert "--set" in str(info.value)


def test_bad_params_file(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("w = [\n")
    with pytest.raises(InputError, match="expected TOML"):
        load_params_file(f)
    with pytest.raises(InputError, match="cannot read"):
        load_params_file(tmp_path / "absent.toml")


def _cli_fuse(world: dict[str, Any], *extra: str, method: str = "mmlf-reference") -> Any:
    return runner.invoke(main_app, ["fuse", method, "--dataset", "synth", "--split", SPLIT,
                                    "--lidar", world["lidar"], "--camera", world["camera-2d"],
                                    "--store", str(world["store"]), *extra])


def test_cli_fuse_parameters(world: dict[str, Any], tmp_path: Path) -> None:
    key_out = tmp_path / "key"
    params = tmp_path / "p.toml"
    params.write_text("w = 0.25\n[factor]\nchild = 0.5\n")
    res = _cli_fuse(world, "--params", str(params), "--set", "factor.child=2.5",
                    "--key-out", str(key_out))
    assert res.exit_code == 0, res.output
    key = key_out.read_text().strip()
    manifest = DetectionCache(world["store"]).get(key).manifest
    got = manifest["inputs"]["detector"]["config"]["params"]
    assert got["w"] == 0.25 and got["factor"]["child"] == 2.5  # --set after --params
    assert got == resolve_params("mmlf-reference", {"w": 0.25, "factor": {"child": 2.5}}
                                 ).as_dict()
    assert key != _fused(world, "mmlf-reference").key
    assert "scores in [0, inf)" in res.output


@pytest.mark.parametrize(("extra", "message"), [
    (["--set", "bogus=1"], "field 'bogus'"),
    (["--set", "factor.unicorn=1"], "field 'factor.unicorn'"),
    (["--set", "iou_threshold=1.5"], "field 'iou_threshold'"),
    (["--calibration", "no-such-calibration"], "no calibration"),
])
def test_cli_fuse_refuses_bad_parameters(world: dict[str, Any], extra: list[str],
                                         message: str) -> None:
    before = sorted(p.name for p in (world["store"] / "detections").iterdir())
    res = _cli_fuse(world, *extra)
    assert res.exit_code == 2, res.output
    assert message in res.output
    assert sorted(p.name for p in (world["store"] / "detections").iterdir()) == before


def test_cli_fuse_bad_params_file_names_file_and_key(world: dict[str, Any],
                                                     tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('w = "high"\n')
    res = _cli_fuse(world, "--params", str(bad))
    assert res.exit_code == 2 and "bad.toml" in res.output and "field 'w'" in res.output


def test_cli_fuse_with_a_calibration(world: dict[str, Any]) -> None:
    grid = {"tau_2d": [0.5, 1.0], "prior": [0.1], "w": [0.4]}
    cal = calibrate("mmlf", "synth", SPLIT, world["lidar"], world["camera-2d"], world["store"],
                    grid=grid)
    res = _cli_fuse(world, "--calibration", cal.key, "--set", "w=0.3", method="mmlf")
    assert res.exit_code == 0, res.output
    key = res.output.split("key ")[1].split(",")[0]
    entry = DetectionCache(world["store"]).get(key)
    assert entry.manifest["notes"]["calibration"] == cal.key
    params = entry.manifest["inputs"]["detector"]["config"]["params"]
    assert params["w"] == 0.3
    for cls, tau in cal.params.get("tau_2d", {}).items():
        assert params["tau_2d"][cls] == tau
    # the same through the library
    same = _fused(world, "mmlf", calibration=cal.key, params={"w": 0.3})
    assert same.key == key


def test_show_summarises_the_provenance(world: dict[str, Any]) -> None:
    entry = _fused(world, "mmlf-reference")
    res = runner.invoke(main_app, ["detections", "show", entry.key, "--store",
                                   str(world["store"])])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    prov = DetectionCache(world["store"]).open_side(entry.key, "provenance")
    assert prov is not None
    want = {str(v["values"]): v["counts"] for v in
            pc.value_counts(prov.column("outcome")).to_pylist()}
    assert doc["provenance"]["outcomes"] == want
    assert doc["provenance"]["rows"] == prov.num_rows == sum(want.values())
    assert want["suppressed"] > 0 and doc["score_domain"] == "[0, inf)"
    assert doc["provenance"]["sources"]["unmatched_lidar"] <= want["unmatched"]
    # a detector entry has no provenance
    res = runner.invoke(main_app, ["detections", "show", world["lidar"], "--store",
                                   str(world["store"])])
    assert "provenance" not in json.loads(res.stdout)


def test_provenance_parquet_matches_fuse(world: dict[str, Any]) -> None:
    """The stored rows are what ``fuse`` returns (provenance and suppressed) for the scene."""
    entry = _fused(world, "mmlf-reference")
    scene = entry.scenes[0]
    stored = pq.read_table(entry.path / scene["side"]["provenance"]["file"])
    st = Store(world["store"])
    cache = DetectionCache(st)
    lid = cache.open(world["lidar"]).filter(pc.field("scene_token") == scene["scene_token"])
    cam = cache.open(world["camera-2d"]).filter(pc.field("scene_token") == scene["scene_token"])
    sens = st.open_dataset("synth").read("sensors").filter(pc.field("modality") == "camera")
    res = fuse("mmlf-reference", lid, cam, None, sens)
    both = pa.concat_tables([res.provenance, res.suppressed])
    order = np.lexsort((both.column("detection_index").to_numpy(),
                        pc.index_in(both.column("sample_token"),
                                    value_set=lid.column("sample_token").unique()).to_numpy()))
    assert stored.cast(PROVENANCE).equals(both.take(pa.array(order)).cast(PROVENANCE))
