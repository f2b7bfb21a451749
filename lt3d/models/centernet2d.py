"""``centernet-2d``: a small anchor-free 2D camera detector (CenterNet-style), trained by lt3d.

The model (config: ``lt3d/models/data/centernet-2d.toml``):

* **Input**: the camera image resized (stretched) to ``input.width`` x ``input.height``, RGB,
  ``(x / 255 - mean) / std``.
* **Backbone**: a stem (3x3 conv, stride 2) then three stages (stride 4, 8, 16), each a strided
  3x3 conv and a 3x3 conv, BatchNorm + ReLU; ``model.channels`` gives the widths.
* **Neck**: a top-down path to stride 4 (1x1 laterals, nearest 2x upsampling, sums, one 3x3
  smoothing conv).
* **Heads** at stride 4 (each a 3x3 conv + ReLU + 1x1 conv): a heatmap per class (the 18
  classes of the taxonomy, sigmoid), the box size (log width and height in output cells) and
  the sub-cell offset of the centre.
* **Training** on the 2D boxes of the 3D GT projected into every camera (the paper's recipe;
  :func:`lt3d.metrics.gt2d.split_gt_2d`), boxes smaller than ``data.min_box_px`` (at the input
  size) left out; elliptical Gaussian heatmap targets (sigma = ``gaussian_alpha`` x side / 6,
  TTFNet's rule) with CenterNet's penalty-reduced focal loss (alpha 2, beta 4), L1 on size and
  offset at the centre cells; horizontal flip and photometric (brightness, contrast,
  saturation) augmentation drawn from the seed and the epoch; AdamW + one-cycle
  (:mod:`lt3d.models.training`).
* **Decoding**: sigmoid heatmap, peaks kept by a ``decode.pool`` x ``decode.pool`` max-pool
  (CenterNet's NMS), the ``decode.top_k`` best over classes and cells, scores below
  ``decode.score_threshold`` dropped, boxes mapped back to the original image's pixels.

torch is imported at this module's top: the CLI and the registry import it only when a
``centernet-2d`` command or detection runs.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lt3d.errors import InputError
from lt3d.models.config import TrainConfig, config_dict, load_config
from lt3d.typing import NDArrayF64, NDArrayI64

MODEL = "centernet-2d"
STRIDE = 4


@dataclass(frozen=True)
class InputConfig:
    """Model input size and normalisation."""

    width: int = field(default=320, metadata={"ge": 32})
    height: int = field(default=192, metadata={"ge": 32})
    mean: tuple[float, ...] = field(default=(0.5, 0.5, 0.5), metadata={"len": 3})
    std: tuple[float, ...] = field(default=(0.25, 0.25, 0.25), metadata={"len": 3, "gt": 0.0})


@dataclass(frozen=True)
class NetConfig:
    """Widths: ``channels`` = stem, stride-4, stride-8 and stride-16 stages."""

    channels: tuple[int, ...] = field(default=(16, 32, 64, 96), metadata={"len": 4, "ge": 4})
    neck_channels: int = field(default=32, metadata={"ge": 4})
    head_channels: int = field(default=32, metadata={"ge": 4})


@dataclass(frozen=True)
class LossConfig:
    """Loss weights and the heatmap Gaussian."""

    heatmap_weight: float = field(default=1.0, metadata={"ge": 0.0})
    size_weight: float = field(default=1.0, metadata={"ge": 0.0})
    offset_weight: float = field(default=1.0, metadata={"ge": 0.0})
    gaussian_alpha: float = field(default=0.54, metadata={"gt": 0.0})


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (photometric + flip)."""

    flip: float = field(default=0.5, metadata={"ge": 0.0, "le": 1.0})
    brightness: float = field(default=0.2, metadata={"ge": 0.0, "lt": 1.0})
    contrast: float = field(default=0.2, metadata={"ge": 0.0, "lt": 1.0})
    saturation: float = field(default=0.2, metadata={"ge": 0.0, "lt": 1.0})


