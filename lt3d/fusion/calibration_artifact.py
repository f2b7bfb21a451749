"""Calibration artifacts: their key, the search grids, and reading and writing them.

A calibration is a versioned JSON document ``<store>/calibration/<key>.json`` (schema
:data:`SCHEMA`, version :data:`CALIBRATION_VERSION`); :func:`calibration_key` hashes what it
depends on (the method and its preset, the input keys, the dataset fingerprint, the splits, the
grid and the evaluation preset, and any fixed overrides). The search that fills it is
:mod:`lt3d.fusion.calibration_search`, run by :func:`lt3d.fusion.calibrate.calibrate`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from lt3d.detections.cache import CacheEntry, canonical_json
from lt3d.errors import InputError, UnknownName
from lt3d.fusion.params import resolve_params
from lt3d.io.store import Dataset, Store
from lt3d.metrics.av2.config import Av2Preset
from lt3d.metrics.presets import EvalPreset

log = logging.getLogger(__name__)

CALIBRATION_VERSION = 1
"""Version of the algorithm and of the artifact's layout (part of the key)."""

SCHEMA = "lt3d.calibration"
_KEY_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
#: The per-class tables a temperature calibration tunes, in this order.
PER_CLASS_TEMPERATURE = ("tau_2d", "tau_3d", "prior")


def default_grid(calibration: str) -> dict[str, Any]:
    """The shipped grid of a calibration rule (``temperature`` or ``linear``)."""
    text = resources.files("lt3d.fusion").joinpath("data", "calibration.toml").read_text()
    doc = tomllib.loads(text)
    if calibration not in doc:
        raise UnknownName(f"no calibration grid for {calibration!r}")
    return dict(doc[calibration])


def check_grid(calibration: str, grid: Mapping[str, Any]) -> dict[str, Any]:
    """A search grid of a calibration rule, checked (keys and values), numbers as floats.

    Raises:
        InputError: an unknown key or a bad value, naming the key.
    """
    origin = "calibration grid"
    out: dict[str, Any] = {}
    if calibration == "temperature":
        allowed = (*PER_CLASS_TEMPERATURE, "w")
        for k, v in grid.items():
            if k not in allowed:
                raise InputError(f"expected grid keys of {list(allowed)}, got {k!r}",
                                 file=origin, field=k)
            if not isinstance(v, list | tuple) or not v or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)
                for x in v
            ):
                raise InputError(f"expected a non-empty list of numbers, got {v!r}",
                                 file=origin, field=k)
            out[k] = [float(x) for x in v]
    else:
        need = {"factor_step": float, "factor_min": float, "factor_max": float, "max_steps": int}
        for k in grid:
            if k not in need:
                raise InputError(f"expected grid keys of {sorted(need)}, got {k!r}",
                                 file=origin, field=k)
        for k, typ in need.items():
            v = grid.get(k)
            if isinstance(v, bool) or not isinstance(v, int | float) or (
                typ is int and not isinstance(v, int)
            ):
                raise InputError(f"expected a number, got {v!r}", file=origin, field=k)
            out[k] = typ(v)
        if not out["factor_step"] > 0 or not 0 <= out["factor_min"] <= out["factor_max"]:
            raise InputError("expected factor_step > 0 and 0 <= factor_min <= factor_max",
                             file=origin, field="factor_step")
    return out


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration artifact.

    Attributes:
        key: the artifact's key (``<method>-<16 hex>``).
        path: its JSON file.
        status: ``computed`` or ``cached``.
        artifact: the whole document (see :func:`calibrate`).
    """

    key: str
    path: Path
    status: str
    artifact: Mapping[str, Any]

    @property
    def method(self) -> str:
        """The fusion method calibrated."""
        return str(self.artifact["method"])

    @property
    def params(self) -> dict[str, Any]:
        """Overrides of the method's preset (empty if the calibration was rejected)."""
        out: dict[str, Any] = json.loads(json.dumps(self.artifact["params"]))  # a deep copy
        return out

    @property
    def before(self) -> dict[str, float]:
        """All/Many/Medium/Few mAP (LCA0) of the uncalibrated method on the tuned split."""
        return dict(self.artifact["before"])

    @property
    def after(self) -> dict[str, float]:
        """The same with the calibrated parameters (as tuned; see ``accepted``)."""
        return dict(self.artifact["after"])


def calibration_dir(store: Store) -> Path:
    """The folder of a store's calibration artifacts."""
    return store.root / "calibration"


def load_calibration(key: str, store: Store | str | Path | None = None) -> CalibrationResult:
    """A stored calibration artifact by key (or by the path of its JSON file).

    Raises:
        UnknownName: no such artifact.
        InputError: the file is not a calibration artifact of this version.
    """
    st = store if isinstance(store, Store) else Store(store)
    path = Path(key)
    if not (path.suffix == ".json" and path.is_file()):
        if not key or not set(key) <= _KEY_CHARS:
            raise UnknownName(f"no calibration {key!r}")
        path = calibration_dir(st) / f"{key}.json"
        if not path.is_file():
            raise UnknownName(f"no calibration {key!r} in store {st.root}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read calibration artifact: {exc}", file=str(path)) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise InputError(f"expected a {SCHEMA} document", file=str(path), field="schema")
    if doc.get("version") != CALIBRATION_VERSION:
        raise InputError(f"expected version {CALIBRATION_VERSION}, got {doc.get('version')!r}",
                         file=str(path), field="version")
    return CalibrationResult(str(doc["key"]), path, "cached", doc)




def cached_artifact(path: Path, store: Store) -> CalibrationResult | None:
    """The stored artifact at ``path``, or None (absent, or damaged: then reported)."""
    if not path.is_file():
        return None
    try:
        found = load_calibration(str(path), store)
    except InputError as exc:
        log.warning("%s; computing it again", exc)
        return None
    log.info("%s: cached", found.key)
    return CalibrationResult(found.key, path, "cached", found.artifact)


def calibration_key(
    method: str,
    dataset: Dataset,
    split: str,
    lidar_entry: CacheEntry,
    camera_entry: CacheEntry | None,
    preset: EvalPreset | Av2Preset,
    train_split: str,
    grid: Mapping[str, Any],
    params: Mapping[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """The artifact key and the facts it hashes (``params``: the fixed overrides, if any).

    Only manifests and presets go in: a cached calibration is found without reading any table.
    The evaluation preset is named with its version and hash; an AV2 one (``av2-lt3d``) also
    with its kind, so an AV2 calibration never shares a key with a nuScenes one (whose facts
    are as they were: their keys do not change).
    """
    base = resolve_params(method, params)
    p = preset
    facts = {
        "calibration_version": CALIBRATION_VERSION,
        "method": method,
        "fusion_preset": {"name": base.name, "version": base.version,
                          "config_hash": base.config_hash()},
        "dataset": {"name": dataset.name, "fingerprint": dataset.fingerprint},
        "split": split,
        "train_split": train_split,
        "lidar": lidar_entry.key,
        "camera": camera_entry.key if camera_entry else None,
        "grid": dict(grid),
        "eval_preset": {"name": p.name, "version": p.version, "config_hash": p.config_hash(),
                        **({"kind": "av2"} if isinstance(p, Av2Preset) else {})},
    }
    if params:
        facts["params"] = json.loads(canonical_json(dict(params)))
    digest = hashlib.sha256(canonical_json(facts).encode()).hexdigest()[:16]
    return f"{method}-{digest}", facts

