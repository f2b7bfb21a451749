"""Learned 2D camera detectors on real pixels: lt3d's ``centernet-2d`` and the users' models.

This module holds what both kinds share: reading a scene's camera images (checked, one clear
error per image that cannot be read or decoded), batching them, and writing the detections in
the ``detections_2d`` columns (the columns of :func:`lt3d.detectors.sim.sim_camera_2d`), ordered
by image then descending score. The models themselves live in :mod:`lt3d.models.centernet2d`
and :mod:`lt3d.detectors.adapters`; torch is imported only when a detector runs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.detectors.scene import SceneInputs
from lt3d.errors import InputError
from lt3d.typing import NDArrayF64, NDArrayI64


@dataclass(frozen=True)
class ImageDetections:
    """Detections of one image, in its pixels.

    Attributes:
        xyxy: (N, 4) boxes, pixels of the original image.
        score: (N,) scores in [0, 1].
        cls: (N,) class codes of the taxonomy.
    """

    xyxy: NDArrayF64
    score: NDArrayF64
    cls: NDArrayI64


def read_image(path: Path, record: str) -> np.ndarray:
    """Decode one image file (BGR uint8, as OpenCV reads it).

    Raises:
        InputError: the file is missing or cannot be decoded, naming the file and the record.
    """
    import cv2

    if not path.is_file():
        raise InputError(f"no image file {path}", file="sensors", record=record,
                         field="file_path")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"cannot decode image {path} (not a readable image)", file="sensors",
                         record=record, field="file_path")
    return np.asarray(img)


def scene_images(scene: SceneInputs, dataroot: Path, channels: Sequence[str] = ()
                 ) -> Iterator[tuple[int, np.ndarray]]:
    """``(camera row, BGR image)`` of the scene's key-frame cameras (``channels``; () = all)."""
    root = dataroot.resolve()
    cams = scene.cameras
    chan = cams.column("channel").to_pylist()
    paths = cams.column("file_path").to_pylist()
    tokens = cams.column("sample_data_token").to_pylist()
    keep = set(channels)
    for i in range(cams.num_rows):
        if keep and chan[i] not in keep:
            continue
        path = (root / paths[i]).resolve()
        if not path.is_relative_to(root):
            raise InputError(f"file path resolves outside the dataset root {root}",
                             file="sensors", record=tokens[i], field="file_path")
        yield i, read_image(path, tokens[i])


def batched(items: Iterator[tuple[int, np.ndarray]], size: int, *, same_shape: bool = False
            ) -> Iterator[list[tuple[int, np.ndarray]]]:
    """Group ``items`` into lists of at most ``size`` (of one image shape if ``same_shape``)."""
    batch: list[tuple[int, np.ndarray]] = []
    for item in items:
        if batch and (len(batch) >= size or (same_shape and item[1].shape != batch[0][1].shape)):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch


def logit(p: NDArrayF64) -> NDArrayF64:
    """``log(p / (1 - p))`` with ``p`` clipped to [1e-6, 1 - 1e-6] (the sim detectors' rule)."""
    q = np.clip(p, 1e-6, 1 - 1e-6)
    return np.asarray(np.log(q / (1 - q)), dtype=np.float64)


def detections_table(scene: SceneInputs, classes: Sequence[str],
                     per_image: Sequence[tuple[int, ImageDetections]]) -> pa.Table:
    """The ``detections_2d`` rows of a scene from each camera row's detections.

    Boxes are clipped to their image; boxes without area are dropped; rows go by camera row,
    then descending score (ties keep the model's order).
    """
    cams = scene.cameras
    w = cams.column("width_px").to_numpy(zero_copy_only=False).astype(np.float64)
    h = cams.column("height_px").to_numpy(zero_copy_only=False).astype(np.float64)
    cam = np.concatenate([np.full(len(d.score), c, np.int64) for c, d in per_image]
                         or [np.zeros(0, np.int64)])
    box = np.concatenate([d.xyxy.reshape(-1, 4) for _, d in per_image]
                         or [np.zeros((0, 4))]).astype(np.float64)
    score = np.concatenate([d.score for _, d in per_image] or [np.zeros(0)]).astype(np.float64)
    cls = np.concatenate([d.cls for _, d in per_image] or [np.zeros(0, np.int64)])
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0.0, w[cam][:, None])
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0.0, h[cam][:, None])
    good = (box[:, 2] > box[:, 0]) & (box[:, 3] > box[:, 1])
    cam, box, score, cls = cam[good], box[good], score[good], cls[good]
    order = np.lexsort((-score, cam))
    cam, box, score, cls = cam[order], box[order], score[order], cls[order]
    first = np.searchsorted(cam, cam, side="left")
    idx = pa.array(cam, pa.int64())
    names = pa.array(list(classes), pa.string())
    n = len(cam)
    return pa.table({
        "sample_token": cams.column("sample_token").take(idx),
        "scene_token": pa.array([scene.scene_token] * n, pa.string()),
        "sample_data_token": cams.column("sample_data_token").take(idx),
        "channel": cams.column("channel").take(idx),
        "detection_index": pa.array((np.arange(n) - first).astype(np.int32)),
        "class_name": names.take(pa.array(cls, pa.int64())),
        "score": pa.array(score),
        "x1_px": box[:, 0], "y1_px": box[:, 1], "x2_px": box[:, 2], "y2_px": box[:, 3],
        "logit": pa.array(logit(score)),
    })


