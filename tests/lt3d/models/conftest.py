from __future__ import annotations

from pathlib import Path

import pytest

TINY = """
name = "centerpoint-tiny"
taxonomy = "nuscenes-lt3d"
[input]
pc_range = [-25.6, -25.6, -5.0, 25.6, 25.6, 3.0]
voxel_size = 0.4
max_points_per_pillar = 8
max_pillars = 12000
[model]
pillar_channels = 16
backbone_channels = [16, 32]
neck_channels = 16
head = "{head}"
head_channels = 32
hierarchy_loss = {hierarchy}
groups = {groups}
[augment]
rotation_rad = 0.0
scale = [1.0, 1.0]
flip_x = false
flip_y = false
shuffle_points = false
[train]
epochs = {epochs}
batch_size = 2
lr = 0.01
pct_start = 0.3
"""
GROUPS = """[["car", "emergency_vehicle"], ["truck", "construction_vehicle"], ["bus", "trailer"],
["barrier"], ["motorcycle", "bicycle"], ["adult", "child", "police_officer",
"construction_worker", "stroller", "personal_mobility"], ["traffic_cone", "pushable_pullable",
"debris"]]"""


def tiny_config(tmp: Path, *, head: str = "grouping-free", hierarchy: bool = True,
                epochs: int = 2) -> Path:
    path = tmp / f"tiny-{head}-{hierarchy}-{epochs}.toml"
    path.write_text(TINY.format(head=head, hierarchy=str(hierarchy).lower(), epochs=epochs,
                                groups=GROUPS if head == "grouped" else "[]"))
    return path


@pytest.fixture(scope="session")
def lidar_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic world (2 scenes x 3 samples), ingested as dataset ``w``."""
    import torch

    from lt3d.io.ingest.nuscenes import ingest_nuscenes
    from lt3d.synth import generate

    torch.set_num_threads(1)
    tmp = tmp_path_factory.mktemp("lidar")
    summary = generate(tmp / "world", scenes=2, samples_per_scene=3, seed=5, val_scenes=1)
    ingest_nuscenes(tmp / "world", summary["version"], tmp / "store", name="w")
    return tmp / "store"
