"""The compiled projection loops: the same bits as numpy, and no valid pair dropped."""

from __future__ import annotations

import numpy as np
import pytest

from lt3d.geometry.boxes import _KERNEL_MIN, Boxes3D, _corners_numpy, box_corners
from lt3d.geometry.camera import (
    CameraBatch,
    _kernel_agrees,
    candidate_pairs,
    project_box_pairs,
)
from lt3d.geometry.se3 import quat_to_rotmat


def _scene(seed: int, n: int = 3000, ncam: int = 5) -> tuple[CameraBatch, Boxes3D]:
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, ncam)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.zeros((ncam, 3, 3))
    r[:, 0, 0], r[:, 0, 1] = sy, -cy
    r[:, 1, 2] = -1.0
    r[:, 2, 0], r[:, 2, 1] = cy, sy
    t = rng.normal(0.0, 50.0, (ncam, 3))
    k = np.tile(np.eye(3), (ncam, 1, 1))
    k[:, 0, 0] = rng.uniform(300.0, 1500.0, ncam)
    k[:, 1, 1] = k[:, 0, 0] * rng.uniform(0.9, 1.1, ncam)
    k[:, 0, 1] = rng.normal(0.0, 2.0, ncam)  # some skew
    k[:, 0, 2], k[:, 1, 2] = 640.0, 360.0
    batch = CameraBatch(k, r, t, np.full(ncam, 1280), np.full(ncam, 720))
    eye = -np.einsum("nji,nj->ni", r, t)
    centre = eye[rng.integers(0, ncam, n)] + rng.normal(0.0, 15.0, (n, 3))
    size = rng.uniform(0.2, 12.0, (n, 3))
    q = rng.normal(size=(n, 4))
    return batch, Boxes3D(centre, size, q)


@pytest.mark.parametrize(("rule", "truncate", "hull"), [
    ("clip", False, False), ("reference", True, False), ("reference", False, False),
    ("clip", False, True), ("clip", True, False),
])
def test_project_box_pairs_equals_project_pairs(rule: str, truncate: bool, hull: bool) -> None:
    assert _kernel_agrees()
    batch, boxes = _scene(1)
    corners = boxes.corners()
    rng = np.random.default_rng(2)
    box = rng.integers(0, len(boxes), 8000)
    cam = rng.integers(0, len(batch), 8000)
    kw = {"rule": rule, "truncate": truncate, "hull": hull, "near_m": 0.3, "min_depth_m": 0.5}
    want = batch.project_pairs(corners[box], cam, **kw)  # type: ignore[arg-type]
    got = project_box_pairs(batch, corners, box, cam, **kw)  # type: ignore[arg-type]
    assert want.valid.any() and not want.valid.all()
    assert np.array_equal(want.valid, got.valid)
    assert np.array_equal(want.xyxy, got.xyxy, equal_nan=True)
    with pytest.raises(ValueError, match="box_index"):
        project_box_pairs(batch, corners, np.array([len(boxes)]), np.array([0]))


@pytest.mark.parametrize("rule", ["clip", "reference"])
def test_candidate_pairs_keep_every_valid_pair(rule: str) -> None:
    batch, boxes = _scene(3)
    n, ncam = len(boxes), len(batch)
    radius = 0.5 * np.sqrt(np.sum(boxes.size_lwh_m**2, axis=1))
    start = np.zeros(n, dtype=np.int64)
    count = np.full(n, ncam, dtype=np.int64)
    cb, cc = candidate_pairs(batch, boxes.center_m, radius, start, count, rule=rule)  # type: ignore[arg-type]
    assert cb.size < n * ncam  # some pairs are dropped
    all_b = np.repeat(np.arange(n), ncam)
    all_c = np.tile(np.arange(ncam), n)
    for hull in (False, True):
        proj = batch.project_pairs(boxes.corners()[all_b], all_c, rule=rule, hull=hull)  # type: ignore[arg-type]
        valid = set(zip(all_b[proj.valid].tolist(), all_c[proj.valid].tolist(), strict=True))
        kept = set(zip(cb.tolist(), cc.tolist(), strict=True))
        assert valid <= kept
    # Runs of cameras: box i with cameras start[i] .. start[i] + count[i] - 1, in order.
    cb, cc = candidate_pairs(batch, boxes.center_m[:4], radius[:4], np.array([0, 1, 2, 3]),
                             np.array([0, 2, 1, 2]), rule=rule)  # type: ignore[arg-type]
    assert all(b in (1, 2, 3) for b in cb.tolist())
    assert np.all(np.diff(cb) >= 0)


def test_box_corners_compiled_equals_numpy() -> None:
    rng = np.random.default_rng(4)
    n = _KERNEL_MIN * 8 + 3
    c = rng.normal(0.0, 2000.0, (n, 3))
    s = rng.uniform(0.0, 20.0, (n, 3))
    q = rng.normal(size=(n, 4))
    want = _corners_numpy(quat_to_rotmat(q), s, c)
    assert np.array_equal(box_corners(c, s, q), want)
    assert np.array_equal(box_corners(c[:5], s[:5], q[:5]), want[:5])
