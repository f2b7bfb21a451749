from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lt3d.errors import InputError
from lt3d.io.store import Store
from lt3d.models import centerpoint as cp
from lt3d.models.centerpoint_io import load_model
from lt3d.models.config import load_config
from lt3d.models.evaluate import simple_map
from lt3d.models.lidar_data import load_frames, split_samples
from lt3d.models.nms import bev_corners, nms_within_class, rotated_iou_pairs
from lt3d.models.train_lidar import read_split, train_lidar
from lt3d.taxonomy import load_taxonomy

from .conftest import tiny_config

CLASSES = load_taxonomy("nuscenes-lt3d").classes


def test_rotated_iou_exact() -> None:
    one = np.array([0.0])
    sq = bev_corners(one, one, one + 2, one + 2, one)
    shifted = bev_corners(one + 1, one, one + 2, one + 2, one)
    turned = bev_corners(one, one, one + 2, one + 2, one + np.pi / 4)
    assert rotated_iou_pairs(sq, shifted)[0] == pytest.approx(1 / 3)
    octagon = 8 * (np.sqrt(2) - 1)
    assert rotated_iou_pairs(sq, turned)[0] == pytest.approx(octagon / (8 - octagon))


def test_nms_is_within_class() -> None:
    x = np.array([0.0, 0.1, 0.0])
    c = bev_corners(x, np.zeros(3), np.full(3, 4.0), np.full(3, 2.0), np.zeros(3))
    keep = nms_within_class(c, np.array([0.9, 0.8, 0.7]), np.array([0, 0, 1]), 0.2)
    assert keep.tolist() == [True, False, True]  # the other class's box survives


@pytest.mark.parametrize(("head", "hierarchy", "n_heat", "n_heads"),
                         [("grouping-free", True, 22, 1), ("grouping-free", False, 18, 1),
                          ("grouped", False, 18, 7), ("grouped", True, 22, 8)])
def test_heads_and_heatmaps(tmp_path: Path, head: str, hierarchy: bool, n_heat: int,
                            n_heads: int) -> None:
    cfg = load_config(tiny_config(tmp_path, head=head, hierarchy=hierarchy), cp.CenterPointConfig)
    hm = cp.heatmaps(cfg)
    assert len(hm.names) == n_heat and len(hm.heads) == n_heads
    if hierarchy:
        assert hm.names[18:] == ("vehicle", "pedestrian", "movable", "object")
    torch.manual_seed(0)
    model = cp.build(cfg)
    pts = np.array([[1.0, 2.0, 0.5, 10.0, 0.0]], dtype=np.float32)
    b = cp.collate([(pts, np.zeros((0, 9)), np.zeros(0, np.int64))], cfg, hm, with_targets=False)
    heat, boxes = model(b.pillars, b.mask, b.index, 1)
    assert heat.shape == (1, n_heat, *cfg.out_grid)
    assert boxes.shape[1] == (7 if head == "grouped" else 1)


def test_overfits_a_handful_of_samples(lidar_world: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg_path = tiny_config(tmp_path, epochs=60)
    cfg = load_config(cfg_path, cp.CenterPointConfig)
    frames = read_split(Store(lidar_world).open_dataset("w"), "mini_train", cfg)[:2]
    card = train_lidar(cfg_path, dataset="w", split="mini_train", out=tmp_path / "ck",
                       store=lidar_world, frames=frames, progress=False)
    assert card.final_losses["loss"] < 1.0
    dec = cp.predict(load_model(tmp_path / "ck"), frames)
    res = simple_map(dec, frames, CLASSES, pc_range=cfg.input.pc_range)
    assert res["mAP"] > 0.9, res


def test_empty_point_cloud_names_the_sample(lidar_world: Path, tmp_path: Path) -> None:
    ds = Store(lidar_world).open_dataset("w")
    samples = split_samples(ds, "mini_train").slice(0, 1)
    token = samples.column("sample_token")[0].as_py()
    sensors = ds.read("sensors")
    row = next(r for r in sensors.to_pylist() if r["sample_token"] == token
               and r["channel"] == "LIDAR_TOP")
    path = ds.dataroot / row["file_path"]
    saved = path.read_bytes()
    try:
        path.write_bytes(b"")
        with pytest.raises(InputError, match=token) as exc:
            load_frames(ds, samples, taxonomy_classes=CLASSES)
        assert "empty point cloud" in str(exc.value)
    finally:
        path.write_bytes(saved)


def test_unknown_split_and_bad_groups(lidar_world: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no sample in split"):
        split_samples(Store(lidar_world).open_dataset("w"), "nope")
    text = tiny_config(tmp_path, head="grouped").read_text().replace('["barrier"], ', "")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(InputError, match=r"model\.groups"):
        cp.heatmaps(load_config(bad, cp.CenterPointConfig))


def _pose_cols(prefix: str, t: tuple[float, float, float], yaw: float) -> dict[str, float]:
    return {f"{prefix}_tx_m": t[0], f"{prefix}_ty_m": t[1], f"{prefix}_tz_m": t[2],
            f"{prefix}_qw": float(np.cos(yaw / 2)), f"{prefix}_qx": 0.0, f"{prefix}_qy": 0.0,
            f"{prefix}_qz": float(np.sin(yaw / 2))}


def test_sweeps_are_moved_into_the_key_frame(tmp_path: Path) -> None:
    import pyarrow as pa

    from lt3d.models.lidar_data import frames_from_rows

    # one static world point at global (15, 0, 0); the key-frame ego is at (10, 0, 0), yaw 0,
    # the earlier sweep's ego at (8, 0, 0) turned by 90 degrees
    def cloud(name: str, xyz: tuple[float, float, float]) -> str:
        np.array([[*xyz, 7.0, 0.0]], dtype="<f4").tofile(tmp_path / name)
        return name

    rows = [
        {"sample_token": "s1", "is_key_frame": True, "timestamp_us": 1_000_000,
         "file_path": cloud("key.bin", (5.0, 0.0, 0.0)), **_pose_cols("ego", (10, 0, 0), 0.0),
         **_pose_cols("sensor", (0, 0, 0), 0.0), "scene_token": "sc"},
        {"sample_token": "s1", "is_key_frame": False, "timestamp_us": 500_000,
         "file_path": cloud("sweep.bin", (-1.0, -7.0, 0.0)), **_pose_cols("ego", (8, 0, 0),
                                                                           np.pi / 2),
         **_pose_cols("sensor", (1, 0, 0), 0.0), "scene_token": "sc"},
    ]
    table = pa.Table.from_pylist(rows)
    samples = pa.table({"sample_token": ["s1"], "scene_token": ["sc"]})
    (one,) = frames_from_rows(tmp_path, table, samples, sweeps=1)
    (two,) = frames_from_rows(tmp_path, table, samples, sweeps=2)
    assert one.points.shape == (1, 5)
    np.testing.assert_allclose(two.points[:, :3], [[5, 0, 0], [5, 0, 0]], atol=1e-5)
    np.testing.assert_allclose(two.points[:, 4], [0.0, 0.5])  # dt, seconds before the key
    cfg = cp.CenterPointConfig(name="x", input=cp.InputConfig(sweeps=2))
    assert cfg.box_dims == 10  # velocity is regressed when sweeps are aggregated
