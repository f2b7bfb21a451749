"""The benchmark config: validation, hashing, TOML round trip."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from lt3d.config import (
    BenchmarkConfig,
    NuScenesSource,
    dump_toml,
    load_config,
    parse_config,
    shipped_configs,
)
from lt3d.errors import InputError, UnknownName
from lt3d.io.store import Store
from lt3d.pipeline.benchmark import plan
from lt3d.pipeline.stages import Step, _ingest_inputs, ingest

from .world import SMALL_TOML, small_config


def test_shipped_default_is_the_synthetic_world() -> None:
    assert "synth" in shipped_configs()
    cfg = load_config("synth")
    assert cfg.dataset.source.kind == "synth"
    assert cfg.detectors.lidar.name == "sim-lidar"
    assert "mmlf" in cfg.fusion.methods and "lidar-only" in cfg.fusion.methods


@pytest.mark.parametrize("name", shipped_configs())
def test_round_trip_through_toml(name: str) -> None:
    cfg = load_config(name)
    again = parse_config(dump_toml(cfg), "round trip")
    assert again == cfg
    assert again.config_hash() == cfg.config_hash()


def test_hash_is_stable_and_sensitive() -> None:
    a, b = small_config(), small_config()
    assert a.config_hash() == b.config_hash()
    assert len(a.config_hash()) == 16
    c = small_config(**{"detectors.camera_2d.seed": 1})
    assert c.config_hash() != a.config_hash()
    # key order in the file does not matter
    shuffled = SMALL_TOML.replace('calibrate = "mini_train"\nevaluate = "mini_val"',
                                  'evaluate = "mini_val"\ncalibrate = "mini_train"')
    assert parse_config(shuffled, "x").config_hash() == a.config_hash()


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (("[fusion]", "[fusion]\nbogus = 1"), "fusion.bogus"),
        (('methods = ["lidar-only", "mmf", "mmlf"]', 'methods = ["lidar-only", "nope"]'), None),
        (('camera_3d = { name = "sim-camera-3d" }', ""), None),
        (('calibrate = ["mmlf"]', 'calibrate = ["mmf"]'), None),
        (('presets = ["lt3d"]', "presets = []"), None),
        (('name = "small"\n[dataset]', 'name = "bad/name"\n[dataset]'), "name"),
        (("scenes = 10", "scenes = 0"), "dataset.source.synth.scenes"),
        (("[splits]", "[splits"), None),
    ],
    ids=["unknown-key", "unknown-method", "mmf-without-camera-3d", "calibrate-non-late",
         "no-presets", "bad-name", "zero-scenes", "bad-toml"],
)
def test_bad_configs_name_the_field(edit: tuple[str, str], field: str | None) -> None:
    assert edit[0] in SMALL_TOML
    with pytest.raises(InputError) as info:
        parse_config(SMALL_TOML.replace(edit[0], edit[1], 1), "bad.toml")
    assert "bad.toml" in str(info.value)
    if field is not None:
        assert info.value.field == field


def test_missing_config(tmp_path: Path) -> None:
    with pytest.raises(UnknownName):
        load_config("no-such-config")
    with pytest.raises(InputError):
        load_config(tmp_path / "absent.toml")


# -- a nuScenes source's splits file; fusion params against the preset schema (issue 16) ----
FIXTURE_ROOT = Path(__file__).resolve().parents[2] / "fixtures" / "nuscenes_sample"

NUSC_TOML = SMALL_TOML.replace(
    'source = { kind = "synth", scenes = 10, samples_per_scene = 3, seed = 1 }',
    f'source = {{ kind = "nuscenes", dataroot = "{FIXTURE_ROOT.as_posix()}", '
    'version = "v1.0-mini" }')


def _nusc(splits: str | None = None) -> BenchmarkConfig:
    text = NUSC_TOML if splits is None else NUSC_TOML.replace(
        'version = "v1.0-mini" }', f'version = "v1.0-mini", splits = "{splits}" }}')
    return parse_config(text, "nusc.toml")


def test_nuscenes_source_takes_a_splits_file(tmp_path: Path) -> None:
    plain = _nusc()
    assert isinstance(plain.dataset.source, NuScenesSource)
    assert plain.dataset.source.splits is None
    # left out of the JSON (and the hash) when not given: older configs keep their hash
    assert "splits" not in json.loads(plain.canonical_json())["dataset"]["source"]
    assert "splits" not in plain.dataset.source.model_dump(mode="json")
    assert '"splits"' not in next(line for line in dump_toml(plain).splitlines()
                                  if line.startswith('"source"'))
    with_file = _nusc((tmp_path / "splits.json").as_posix())
    source = with_file.dataset.source
    assert isinstance(source, NuScenesSource)
    assert source.splits == (tmp_path / "splits.json").as_posix()
    assert with_file.config_hash() != plain.config_hash()
    again = parse_config(dump_toml(with_file), "round trip")
    assert again == with_file and again.config_hash() == with_file.config_hash()
    with pytest.raises(InputError) as info:
        parse_config(NUSC_TOML.replace('version = "v1.0-mini" }',
                                       'version = "v1.0-mini", splitz = "x" }'), "bad.toml")
    assert info.value.field == "dataset.source.nuscenes.splitz"


def _ingest_step(cfg: BenchmarkConfig) -> Step:
    return plan(cfg)[0]


def test_splits_file_digest_enters_the_ingest_key(tmp_path: Path) -> None:
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"splits": {"mine": ["scene-0061"]}}))
    plain = _ingest_inputs(_ingest_step(_nusc()).params)
    assert "splits" not in plain
    a = _ingest_inputs(_ingest_step(_nusc(splits.as_posix())).params)
    assert a["splits"] == hashlib.sha256(splits.read_bytes()).hexdigest()[:16]
    splits.write_text(json.dumps({"splits": {"yours": ["scene-0061"]}}))
    b = _ingest_inputs(_ingest_step(_nusc(splits.as_posix())).params)
    assert b["splits"] != a["splits"] and b["source"] == a["source"]  # same path, new content
    with pytest.raises(InputError) as info:
        _ingest_inputs(_ingest_step(_nusc((tmp_path / "absent.json").as_posix())).params)
    assert "absent.json" in str(info.value)


def test_ingest_stage_uses_the_splits_file(tmp_path: Path) -> None:
    splits = tmp_path / "splits.json"
    splits.write_text(json.dumps({"splits": {"mine": ["scene-0061"]}}))
    store = Store(tmp_path / "store")
    res = ingest(_ingest_step(_nusc(splits.as_posix())), {}, store)
    assert res.status == "computed"
    scenes = store.open_dataset(res.ref["dataset"]).read("scenes")
    assert scenes.column("splits").to_pylist() == [["mine"]]
    # the official lists put scene-0061 in mini_train
    other = Store(tmp_path / "store2")
    plain = ingest(_ingest_step(_nusc()), {}, other)
    assert "mini_train" in other.open_dataset(plain.ref["dataset"]).read(
        "scenes").column("splits").to_pylist()[0]
    assert plain.key != res.key


@pytest.mark.parametrize(("params", "key"), [
    ('{ bogus = 1 }', "bogus"),
    ('{ w = "high" }', "w"),
    ('{ name = "x" }', "name"),
    ('{ tau_2d = { unicorn = 1.0 } }', "tau_2d.unicorn"),
])
def test_fusion_params_are_checked_against_the_preset(params: str, key: str) -> None:
    text = SMALL_TOML.replace('calibrate = ["mmlf"]\n',
                              f'calibrate = ["mmlf"]\nparams = {{ mmlf = {params} }}\n')
    assert text != SMALL_TOML
    with pytest.raises(InputError) as info:
        parse_config(text, "bad.toml")
    assert f"fusion.params.mmlf: field '{key}'" in str(info.value)
    good = SMALL_TOML.replace('calibrate = ["mmlf"]\n',
                              'calibrate = ["mmlf"]\nparams = { mmlf = { w = 0.3 } }\n')
    assert parse_config(good, "good.toml").fusion_params("mmlf") == {"w": 0.3}
