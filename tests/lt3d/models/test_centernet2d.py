"""centernet-2d: it learns (overfits a handful of synthetic images), trains deterministically,
runs as a registered detector from its checkpoint, and refuses bad checkpoints and configs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc
import pytest
import torch
from typer.testing import CliRunner

from lt3d.cli import app
from lt3d.detections.cache import DetectionCache
from lt3d.detectors.run import run_detector
from lt3d.errors import InputError
from lt3d.io.ingest.nuscenes import ingest_nuscenes
from lt3d.io.parquet import conform
from lt3d.io.store import Store
from lt3d.metrics.eval2d import evaluate_2d
from lt3d.models import centernet2d as cn
from lt3d.models.checkpoint import read_card, read_safetensors, save_checkpoint
from lt3d.synth import generate

torch.set_num_threads(1)

# A small input and no augmentation: the test asks whether the model can fit its training set.
OVERFIT = """name = "centernet-2d-overfit"
[input]
width = 160
height = 96
[augment]
flip = 0.0
brightness = 0.0
contrast = 0.0
saturation = 0.0
[data]
min_box_px = 3.0
[train]
epochs = {epochs}
batch_size = 6
lr = 1e-2
weight_decay = 0.0
pct_start = 0.2
checkpoint_every = 1000
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("cn2d")
    # two scenes of one sample: mini_train is one sample, its six camera images
    summary = generate(tmp / "world", scenes=2, samples_per_scene=1, seed=5)
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="w")
    return tmp / "store"


@pytest.fixture(scope="module")
def trained(world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("cn2d-train")
    cfg = tmp / "overfit.toml"
    cfg.write_text(OVERFIT.format(epochs=100))
    res = CliRunner().invoke(app, ["train", "camera-2d", str(cfg), "--dataset", "w", "--split",
                                   "mini_train", "--out", str(tmp / "ckpt"), "--store",
                                   str(world), "--seed", "0", "--threads", "1"])
    assert res.exit_code == 0, res.output
    return tmp / "ckpt"


def test_overfits_a_handful_of_images(world: Path, trained: Path) -> None:
    det, card = cn.load_detector(trained)
    samples = cn.load_samples(Store(world).open_dataset("w"), "mini_train", det.cfg)
    assert len(samples) == 6 and sum(len(s.cls) for s in samples) >= 30
    res = cn.evaluate_samples(det, samples, 18)
    # COCO AP at IoU 0.5 (lt3d.metrics.coco2d) on the boxes it trained on
    assert res.map50 > 0.9, (res.map50, res.map)
    history = json.loads((trained / "last" / "state.json").read_text())["history"]
    assert history[-1]["loss"] < 0.1 * history[0]["loss"]  # the loss decreases
    assert history[-1]["heatmap"] < history[0]["heatmap"]
    assert card.final_losses == history[-1] and card.dataset["split"] == "mini_train"
    assert card.command.startswith("lt3d train camera-2d")


def test_detector_from_checkpoint(world: Path, trained: Path, tmp_path: Path) -> None:
    entry = run_detector("centernet-2d", "w", "mini_train", world,
                         overrides={"weights": str(trained), "batch": 4, "threads": 1})
    table = DetectionCache(world).open(entry.key)
    conform(table, "detections_2d")
    # the registered detector gives the model's own detections on each image
    det, _ = cn.load_detector(trained)
    ds = Store(world).open_dataset("w")
    cams = ds.read("sensors").filter(pc.is_valid(ds.read("sensors").column("camera_intrinsic")))
    n = 0
    for r in cams.to_pylist():
        rows = table.filter(pc.equal(table.column("sample_data_token"), r["sample_data_token"]))
        if r["sample_token"] not in set(table.column("sample_token").to_pylist()):
            continue
        box, score, cls = det.detect([cv2.imread(str(ds.dataroot / r["file_path"]))])[0]
        box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, r["width_px"])
        box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, r["height_px"])
        keep = (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])
        order = np.argsort(-score[keep], kind="stable")
        # float32 convolutions differ in the last bits between a batch of 4 and of 1
        np.testing.assert_allclose(rows.column("score").to_numpy(), score[keep][order],
                                   atol=1e-5)
        got = np.column_stack([rows.column(c).to_numpy() for c in
                               ("x1_px", "y1_px", "x2_px", "y2_px")]).reshape(-1, 4)
        np.testing.assert_allclose(got, box[keep][order], atol=1e-3)  # pixels
        names = [cn.classes_of(det.cfg)[c] for c in cls[keep][order]]
        assert rows.column("class_name").to_pylist() == names
        n += 1
    assert n == 6
    # lt3d's 2D evaluator against every projected GT box of the split (tiny ones included)
    assert evaluate_2d(ds, "mini_train", table).map50 > 0.5
    # the same weights elsewhere: the same key; other weights: another key
    copy = tmp_path / "copy"
    shutil.copytree(trained, copy, ignore=shutil.ignore_patterns("last"))
    again = run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(copy)})
    assert again.key == entry.key and again.status != "computed"
    tensors = read_safetensors(trained / "model.safetensors")
    tensors = {k: (v + 0.01 if v.is_floating_point() else v) for k, v in tensors.items()}
    save_checkpoint(tmp_path / "other", tensors, read_card(trained))
    other = run_detector("centernet-2d", "w", "mini_train", world,
                         overrides={"weights": str(tmp_path / "other")})
    assert other.key != entry.key


