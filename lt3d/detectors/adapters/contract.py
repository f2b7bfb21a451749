"""The input/output contract of a user's 2D detector, given as a TOML model spec next to the model.

A model spec (``detector.toml``, beside ``detector.onnx``) says what the model is, how lt3d must
feed it and how to read what it gives back::

    format = "onnx"                    # onnx | torchscript | torchvision
    model = "detector.onnx"            # the model file, relative to this spec
    class_map = "coco-to-lt3d"         # a class map file relative to this spec, or a shipped one
    description = "YOLOv8n exported with opset 17"

    [input]                            # pre-processing
    name = ""                          # ONNX input name ("": the model's only input)
    width = 640                        # model input size (0 and 0: each image at its own size)
    height = 384
    resize = "stretch"                 # stretch (each axis on its own) | letterbox (keep aspect,
    pad_value = 114.0                  #   centre, pad with pad_value, 0-255 scale)
    colour = "rgb"                     # channel order the model expects: rgb | bgr
    scale = 255.0                      # pixel values (0-255) are divided by this ...
    mean = [0.0, 0.0, 0.0]             # ... then (x - mean) / std, per channel in `colour` order
    std = [1.0, 1.0, 1.0]
    batch = 1                          # images per call (a model exported with batch 1: 1)

    [output]
    boxes = "boxes"                    # output names (ONNX; TorchScript: dict keys, or a tuple
    scores = "scores"                  #   (boxes, scores, labels) by position)
    labels = "labels"
    box_format = "xyxy"                # xyxy | xywh (x1, y1, w, h) | cxcywh
    normalized = false                 # coordinates in [0, 1] of the model input, else its pixels
    batched = true                     # outputs have a leading batch axis: (B, N, 4), (B, N)
    score = "probability"              # probability | logit (a sigmoid is applied)
    score_threshold = 0.05             # detections scored below are dropped
    max_detections = 100               # per image, highest scores first

The tensor the model gets is float32 ``(B, 3, H, W)`` (NCHW). Boxes come back in the model
input's frame; lt3d maps them to the original image's pixels (undoing the resize and the
letterbox padding), clips them to the image and drops the boxes without area. Labels are the
model's integer labels, mapped to the taxonomy by the class map (:mod:`.classmap`); labels the
map does not name are dropped.

``format = "torchvision"`` is a torchvision detection architecture built from a state dict
(``[torchvision] architecture``, ``num_classes``): such a model normalises and resizes inside
(``GeneralizedRCNNTransform``), takes a list of RGB images in [0, 1] and returns, per image,
``boxes`` (xyxy pixels of that image), ``scores`` and ``labels``: its spec keeps the defaults of
``colour``, ``scale``, ``mean``, ``std``, ``box_format`` and ``normalized`` (others are
refused, naming the field), and ``width``/``height`` 0 feed each image at its own size.
"""

from __future__ import annotations

import hashlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lt3d.errors import InputError
from lt3d.models.config import config_dict, config_from_dict


@dataclass(frozen=True)
class InputContract:
    """Pre-processing (the ``[input]`` table, module docstring)."""

    name: str = ""
    width: int = field(default=0, metadata={"ge": 0})
    height: int = field(default=0, metadata={"ge": 0})
    resize: str = field(default="stretch", metadata={"choices": ("stretch", "letterbox")})
    pad_value: float = field(default=114.0, metadata={"ge": 0.0, "le": 255.0})
    colour: str = field(default="rgb", metadata={"choices": ("rgb", "bgr")})
    scale: float = field(default=255.0, metadata={"gt": 0.0})
    mean: tuple[float, ...] = field(default=(0.0, 0.0, 0.0), metadata={"len": 3})
    std: tuple[float, ...] = field(default=(1.0, 1.0, 1.0), metadata={"len": 3, "gt": 0.0})
    batch: int = field(default=1, metadata={"ge": 1})


@dataclass(frozen=True)
class OutputContract:
    """How the outputs read (the ``[output]`` table, module docstring)."""

    boxes: str = "boxes"
    scores: str = "scores"
    labels: str = "labels"
    box_format: str = field(default="xyxy", metadata={"choices": ("xyxy", "xywh", "cxcywh")})
    normalized: bool = False
    batched: bool = True
    score: str = field(default="probability", metadata={"choices": ("probability", "logit")})
    score_threshold: float = field(default=0.05, metadata={"ge": 0.0, "le": 1.0})
    max_detections: int = field(default=100, metadata={"ge": 1})


