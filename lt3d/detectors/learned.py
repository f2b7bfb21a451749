"""The learned LiDAR detector ``centerpoint-lt3d``: lt3d's CenterPoint from a checkpoint.

``lt3d detect centerpoint-lt3d --weights DIR`` runs a checkpoint folder written by
``lt3d train lidar`` (without ``--weights``: the shipped one under
``lt3d/models/weights/centerpoint-lt3d/``). Frames are read from the scene's LiDAR records
(sweeps aggregated as the checkpoint's config says), run in batches under
``torch.inference_mode`` on the CPU (or CUDA when asked for and present), decoded with the
reference post-processing and written as ``detections_3d`` rows (global frame, the columns of
:func:`lt3d.detectors.sim.sim_lidar`). The cache key holds the weights' SHA-256 and the card's
model config (:func:`identity`), so new weights give a new key. torch is imported only when the
detector runs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.detectors.scene import SceneInputs
from lt3d.errors import InputError

NAME = "centerpoint-lt3d"
DESCRIPTION = "lt3d's LT3D CenterPoint (grouping-free head, hierarchy loss), learned, LiDAR"


def _defaults() -> dict[str, Any]:
    import tomllib
    from importlib import resources

    text = resources.files("lt3d.detectors").joinpath("data", "learned3d.toml").read_text()
    return dict(tomllib.loads(text)[NAME])


def version() -> int:
    """The detector's version (in its cache key)."""
    return int(_defaults()["version"])


def configure(overrides: dict[str, Any] | None, label: str) -> dict[str, Any]:
    """The detector's parameters with ``overrides``, checked.

    Raises:
        lt3d.detectors.sim.ParameterError: an unknown parameter or a bad value (named).
    """
    from lt3d.detectors.sim import ParameterError

    base = {k: v for k, v in _defaults().items() if k != "version"}
    out = dict(base)
    for k, v in (overrides or {}).items():
        where = f"{label} {k}" if label.startswith("-") else f"{label}.{k}"
        if k not in base:
            raise ParameterError(f"unknown parameter {k!r}; expected one of {sorted(base)}",
                                 record=NAME, field=where)
        d = base[k]
        if isinstance(d, str):
            ok = isinstance(v, str) and (k != "device" or v in ("cpu", "cuda"))
        else:
            ok = isinstance(v, int) and not isinstance(v, bool) and v >= (1 if k == "batch"
                                                                          else 0)
        if not ok:
            raise ParameterError(f"expected a value like {d!r}, got {v!r:.80}", record=NAME,
                                 field=where)
        out[k] = v
    return out


def shipped_weights() -> Path:
    """The shipped checkpoint folder."""
    return Path(__file__).resolve().parents[1] / "models" / "weights" / NAME


def _folder(params: dict[str, Any]) -> Path:
    return Path(params["weights"]) if params["weights"] else shipped_weights()


_LOADED: dict[tuple[str, ...], Any] = {}


def load(folder: Path, *, threads: int = 0, device: str = "cpu") -> Any:
    """The model of a checkpoint folder, validated (cached by folder, digest and device).

    Raises:
        InputError: see :func:`lt3d.models.centerpoint_io.load_model`; CUDA asked for but absent.
    """
    from lt3d.models.checkpoint import weights_digest

    key = (str(Path(folder).resolve()), weights_digest(folder), device)
    if key not in _LOADED:
        import torch

        from lt3d.models.centerpoint_io import load_model

        if device == "cuda" and not torch.cuda.is_available():
            raise InputError("device 'cuda' asked for, but torch sees no CUDA device",
                             record=NAME, field="device")
        _LOADED.clear()
        _LOADED[key] = load_model(folder).to(device)
    if threads:
        import torch

        torch.set_num_threads(threads)
    return _LOADED[key]


