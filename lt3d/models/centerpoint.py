"""The LT3D CenterPoint: pillars -> BEV backbone + neck -> centre heatmaps with box regression.

* **Pillar encoder**: each point is decorated with its offset from its pillar's mean and centre
  (PointPillars), a shared linear layer + LayerNorm + ReLU, max over the pillar's points, and the
  pillar features are scattered onto the BEV grid.
* **Backbone + neck**: two stride-2 conv blocks (GroupNorm: batch-size independent, the same in
  training and inference), the second upsampled and concatenated with the first: output
  stride 2 of the pillar grid.
* **Head** (``model.head``): ``grouping-free`` (LT3D): one shared conv head and one linear
  (1x1) classifier per class, one box regression; ``grouped`` (the baseline): one head per class
  group of ``model.groups`` (seven for the 18 classes), each with its own classifiers and box
  regression. Box regression per cell: BEV offset (2), z, log(l, w, h), sin / cos yaw, and the
  velocity (2) when sweeps are aggregated.
* **Hierarchy loss** (``model.hierarchy_loss``): 22 = 18 fine + 3 superclass + ``object``
  heatmaps (spec §2); every GT box is drawn on its fine, its superclass and the ``object``
  heatmap. The coarse heatmaps train the trunk; decoding reports the 18 fine classes only. In
  the grouped variant the 4 coarse heatmaps are an extra head.
* **Loss**: per-heatmap sigmoid focal loss on Gaussian targets (CenterNet's penalty-reduced form,
  the reference's GaussianFocalLoss) + ``loss.box_weight`` (0.25) x L1 on the box terms.
* **Decoding**: 3x3 peaks of the fine heatmaps, the top ``pre_max_size`` above
  ``score_threshold``, within-class rotated BEV NMS (:mod:`lt3d.models.nms`), the top
  ``post_max_size`` (spec §4c).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from lt3d.models.config import TrainConfig
from lt3d.models.lidar_data import Frame
from lt3d.models.nms import bev_corners, nms_within_class
from lt3d.taxonomy import load_taxonomy
from lt3d.typing import NDArrayF32, NDArrayF64, NDArrayI64

MODEL = "centerpoint"
POINT_FEATURES = 10  # x y z intensity dt + (x y z) - pillar mean + (x y) - pillar centre


@dataclass(frozen=True)
class InputConfig:
    """``[input]``: the grid and the points."""

    pc_range: tuple[float, ...] = field(default=(-51.2, -51.2, -5.0, 51.2, 51.2, 3.0),
                                        metadata={"len": 6})
    voxel_size: float = field(default=0.4, metadata={"gt": 0.0})
    max_points_per_pillar: int = field(default=20, metadata={"ge": 1})
    max_pillars: int = field(default=30000, metadata={"ge": 1})
    sweeps: int = field(default=1, metadata={"ge": 1})


@dataclass(frozen=True)
class ModelConfig:
    """``[model]``: channels and the head."""

    pillar_channels: int = field(default=32, metadata={"ge": 1})
    backbone_channels: tuple[int, ...] = field(default=(32, 64), metadata={"len": 2, "ge": 1})
    neck_channels: int = field(default=32, metadata={"ge": 1})
    head: str = field(default="grouping-free", metadata={"choices": ("grouped",
                                                                      "grouping-free")})
    head_channels: int = field(default=64, metadata={"ge": 1})
    hierarchy_loss: bool = True
    groups: tuple[tuple[str, ...], ...] = ()


@dataclass(frozen=True)
class LossConfig:
    """``[loss]``: focal and box terms."""

    box_weight: float = field(default=0.25, metadata={"ge": 0.0})
    focal_alpha: float = field(default=2.0, metadata={"gt": 0.0})
    focal_beta: float = field(default=4.0, metadata={"gt": 0.0})
    min_radius: int = field(default=2, metadata={"ge": 0})
    gaussian_overlap: float = field(default=0.1, metadata={"gt": 0.0, "lt": 1.0})


@dataclass(frozen=True)
class DecodeConfig:
    """``[decode]``: the reference post-processing (spec §4c)."""

    score_threshold: float = field(default=0.01, metadata={"ge": 0.0, "lt": 1.0})
    nms_iou: float = field(default=0.2, metadata={"gt": 0.0, "le": 1.0})
    pre_max_size: int = field(default=1000, metadata={"ge": 1})
    post_max_size: int = field(default=500, metadata={"ge": 1})


@dataclass(frozen=True)
class AugmentConfig:
    """``[augment]``: global rotation / scale / flips and point shuffle (training only)."""

    rotation_rad: float = field(default=0.3927, metadata={"ge": 0.0})
    scale: tuple[float, ...] = field(default=(0.95, 1.05), metadata={"len": 2, "gt": 0.0})
    flip_x: bool = True
    flip_y: bool = True
    shuffle_points: bool = True


@dataclass(frozen=True)
class CenterPointConfig:
    """A CenterPoint config (``lt3d/models/data/centerpoint-*.toml``)."""

    name: str
    taxonomy: str = "nuscenes-lt3d"
    input: InputConfig = field(default_factory=InputConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def grid(self) -> tuple[int, int]:
        """Pillar grid (ny, nx)."""
        r, v = self.input.pc_range, self.input.voxel_size
        return round((r[4] - r[1]) / v), round((r[3] - r[0]) / v)

    @property
    def out_grid(self) -> tuple[int, int]:
        """Head grid (stride 2 of the pillar grid)."""
        ny, nx = self.grid
        return ny // 2, nx // 2

    @property
    def box_dims(self) -> int:
        """Box regression channels: offset 2, z, log lwh 3, sin/cos 2 (+ velocity 2)."""
        return 8 + (2 if self.input.sweeps > 1 else 0)


@dataclass(frozen=True)
class Heatmaps:
    """The heatmap layout of a config.

    Attributes:
        names: heatmap names: the fine classes, then (hierarchy) the superclasses and the root.
        fine: number of fine classes (the first ``fine`` heatmaps).
        parent: (fine,) heatmap index of each fine class's superclass (-1 without hierarchy).
        root: heatmap index of the root (``object``), -1 without hierarchy.
        heads: per head, the heatmap indices it predicts.
        box_head: (fine,) the head whose box regression a fine class uses.
    """

    names: tuple[str, ...]
    fine: int
    parent: NDArrayI64
    root: int
    heads: tuple[tuple[int, ...], ...]
    box_head: NDArrayI64


def heatmaps(cfg: CenterPointConfig) -> Heatmaps:
    """The heatmaps, heads and class groups of ``cfg`` (validated against the taxonomy).

    Raises:
        lt3d.errors.InputError: ``grouped`` groups that are not a partition of the classes.
    """
    from lt3d.errors import InputError

    tax = load_taxonomy(cfg.taxonomy)
    classes = tuple(tax.classes)
    names = list(classes)
    parent = np.full(len(classes), -1, dtype=np.int64)
    root = -1
    if cfg.model.hierarchy_loss:
        supers = list(dict.fromkeys(str(tax.parent(c)) for c in classes))
        names += supers
        parent = np.array([len(classes) + supers.index(str(tax.parent(c))) for c in classes])
        root_name = tax.parent(supers[0]) or "object"
        names.append(str(root_name))
        root = len(names) - 1
    coarse = tuple(range(len(classes), len(names)))
    if cfg.model.head == "grouping-free":
        heads: tuple[tuple[int, ...], ...] = (tuple(range(len(names))),)
        box_head = np.zeros(len(classes), dtype=np.int64)
    else:
        flat = [c for g in cfg.model.groups for c in g]
        if sorted(flat) != sorted(classes) or len(flat) != len(set(flat)):
            bad = sorted(set(flat) ^ set(classes)) or ["(a repeated class)"]
            raise InputError(f"expected the groups to partition the {len(classes)} classes of "
                             f"{cfg.taxonomy}, got a mismatch on {', '.join(bad[:4])}",
                             file=cfg.name, field="model.groups")
        heads = tuple(tuple(classes.index(c) for c in g) for g in cfg.model.groups)
        box_head = np.zeros(len(classes), dtype=np.int64)
        for h, g in enumerate(heads):
            box_head[list(g)] = h
        if coarse:
            heads = (*heads, coarse)
    return Heatmaps(tuple(names), len(classes), parent, root, heads, box_head)


# ---------------------------------------------------------------- data: pillars and targets


@dataclass
class Batch:
    """A batch of frames as tensors.

    Attributes:
        pillars: (P, M, 10) decorated points of every pillar of the batch.
        mask: (P, M) which point slots are real.
        index: (P,) flat BEV cell of each pillar, ``b * ny * nx + cell``.
        size: frames in the batch.
        heat: (B, K, H, W) heatmap targets (None at inference).
        box_target: (B, T, D) box targets of the GT centres.
        box_index: (B, T) flat head-grid cell of each target.
        box_head: (B, T) the head whose regression each target trains.
        box_mask: (B, T) which target slots are real.
    """

    pillars: torch.Tensor
    mask: torch.Tensor
    index: torch.Tensor
    size: int
    heat: torch.Tensor | None = None
    box_target: torch.Tensor | None = None
    box_index: torch.Tensor | None = None
    box_head: torch.Tensor | None = None
    box_mask: torch.Tensor | None = None


def pillarize(points: NDArrayF32, cfg: CenterPointConfig) -> tuple[NDArrayF32, NDArrayF32,
                                                                    NDArrayI64]:
    """Group points into pillars: (P, M, 10) features, (P, M) mask, (P,) cell index."""
    r, v = cfg.input.pc_range, cfg.input.voxel_size
    ny, nx = cfg.grid
    m = cfg.input.max_points_per_pillar
    ix = np.floor((points[:, 0] - r[0]) / v).astype(np.int64)
    iy = np.floor((points[:, 1] - r[1]) / v).astype(np.int64)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny) & (points[:, 2] >= r[2]) & (
        points[:, 2] < r[5])
    pts, ix, iy = points[ok], ix[ok], iy[ok]
    cell = iy * nx + ix
    order = np.argsort(cell, kind="stable")
    pts, cell, ix, iy = pts[order], cell[order], ix[order], iy[order]
    uniq, start, counts = np.unique(cell, return_index=True, return_counts=True)
    uniq, start, counts = (uniq[: cfg.input.max_pillars], start[: cfg.input.max_pillars],
                           counts[: cfg.input.max_pillars])
    p = len(uniq)
    pid = np.repeat(np.arange(p), counts)
    n_used = int(counts.sum())
    pts, ix, iy = pts[:n_used], ix[:n_used], iy[:n_used]
    rank = np.arange(n_used) - np.repeat(start, counts)
    keep = rank < m
    used = np.minimum(counts, m).astype(np.float64)
    mean = np.zeros((p, 3))
    for d in range(3):
        mean[:, d] = np.bincount(pid[keep], weights=pts[keep, d], minlength=p) / np.maximum(
            used, 1)
    feats = np.zeros((n_used, POINT_FEATURES), dtype=np.float32)
    feats[:, :5] = pts[:, :5]
    feats[:, 5:8] = pts[:, :3] - mean[pid]
    feats[:, 8] = pts[:, 0] - (ix * v + r[0] + v / 2)
    feats[:, 9] = pts[:, 1] - (iy * v + r[1] + v / 2)
    dense = np.zeros((p, m, POINT_FEATURES), dtype=np.float32)
    mask = np.zeros((p, m), dtype=np.float32)
    dense[pid[keep], rank[keep]] = feats[keep]
    mask[pid[keep], rank[keep]] = 1.0
    return dense, mask, uniq.astype(np.int64)


def gaussian_radius(length: NDArrayF64, width: NDArrayF64, overlap: float) -> NDArrayF64:
    """CornerNet's Gaussian radius (in cells) for boxes of ``length x width`` cells."""
    h, w = length, width
    b1 = h + w
    c1 = w * h * (1 - overlap) / (1 + overlap)
    r1 = (b1 + np.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - overlap) * w * h
    r2 = (b2 + np.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * overlap
    b3 = -2 * overlap * (h + w)
    c3 = (overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def targets(frame_boxes: NDArrayF64, labels: NDArrayI64, cfg: CenterPointConfig, hm: Heatmaps
            ) -> tuple[NDArrayF32, NDArrayF32, NDArrayI64, NDArrayI64]:
    """Heatmaps (K, H, W), box targets (G, D), their cells (G,) and heads (G,) of one frame."""
    r, v = cfg.input.pc_range, cfg.input.voxel_size * 2
    oh, ow = cfg.out_grid
    k = len(hm.names)
    heat = np.zeros((k, oh * ow), dtype=np.float32)
    fx = (frame_boxes[:, 0] - r[0]) / v
    fy = (frame_boxes[:, 1] - r[1]) / v
    cx, cy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    inside = (cx >= 0) & (cx < ow) & (cy >= 0) & (cy < oh)
    b, lab, fx, fy, cx, cy = frame_boxes[inside], labels[inside], fx[inside], fy[inside], \
        cx[inside], cy[inside]
    g = len(b)
    rad = np.maximum(cfg.loss.min_radius, np.floor(gaussian_radius(
        b[:, 3] / v, b[:, 4] / v, cfg.loss.gaussian_overlap))).astype(np.int64)
    rmax = int(rad.max()) if g else 0
    off = np.arange(-rmax, rmax + 1)
    gy, gx = np.meshgrid(off, off, indexing="ij")
    dx, dy = gx.ravel(), gy.ravel()
    sigma = (2 * rad + 1) / 6.0
    val = np.exp(-(dx[None] ** 2 + dy[None] ** 2) / (2 * sigma[:, None] ** 2))
    px, py = cx[:, None] + dx[None], cy[:, None] + dy[None]
    ok = (np.abs(dx[None]) <= rad[:, None]) & (np.abs(dy[None]) <= rad[:, None]) & (
        px >= 0) & (px < ow) & (py >= 0) & (py < oh)
    cells = py * ow + px
    channels = [lab]
    if hm.root >= 0:
        channels += [hm.parent[lab], np.full(g, hm.root)]
    for ch in channels:
        rows = np.broadcast_to(ch[:, None], cells.shape)
        np.maximum.at(heat, (rows[ok], cells[ok]), val[ok].astype(np.float32))
    d = cfg.box_dims
    box = np.zeros((g, d), dtype=np.float32)
    box[:, 0], box[:, 1] = fx - cx, fy - cy
    box[:, 2] = b[:, 2]
    box[:, 3:6] = np.log(np.maximum(b[:, 3:6], 1e-3))
    box[:, 6], box[:, 7] = np.sin(b[:, 6]), np.cos(b[:, 6])
    if d > 8:
        box[:, 8:10] = b[:, 7:9]
    return heat.reshape(k, oh, ow), box, (cy * ow + cx).astype(np.int64), hm.box_head[lab]


def augment(frame: Frame, cfg: AugmentConfig, rng: np.random.Generator
            ) -> tuple[NDArrayF32, NDArrayF64]:
    """Global rotation, scale, flips and point shuffle of a frame (points, boxes)."""
    pts = frame.points.copy()
    boxes = frame.boxes.copy()
    if cfg.shuffle_points:
        pts = pts[rng.permutation(len(pts))]
    for flip, axis in ((cfg.flip_x, 1), (cfg.flip_y, 0)):  # flip_x mirrors y, flip_y mirrors x
        if flip and rng.random() < 0.5:
            pts[:, axis] = -pts[:, axis]
            boxes[:, axis] = -boxes[:, axis]
            boxes[:, 7 + axis] = -boxes[:, 7 + axis]
            boxes[:, 6] = -boxes[:, 6] if axis == 1 else math.pi - boxes[:, 6]
    a = rng.uniform(-cfg.rotation_rad, cfg.rotation_rad)
    c, s = math.cos(a), math.sin(a)
    rot = np.array([[c, -s], [s, c]])
    pts[:, :2] = (pts[:, :2].astype(np.float64) @ rot.T).astype(np.float32)
    boxes[:, :2] = boxes[:, :2] @ rot.T
    boxes[:, 7:9] = boxes[:, 7:9] @ rot.T
    boxes[:, 6] += a
    sc = rng.uniform(cfg.scale[0], cfg.scale[1])
    pts[:, :3] *= np.float32(sc)
    boxes[:, :6] *= sc
    boxes[:, 7:9] *= sc
    return pts, boxes


def collate(items: list[tuple[NDArrayF32, NDArrayF64, NDArrayI64]], cfg: CenterPointConfig,
            hm: Heatmaps, *, with_targets: bool) -> Batch:
    """Frames (points, boxes, labels) -> a :class:`Batch`."""
    ny, nx = cfg.grid
    pil, msk, idx = [], [], []
    heats, boxes, cells, heads = [], [], [], []
    for bi, (points, b, lab) in enumerate(items):
        p, m, i = pillarize(points, cfg)
        pil.append(p)
        msk.append(m)
        idx.append(i + bi * ny * nx)
        if with_targets:
            h, bx, c, hd = targets(b, lab, cfg, hm)
            heats.append(h)
            boxes.append(bx)
            cells.append(c)
            heads.append(hd)
    batch = Batch(torch.from_numpy(np.concatenate(pil)), torch.from_numpy(np.concatenate(msk)),
                  torch.from_numpy(np.concatenate(idx)), len(items))
    if with_targets:
        t = max(1, max(len(c) for c in cells))
        d = cfg.box_dims
        bt = np.zeros((len(items), t, d), dtype=np.float32)
        bi_ = np.zeros((len(items), t), dtype=np.int64)
        bh = np.zeros((len(items), t), dtype=np.int64)
        bm = np.zeros((len(items), t), dtype=np.float32)
        for j, (bx, c, hd) in enumerate(zip(boxes, cells, heads, strict=True)):
            bt[j, : len(c)], bi_[j, : len(c)], bh[j, : len(c)], bm[j, : len(c)] = bx, c, hd, 1
        batch.heat = torch.from_numpy(np.stack(heats))
        batch.box_target, batch.box_index = torch.from_numpy(bt), torch.from_numpy(bi_)
        batch.box_head, batch.box_mask = torch.from_numpy(bh), torch.from_numpy(bm)
    return batch


# ---------------------------------------------------------------- the network


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
                         nn.GroupNorm(math.gcd(8, cout), cout), nn.ReLU())


class _Head(nn.Module):
    """One CenterPoint head: a shared conv, one linear classifier per heatmap, box regression."""

    def __init__(self, cin: int, ch: int, n_heat: int, box_dims: int, *, boxes: bool) -> None:
        super().__init__()
        self.shared = _conv(cin, ch)
        self.cls = nn.Conv2d(ch, n_heat, 1)  # a 1x1 conv: one linear classifier per heatmap
        assert self.cls.bias is not None
        nn.init.constant_(self.cls.bias, -2.19)  # prior 0.1, as CenterPoint
        self.box = nn.Sequential(_conv(ch, ch), nn.Conv2d(ch, box_dims, 1)) if boxes else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.shared(x)
        return self.cls(h), (self.box(h) if self.box is not None else None)


class CenterPoint(nn.Module):
    """The pillar CenterPoint of a :class:`CenterPointConfig` (see the module doc)."""

    def __init__(self, cfg: CenterPointConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.hm = heatmaps(cfg)
        m = cfg.model
        c0 = m.pillar_channels
        c1, c2 = m.backbone_channels
        self.pfn = nn.Linear(POINT_FEATURES, c0, bias=False)
        self.pfn_norm = nn.LayerNorm(c0)
        self.block1 = nn.Sequential(_conv(c0, c1, 2), _conv(c1, c1))
        self.block2 = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))
        self.lat1 = nn.Sequential(nn.Conv2d(c1, m.neck_channels, 1, bias=False),
                                  nn.GroupNorm(math.gcd(8, m.neck_channels), m.neck_channels),
                                  nn.ReLU())
        self.up2 = nn.Sequential(nn.Conv2d(c2, m.neck_channels, 1, bias=False),
                                 nn.GroupNorm(math.gcd(8, m.neck_channels), m.neck_channels),
                                 nn.ReLU())
        cin = 2 * m.neck_channels
        n_box_heads = len(cfg.model.groups) if m.head == "grouped" else 1
        self.heads = nn.ModuleList([
            _Head(cin, m.head_channels, len(ids), cfg.box_dims, boxes=h < n_box_heads)
            for h, ids in enumerate(self.hm.heads)])

    def forward(self, pillars: torch.Tensor, mask: torch.Tensor, index: torch.Tensor,
                batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Heatmap logits (B, K, H, W) in heatmap order and box maps (B, n_box_heads, D, H, W)."""
        ny, nx = self.cfg.grid
        f = F.relu(self.pfn_norm(self.pfn(pillars))) * mask.unsqueeze(-1)
        f = f.max(dim=1).values
        canvas = f.new_zeros((batch_size * ny * nx, f.shape[1]))
        canvas = canvas.index_copy(0, index, f)
        x = canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2)
        x1 = self.block1(x)
        x2 = self.block2(x1)
        up = F.interpolate(self.up2(x2), size=x1.shape[-2:], mode="nearest")
        x = torch.cat([self.lat1(x1), up], dim=1)
        heat = x.new_zeros((batch_size, len(self.hm.names), *x.shape[-2:]))
        boxes = []
        for ids, head in zip(self.hm.heads, self.heads, strict=True):
            logit, box = head(x)
            heat = heat.index_copy(1, torch.tensor(ids, dtype=torch.long), logit)
            if box is not None:
                boxes.append(box)
        return heat, torch.stack(boxes, dim=1)


def focal_loss(logit: torch.Tensor, target: torch.Tensor, alpha: float, beta: float
               ) -> torch.Tensor:
    """CenterNet's penalty-reduced sigmoid focal loss, summed (divide by the positives)."""
    p = torch.sigmoid(logit).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p**alpha * (1 - target) ** beta * (1 - pos)
    return pos_loss.sum() + neg_loss.sum()


def compute_loss(model: CenterPoint, batch: Batch) -> dict[str, torch.Tensor]:
    """Heatmap focal loss + ``box_weight`` x L1 box loss of a training batch."""
    assert batch.heat is not None and batch.box_target is not None
    assert batch.box_index is not None and batch.box_head is not None
    assert batch.box_mask is not None
    cfg = model.cfg
    heat, boxes = model(batch.pillars, batch.mask, batch.index, batch.size)
    n_pos = batch.heat.eq(1).float().sum().clamp(min=1.0)
    l_heat = focal_loss(heat, batch.heat, cfg.loss.focal_alpha, cfg.loss.focal_beta) / n_pos
    b, nh, d, h, w = boxes.shape
    flat = boxes.view(b, nh, d, h * w).permute(0, 1, 3, 2)  # (B, nh, HW, D)
    bidx = torch.arange(b).unsqueeze(1).expand_as(batch.box_index)
    pred = flat[bidx, batch.box_head, batch.box_index]  # (B, T, D)
    m = batch.box_mask.unsqueeze(-1)
    l_box = (torch.abs(pred - batch.box_target) * m).sum() / m.sum().clamp(min=1.0)
    return {"loss": l_heat + cfg.loss.box_weight * l_box, "heatmap": l_heat, "box": l_box}


@dataclass(frozen=True)
class Decoded:
    """Decoded boxes of one frame (ego frame).

    Attributes:
        boxes: (N, 9) ``x, y, z, l, w, h, yaw, vx, vy``.
        scores: (N,) sigmoid scores.
        labels: (N,) fine-class codes.
    """

    boxes: NDArrayF64
    scores: NDArrayF64
    labels: NDArrayI64


def decode(model: CenterPoint, heat: torch.Tensor, boxes: torch.Tensor) -> list[Decoded]:
    """Peaks of the fine heatmaps -> boxes, within-class NMS, capped (spec §4c)."""
    cfg = model.cfg
    dc = cfg.decode
    hm = model.hm
    fine = torch.sigmoid(heat[:, : hm.fine])
    peak = fine == F.max_pool2d(fine, 3, 1, 1)
    score = (fine * peak).flatten(1)  # (B, C*H*W)
    b, _, h, w = fine.shape
    k = min(dc.pre_max_size, score.shape[1])
    top, where = torch.topk(score, k, dim=1)
    r, v = cfg.input.pc_range, cfg.input.voxel_size * 2
    out = []
    box_head = torch.from_numpy(hm.box_head)
    for i in range(b):
        keep = top[i] > dc.score_threshold
        s, idx = top[i][keep], where[i][keep]
        cls = idx // (h * w)
        cell = idx % (h * w)
        cy, cx = cell // w, cell % w
        reg = boxes[i, box_head[cls], :, cy, cx].double().numpy()  # (n, D)
        n = len(s)
        bx = np.zeros((n, 9))
        bx[:, 0] = (cx.double().numpy() + reg[:, 0]) * v + r[0]
        bx[:, 1] = (cy.double().numpy() + reg[:, 1]) * v + r[1]
        bx[:, 2] = reg[:, 2]
        bx[:, 3:6] = np.exp(np.clip(reg[:, 3:6], -5, 5))
        bx[:, 6] = np.arctan2(reg[:, 6], reg[:, 7])
        if reg.shape[1] > 8:
            bx[:, 7:9] = reg[:, 8:10]
        sc = s.double().numpy()
        lab = cls.numpy().astype(np.int64)
        inr = (bx[:, 0] >= r[0]) & (bx[:, 0] <= r[3]) & (bx[:, 1] >= r[1]) & (bx[:, 1] <= r[4])
        bx, sc, lab = bx[inr], sc[inr], lab[inr]
        corners = bev_corners(bx[:, 0], bx[:, 1], bx[:, 3], bx[:, 4], bx[:, 6])
        kept = nms_within_class(corners, sc, lab, dc.nms_iou)
        bx, sc, lab = bx[kept], sc[kept], lab[kept]
        order = np.lexsort((np.arange(len(sc)), -sc))[: dc.post_max_size]
        out.append(Decoded(bx[order], sc[order], lab[order]))
    return out


def predict(model: CenterPoint, frames: list[Frame], *, batch_size: int = 4,
            device: str = "cpu") -> list[Decoded]:
    """Run the model on frames (no augmentation), batched, under ``inference_mode``."""
    model.eval()
    out: list[Decoded] = []
    with torch.inference_mode():
        for i in range(0, len(frames), batch_size):
            chunk = frames[i: i + batch_size]
            batch = collate([(f.points, f.boxes, f.labels) for f in chunk], model.cfg, model.hm,
                            with_targets=False)
            heat, boxes = model(batch.pillars.to(device), batch.mask.to(device),
                                batch.index.to(device), batch.size)
            out += decode(model, heat.float().cpu(), boxes.float().cpu())
    return out


def build(cfg: CenterPointConfig) -> CenterPoint:
    """A freshly initialised model (seed torch first for reproducible weights)."""
    return CenterPoint(cfg)


def describe(cfg: CenterPointConfig) -> dict[str, Any]:
    """A short description of a config, for the card's ``extra``."""
    hm = heatmaps(cfg)
    return {"heatmaps": len(hm.names), "heads": len(hm.heads), "grid": list(cfg.grid),
            "out_grid": list(cfg.out_grid), "box_dims": cfg.box_dims}
