from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.models import centerpoint as cp
from lt3d.models.centerpoint_io import load_model
from lt3d.models.checkpoint import read_card, save_checkpoint
from lt3d.models.config import load_config
from lt3d.models.train_lidar import read_split, train_lidar

from .conftest import tiny_config


@pytest.fixture(scope="module")
def ckpt(lidar_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("ck")
    cfg = tiny_config(tmp, epochs=2)
    frames = read_split(Store(lidar_world).open_dataset("w"), "mini_train",
                        load_config(cfg, cp.CenterPointConfig))[:2]
    train_lidar(cfg, dataset="w", split="mini_train", out=tmp / "ck", store=lidar_world,
                frames=frames, progress=False)
    return tmp / "ck"


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in ("model.safetensors", "card.json"):
        (dst / f).write_bytes((src / f).read_bytes())
    return dst


def test_round_trip_identical_detections(ckpt: Path, lidar_world: Path) -> None:
    model = load_model(ckpt)
    frames = read_split(Store(lidar_world).open_dataset("w"), "mini_val", model.cfg)
    a = cp.predict(model, frames)
    again = _copy(ckpt, ckpt.parent / "again")
    b = cp.predict(load_model(again), frames)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.boxes, y.boxes) and np.array_equal(x.scores, y.scores)
    card = read_card(ckpt)
    assert card.model == "centerpoint" and len(card.classes) == 18
    assert card.dataset["name"] == "w" and card.git_commit and card.final_losses


def test_bad_checkpoints(ckpt: Path, tmp_path: Path) -> None:
    # the card does not match the config
    d = _copy(ckpt, tmp_path / "cfg")
    with pytest.raises(InputError, match="config") as exc:
        load_model(d, config="centerpoint-lt3d")
    assert "card.json" in str(exc.value)
    # the card's taxonomy classes differ
    d = _copy(ckpt, tmp_path / "tax")
    body = json.loads((d / "card.json").read_text())
    body["classes"] = body["classes"][::-1]
    (d / "card.json").write_text(json.dumps(body))
    with pytest.raises(InputError, match="classes"):
        load_model(d)
    # missing weights
    d = _copy(ckpt, tmp_path / "missing")
    (d / "model.safetensors").unlink()
    with pytest.raises(InputError, match="missing weights") as exc:
        load_model(d)
    assert "model.safetensors" in str(exc.value)
    # truncated weights
    d = _copy(ckpt, tmp_path / "trunc")
    data = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(data[: len(data) - 100])
    with pytest.raises(InputError, match="truncated"):
        load_model(d)
    # a pickle where safetensors is expected (never unpickled)
    d = _copy(ckpt, tmp_path / "pickle")
    (d / "model.safetensors").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(InputError, match="pickle"):
        load_model(d)
    d = _copy(ckpt, tmp_path / "torchsave")
    torch.save({"w": torch.zeros(2)}, d / "model.safetensors")
    with pytest.raises(InputError, match="pickle"):
        load_model(d)
    # weights of another run under this card
    d = _copy(ckpt, tmp_path / "swap")
    tensors = {k: v + 1 for k, v in load_model(ckpt).state_dict().items()}
    from safetensors.torch import save_file
    save_file(tensors, str(d / "model.safetensors"))
    with pytest.raises(InputError, match=r"weights_sha256|do not belong"):
        load_model(d)


def test_new_weights_new_cache_key(ckpt: Path, lidar_world: Path, tmp_path: Path) -> None:
    a = run_detector("centerpoint-lt3d", "w", "mini_val", lidar_world,
                     overrides={"weights": str(ckpt), "threads": 1})
    assert a.status == "computed" and a.rows > 0
    again = run_detector("centerpoint-lt3d", "w", "mini_val", lidar_world,
                         overrides={"weights": str(ckpt), "threads": 1, "batch": 2})
    assert again.key == a.key and again.status != "computed"  # threads/batch not in the key
    other = _copy(ckpt, tmp_path / "other")
    model = load_model(ckpt)
    tensors = {k: v * 1.01 if v.is_floating_point() else v
               for k, v in model.state_dict().items()}
    save_checkpoint(other, tensors, read_card(ckpt))
    b = run_detector("centerpoint-lt3d", "w", "mini_val", lidar_world,
                     overrides={"weights": str(other), "threads": 1})
    assert b.key != a.key and b.status == "computed"


def test_shipped_checkpoint_validates() -> None:
    from lt3d.detectors.learned import shipped_weights
    from lt3d.models.config import config_dict

    model = load_model(shipped_weights(), config="centerpoint-lt3d")
    card = read_card(shipped_weights())
    assert card.config == config_dict(model.cfg) and card.dataset["name"] == "synth-seed1"
    assert card.command.startswith("lt3d train lidar centerpoint-lt3d")
