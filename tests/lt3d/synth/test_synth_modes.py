"""The two modes of the synthetic world: full (tables and sensor files) and metadata-only.

Same seed, same bytes in both modes; the metadata-only tables are byte-equal to the full
world's (``num_lidar_pts`` and the visibility levels still come from the LiDAR cast and the
camera id buffers); no sensor file is written. Then the CLI (``lt3d synth --metadata-only``),
the config override (``lt3d benchmark --metadata-only``) and a small metadata-only benchmark run
end to end, its report's gallery saying there are no images.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.config import SynthSource, dump_toml, load_config, metadata_only_config, parse_config
from lt3d.errors import InputError
from lt3d.synth import generate
from lt3d.synth.generate import _load_splits, choose_scenes, plan_scenes

from .conftest import TINY, World

runner = CliRunner()
SENSOR_SUFFIXES = (".pcd.bin", ".jpg")


def _digest(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _tables(digest: dict[str, str]) -> dict[str, str]:
    """The v1.0 tables and maps of a world's digest (what both modes share)."""
    return {k: v for k, v in digest.items() if k.startswith(("v1.0-", "maps/"))}


@pytest.fixture(scope="module")
def meta_world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    root = tmp_path_factory.mktemp("synth_meta")
    return root, generate(root, **TINY, metadata_only=True)


def test_same_seed_same_bytes_in_both_modes(
    tmp_path: Path, tiny_world: World, meta_world: tuple[Path, dict[str, object]]
) -> None:
    full = _digest(tiny_world.root)
    generate(tmp_path / "full", **TINY)
    assert _digest(tmp_path / "full") == full
    meta_root, _ = meta_world
    generate(tmp_path / "meta", **TINY, metadata_only=True)
    assert _digest(tmp_path / "meta") == _digest(meta_root)


def test_metadata_only_tables_equal_the_full_worlds(
    tiny_world: World, meta_world: tuple[Path, dict[str, object]]
) -> None:
    full, meta = _digest(tiny_world.root), _digest(meta_world[0])
    tables = _tables(full)
    assert len([k for k in tables if k.endswith(".json")]) == 13
    assert _tables(meta) == tables
    # The counts are the cast's and the renders', not defaults: points and every level occur.
    ann = tiny_world.tables["sample_annotation"]
    assert any(a["num_lidar_pts"] > 0 for a in ann)
    assert len({a["visibility_token"] for a in ann}) > 1


def test_metadata_only_writes_no_sensor_files(
    tiny_world: World, meta_world: tuple[Path, dict[str, object]]
) -> None:
    root, summary = meta_world
    files = _digest(root)
    assert not [k for k in files if k.endswith(SENSOR_SUFFIXES)]
    assert not (root / "samples").exists() and not (root / "sweeps").exists()
    assert set(files) == set(_tables(files)) | {"lt3d_synth.json"}
    # ... while the full world has every sensor file its sample_data names.
    sd = tiny_world.tables["sample_data"]
    assert all((tiny_world.root / r["filename"]).is_file() for r in sd)
    params = summary["parameters"]
    assert isinstance(params, dict) and params["metadata_only"] is True
    assert tiny_world.summary["parameters"]["metadata_only"] is False
    counts = summary["counts"]
    assert isinstance(counts, dict)
    assert counts["tables"] == tiny_world.summary["counts"]["tables"]
    assert counts["files"] == len([k for k in files if k.startswith("maps/")])  # maps only


def test_cli_synth_metadata_only(tmp_path: Path, meta_world: tuple[Path, dict[str, object]]
                                 ) -> None:
    out = tmp_path / "world"
    args = ["synth", str(out), "--scenes", str(TINY["scenes"]), "--samples-per-scene",
            str(TINY["samples_per_scene"]), "--seed", str(TINY["seed"]), "--metadata-only"]
    res = runner.invoke(app, [*args, "--workers", "2"])
    assert res.exit_code == 0, res.output
    assert "metadata only: no sensor files" in res.output
    assert _digest(out) == _digest(meta_world[0])  # two processes: the same bytes
    res = runner.invoke(app, ["synth", str(tmp_path / "bad"), "--scenes", "3",
                              "--val-scenes", "3"])
    assert res.exit_code == 2 and "val_scenes" in res.output


def test_val_scenes_picks_the_split_sizes() -> None:
    splits = _load_splits()
    version, chosen = choose_scenes(np.random.default_rng([0, 0]), 180, splits, 150)
    assert version == "v1.0-trainval"
    val = [n for n, s in chosen if s == "val"]
    assert len(val) == 150 and sorted(val) == sorted(splits["val"])
    assert len([n for n, s in chosen if s == "train"]) == 30
    assert len({n for n, _ in chosen}) == 180
    for bad in (151, 180, 0):
        with pytest.raises(ValueError, match="val_scenes"):
            choose_scenes(np.random.default_rng(0), 180, splits, bad)


def test_shipped_synth_val_is_nuscenes_val_sized() -> None:
    cfg = load_config("synth-val")
    src = cfg.dataset.source
    assert isinstance(src, SynthSource)
    assert src.val_scenes == 150 and src.samples_per_scene == 40 and src.scenes == 180
    assert (cfg.splits.calibrate, cfg.splits.evaluate) == ("train", "val")
    assert not src.metadata_only
    # 44 objects per scene (the default 32): about nuScenes' ~34 annotations per key frame
    assert src.instances_per_scene == 44
    _, jobs = plan_scenes(Path("unused"), scenes=180, samples_per_scene=40, val_scenes=150,
                          instances_per_scene=44)
    _, default = plan_scenes(Path("unused"), scenes=180, samples_per_scene=40, val_scenes=150)
    placed = [sum(n for n, _ in j.placements.values()) for j in jobs]
    assert sum(placed) > 1.3 * sum(sum(n for n, _ in j.placements.values()) for j in default)
    with pytest.raises(ValueError, match="instances_per_scene"):
        plan_scenes(Path("unused"), instances_per_scene=0)