def run_on_scene(scene: SceneInputs, dataroot: Path, classes: Sequence[str],
                 detect: Callable[[list[np.ndarray]], list[ImageDetections]], batch: int,
                 *, channels: Sequence[str] = (), same_shape: bool = False) -> pa.Table:
    """Run ``detect`` (a batch of BGR images -> their detections) over a scene's cameras."""
    out: list[tuple[int, ImageDetections]] = []
    for group in batched(scene_images(scene, dataroot, channels), batch,
                         same_shape=same_shape):
        dets = detect([img for _, img in group])
        out.extend((c, d) for (c, _), d in zip(group, dets, strict=True))
    return detections_table(scene, classes, out)


def param_threads(params: dict[str, Any]) -> int:
    """The ``threads`` parameter (0: torch's / ONNX Runtime's default)."""
    return int(params.get("threads", 0))


# --------------------------------------------------------------------------- registry entries

#: Shipped checkpoint of ``centernet-2d`` (``lt3d/models/weights/centernet-2d/``).
SHIPPED = ("lt3d.models", "weights/centernet-2d")
DESCRIPTIONS = {
    "centernet-2d": "lt3d's CenterNet-style 2D camera detector (trained by lt3d train)",
    "onnx-2d": "a user's 2D detector in ONNX (ONNX Runtime; --model SPEC.toml)",
    "torchscript-2d": "a user's 2D detector in TorchScript (--model SPEC.toml)",
    "torchvision-2d": "a torchvision detection architecture from a state dict (--model SPEC)",
}


def _defaults() -> dict[str, dict[str, Any]]:
    import tomllib
    from importlib import resources

    text = resources.files("lt3d.detectors").joinpath("data", "learned2d.toml").read_text()
    return tomllib.loads(text)


def configure(name: str, overrides: dict[str, Any] | None, label: str) -> dict[str, Any]:
    """The parameters of learned detector ``name`` with ``overrides``, checked (types, ranges).

    Raises:
        lt3d.detectors.sim.ParameterError: an unknown parameter or a bad value (named).
    """
    from lt3d.detectors.sim import ParameterError

    base = {k: v for k, v in _defaults()[name].items() if k != "version"}

    def where(k: str) -> str:
        return f"{label} {k}" if label.startswith("-") else f"{label}.{k}"

    out = dict(base)
    for k, v in (overrides or {}).items():
        if k not in base:
            raise ParameterError(f"unknown parameter {k!r}; expected one of {sorted(base)}",
                                 record=name, field=where(k))
        d = base[k]
        ok = (isinstance(v, str) if isinstance(d, str)
              else isinstance(v, list) and all(isinstance(x, str) for x in v)
              if isinstance(d, list)
              else isinstance(v, int) and not isinstance(v, bool) and v >= (1 if k == "batch"
                                                                             else 0))
        if k == "device" and v not in ("cpu", "cuda"):
            ok = False
        if not ok:
            raise ParameterError(f"expected a value like {d!r}, got {v!r:.80}", record=name,
                                 field=where(k))
        out[k] = v
    return out


def _checkpoint_folder(params: dict[str, Any]) -> Path:
    from importlib import resources

    if params["weights"]:
        return Path(params["weights"])
    return Path(str(resources.files(SHIPPED[0]).joinpath(SHIPPED[1])))


def _centernet_identity(params: dict[str, Any]) -> tuple[Path | None, dict[str, Any]]:
    from lt3d.models.checkpoint import weights_path

    folder = _checkpoint_folder(params)
    if not (folder / "card.json").exists() and not params["weights"]:
        raise InputError("no shipped centernet-2d checkpoint in this install; train one with "
                         "`lt3d train camera-2d` and give it with --weights DIR",
                         file=str(folder), field="weights")
    _, card = _centernet(folder, 0, "cpu")
    return weights_path(folder), {"config": card.config, "config_digest": card.config_digest,
                                  "channels": params["channels"]}


