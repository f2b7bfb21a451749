"""torchvision detection architectures from a state dict (``format = "torchvision"``).

``[torchvision] architecture`` names a builder of ``torchvision.models.detection`` (for example
``fasterrcnn_resnet50_fpn``, ``retinanet_resnet50_fpn``, ``fcos_resnet50_fpn``, ``ssd300_vgg16``);
the model is built with ``weights=None, weights_backbone=None, num_classes=...`` (nothing is
downloaded) and the state dict is loaded strictly from ``model``: a ``.safetensors`` file, or a
torch file read with ``torch.load(..., weights_only=True)`` (never unpickling objects). Such a
model normalises and resizes inside and returns, per image, ``boxes`` (xyxy pixels of the image
it was given), ``scores`` and ``labels`` (COCO category ids for the COCO-trained ones: use the
shipped ``coco91-to-lt3d`` class map).

torchvision is imported only here, when such a model is loaded, and is not a dependency of
lt3d: install the torchvision build matching your torch to use this backend. UNTESTED in lt3d's
suite: PyPI's torchvision wheels do not load beside lt3d's CPU torch build (``operator
torchvision::nms does not exist``), so the suite checks only the error when it is absent.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lt3d.detectors.adapters.contract import ModelSpec
from lt3d.detectors.adapters.core import Backend
from lt3d.errors import InputError, LT3DError


class MissingDependency(LT3DError):
    """An optional package a command needs is not installed (or does not load)."""


def import_torchvision() -> Any:
    """``torchvision.models.detection``, or a clear error when torchvision cannot be loaded."""
    import importlib

    try:
        detection = importlib.import_module("torchvision.models.detection")
    except (ImportError, RuntimeError) as exc:
        raise MissingDependency(
            "format 'torchvision' needs torchvision, which is not installed or does not load "
            f"with this torch ({exc}); install the torchvision build matching torch, or export "
            "the model to ONNX or TorchScript and use format 'onnx' or 'torchscript'"
        ) from None
    return detection


def load_state_dict(path: str) -> dict[str, Any]:
    """A state dict from safetensors, or a torch file without unpickling objects."""
    import torch

    try:
        if path.endswith(".safetensors"):
            from safetensors.torch import load_file

            return dict(load_file(path, device="cpu"))
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"cannot read the state dict: {exc}", file=path, field="model") from None
    if not isinstance(sd, dict):
        raise InputError(f"expected a state dict (name -> tensor), got {type(sd).__name__}",
                         file=path, field="model")
    return sd


def torchvision_backend(spec: ModelSpec, threads: int = 0) -> Backend:
    """A torchvision detection model as a backend (module docstring)."""
    import torch

    detection = import_torchvision()
    tv = spec.data.torchvision
    builder = getattr(detection, tv.architecture, None)
    if not callable(builder):
        raise InputError(f"torchvision.models.detection has no architecture "
                         f"{tv.architecture!r}", file=str(spec.path),
                         field="torchvision.architecture")
    if threads > 0:
        torch.set_num_threads(threads)
    model = builder(weights=None, weights_backbone=None, num_classes=tv.num_classes)
    file = str(spec.model_path)
    try:
        model.load_state_dict(load_state_dict(file), strict=True)
    except RuntimeError as exc:
        raise InputError(f"the state dict does not fit {tv.architecture} with "
                         f"{tv.num_classes} classes: {exc}", file=file, field="model") from None
    model.eval()

    def run(x: np.ndarray) -> list[tuple[Any, Any, Any]]:
        with torch.inference_mode():
            res = model(list(torch.from_numpy(x)))
        return [(r["boxes"].numpy(), r["scores"].numpy(), r["labels"].numpy()) for r in res]

    return run