def test_metadata_only_override_parses_and_changes_the_keys() -> None:
    from lt3d.pipeline.benchmark import plan
    from lt3d.pipeline.stages import _hash, _ingest_inputs

    for name in ("synth", "synth-val"):
        cfg = load_config(name)
        meta, notes = metadata_only_config(cfg)
        assert "metadata_only" not in cfg.canonical_json()  # old configs keep their hash
        assert isinstance(meta.dataset.source, SynthSource) and meta.dataset.source.metadata_only
        assert '"metadata_only":true' in meta.canonical_json()
        assert meta.config_hash() != cfg.config_hash()
        keys = [_hash(_ingest_inputs(plan(c)[0].params)) for c in (cfg, meta)]
        assert keys[0] != keys[1]
        # the ablation reads the LiDAR points: left out, with a note
        assert cfg.report.ablation and not meta.report.ablation and "ablation" in notes[0]
        assert parse_config(dump_toml(meta), "round trip") == meta


def test_metadata_only_refuses_what_needs_sensor_files() -> None:
    cfg = load_config("synth")
    with pytest.raises(InputError, match="mmlf-3d"):
        metadata_only_config(cfg.with_changes({"fusion.methods": ["lidar-only", "mmlf-3d"],
                                               "fusion.calibrate": []}))
    with pytest.raises(InputError, match="hog-people"):
        metadata_only_config(cfg.with_changes({"detectors.camera_2d.name": "hog-people"}))
    nusc = cfg.with_changes({"dataset.source": {"kind": "nuscenes", "dataroot": "/nowhere"}})
    with pytest.raises(InputError, match="synthetic source"):
        metadata_only_config(nusc)


def test_benchmark_metadata_only_on_a_nuscenes_config_exits_2(tmp_path: Path) -> None:
    config = tmp_path / "nusc.toml"
    config.write_text(
        'name = "n"\n[dataset]\nname = "n"\n'
        'source = { kind = "nuscenes", dataroot = "/nowhere", version = "v1.0-mini" }\n'
        '[detectors]\nlidar = { name = "sim-lidar" }\n[fusion]\nmethods = ["lidar-only"]\n'
        'calibrate = []\n')
    res = runner.invoke(app, ["benchmark", str(config), "--store", str(tmp_path / "store"),
                              "--no-prefect", "--metadata-only"])
    assert res.exit_code == 2, res.output
    assert "synthetic source" in res.output


def test_has_images_of_a_dataset_without_a_synth_summary(tmp_path: Path) -> None:
    from lt3d.reports.sensors import has_images

    sensors = pa.table({"file_path": ["samples/CAM_FRONT/a.jpg", "samples/LIDAR_TOP/a.bin"],
                        "camera_intrinsic": [[1.0] * 9, None]})
    assert not has_images(tmp_path, sensors)  # a metadata-only download
    (tmp_path / "samples" / "CAM_FRONT").mkdir(parents=True)
    (tmp_path / "samples" / "CAM_FRONT" / "a.jpg").write_bytes(b"\xff\xd8")
    assert has_images(tmp_path, lambda: sensors)


def test_small_metadata_only_benchmark_end_to_end(tmp_path: Path) -> None:
    config = tmp_path / "tiny.toml"
    config.write_text(
        'name = "tinymeta"\n[dataset]\nname = "tinymeta"\n'
        'source = { kind = "synth", scenes = 4, samples_per_scene = 2, seed = 3 }\n'
        '[splits]\ncalibrate = "mini_train"\nevaluate = "mini_val"\n'
        '[detectors]\nlidar = { name = "sim-lidar" }\ncamera_2d = { name = "sim-camera-2d" }\n'
        'camera_3d = { name = "sim-camera-3d" }\n'
        '[fusion]\nmethods = ["lidar-only", "mmf", "mmlf"]\ncalibrate = ["mmlf"]\n'
        '[evaluation]\npresets = ["lt3d"]\nbreakdowns = ["distance"]\n'
        '[report]\nchecks = false\n')
    store = tmp_path / "store"
    args = ["benchmark", str(config), "--store", str(store), "--no-prefect"]
    res = runner.invoke(app, [*args, "--metadata-only"])
    assert res.exit_code == 0, res.output
    assert "report: " in res.output
    sources = [p for p in (store / "sources").iterdir() if p.is_dir()]
    assert len(sources) == 1
    summary = json.loads((sources[0] / "lt3d_synth.json").read_text())
    assert summary["parameters"]["metadata_only"] is True
    assert not [p for p in sources[0].rglob("*") if p.name.endswith(SENSOR_SUFFIXES)]
    from lt3d.io.store import Store

    ds = Store(store).open_dataset("tinymeta")
    assert Path(ds.dataroot) == sources[0].resolve()
    assert ds.read("sensors").num_rows > 0  # the rows are there, the files are not
    reports = list((store / "reports").glob("report-*/report.md"))
    assert len(reports) == 1
    assert "no images in a metadata-only dataset" in reports[0].read_text().lower()
    res = runner.invoke(app, ["check", "--store", str(store), "--deep"])
    assert res.exit_code == 0, res.output
    # The full world after it: its own source, the dataset ingested from it, its own report.
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    ds = Store(store).open_dataset("tinymeta")
    assert (ds.dataroot / "samples").is_dir()
    assert len(list((store / "reports").glob("report-*/report.md"))) == 2
