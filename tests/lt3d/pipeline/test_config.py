"""The benchmark config: validation, hashing, TOML round trip."""

from __future__ import annotations

from pathlib import Path

import pytest

from lt3d.config import dump_toml, load_config, parse_config, shipped_configs
from lt3d.errors import InputError, UnknownName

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