@dataclass(frozen=True)
class TorchvisionContract:
    """A torchvision detection architecture (``format = "torchvision"``)."""

    architecture: str = ""
    num_classes: int = field(default=91, metadata={"ge": 2})


@dataclass(frozen=True)
class ModelSpecData:
    """The model spec file's content (validated by :func:`lt3d.models.config.config_from_dict`)."""

    format: str = field(metadata={"choices": ("onnx", "torchscript", "torchvision")})
    model: str
    class_map: str
    description: str = ""
    input: InputContract = field(default_factory=InputContract)
    output: OutputContract = field(default_factory=OutputContract)
    torchvision: TorchvisionContract = field(default_factory=TorchvisionContract)


@dataclass(frozen=True)
class ModelSpec:
    """A loaded model spec.

    Attributes:
        path: the spec file.
        data: its validated content.
        model_path: the model file (resolved against the spec's folder).
        class_map_path: the class map file.
    """

    path: Path
    data: ModelSpecData
    model_path: Path
    class_map_path: Path

    def as_dict(self) -> dict[str, Any]:
        """The spec's content as plain data (for the cache key)."""
        return config_dict(self.data)


def _shipped(name: str) -> Path:
    from importlib import resources

    return Path(str(resources.files("lt3d.detectors").joinpath("data", f"{name}.toml")))


def resolve_class_map(value: str, base: Path) -> Path:
    """A class map path relative to ``base`` (the spec's folder), or a shipped map by name."""
    path = base / value
    if path.suffix != ".toml" and not path.exists() and _shipped(value).exists():
        return _shipped(value)
    return path


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file; a missing, unreadable or malformed file is an :class:`InputError`."""
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no such file", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", file=str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"expected TOML: {exc}", file=str(path)) from None


_TORCHVISION_FIXED = {
    "input.colour": "rgb", "input.scale": 255.0, "input.mean": (0.0, 0.0, 0.0),
    "input.std": (1.0, 1.0, 1.0), "output.box_format": "xyxy", "output.normalized": False,
}


def load_model_spec(path: str | Path) -> ModelSpec:
    """Read and check a model spec file (module docstring).

    Raises:
        InputError: a missing or malformed file, an unknown key, a bad value, a missing model
            or class map file, a torchvision spec that changes what torchvision fixes; each
            names the spec file and the field.
    """
    spec_path = Path(path)
    data = config_from_dict(ModelSpecData, read_toml(spec_path), file=str(spec_path))
    base = spec_path.parent
    model_path = base / data.model
    if not model_path.is_file():
        raise InputError(f"no model file {model_path}", file=str(spec_path), field="model")
    class_map_path = resolve_class_map(data.class_map, base)
    if not class_map_path.is_file():
        raise InputError(f"no class map file {class_map_path} (a path relative to the spec or "
                         "a shipped map such as coco-to-lt3d)", file=str(spec_path),
                         field="class_map")
    if data.format == "torchvision":
        if not data.torchvision.architecture:
            raise InputError("format torchvision needs an architecture (e.g. "
                             "fasterrcnn_resnet50_fpn)", file=str(spec_path),
                             field="torchvision.architecture")
        for dotted, fixed in _TORCHVISION_FIXED.items():
            table, key = dotted.split(".")
            got = getattr(getattr(data, table), key)
            if got != fixed:
                raise InputError(f"torchvision models fix this to {fixed!r} (they normalise "
                                 f"inside), got {got!r}", file=str(spec_path), field=dotted)
    if (data.input.width == 0) != (data.input.height == 0):
        raise InputError("give both width and height, or neither (0: native size)",
                         file=str(spec_path), field="input.width")
    if not data.output.batched and data.input.batch != 1:
        raise InputError("outputs without a batch axis (batched = false) need batch = 1",
                         file=str(spec_path), field="input.batch")
    return ModelSpec(spec_path, data, model_path, class_map_path)


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