@dataclass(frozen=True)
class DecodeConfig:
    """Peak extraction."""

    pool: int = field(default=3, metadata={"ge": 1})
    top_k: int = field(default=100, metadata={"ge": 1})
    score_threshold: float = field(default=0.05, metadata={"ge": 0.0, "le": 1.0})


@dataclass(frozen=True)
class DataConfig:
    """Which boxes and cameras train the model."""

    min_box_px: float = field(default=2.0, metadata={"ge": 0.0})
    channels: tuple[str, ...] = ()


@dataclass(frozen=True)
class CenterNet2DConfig:
    """The whole ``centernet-2d`` config (``lt3d/models/data/centernet-2d.toml``)."""

    name: str = MODEL
    taxonomy: str = "nuscenes-lt3d"
    input: InputConfig = field(default_factory=InputConfig)
    model: NetConfig = field(default_factory=NetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def load_centernet_config(source: str | Path = MODEL) -> CenterNet2DConfig:
    """A ``centernet-2d`` config from a TOML path or a shipped name."""
    cfg = load_config(source, CenterNet2DConfig)
    if cfg.input.width % 16 or cfg.input.height % 16:
        raise InputError(f"expected multiples of 16 (the stride-16 stage), got "
                         f"{cfg.input.width} x {cfg.input.height}", file=str(source),
                         field="input.width")
    return cfg


def classes_of(cfg: CenterNet2DConfig) -> tuple[str, ...]:
    """The taxonomy's classes (the heatmaps' order)."""
    from lt3d.taxonomy import load_taxonomy

    return tuple(load_taxonomy(cfg.taxonomy).classes)


# --------------------------------------------------------------------------- the network


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class CenterNet2D(nn.Module):
    """The network: ``(B, 3, H, W)`` -> heatmap logits, log sizes and offsets at stride 4."""

    def __init__(self, cfg: CenterNet2DConfig, num_classes: int) -> None:
        super().__init__()
        c0, c1, c2, c3 = cfg.model.channels
        n, h = cfg.model.neck_channels, cfg.model.head_channels
        self.stem = _conv(3, c0, 2)
        self.s4 = nn.Sequential(_conv(c0, c1, 2), _conv(c1, c1))
        self.s8 = nn.Sequential(_conv(c1, c2, 2), _conv(c2, c2))
        self.s16 = nn.Sequential(_conv(c2, c3, 2), _conv(c3, c3))
        self.lat4, self.lat8, self.lat16 = (nn.Conv2d(c, n, 1) for c in (c1, c2, c3))
        self.smooth = _conv(n, n)

        def head(cout: int) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(n, h, 3, 1, 1), nn.ReLU(inplace=True),
                                 nn.Conv2d(h, cout, 1))

        self.heatmap = head(num_classes)
        self.size = head(2)
        self.offset = head(2)
        last = self.heatmap[-1]
        assert isinstance(last, nn.Conv2d) and last.bias is not None
        nn.init.constant_(last.bias, -math.log((1 - 0.1) / 0.1))  # CenterNet's prior 0.1

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Heatmap logits ``(B, C, H/4, W/4)``, log sizes and offsets ``(B, 2, H/4, W/4)``."""
        f4 = self.s4(self.stem(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        p = self.lat16(f16)
        p = self.lat8(f8) + F.interpolate(p, scale_factor=2.0, mode="nearest")
        p = self.lat4(f4) + F.interpolate(p, scale_factor=2.0, mode="nearest")
        p = self.smooth(p)
        return self.heatmap(p), self.size(p), self.offset(p)


def fold_batchnorm(model: CenterNet2D) -> CenterNet2D:
    """An inference copy of ``model`` with each BatchNorm folded into the conv before it.

    ``conv(x) * g / sqrt(v + eps) + (b - m * g / sqrt(v + eps))`` with the running statistics:
    the same function in ``eval`` mode (to float rounding), one pass less over each feature map.
    """
    import copy

    out = copy.deepcopy(model).eval()
    for seq in out.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        for i in range(len(seq) - 1):
            conv, bn = seq[i], seq[i + 1]
            if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
                continue
            assert bn.running_var is not None and bn.running_mean is not None
            scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
            bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(scale)
            conv.weight = nn.Parameter(conv.weight.detach() * scale[:, None, None, None])
            conv.bias = nn.Parameter(bn.bias.detach() + (bias - bn.running_mean) * scale)
            seq[i + 1] = nn.Identity()
    return out


def build_model(cfg: CenterNet2DConfig) -> CenterNet2D:
    """The network for ``cfg`` (weights drawn from torch's current random state)."""
    return CenterNet2D(cfg, len(classes_of(cfg)))


# --------------------------------------------------------------------------- pre/post


def resize_bgr(image_bgr: np.ndarray, cfg: CenterNet2DConfig) -> np.ndarray:
    """A BGR uint8 image resized to the model input (area interpolation)."""
    import cv2

    w, h = cfg.input.width, cfg.input.height
    if image_bgr.shape[:2] == (h, w):
        return image_bgr
    return np.asarray(cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA))


