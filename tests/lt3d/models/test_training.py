from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.models import centerpoint as cp
from lt3d.models.config import TrainConfig, config_from_dict, load_config
from lt3d.models.train_lidar import read_split, train_lidar

from .conftest import tiny_config


def _frames(world: Path, cfg_path: Path) -> list:
    cfg = load_config(cfg_path, cp.CenterPointConfig)
    return read_split(Store(world).open_dataset("w"), "mini_train", cfg)[:2]


def test_same_seed_same_bytes_and_loss_decreases(lidar_world: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(tmp_path, epochs=4)
    frames = _frames(lidar_world, cfg)
    a = train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "a", store=lidar_world,
                    frames=frames, progress=False, seed=3)
    b = train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "b", store=lidar_world,
                    frames=frames, progress=False, seed=3)
    assert (tmp_path / "a/model.safetensors").read_bytes() == (
        tmp_path / "b/model.safetensors").read_bytes()
    assert a.weights_sha256 == b.weights_sha256
    c = train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "c", store=lidar_world,
                    frames=frames, progress=False, seed=4)
    assert c.weights_sha256 != a.weights_sha256
    import json
    hist = json.loads((tmp_path / "a/last/state.json").read_text())["history"]
    assert hist[-1]["loss"] < hist[0]["loss"]


def test_resume_gives_the_uninterrupted_bytes(lidar_world: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(tmp_path, epochs=3)
    frames = _frames(lidar_world, cfg)
    full = train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "full",
                       store=lidar_world, frames=frames, progress=False)
    real = cp.collate
    calls = {"n": 0}

    def dying(*args: object, **kw: object) -> cp.Batch:
        calls["n"] += 1
        if calls["n"] == 3:  # in the third epoch (one batch per epoch)
            raise KeyboardInterrupt
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(cp, "collate", dying)
    with pytest.raises(KeyboardInterrupt):
        train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "r", store=lidar_world,
                    frames=frames, progress=False)
    monkeypatch.setattr(cp, "collate", real)
    resumed = train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "r",
                          store=lidar_world, frames=frames, progress=False, resume=True)
    assert resumed.weights_sha256 == full.weights_sha256
    with pytest.raises(InputError, match="seed"):
        train_lidar(cfg, dataset="w", split="mini_train", out=tmp_path / "r", store=lidar_world,
                    frames=frames, progress=False, resume=True, seed=9)


@pytest.mark.parametrize(("data", "field"), [
    ({"lr": -1.0}, "lr"), ({"epochs": 1.5}, "epochs"), ({"betas": [0.9]}, "betas"),
    ({"nope": 1}, "nope"), ({"grad_clip_norm": "x"}, "grad_clip_norm"),
])
def test_config_errors_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(InputError, match=field) as exc:
        config_from_dict(TrainConfig, data, file="x.toml")
    assert exc.value.field == field and exc.value.file == "x.toml"


def test_shipped_configs_load() -> None:
    for name, head, hier in [("centerpoint-lt3d", "grouping-free", True),
                             ("centerpoint-grouping-free", "grouping-free", False),
                             ("centerpoint-grouped", "grouped", False),
                             ("centerpoint-grouped-hierarchy", "grouped", True)]:
        cfg = load_config(name, cp.CenterPointConfig)
        assert (cfg.model.head, cfg.model.hierarchy_loss) == (head, hier)
        cp.heatmaps(cfg)


def test_cli_train_lidar(lidar_world: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from lt3d.cli import app
    from lt3d.models.checkpoint import read_card

    torch.set_num_threads(1)
    cfg = tiny_config(tmp_path, epochs=1)
    out = tmp_path / "out"
    args = ["train", "lidar", str(cfg), "--dataset", "w", "--split", "mini_train", "--out",
            str(out), "--store", str(lidar_world), "--seed", "2", "--threads", "1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    card = read_card(out)
    assert card.seed == 2 and card.dataset["split"] == "mini_train" and card.epochs == 1
    assert card.command == (f"lt3d train lidar {cfg} --dataset w --split mini_train --seed 2 "
                            f"--threads 1 --out {out} --store {lidar_world}")
    bad = tmp_path / "bad.toml"
    bad.write_text(cfg.read_text().replace("lr = 0.01", "lr = -0.01"))
    res = CliRunner().invoke(app, [*args[:2], str(bad), *args[3:]])
    assert res.exit_code == 2 and "train.lr" in res.output
