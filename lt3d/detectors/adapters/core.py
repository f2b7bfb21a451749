"""Pre-processing and output decoding of the model contract (:mod:`.contract`), vectorised.

A backend (:mod:`.onnx`, :mod:`.torchscript`, :mod:`.torchvision`) turns a float32 NCHW batch
into raw ``(boxes, scores, labels)`` arrays per image; this module prepares the batch from BGR
images and turns the raw arrays into :class:`~lt3d.detectors.learned2d.ImageDetections`,
checking them against the contract (shapes, finite values, integer labels, score range).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lt3d.detectors.adapters.classmap import ClassMap, load_class_map
from lt3d.detectors.adapters.contract import (
    InputContract,
    ModelSpec,
    OutputContract,
    load_model_spec,
)
from lt3d.detectors.learned2d import ImageDetections
from lt3d.errors import InputError
from lt3d.typing import NDArrayF64


@dataclass(frozen=True)
class Frame:
    """Where an image went in the model input: ``model = image * scale + pad`` (per axis)."""

    scale_xy: tuple[float, float]
    pad_xy: tuple[float, float]
    size_wh: tuple[int, int]  # model input size


def preprocess(images_bgr: list[np.ndarray], c: InputContract
               ) -> tuple[np.ndarray, list[Frame]]:
    """The float32 ``(B, 3, H, W)`` model input of BGR uint8 images, and each image's frame.

    Images of a batch must share a shape when the contract keeps the native size.
    """
    import cv2

    mean = np.asarray(c.mean, np.float32).reshape(1, 1, 3)
    std = np.asarray(c.std, np.float32).reshape(1, 1, 3)
    out, frames = [], []
    for img in images_bgr:
        ih, iw = img.shape[:2]
        w, h = (c.width, c.height) if c.width else (iw, ih)
        if c.resize == "letterbox" and (w, h) != (iw, ih):
            s = min(w / iw, h / ih)
            nw, nh = max(1, round(iw * s)), max(1, round(ih * s))
            px, py = (w - nw) // 2, (h - nh) // 2
            canvas = np.full((h, w, 3), c.pad_value, np.float32)
            canvas[py:py + nh, px:px + nw] = cv2.resize(img, (nw, nh),
                                                        interpolation=cv2.INTER_LINEAR)
            x = canvas
            frames.append(Frame((nw / iw, nh / ih), (float(px), float(py)), (w, h)))
        else:
            x = (cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
                 if (w, h) != (iw, ih) else img).astype(np.float32)
            frames.append(Frame((w / iw, h / ih), (0.0, 0.0), (w, h)))
        if c.colour == "rgb":
            x = x[:, :, ::-1]
        out.append(((x / np.float32(c.scale) - mean) / std).transpose(2, 0, 1))
    return np.ascontiguousarray(np.stack(out), dtype=np.float32), frames


def _fail(spec: ModelSpec, field: str, message: str) -> InputError:
    return InputError(f"the model's output does not follow the contract: {message}",
                      file=str(spec.model_path), field=field)


def decode(spec: ModelSpec, cmap: ClassMap, raw: tuple[Any, Any, Any], frame: Frame
           ) -> ImageDetections:
    """One image's raw outputs -> its detections in the original image's pixels.

    Raises:
        InputError: outputs that do not follow the contract (shapes, non-finite values,
            non-integer labels, probabilities outside [0, 1]), naming the model file and the
            output (``output.boxes``).
    """
    o: OutputContract = spec.data.output
    boxes = np.asarray(raw[0], dtype=np.float64)
    scores = np.asarray(raw[1], dtype=np.float64)
    labels_f = np.asarray(raw[2], dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise _fail(spec, "output.boxes", f"expected shape (N, 4) per image, got {boxes.shape}")
    n = boxes.shape[0]
    if scores.shape != (n,):
        raise _fail(spec, "output.scores", f"expected shape ({n},) per image, got "
                    f"{scores.shape}")
    if labels_f.shape != (n,):
        raise _fail(spec, "output.labels", f"expected shape ({n},) per image, got "
                    f"{labels_f.shape}")
    for name, arr in (("boxes", boxes), ("scores", scores), ("labels", labels_f)):
        if not np.all(np.isfinite(arr)):
            raise _fail(spec, f"output.{name}", "expected finite values, got NaN or inf")
    if np.any(labels_f != np.round(labels_f)):
        raise _fail(spec, "output.labels", "expected integer labels")
    if o.score == "logit":
        scores = 1.0 / (1.0 + np.exp(-scores))
    elif np.any((scores < 0) | (scores > 1)):
        raise _fail(spec, "output.scores", "expected probabilities in [0, 1] (score = "
                    "'probability'); set score = 'logit' for raw logits")
    xyxy = to_xyxy(boxes, o.box_format)
    if o.normalized:
        w, h = frame.size_wh
        xyxy = xyxy * np.array([w, h, w, h], np.float64)
    sx, sy = frame.scale_xy
    px, py = frame.pad_xy
    xyxy = (xyxy - np.array([px, py, px, py])) / np.array([sx, sy, sx, sy])
    cls = cmap.codes(labels_f.astype(np.int64))
    keep = np.nonzero((cls >= 0) & (scores >= o.score_threshold))[0]
    keep = keep[np.argsort(-scores[keep], kind="stable")][: o.max_detections]
    return ImageDetections(xyxy[keep], scores[keep], cls[keep])


def to_xyxy(b: NDArrayF64, fmt: str) -> NDArrayF64:
    """Boxes of format ``xyxy``, ``xywh`` (corner, size) or ``cxcywh`` as ``xyxy``."""
    if fmt == "xyxy":
        return np.asarray(b, dtype=np.float64).copy()
    if fmt == "xywh":
        return np.column_stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]])
    half = b[:, 2:4] / 2
    return np.column_stack([b[:, 0] - half[:, 0], b[:, 1] - half[:, 1],
                            b[:, 0] + half[:, 0], b[:, 1] + half[:, 1]])


def split_batch(spec: ModelSpec, outs: tuple[Any, Any, Any], b: int
                ) -> list[tuple[Any, Any, Any]]:
    """Per-image raw outputs of a batch (``batched``: leading axis B; else one image, no axis)."""
    if not spec.data.output.batched:
        if b != 1:  # pragma: no cover - the adapters call unbatched models one image at a time
            raise AssertionError("unbatched outputs need batches of one image")
        return [outs]
    for name, arr in zip(("boxes", "scores", "labels"), outs, strict=True):
        shape = np.shape(arr)
        if len(shape) < 1 or shape[0] != b:
            raise _fail(spec, f"output.{name}", f"expected a leading batch axis of {b} "
                        f"(batched = true), got shape {tuple(shape)}")
    return [(outs[0][i], outs[1][i], outs[2][i]) for i in range(b)]


Backend = Callable[[np.ndarray], list[tuple[Any, Any, Any]]]


@dataclass(frozen=True)
class LoadedModel:
    """A user's model ready to run: its spec, class map and backend."""

    spec: ModelSpec
    class_map: ClassMap
    backend: Backend

    def detect(self, images_bgr: list[np.ndarray]) -> list[ImageDetections]:
        """Detections of a batch of BGR images."""
        x, frames = preprocess(images_bgr, self.spec.data.input)
        raws = self.backend(x)
        return [decode(self.spec, self.class_map, r, f) for r, f in zip(raws, frames,
                                                                          strict=True)]


def load_model(spec_path: str | Path, threads: int = 0) -> LoadedModel:
    """Load a model spec, its class map and its backend (``format``)."""
    spec = load_model_spec(spec_path)
    cmap = load_class_map(spec.class_map_path)
    fmt = spec.data.format
    if fmt == "onnx":
        from lt3d.detectors.adapters.onnx import onnx_backend

        backend = onnx_backend(spec, threads)
    elif fmt == "torchscript":
        from lt3d.detectors.adapters.torchscript import torchscript_backend

        backend = torchscript_backend(spec, threads)
    else:
        from lt3d.detectors.adapters.torchvision import torchvision_backend

        backend = torchvision_backend(spec, threads)
    return LoadedModel(spec, cmap, backend)