def to_tensor(resized_bgr: Sequence[np.ndarray] | np.ndarray, cfg: CenterNet2DConfig
              ) -> torch.Tensor:
    """Resized BGR uint8 images (or float HWC in 0-255) -> the normalised RGB NCHW batch."""
    x = np.stack([np.asarray(im, np.float32)[:, :, ::-1] for im in resized_bgr])
    mean = np.asarray(cfg.input.mean, np.float32) * 255.0
    std = np.asarray(cfg.input.std, np.float32) * 255.0
    x = (x - mean) / std
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def decode(heat_logits: torch.Tensor, size: torch.Tensor, offset: torch.Tensor,
           cfg: CenterNet2DConfig) -> list[tuple[NDArrayF64, NDArrayF64, NDArrayI64]]:
    """Per image: boxes xyxy in model-input pixels, scores, class codes (module docstring)."""
    heat = torch.sigmoid(heat_logits)
    k = cfg.decode.pool
    peaks = F.max_pool2d(heat, k, stride=1, padding=k // 2)
    heat = heat * (peaks == heat).to(heat.dtype)
    b, c, h, w = heat.shape
    top = min(cfg.decode.top_k, c * h * w)
    scores, idx = torch.topk(heat.reshape(b, -1), top, dim=1)
    cls = idx // (h * w)
    cell = idx % (h * w)
    ys, xs = (cell // w).to(heat.dtype), (cell % w).to(heat.dtype)
    off = offset.reshape(b, 2, h * w).gather(2, cell[:, None, :].expand(b, 2, top))
    wh = torch.exp(size.reshape(b, 2, h * w).gather(2, cell[:, None, :].expand(b, 2, top))
                   .clamp(max=10.0))
    cx, cy = (xs + off[:, 0]) * STRIDE, (ys + off[:, 1]) * STRIDE
    bw, bh = wh[:, 0] * STRIDE, wh[:, 1] * STRIDE
    boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=2)
    out = []
    for i in range(b):
        keep = scores[i] >= cfg.decode.score_threshold
        out.append((boxes[i][keep].double().numpy(), scores[i][keep].double().numpy(),
                    cls[i][keep].numpy().astype(np.int64)))
    return out


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class Sample:
    """One training image: resized BGR pixels and its GT boxes at the input size."""

    token: str
    image: np.ndarray
    boxes: NDArrayF64  # (N, 4) xyxy, model-input pixels
    cls: NDArrayI64


def load_samples(dataset: Any, split: str, cfg: CenterNet2DConfig) -> list[Sample]:
    """The split's key-frame camera images (resized) with their projected 2D GT.

    Raises:
        InputError: no sample in the split, an image that cannot be read or decoded.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    from lt3d.detectors.learned2d import read_image
    from lt3d.io.store import in_split
    from lt3d.metrics.gt2d import split_gt_2d

    classes = classes_of(cfg)
    gt = split_gt_2d(dataset, split, taxonomy=cfg.taxonomy)
    samples = dataset.read("samples", columns=["sample_token", "splits"])
    tokens = samples.column("sample_token").filter(in_split(samples.column("splits"), split))
    sensors = dataset.read("sensors")
    cams = sensors.filter(pc.and_(pc.is_valid(sensors.column("camera_intrinsic")),
                                  pc.is_in(sensors.column("sample_token"), value_set=tokens)))
    if cfg.data.channels:
        chan = pa.array(list(cfg.data.channels), pa.string())
        cams = cams.filter(pc.is_in(cams.column("channel"), value_set=chan))
    cams = cams.sort_by([("sample_token", "ascending"), ("channel", "ascending")])
    g_tok = np.asarray(gt.column("sample_data_token").to_pylist(), dtype=object)
    g_box = np.column_stack([gt.column(c).to_numpy() for c in ("x1_px", "y1_px", "x2_px",
                                                               "y2_px")]).reshape(-1, 4)
    code = {c: i for i, c in enumerate(classes)}
    g_cls = np.array([code[c] for c in gt.column("class_name").to_pylist()], np.int64)
    order = np.argsort(g_tok, kind="stable")
    g_tok, g_box, g_cls = g_tok[order], g_box[order], g_cls[order]
    root = dataset.dataroot.resolve()
    out = []
    for tok, path, w, h in zip(cams.column("sample_data_token").to_pylist(),
                               cams.column("file_path").to_pylist(),
                               cams.column("width_px").to_pylist(),
                               cams.column("height_px").to_pylist(), strict=True):
        img = resize_bgr(read_image((root / path).resolve(), tok), cfg)
        lo, hi = np.searchsorted(g_tok, tok, "left"), np.searchsorted(g_tok, tok, "right")
        sx, sy = cfg.input.width / float(w), cfg.input.height / float(h)
        box = g_box[lo:hi] * np.array([sx, sy, sx, sy])
        ok = np.minimum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]) >= cfg.data.min_box_px
        out.append(Sample(tok, img, box[ok], g_cls[lo:hi][ok]))
    return out


def augment(s: Sample, rng: np.random.Generator, cfg: CenterNet2DConfig
            ) -> tuple[np.ndarray, NDArrayF64]:
    """Flip and photometric jitter of one sample: float HWC BGR pixels (0-255) and its boxes."""
    a = cfg.augment
    img = s.image.astype(np.float32)
    boxes = s.boxes.copy()
    if rng.random() < a.flip:
        img = img[:, ::-1]
        w = cfg.input.width
        boxes = np.column_stack([w - boxes[:, 2], boxes[:, 1], w - boxes[:, 0], boxes[:, 3]])
    b = 1.0 + rng.uniform(-a.brightness, a.brightness)
    c = 1.0 + rng.uniform(-a.contrast, a.contrast)
    sat = 1.0 + rng.uniform(-a.saturation, a.saturation)
    grey = img.mean(axis=2, keepdims=True)
    img = grey + (img - grey) * np.float32(sat)
    img = (img - img.mean()) * np.float32(c) + img.mean()
    img = np.clip(img * np.float32(b), 0.0, 255.0)
    return img, boxes.reshape(-1, 4)


@dataclass(frozen=True)
class Targets:
    """A batch's training targets at stride 4."""

    heat: torch.Tensor  # (B, C, h, w) Gaussian heatmaps, 1 at the centre cells
    index: torch.Tensor  # (B, M) flat centre cell of each object (padding 0)
    reg: torch.Tensor  # (B, M, 4) offset x, offset y, log w, log h (cells)
    mask: torch.Tensor  # (B, M) 1 for real objects


def make_targets(boxes: Sequence[NDArrayF64], cls: Sequence[NDArrayI64],
                 cfg: CenterNet2DConfig, num_classes: int) -> Targets:
    """Heatmap and regression targets of a batch (vectorised over each image's objects)."""
    h, w = cfg.input.height // STRIDE, cfg.input.width // STRIDE
    b = len(boxes)
    m = max([len(x) for x in boxes] + [1])
    heat = np.zeros((b, num_classes, h, w), np.float32)
    index = np.zeros((b, m), np.int64)
    reg = np.zeros((b, m, 4), np.float32)
    mask = np.zeros((b, m), np.float32)
    ys, xs = np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64)
    for i, (bx, cl) in enumerate(zip(boxes, cls, strict=True)):
        if not len(bx):
            continue
        cx = (bx[:, 0] + bx[:, 2]) / 2 / STRIDE
        cy = (bx[:, 1] + bx[:, 3]) / 2 / STRIDE
        bw = np.maximum((bx[:, 2] - bx[:, 0]) / STRIDE, 1e-3)
        bh = np.maximum((bx[:, 3] - bx[:, 1]) / STRIDE, 1e-3)
        ix = np.clip(np.floor(cx), 0, w - 1)
        iy = np.clip(np.floor(cy), 0, h - 1)
        sx = np.maximum(cfg.loss.gaussian_alpha * bw / 6, 0.3)
        sy = np.maximum(cfg.loss.gaussian_alpha * bh / 6, 0.3)
        gx = np.exp(-((xs[None, :] - ix[:, None]) ** 2) / (2 * sx[:, None] ** 2))
        gy = np.exp(-((ys[None, :] - iy[:, None]) ** 2) / (2 * sy[:, None] ** 2))
        g = (gy[:, :, None] * gx[:, None, :]).astype(np.float32)
        np.maximum.at(heat[i], cl, g)
        heat[i, cl, iy.astype(np.int64), ix.astype(np.int64)] = 1.0
        n = len(bx)
        index[i, :n] = (iy * w + ix).astype(np.int64)
        reg[i, :n] = np.column_stack([cx - ix, cy - iy, np.log(bw), np.log(bh)])
        mask[i, :n] = 1.0
    return Targets(torch.from_numpy(heat), torch.from_numpy(index), torch.from_numpy(reg),
                   torch.from_numpy(mask))


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), over the number of objects."""
    pos = target.eq(1.0).to(logits.dtype)
    log_p = F.logsigmoid(logits)
    log_1p = F.logsigmoid(-logits)
    p = torch.sigmoid(logits)
    pos_loss = (log_p * (1 - p) ** 2 * pos).sum()
    neg_loss = (log_1p * p ** 2 * (1 - target) ** 4 * (1 - pos)).sum()
    return -(pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


def losses(model: nn.Module, batch: tuple[torch.Tensor, Targets], cfg: CenterNet2DConfig
           ) -> dict[str, torch.Tensor]:
    """The named losses of a batch (``loss`` = the weighted sum)."""
    x, t = batch
    heat, size, offset = model(x)
    b = x.shape[0]
    hm = focal_loss(heat, t.heat)

    def gather(m: torch.Tensor) -> torch.Tensor:  # (B, 2, h, w) -> (B, M, 2)
        flat = m.reshape(b, 2, -1)
        return flat.gather(2, t.index[:, None, :].expand(b, 2, t.index.shape[1])
                           ).permute(0, 2, 1)

    n = t.mask.sum().clamp(min=1.0)
    mk = t.mask[:, :, None]
    off_l = (torch.abs(gather(offset) - t.reg[:, :, 0:2]) * mk).sum() / n
    size_l = (torch.abs(gather(size) - t.reg[:, :, 2:4]) * mk).sum() / n
    lc = cfg.loss
    total = lc.heatmap_weight * hm + lc.size_weight * size_l + lc.offset_weight * off_l
    return {"loss": total, "heatmap": hm, "size": size_l, "offset": off_l}


def batches(samples: Sequence[Sample], cfg: CenterNet2DConfig, seed: int, epoch: int,
            num_classes: int) -> Iterator[tuple[torch.Tensor, Targets]]:
    """The epoch's augmented batches (depend only on the seed and the epoch)."""
    from lt3d.models.training import epoch_order, epoch_rng

    order = epoch_order(len(samples), seed, epoch)
    rng = epoch_rng(seed, epoch, 1)
    bs = cfg.train.batch_size
    for start in range(0, len(order), bs):
        chunk = [samples[i] for i in order[start:start + bs]]
        aug = [augment(s, rng, cfg) for s in chunk]
        x = to_tensor([a[0] for a in aug], cfg)
        yield x, make_targets([a[1] for a in aug], [s.cls for s in chunk], cfg, num_classes)


