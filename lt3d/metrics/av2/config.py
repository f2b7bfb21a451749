"""AV2 evaluation presets: av2's ``DetectionCfg`` as data (``lt3d/metrics/presets/<name>.toml``).

A preset file of ``kind = "av2"`` holds the fields of :class:`Av2Preset`; other keys (the
hierarchy settings of ``av2-lt3d``, written by its owner) are kept in :attr:`Av2Preset.extra`.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from typing import Any

from lt3d.errors import UnknownName
from lt3d.metrics.presets import _preset_doc, available_presets


@dataclass(frozen=True)
class Av2Preset:
    """av2's ``DetectionCfg`` (0.3.6) plus the summary constants; see ``presets/av2.toml``."""

    name: str
    version: int
    description: str
    taxonomy: str
    categories: tuple[str, ...]
    affinity_thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    tp_threshold_m: float = 2.0
    max_range_m: float = 150.0
    max_num_dts_per_category: int = 100
    num_recall_samples: int = 101
    eval_only_roi_instances: bool = True
    num_decimals: int = 3
    min_ap: float = 0.0
    max_normalized_ase: float = 1.0
    min_cds: float = 0.0
    max_scale_error: float = 1.0
    affinity_type: str = "CENTER"
    filter_metric: str = "EUCLIDEAN"
    reference: str = "av2==0.3.6"
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def max_yaw_rad_error(self) -> float:
        """av2's ``MAX_YAW_RAD_ERROR`` (pi)."""
        return math.pi

    @property
    def metrics_defaults(self) -> tuple[float, float, float, float, float]:
        """AP, ATE, ASE, AOE, CDS of a category without GT or TP (``DetectionCfg``)."""
        return (self.min_ap, self.tp_threshold_m, self.max_normalized_ase,
                self.max_yaw_rad_error, self.min_cds)

    @property
    def tp_normalization_terms(self) -> tuple[float, float, float]:
        """The divisors of ATE, ASE, AOE in the TP scores."""
        return (self.tp_threshold_m, self.max_scale_error, self.max_yaw_rad_error)

    def with_roi(self, on: bool) -> Av2Preset:
        """The same preset with ROI filtering on or off."""
        return replace(self, eval_only_roi_instances=on)

    def as_dict(self) -> dict[str, Any]:
        """All parameters, JSON-friendly (``extra`` included)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def config_hash(self) -> str:
        """Stable hash of the parameters (canonical JSON)."""
        doc = json.dumps(self.as_dict(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(doc.encode()).hexdigest()[:16]


_FIELDS = {
    "affinity_thresholds_m": lambda v: tuple(float(x) for x in v),
    "tp_threshold_m": float, "max_range_m": float, "max_num_dts_per_category": int,
    "num_recall_samples": int, "eval_only_roi_instances": bool, "num_decimals": int,
    "min_ap": float, "max_normalized_ase": float, "min_cds": float, "max_scale_error": float,
    "affinity_type": str, "filter_metric": str, "reference": str,
}


@cache
def load_av2_preset(name: str) -> Av2Preset:
    """Load a shipped AV2 preset (``kind = "av2"``) by name.

    A preset other than ``av2`` takes the keys it leaves out from ``av2.toml``.

    Raises:
        UnknownName: no preset of that name, or one of another kind.
    """
    doc = _preset_doc(name)
    if doc.get("kind") != "av2":
        raise UnknownName(
            f"preset {name!r} is not an AV2 preset; expected one of "
            f"{[n for n in available_presets() if _preset_doc(n).get('kind') == 'av2']}"
        )
    if name != "av2":  # keys a derived preset leaves out are the official preset's
        doc = {**{k: v for k, v in _preset_doc("av2").items() if k in _FIELDS
                  or k in ("taxonomy", "categories")}, **doc}
    known = {"kind", "name", "version", "description", "taxonomy", "categories", *_FIELDS}
    kwargs: dict[str, Any] = {k: conv(doc[k])  # type: ignore[operator]
                              for k, conv in _FIELDS.items() if k in doc}
    return Av2Preset(
        name=str(doc["name"]), version=int(doc["version"]),
        description=str(doc["description"]), taxonomy=str(doc["taxonomy"]),
        categories=tuple(str(c) for c in doc["categories"]),
        extra={k: v for k, v in doc.items() if k not in known},
        **kwargs,
    )