def test_same_seed_same_bytes(world: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(OVERFIT.format(epochs=2).replace("width = 160", "width = 64")
                   .replace("height = 96", "height = 48").replace("flip = 0.0", "flip = 0.5")
                   .replace("brightness = 0.0", "brightness = 0.2"))
    outs = []
    for run in ("a", "b"):
        cn.train_camera_2d(cfg, "w", "mini_train", tmp_path / run, store=world, seed=3,
                           progress=False, threads=1)
        outs.append((tmp_path / run / "model.safetensors").read_bytes())
    assert outs[0] == outs[1]
    cn.train_camera_2d(cfg, "w", "mini_train", tmp_path / "c", store=world, seed=4,
                       progress=False, threads=1)
    assert (tmp_path / "c" / "model.safetensors").read_bytes() != outs[0]


def test_bad_checkpoints_and_configs(world: Path, trained: Path, tmp_path: Path) -> None:
    before = {e.key for e in DetectionCache(world).entries()}
    # a truncated weights file
    bad = tmp_path / "truncated"
    shutil.copytree(trained, bad, ignore=shutil.ignore_patterns("last"))
    data = (bad / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated") as e:
        run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(bad)})
    assert e.value.field == "weights"
    (bad / "model.safetensors").unlink()  # missing
    with pytest.raises(InputError, match="missing weights file") as e:
        run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(bad)})
    assert e.value.field == "weights"
    # a card whose classes are not the taxonomy's
    bad = tmp_path / "classes"
    shutil.copytree(trained, bad, ignore=shutil.ignore_patterns("last"))
    card = json.loads((bad / "card.json").read_text())
    card["classes"] = card["classes"][::-1]
    (bad / "card.json").write_text(json.dumps(card))
    with pytest.raises(InputError, match="classes") as e:
        run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(bad)})
    assert e.value.field == "classes"
    # a card whose config does not fit the tensors (other widths)
    bad = tmp_path / "config"
    shutil.copytree(trained, bad, ignore=shutil.ignore_patterns("last"))
    card = json.loads((bad / "card.json").read_text())
    card["config"]["model"]["head_channels"] = 16
    (bad / "card.json").write_text(json.dumps(card))
    with pytest.raises(InputError, match=r"expected torch\.float32") as e:
        run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(bad)})
    assert e.value.field == "weights" and e.value.record is not None
    # a pickle where safetensors is expected
    bad = tmp_path / "pickle"
    shutil.copytree(trained, bad, ignore=shutil.ignore_patterns("last"))
    torch.save({"w": torch.zeros(2)}, bad / "model.safetensors")
    with pytest.raises(InputError, match="pickle") as e:
        run_detector("centernet-2d", "w", "mini_train", world, overrides={"weights": str(bad)})
    assert {e.key for e in DetectionCache(world).entries()} == before
    # configs: sizes the network cannot take, unknown keys
    cfg = tmp_path / "c.toml"
    cfg.write_text('[input]\nwidth = 100\n')
    with pytest.raises(InputError, match="multiples of 16") as e:
        cn.load_centernet_config(cfg)
    assert e.value.field == "input.width"
    cfg.write_text('[model]\nwidths = [1]\n')
    with pytest.raises(InputError, match="unknown key") as e:
        cn.load_centernet_config(cfg)
    assert e.value.field == "model.widths"
    res = CliRunner().invoke(app, ["train", "camera-2d", str(cfg), "--dataset", "w", "--split",
                                   "mini_train", "--out", str(tmp_path / "o"), "--store",
                                   str(world)])
    assert res.exit_code == 2 and "model.widths" in res.output
    assert not (tmp_path / "o").exists()
    assert cn.load_centernet_config("centernet-2d").input.width == 320  # the shipped config