# --------------------------------------------------------------------------- inference


class Detector:
    """A trained ``centernet-2d`` ready to run on BGR images of any size."""

    def __init__(self, model: CenterNet2D, cfg: CenterNet2DConfig, *, threads: int = 0,
                 device: str = "cpu") -> None:
        if device == "cuda" and not torch.cuda.is_available():
            raise InputError("device 'cuda' asked for, but torch sees no CUDA device",
                             record=MODEL, field="device")
        # inference: BatchNorm folded into the convs, NHWC ("channels last") tensors
        folded: Any = fold_batchnorm(model).to(device)
        self.model: CenterNet2D = folded.to(memory_format=torch.channels_last)
        self.cfg = cfg
        self.device = device
        self.set_threads(threads)

    def set_threads(self, threads: int) -> None:
        """Set torch's intra-op threads (0: leave torch's setting)."""
        if threads > 0:
            torch.set_num_threads(threads)

    def raw(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The network's outputs on a prepared batch."""
        with torch.inference_mode():
            h, s, o = self.model(x.to(self.device).contiguous(memory_format=torch.channels_last))
        return h.contiguous().cpu(), s.contiguous().cpu(), o.contiguous().cpu()

    def detect(self, images_bgr: Sequence[np.ndarray]
               ) -> list[tuple[NDArrayF64, NDArrayF64, NDArrayI64]]:
        """Per image: xyxy boxes in its own pixels, scores, class codes."""
        x = to_tensor([resize_bgr(im, self.cfg) for im in images_bgr], self.cfg)
        out = []
        for (box, score, cls), im in zip(decode(*self.raw(x), self.cfg), images_bgr,
                                         strict=True):
            sx = im.shape[1] / self.cfg.input.width
            sy = im.shape[0] / self.cfg.input.height
            out.append((box * np.array([sx, sy, sx, sy]), score, cls))
        return out


def load_detector(folder: Path, *, threads: int = 0, device: str = "cpu"
                  ) -> tuple[Detector, Any]:
    """The detector of a checkpoint folder (validated, :func:`lt3d.models.checkpoint`)."""
    from lt3d.models.checkpoint import load_checkpoint, load_into, read_card, weights_path
    from lt3d.models.config import config_from_dict

    card_cfg = read_card(folder).config
    cfg = config_from_dict(CenterNet2DConfig, card_cfg, file=str(Path(folder) / "card.json"))
    tensors, card = load_checkpoint(folder, model=MODEL, taxonomy=cfg.taxonomy,
                                    classes=list(classes_of(cfg)))
    model = build_model(cfg)
    load_into(model, tensors, file=str(weights_path(folder)))
    return Detector(model, cfg, threads=threads, device=device), card


# --------------------------------------------------------------------------- training


def evaluate_samples(det: Detector, samples: Sequence[Sample], num_classes: int) -> Any:
    """COCO AP of the detector on ``samples``' training targets.

    The targets are their GT boxes at the input size (those of at least ``min_box_px``);
    :func:`lt3d.metrics.coco2d.coco_map_2d` computes the AP.
    """
    from lt3d.metrics.coco2d import coco_map_2d

    gi, gc, gb, di, dc, ds, db = [], [], [], [], [], [], []
    for i, start in enumerate(range(0, len(samples), 8)):
        chunk = samples[start:start + 8]
        x = to_tensor([s.image for s in chunk], det.cfg)
        for j, (s, (box, score, cls)) in enumerate(zip(chunk, decode(*det.raw(x), det.cfg),
                                                       strict=True)):
            img = i * 8 + j
            gi.append(np.full(len(s.cls), img))
            gc.append(s.cls)
            gb.append(s.boxes)
            di.append(np.full(len(cls), img))
            dc.append(cls)
            ds.append(score)
            db.append(box)
    cat = [np.concatenate(v) if v else np.zeros(0) for v in (gi, gc, di, dc, ds)]
    return coco_map_2d(cat[0].astype(int), cat[1].astype(int),
                       np.concatenate(gb).reshape(-1, 4), cat[2].astype(int),
                       cat[3].astype(int), cat[4], np.concatenate(db).reshape(-1, 4),
                       num_classes)


def train(cfg: CenterNet2DConfig, train_samples: Sequence[Sample], out: Path, *, seed: int,
          val_samples: Sequence[Sample] | None = None, resume: bool = False,
          progress: bool = True, threads: int | None = None) -> tuple[CenterNet2D, Any]:
    """Train a ``centernet-2d`` on prepared samples; return the model and the fit result."""
    from lt3d.models.training import fit, seed_everything

    seed_everything(seed, threads=threads)
    num_classes = len(classes_of(cfg))
    model = build_model(cfg)
    steps = math.ceil(len(train_samples) / cfg.train.batch_size)

    def validate(m: nn.Module, epoch: int) -> dict[str, float]:
        assert isinstance(m, CenterNet2D) and val_samples is not None
        res = evaluate_samples(Detector(m, cfg), val_samples, num_classes)
        return {"map": float(res.map), "map50": float(res.map50)}

    result = fit(model, cfg.train, batches=lambda e: batches(train_samples, cfg, seed, e,
                                                             num_classes),
                 steps_per_epoch=steps, loss=lambda m, b: losses(m, b, cfg), out=out,
                 seed=seed, validate=validate if val_samples else None, resume=resume,
                 config_id=cfg, progress=progress, description=MODEL)
    return model, result


def train_camera_2d(config: str | Path, dataset: str, split: str, out: Path, *,
                    store: Any = None, val_split: str | None = None, seed: int = 0,
                    resume: bool = False, threads: int | None = None, progress: bool = True,
                    command: str = "", epochs: int | None = None) -> Any:
    """``lt3d train camera-2d``: train on a split of a dataset, write the checkpoint + card.

    ``epochs`` overrides the config's ``train.epochs`` (the card records the config trained).
    """
    from lt3d import __version__
    from lt3d.io.store import Store
    from lt3d.models.checkpoint import Card, git_commit, save_checkpoint
    from lt3d.models.config import config_digest

    cfg = load_centernet_config(config)
    if epochs is not None:
        if epochs < 1:
            raise InputError(f"expected epochs >= 1, got {epochs}", field="--epochs")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=epochs))
    st = store if isinstance(store, Store) else Store(store)
    ds = st.open_dataset(dataset)
    train_s = load_samples(ds, split, cfg)
    if not any(len(s.cls) for s in train_s):
        raise InputError(f"no 2D GT box of at least {cfg.data.min_box_px} px in split "
                         f"{split!r}", file=dataset, field="split")
    val_s = load_samples(ds, val_split, cfg) if val_split else None
    t0 = time.perf_counter()
    model, result = train(cfg, train_s, Path(out), seed=seed, val_samples=val_s,
                          resume=resume, progress=progress, threads=threads)
    seconds = time.perf_counter() - t0
    card = Card(model=MODEL, name=cfg.name, config=config_dict(cfg),
                config_digest=config_digest(cfg), taxonomy=cfg.taxonomy,
                classes=list(classes_of(cfg)),
                dataset={"name": dataset, "fingerprint": ds.fingerprint, "split": split},
                val_split=val_split, seed=seed, epochs=result.epochs,
                lt3d_version=__version__, git_commit=git_commit(), command=command,
                final_losses=result.final_losses, val_metrics=result.val_metrics,
                extra={"train_images": len(train_s),
                       "train_boxes": int(sum(len(s.cls) for s in train_s)),
                       "steps": result.steps, "threads": torch.get_num_threads(),
                       # wall time of this call (not of resumed epochs): informational only,
                       # kept out of the weights (same seed, same bytes)
                       "train_seconds": round(seconds, 1)})
    return save_checkpoint(Path(out), model.state_dict(), card)