def identity(params: dict[str, Any]) -> tuple[Path | None, dict[str, Any]]:
    """``(weights file, key params)`` for the cache key: the weights and the card's config.

    Raises:
        InputError: no checkpoint there, or one that does not validate.
    """
    from lt3d.models.checkpoint import read_card, weights_path

    folder = _folder(params)
    if not (folder / "card.json").exists() and not params["weights"]:
        raise InputError(f"no shipped {NAME} checkpoint in this install; train one with "
                         "`lt3d train lidar` (scripts/train_models.sh) and give it with "
                         "--weights DIR", file=str(folder), field="weights")
    load(folder, device="cpu")
    if params["device"] == "cuda":
        import torch

        if not torch.cuda.is_available():  # refused before anything is written
            raise InputError("device 'cuda' asked for, but torch sees no CUDA device",
                             record=NAME, field="device")
    card = read_card(folder)
    return weights_path(folder), {"config": card.config, "config_digest": card.config_digest}


def run(scene: SceneInputs, dataroot: Path, seed: int, params: dict[str, Any]) -> pa.Table:
    """The detections of one scene (``seed`` is unused: inference is deterministic)."""
    from lt3d.models.centerpoint import predict
    from lt3d.models.lidar_data import frames_from_rows, to_global

    device = str(params["device"])
    model = load(_folder(params), threads=int(params["threads"]), device=device)
    if scene.lidar is None or scene.lidar.num_rows == 0:
        raise InputError("expected LIDAR_TOP records for the scene's samples", file="sensors",
                         record=scene.scene_token, field="channel")
    rows = scene.lidar.append_column("scene_token", pa.array(
        [scene.scene_token] * scene.lidar.num_rows, pa.string()))
    frames = frames_from_rows(Path(dataroot), rows, scene.samples,
                              sweeps=model.cfg.input.sweeps)
    dets = predict(model, frames, batch_size=int(params["batch"]), device=device)
    parts = []
    for i, (fr, d) in enumerate(zip(frames, dets, strict=True)):
        g = to_global(d.boxes, fr.ego_rotation, fr.ego_translation)
        parts.append((np.full(len(d.scores), i, dtype=np.int64), d.labels, d.scores, g))
    sample = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
    cls = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
    score = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0)
    box = np.concatenate([p[3] for p in parts]) if parts else np.zeros((0, 9))
    return detections_table(scene, sample, cls, score, box, model.hm.names[: model.hm.fine])


def detections_table(scene: SceneInputs, sample: np.ndarray, cls: np.ndarray,
                     score: np.ndarray, box: np.ndarray, classes: tuple[str, ...]) -> pa.Table:
    """``detections_3d`` rows: per sample by descending score (the columns of sim_lidar)."""
    from lt3d.geometry.se3 import quat_from_yaw

    order = np.lexsort((np.arange(len(score)), -score, sample))
    sample, cls, score, box = sample[order], cls[order], score[order], box[order]
    first = np.searchsorted(sample, sample, side="left")
    q = quat_from_yaw(box[:, 6]) if len(box) else np.zeros((0, 4))
    tokens = np.array(scene.samples.column("sample_token").to_pylist(), dtype=object)
    names = np.array(classes, dtype=object)
    n = len(sample)
    p = np.clip(score, 1e-12, 1 - 1e-12)
    return pa.table({
        "sample_token": pa.array(tokens[sample].tolist() if n else [], pa.string()),
        "scene_token": pa.array([scene.scene_token] * n, pa.string()),
        "detection_index": pa.array((np.arange(n) - first).astype(np.int32)),
        "class_name": pa.array(names[cls].tolist() if n else [], pa.string()),
        "score": pa.array(score.astype(np.float64)),
        "tx_m": box[:, 0], "ty_m": box[:, 1], "tz_m": box[:, 2],
        "length_m": box[:, 3], "width_m": box[:, 4], "height_m": box[:, 5],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "vx_m_per_s": box[:, 7], "vy_m_per_s": box[:, 8],
        "attribute_name": pa.array([None] * n, pa.string()),
        "logit": pa.array(np.log(p / (1 - p))),
    })


def learned3d_detectors(cls: Any) -> dict[str, Any]:
    """The registry entries (``cls``: :class:`lt3d.detectors.registry.RegisteredDetector`)."""
    return {NAME: cls(NAME, "lidar", "detections_3d", False, DESCRIPTION, run,
                      configure=configure, identity=identity, model_version=version())}
