"""Evaluation presets: named, versioned protocol parameters stored as data (``presets/*.toml``)."""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass
from functools import cache
from importlib import resources
from typing import Any

from lt3d.errors import UnknownName
from lt3d.taxonomy import Taxonomy, load_taxonomy


@dataclass(frozen=True)
class EvalPreset:
    """A detection-evaluation protocol.

    Attributes:
        name: preset name (``nuscenes``, ``lt3d``).
        version: data version of the preset file.
        description: one line for reports.
        taxonomy: taxonomy whose ``eval_order`` classes are evaluated.
        dist_ths: matching thresholds on the BEV centre distance, metres.
        dist_th_tp: the threshold whose matches give the TP errors.
        min_recall: recall below which precision is ignored by AP and TP errors.
        min_precision: precision subtracted (and clipped) in AP.
        max_boxes_per_sample: more predictions in a sample is an error.
        mean_ap_weight: weight of mAP in NDS.
        lca_levels: hierarchy levels evaluated (0 = the fine class only).
        key_format: how the reference writes ``label_aps`` keys.
        bike_rack_category: raw category of the bike racks used by the filter.
        bike_rack_classes: classes dropped when their centre lies in a bike rack.
        attributes: the attribute names a prediction may carry ('' too).
    """

    name: str
    version: int
    description: str
    taxonomy: str
    dist_ths: tuple[float, ...]
    dist_th_tp: float
    min_recall: float
    min_precision: float
    max_boxes_per_sample: int
    mean_ap_weight: int
    lca_levels: tuple[int, ...]
    key_format: str
    bike_rack_category: str
    bike_rack_classes: tuple[str, ...]
    attributes: tuple[str, ...]
    dist_fcn: str = "center_distance"

    @property
    def tax(self) -> Taxonomy:
        """The preset's taxonomy."""
        return load_taxonomy(self.taxonomy)

    @property
    def class_names(self) -> tuple[str, ...]:
        """Evaluated classes, in the evaluator's loop order."""
        return self.tax.eval_order

    def class_range(self) -> dict[str, float]:
        """Evaluation range per class, metres, in loop order."""
        return {c: self.tax.range_m(c) for c in self.class_names}

    def as_dict(self) -> dict[str, Any]:
        """All parameters, JSON-friendly."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def config_hash(self) -> str:
        """Stable hash of the parameters (canonical JSON)."""
        doc = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(doc.encode()).hexdigest()[:16]

    def devkit_cfg(self) -> dict[str, Any]:
        """The ``cfg`` block of the devkit's metrics_summary.json."""
        return {
            "class_range": {c: _num(r) for c, r in self.class_range().items()},
            "dist_fcn": self.dist_fcn,
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }


def _num(x: float) -> float | int:
    return int(x) if float(x).is_integer() else x


def available_presets() -> tuple[str, ...]:
    """Names of the shipped presets."""
    files = resources.files("lt3d.metrics").joinpath("presets").iterdir()
    return tuple(sorted(f.name.removesuffix(".toml") for f in files if f.name.endswith(".toml")))


def _preset_doc(name: str) -> dict[str, Any]:
    if name not in available_presets():
        raise UnknownName(f"unknown preset {name!r}; expected one of {list(available_presets())}")
    return tomllib.loads(
        resources.files("lt3d.metrics").joinpath("presets", f"{name}.toml").read_text()
    )


def preset_kind(name: str) -> str:
    """The kind of a shipped preset, its file's ``kind`` key.

    ``nuscenes`` (nuScenes-style, :class:`EvalPreset`: ``nuscenes``, ``lt3d``) or ``av2``
    (:class:`~lt3d.metrics.av2.config.Av2Preset`: ``av2``, ``av2-lt3d``).

    Raises:
        UnknownName: no preset of that name.
    """
    return str(_preset_doc(name).get("kind", "nuscenes"))


@cache
def load_preset(name: str) -> EvalPreset:
    """Load a shipped nuScenes-style evaluation preset by name.

    Raises:
        UnknownName: no preset of that name, or an AV2 preset (load it with
            :func:`lt3d.metrics.av2.config.load_av2_preset`).
    """
    doc = _preset_doc(name)
    if doc.get("kind", "nuscenes") != "nuscenes":
        raise UnknownName(
            f"preset {name!r} is of kind {doc['kind']!r}, not a nuScenes-style preset; "
            f"expected one of {[n for n in available_presets() if preset_kind(n) == 'nuscenes']}"
        )
    return EvalPreset(
        name=str(doc["name"]),
        version=int(doc["version"]),
        description=str(doc["description"]),
        taxonomy=str(doc["taxonomy"]),
        dist_ths=tuple(float(x) for x in doc["dist_ths"]),
        dist_th_tp=float(doc["dist_th_tp"]),
        min_recall=float(doc["min_recall"]),
        min_precision=float(doc["min_precision"]),
        max_boxes_per_sample=int(doc["max_boxes_per_sample"]),
        mean_ap_weight=int(doc["mean_ap_weight"]),
        lca_levels=tuple(int(x) for x in doc["lca_levels"]),
        key_format=str(doc["key_format"]),
        bike_rack_category=str(doc["bike_rack_category"]),
        bike_rack_classes=tuple(doc["bike_rack_classes"]),
        attributes=tuple(doc["attributes"]),
        dist_fcn=str(doc.get("dist_fcn", "center_distance")),
    )
