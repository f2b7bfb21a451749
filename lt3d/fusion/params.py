"""Fusion presets: named parameter sets with provenance, stored as data (``presets/*.toml``).

A preset file has top-level keys named as the fields of :class:`FusionParams` plus ``name``,
``version``, ``description`` and ``provenance``; per-class tables (``tau_2d``, ``tau_3d``,
``prior``, ``factor``) are TOML tables ``class = value``, and a class missing from a table takes
the table's ``default_*`` value. Overrides (:func:`resolve_params`) use the same keys; a per-class
override is merged key by key into the preset's table.

The parameter schema is :class:`FusionParams` (each field's type, the choices of
``_CHOICES``, the ranges :func:`_check` enforces). Overrides from the command line
(``lt3d fuse METHOD --set KEY=VALUE --params FILE.toml``) are parsed by :func:`parse_set` and
:func:`load_params_file`, merged by :func:`merge_overrides` and validated by
:func:`check_overrides`: an unknown key, a key that is not a parameter (the preset's
``name``, ``version``, ``description``, ``provenance``, its ``method``) or a bad value is an
:class:`~lt3d.errors.InputError` naming the key.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from lt3d.errors import InputError, UnknownName
from lt3d.taxonomy import load_taxonomy

Method = Literal["late", "mmf", "identity"]
Gate = Literal["none", "gt", "ge"]
Objective = Literal["iou", "iou_minus_threshold"]
Calibration = Literal["temperature", "linear"]
Disagreement = Literal["relabel_calibrated", "relabel_raw"]
NotProjected = Literal["keep", "unmatched"]
Distance = Literal["bev", "3d"]
MatchMode = Literal["image_iou", "center_3d"]
DepthStatistic = Literal["median", "mean"]

_CHOICES: dict[str, tuple[str, ...]] = {
    "method": ("late", "mmf", "identity"),
    "lidar_score_gate": ("none", "gt", "ge"),
    "camera_score_gate": ("none", "gt", "ge"),
    "projection_rule": ("clip", "reference"),
    "assignment_objective": ("iou", "iou_minus_threshold"),
    "calibration": ("temperature", "linear"),
    "disagreement": ("relabel_calibrated", "relabel_raw"),
    "not_projected": ("keep", "unmatched"),
    "mmf_distance": ("bev", "3d"),
    "match_mode": ("image_iou", "center_3d"),
    "depth_statistic": ("median", "mean"),
}
_PER_CLASS = ("tau_2d", "tau_3d", "prior", "factor")
_META = ("name", "version", "description", "provenance")
#: Keys an override may not set: the preset's identity, and the kind of method it is.
FIXED_KEYS = (*_META, "method")
#: Parameters of the ``center_3d`` matching (``mmlf-3d``); left out of :meth:`FusionParams.as_dict`
#: (so of the config hash) while ``match_mode`` is ``image_iou`` and they are at their defaults,
#: which keeps the hashes (and cache keys) of the image-plane presets as they were.
_CENTER_3D = ("match_mode", "center_dist_m", "depth_statistic", "min_points")


@dataclass(frozen=True)
class FusionParams:
    """Every parameter of the fusion methods (meaning of each: ``presets/mmlf.toml``).

    Attributes:
        name: preset name.
        version: data version of the preset file.
        description: one line for reports.
        provenance: where the values come from.
        method: ``late`` (MMLF-style 2D late fusion), ``mmf`` (3D filtering) or ``identity``.
        taxonomy: taxonomy whose classes the per-class tables may name.
        lidar_score_gate: ``none``, ``gt`` (keep ``score > t``) or ``ge`` (keep ``score >= t``);
            LiDAR detections failing it are deleted.
        lidar_score_threshold: the LiDAR gate's threshold.
        camera_score_gate: the same for 2D detections (failing ones are ignored).
        camera_score_threshold: the 2D gate's threshold.
        projection_rule: ``clip`` or ``reference`` (:mod:`lt3d.geometry.camera`).
        near_m: near plane of the ``clip`` rule; for ``center_3d``, also the minimum depth of
            the LiDAR points that inflate a 2D box.
        min_depth_m: minimum corner depth of the ``reference`` rule.
        truncate: truncate projected pixel coordinates toward zero.
        hull: cut the projected points' convex hull to the image.
        iou_threshold: a pair can match only if its IoU is strictly above this.
        assignment_objective: per camera, maximise the sum over matched pairs of ``iou`` or of
            ``iou_minus_threshold``.
        class_aware_matching: only same-class pairs can match (so no relabelling).
        calibration: ``temperature`` (``sigmoid(logit / tau)``) or ``linear`` (``factor * s2``,
            the 3D score raw).
        disagreement: on a class mismatch take the 2D class and the ``relabel_calibrated`` or
            ``relabel_raw`` 2D score.
        w: factor on the score of a projected but unmatched LiDAR detection.
        not_projected: a box projecting into no camera ``keep``s its score or is treated as
            ``unmatched`` (score times ``w``).
        default_tau: temperature of classes missing from ``tau_2d`` / ``tau_3d``.
        default_prior: prior of classes missing from ``prior``.
        default_factor: linear factor of classes missing from ``factor``.
        tau_2d: per-class temperature of the 2D scores.
        tau_3d: per-class temperature of the LiDAR scores.
        prior: per-class prior ``p(c)``.
        factor: per-class linear factor on the 2D score (``linear`` calibration).
        mmf_radius_m: MMF keeps a LiDAR detection with a same-class camera-3D detection at a
            distance ``< mmf_radius_m``.
        mmf_distance: ``bev`` (xy) or ``3d`` (xyz) centre distance.
        mmf_classes: the classes MMF filters; others pass through.
        match_mode: ``image_iou`` (projected LiDAR boxes matched to 2D boxes by IoU) or
            ``center_3d`` (2D boxes inflated to 3D with the LiDAR points in their frustum,
            matched by centre distance; ``presets/mmlf-3d.toml``).
        center_dist_m: ``center_3d``: a pair can match only if the BEV (xy, ego frame of the
            LiDAR key frame) distance of the centres is strictly below this.
        depth_statistic: ``center_3d``: the depth of an inflated 2D box, ``median`` or ``mean``
            of the depths of the LiDAR points projecting inside it (depth ``> near_m``).
        min_points: ``center_3d``: a 2D box with fewer LiDAR points inside is not inflated (and
            so matches nothing).
    """

    name: str = "custom"
    version: int = 1
    description: str = ""
    provenance: str = ""
    method: Method = "late"
    taxonomy: str = "nuscenes-lt3d"
    lidar_score_gate: Gate = "none"
    lidar_score_threshold: float = 0.0
    camera_score_gate: Gate = "none"
    camera_score_threshold: float = 0.0
    projection_rule: Literal["clip", "reference"] = "clip"
    near_m: float = 0.1
    min_depth_m: float = 0.5
    truncate: bool = False
    hull: bool = False
    iou_threshold: float = 0.5
    assignment_objective: Objective = "iou"
    class_aware_matching: bool = False
    calibration: Calibration = "temperature"
    disagreement: Disagreement = "relabel_calibrated"
    w: float = 0.4
    not_projected: NotProjected = "keep"
    default_tau: float = 1.0
    default_prior: float = 0.1
    default_factor: float = 1.0
    tau_2d: Mapping[str, float] = field(default_factory=dict)
    tau_3d: Mapping[str, float] = field(default_factory=dict)
    prior: Mapping[str, float] = field(default_factory=dict)
    factor: Mapping[str, float] = field(default_factory=dict)
    mmf_radius_m: float = 8.0
    mmf_distance: Distance = "bev"
    mmf_classes: tuple[str, ...] = ()
    match_mode: MatchMode = "image_iou"
    center_dist_m: float = 2.0
    depth_statistic: DepthStatistic = "median"
    min_points: int = 3

    @property
    def needs_points(self) -> bool:
        """Whether the method reads the LiDAR point clouds (``center_3d`` matching)."""
        return self.method == "late" and self.match_mode == "center_3d"

    def as_dict(self) -> dict[str, Any]:
        """All parameters, JSON-friendly (per-class tables sorted by class)."""
        out: dict[str, Any] = {}
        for k, v in asdict(self).items():
            if isinstance(v, tuple):
                out[k] = list(v)
            elif isinstance(v, Mapping):
                out[k] = {c: v[c] for c in sorted(v)}
            else:
                out[k] = v
        if self.match_mode == "image_iou" and all(
            out[k] == _DEFAULTS[k] for k in _CENTER_3D
        ):
            for k in _CENTER_3D:
                del out[k]
        return out

    def config_hash(self) -> str:
        """Stable hash of the parameters (canonical JSON, without name/description/provenance)."""
        doc = {k: v for k, v in self.as_dict().items() if k not in _META}
        text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def class_value(self, table: str, cls: str) -> float:
        """The per-class value of ``table`` (``tau_2d``, ``tau_3d``, ``prior``, ``factor``)."""
        values: Mapping[str, float] = getattr(self, table)
        default = {
            "tau_2d": self.default_tau,
            "tau_3d": self.default_tau,
            "prior": self.default_prior,
            "factor": self.default_factor,
        }[table]
        return float(values.get(cls, default))


_DEFAULTS: dict[str, Any] = {f.name: f.default for f in fields(FusionParams)}


def _bad(key: str, message: str, origin: str) -> InputError:
    return InputError(message, file=origin, field=key)


def _number(value: Any, key: str, origin: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _bad(key, f"expected a number, got {value!r}", origin)
    x = float(value)
    if not math.isfinite(x):
        raise _bad(key, f"expected a finite number, got {value!r}", origin)
    return x


def _build(doc: Mapping[str, Any], origin: str) -> FusionParams:
    known = {f.name: f for f in fields(FusionParams)}
    kwargs: dict[str, Any] = {}
    for key, value in doc.items():
        if key not in known:
            raise _bad(key, f"unknown fusion parameter; expected one of {sorted(known)}", origin)
        default = known[key].default
        if key in _PER_CLASS:
            if not isinstance(value, Mapping):
                raise _bad(key, f"expected a table class = value, got {value!r}", origin)
            kwargs[key] = {str(c): _number(v, f"{key}.{c}", origin) for c, v in value.items()}
        elif key == "mmf_classes":
            if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
                raise _bad(key, f"expected a list of class names, got {value!r}", origin)
            kwargs[key] = tuple(value)
        elif key in _CHOICES:
            if value not in _CHOICES[key]:
                raise _bad(key, f"expected one of {list(_CHOICES[key])}, got {value!r}", origin)
            kwargs[key] = value
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise _bad(key, f"expected true or false, got {value!r}", origin)
            kwargs[key] = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise _bad(key, f"expected an integer, got {value!r}", origin)
            kwargs[key] = value
        elif isinstance(default, float):
            kwargs[key] = _number(value, key, origin)
        else:
            if not isinstance(value, str):
                raise _bad(key, f"expected a string, got {value!r}", origin)
            kwargs[key] = value
    params = FusionParams(**kwargs)
    _check(params, origin)
    return params


def _check(p: FusionParams, origin: str) -> None:
    tax = load_taxonomy(p.taxonomy)
    classes = set(tax.classes)
    for table in _PER_CLASS:
        for cls, v in getattr(p, table).items():
            if cls not in classes:
                raise _bad(f"{table}.{cls}", f"expected a class of {p.taxonomy}", origin)
            if table in ("tau_2d", "tau_3d") and not v > 0:
                raise _bad(f"{table}.{cls}", f"expected a temperature > 0, got {v}", origin)
            if table == "prior" and not 0 < v < 1:
                raise _bad(f"{table}.{cls}", f"expected a prior in (0, 1), got {v}", origin)
    for cls in p.mmf_classes:
        if cls not in classes:
            raise _bad("mmf_classes", f"expected classes of {p.taxonomy}, got {cls!r}", origin)
    if not p.default_tau > 0:
        raise _bad("default_tau", f"expected > 0, got {p.default_tau}", origin)
    if not 0 < p.default_prior < 1:
        raise _bad("default_prior", f"expected in (0, 1), got {p.default_prior}", origin)
    if not 0 <= p.iou_threshold < 1:
        raise _bad("iou_threshold", f"expected in [0, 1), got {p.iou_threshold}", origin)
    if not p.w >= 0:
        raise _bad("w", f"expected >= 0, got {p.w}", origin)
    if not p.mmf_radius_m > 0:
        raise _bad("mmf_radius_m", f"expected > 0, got {p.mmf_radius_m}", origin)
    if not p.near_m > 0:
        raise _bad("near_m", f"expected > 0, got {p.near_m}", origin)
    if not p.center_dist_m > 0:
        raise _bad("center_dist_m", f"expected > 0, got {p.center_dist_m}", origin)
    if not p.min_points >= 1:
        raise _bad("min_points", f"expected >= 1, got {p.min_points}", origin)
    if not p.min_depth_m >= 0:
        raise _bad("min_depth_m", f"expected >= 0, got {p.min_depth_m}", origin)


def available_presets() -> tuple[str, ...]:
    """Names of the shipped fusion presets."""
    files = resources.files("lt3d.fusion").joinpath("presets").iterdir()
    return tuple(sorted(f.name.removesuffix(".toml") for f in files if f.name.endswith(".toml")))


@cache
def load_preset(name: str) -> FusionParams:
    """Load a shipped fusion preset by name (``mmlf``, ``mmlf-reference``, ``mmf``, ...).

    Raises:
        UnknownName: no preset of that name.
    """
    if name not in available_presets():
        raise UnknownName(
            f"unknown fusion method {name!r}; expected one of {list(available_presets())}"
        )
    origin = f"fusion preset {name}.toml"
    text = resources.files("lt3d.fusion").joinpath("presets", f"{name}.toml").read_text()
    params = _build(tomllib.loads(text), origin)
    if params.name != name:
        raise _bad("name", f"expected {name!r} (the file name), got {params.name!r}", origin)
    return params


def resolve_params(method: str, overrides: Mapping[str, Any] | None = None, *,
                   origin: str | None = None) -> FusionParams:
    """A preset with overrides applied (per-class tables merged class by class).

    Args:
        method: the preset name.
        overrides: parameter name -> value, e.g. ``{"w": 0.35, "factor": {"child": 3.0}}``.
        origin: where the overrides come from, named in errors (default ``overrides of fusion
            preset METHOD``).

    Returns:
        The parameters; ``name`` stays the preset's, and the config hash tells them apart.

    Raises:
        UnknownName: no preset of that name.
        InputError: an unknown parameter or a bad value.
    """
    base = load_preset(method)
    if not overrides:
        return base
    doc = {k: v for k, v in base.as_dict().items()}
    for key, value in overrides.items():
        if key in _PER_CLASS and isinstance(value, Mapping) and key in doc:
            doc[key] = {**doc[key], **value}
        else:
            doc[key] = value
    built = _build(doc, origin or f"overrides of fusion preset {method}")
    return replace(built, name=base.name)


def tunable_keys() -> list[str]:
    """The parameters an override may set, sorted: every field but :data:`FIXED_KEYS`."""
    return sorted(f.name for f in fields(FusionParams) if f.name not in FIXED_KEYS)


def check_overrides(method: str, overrides: Mapping[str, Any] | None, *,
                    origin: str = "--set") -> FusionParams:
    """Validate overrides of preset ``method`` against its parameter schema; the result.

    Raises:
        UnknownName: no preset of that name.
        InputError: an unknown key, one of :data:`FIXED_KEYS`, or a bad value (a wrong type, a
            choice not offered, a value out of range, a class outside the taxonomy), naming
            ``origin`` and the key.
    """
    known = tunable_keys()
    for key in overrides or {}:
        if key in FIXED_KEYS:
            raise _bad(key, f"not a parameter (it names the preset); expected one of {known}",
                       origin)
        if key not in known:
            raise _bad(key, f"unknown fusion parameter; expected one of {known}", origin)
    return resolve_params(method, overrides, origin=origin)


def merge_overrides(*layers: Mapping[str, Any] | None) -> dict[str, Any]:
    """Overrides merged in order, later layers winning (per-class tables merged by class)."""
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in (layer or {}).items():
            if key in _PER_CLASS and isinstance(value, Mapping) and isinstance(
                    out.get(key), Mapping):
                out[key] = {**out[key], **value}
            elif isinstance(value, Mapping):
                out[key] = dict(value)
            else:
                out[key] = value
    return out


def parse_set(items: Sequence[str], *, origin: str = "--set") -> dict[str, Any]:
    """``KEY=VALUE`` items as overrides (``lt3d fuse --set``), later items winning.

    ``VALUE`` is read as JSON where it parses (``0.35``, ``true``, ``["car"]``,
    ``{"child": 3.0}``), else taken as a string (``relabel_raw``). ``TABLE.CLASS=VALUE`` sets one
    class of a per-class table (``factor.child=3.0``). The result is not validated yet
    (:func:`check_overrides`).

    Raises:
        InputError: an item without ``=``, an empty key, or a dotted key that is not
            ``TABLE.CLASS`` of a per-class table (naming the key).
    """
    layers: list[dict[str, Any]] = []
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"expected KEY=VALUE, got {item!r}", file=origin,
                             field=key if sep else None)
        try:
            value: Any = json.loads(text)
        except json.JSONDecodeError:
            value = text
        head, dot, cls = key.partition(".")
        if dot:
            if head not in _PER_CLASS or not cls or "." in cls:
                raise _bad(key, f"expected KEY or TABLE.CLASS with TABLE one of "
                                f"{list(_PER_CLASS)}", origin)
            layers.append({head: {cls: value}})
        else:
            layers.append({key: value})
    return merge_overrides(*layers)


def load_params_file(path: str | Path) -> dict[str, Any]:
    """Overrides from a TOML file (``lt3d fuse --params FILE.toml``): the preset files' keys.

    Top-level ``key = value`` parameters and per-class tables (``[factor]`` ``child = 3.0``);
    not validated yet (:func:`check_overrides`).

    Raises:
        InputError: the file cannot be read or is not TOML, naming the file.
    """
    p = Path(path)
    try:
        return dict(tomllib.loads(p.read_text()))
    except OSError as exc:
        raise InputError(f"cannot read the parameters file: {exc.strerror or exc}",
                         file=str(p)) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"expected TOML, got an error: {exc}", file=str(p)) from None