_LOADED: dict[tuple[str, ...], Any] = {}


def _centernet(folder: Path, threads: int, device: str) -> tuple[Any, Any]:
    """The loaded checkpoint (cached by folder and weights digest: one load per stage)."""
    from lt3d.models.checkpoint import weights_digest

    key = ("centernet-2d", str(folder.resolve()), weights_digest(folder), device)
    if key not in _LOADED:
        from lt3d.models.centernet2d import load_detector

        _LOADED.clear()
        _LOADED[key] = load_detector(folder, threads=threads, device=device)
    det, card = _LOADED[key]
    det.set_threads(threads)
    return det, card


def _centernet_run(scene: SceneInputs, dataroot: Path, seed: int, params: dict[str, Any]
                   ) -> pa.Table:
    det, _ = _centernet(_checkpoint_folder(params), param_threads(params), params["device"])

    def detect(images: list[np.ndarray]) -> list[ImageDetections]:
        return [ImageDetections(b, s, c) for b, s, c in det.detect(images)]

    from lt3d.models.centernet2d import classes_of

    return run_on_scene(scene, dataroot, classes_of(det.cfg), detect, int(params["batch"]),
                        channels=params["channels"])


def _spec_path(name: str, params: dict[str, Any]) -> Path:
    if not params["model"]:
        raise InputError(f"{name} needs a model spec: --model SPEC.toml (or --set model=...)",
                         record=name, field="model")
    return Path(params["model"])


def _adapter(name: str, params: dict[str, Any]) -> Any:
    from lt3d.detectors.adapters.contract import file_digest, load_model_spec

    path = _spec_path(name, params)
    spec = load_model_spec(path)
    stamp = [f"{p.stat().st_mtime_ns}:{p.stat().st_size}"
             for p in (path, spec.model_path, spec.class_map_path)]
    key = (name, str(path.resolve()), *stamp, str(param_threads(params)))
    if key not in _LOADED:
        from lt3d.detectors.adapters.core import load_model

        _LOADED.clear()
        model = load_model(path, param_threads(params))
        want = {"onnx-2d": "onnx", "torchscript-2d": "torchscript",
                "torchvision-2d": "torchvision"}[name]
        if model.spec.data.format != want:
            raise InputError(f"{name} runs format {want!r} models, the spec says "
                             f"{model.spec.data.format!r}", file=str(path), field="format")
        _LOADED[key] = (model, file_digest(model.spec.model_path))
    return _LOADED[key]


def _adapter_identity(name: str) -> Callable[[dict[str, Any]], tuple[Path | None,
                                                                      dict[str, Any]]]:
    def identity(params: dict[str, Any]) -> tuple[Path | None, dict[str, Any]]:
        model, _ = _adapter(name, params)
        return model.spec.model_path, {"spec": model.spec.as_dict(),
                                       "class_map": model.class_map.as_dict(),
                                       "channels": params["channels"]}

    return identity


def _adapter_run(name: str) -> Callable[[SceneInputs, Path, int, dict[str, Any]], pa.Table]:
    def run(scene: SceneInputs, dataroot: Path, seed: int, params: dict[str, Any]) -> pa.Table:
        model, _ = _adapter(name, params)
        c = model.spec.data.input
        return run_on_scene(scene, dataroot, model.class_map.classes, model.detect, c.batch,
                            channels=params["channels"], same_shape=c.width == 0)

    return run


def learned2d_detectors(cls: Any) -> dict[str, Any]:
    """The registry entries (``cls``: :class:`lt3d.detectors.registry.RegisteredDetector`)."""
    versions = {k: int(v["version"]) for k, v in _defaults().items()}
    out: dict[str, Any] = {
        "centernet-2d": cls(
            "centernet-2d", "camera-2d", "detections_2d", False, DESCRIPTIONS["centernet-2d"],
            _centernet_run, configure=lambda o, lab: configure("centernet-2d", o, lab),
            identity=_centernet_identity, model_version=versions["centernet-2d"]),
    }
    for name in ("onnx-2d", "torchscript-2d", "torchvision-2d"):
        out[name] = cls(
            name, "camera-2d", "detections_2d", False, DESCRIPTIONS[name], _adapter_run(name),
            configure=lambda o, lab, n=name: configure(n, o, lab),
            identity=_adapter_identity(name), model_version=versions[name])
    return out
