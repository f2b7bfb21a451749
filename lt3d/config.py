"""The benchmark config: one TOML file naming everything a benchmark run does.

A config is validated into the frozen pydantic model :class:`BenchmarkConfig` (unknown keys
are errors) and hashed: :meth:`BenchmarkConfig.config_hash` is the SHA-256 (first 16 hex) of its
canonical JSON, recorded with every run. Shipped configs live in ``lt3d/data/benchmarks/`` and
are named by their file stem (``lt3d benchmark synth``); any other path is read as a file.

Example (the shipped default, ``synth``)::

    name = "synth"
    [dataset]
    name = "synth"
    source = { kind = "synth", scenes = 10, samples_per_scene = 20, seed = 0 }
    [splits]
    calibrate = "mini_train"
    evaluate = "mini_val"
    [detectors]
    lidar = { name = "sim-lidar" }
    camera_2d = { name = "sim-camera-2d" }
    camera_3d = { name = "sim-camera-3d" }
    [fusion]
    methods = ["lidar-only", "mmf", "mmlf"]
    calibrate = ["mmlf"]
    [evaluation]
    presets = ["lt3d", "nuscenes"]
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    model_serializer,
    model_validator,
)

from lt3d.errors import InputError, UnknownName

_FROZEN = ConfigDict(frozen=True, extra="forbid")
_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
ROLES = ("lidar", "camera_2d", "camera_3d")


class SynthSource(BaseModel):
    """The synthetic world (``lt3d synth``), generated into the store."""

    model_config = _FROZEN
    kind: Literal["synth"] = "synth"
    scenes: int = Field(10, ge=1)
    samples_per_scene: int = Field(20, ge=1)
    seed: int = Field(0, ge=0)


class NuScenesSource(BaseModel):
    """A nuScenes-format dataset on disk (``lt3d ingest nuscenes``).

    ``splits``: a split-lists JSON file (``{"splits": {name: [scene names]}}``, as ``lt3d ingest
    nuscenes --splits``) instead of the official lists; its SHA-256 is part of the ingest key.
    Left out of the config's JSON (and so of its hash) when not given.
    """

    model_config = _FROZEN
    kind: Literal["nuscenes"] = "nuscenes"
    dataroot: str
    version: str = "v1.0-trainval"
    sweeps: bool = False
    check_files: bool = False
    splits: str | None = Field(default=None, min_length=1,
                               description="split-lists JSON file (default: the official lists)")

    @model_serializer(mode="wrap")
    def _without_default_splits(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        doc: dict[str, Any] = handler(self)
        if doc.get("splits") is None:
            doc.pop("splits", None)  # configs without it keep their hash and ingest key
        return doc


class DatasetConfig(BaseModel):
    """The dataset: its name in the store and where it comes from."""

    model_config = _FROZEN
    name: str = Field(pattern=_NAME)
    source: Annotated[SynthSource | NuScenesSource, Field(discriminator="kind")]


class SplitsConfig(BaseModel):
    """The split calibration is tuned on and the split evaluated (they may be the same)."""

    model_config = _FROZEN
    calibrate: str = "mini_train"
    evaluate: str = "mini_val"
    train: str | None = Field(default=None, description="split whose GT counts order the "
                              "classes (default: the calibrate split)")


class ImportConfig(BaseModel):
    """A detections file imported into the cache (one file per split)."""

    model_config = _FROZEN
    format: Literal["nusc", "coco", "txt"]
    paths: dict[str, str] = Field(description="split -> file (folder for txt)")
    version: str = "import"
    taxonomy: str = "nuscenes-lt3d"


class DetectorConfig(BaseModel):
    """One detector: a registered one (``name``) run in the pipeline, or an import."""

    model_config = _FROZEN
    name: str = Field(pattern=_NAME)
    seed: int = Field(0, ge=0)
    params: dict[str, Any] = Field(default_factory=dict)
    import_: ImportConfig | None = Field(None, alias="import")


class DetectorsConfig(BaseModel):
    """The LiDAR 3D, camera 2D and camera 3D detectors (camera ones optional)."""

    model_config = _FROZEN
    lidar: DetectorConfig
    camera_2d: DetectorConfig | None = None
    camera_3d: DetectorConfig | None = None


class FusionConfig(BaseModel):
    """The fusion methods to run and evaluate, and which of them are calibrated first."""

    model_config = _FROZEN
    methods: tuple[str, ...] = ("lidar-only", "mmf", "mmlf")
    calibrate: tuple[str, ...] = ("mmlf",)
    params: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="method -> fixed parameter overrides")
    grid: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="method -> calibration grid (default: the preset's)")


class EvaluationConfig(BaseModel):
    """The evaluation presets; the first is the one the method table shows."""

    model_config = _FROZEN
    presets: tuple[str, ...] = ("lt3d",)
    breakdowns: tuple[str, ...] = ("confusion", "distance", "visibility", "superclass")


class ReportConfig(BaseModel):
    """The report stage."""

    model_config = _FROZEN
    enabled: bool = True
    checks: bool = True
    ablation: bool = Field(default=False, description="also run the fusion ablation (needs all "
                           "three detectors) and show it in the report")


class BenchmarkConfig(BaseModel):
    """A whole benchmark (see the module docstring)."""

    model_config = _FROZEN
    name: str = Field(pattern=_NAME)
    description: str = ""
    dataset: DatasetConfig
    splits: SplitsConfig = SplitsConfig()
    detectors: DetectorsConfig
    fusion: FusionConfig = FusionConfig()
    evaluation: EvaluationConfig = EvaluationConfig()
    report: ReportConfig = ReportConfig()

    @model_validator(mode="after")
    def _consistent(self) -> BenchmarkConfig:
        from lt3d.fusion.params import check_overrides, resolve_params
        from lt3d.metrics.presets import load_preset

        for method in self.fusion.methods:
            kind = resolve_params(method).method  # UnknownName for an unknown method
            if kind == "late" and self.detectors.camera_2d is None:
                raise ValueError(f"fusion method {method!r} needs detectors.camera_2d")
            if kind == "mmf" and self.detectors.camera_3d is None:
                raise ValueError(f"fusion method {method!r} needs detectors.camera_3d")
        for method in self.fusion.calibrate:
            if method not in self.fusion.methods:
                raise ValueError(f"fusion.calibrate names {method!r}, not in fusion.methods")
            if resolve_params(method).method != "late":
                raise ValueError(f"fusion.calibrate: {method!r} is not a late-fusion method")
        for method in (*self.fusion.params, *self.fusion.grid):
            if method not in self.fusion.methods:
                raise ValueError(f"fusion params/grid for {method!r}, not in fusion.methods")
        for method, params in self.fusion.params.items():
            try:  # against the preset's parameter schema, before any stage runs
                check_overrides(method, params, origin=f"fusion.params.{method}")
            except InputError as exc:
                raise ValueError(str(exc)) from None
        if self.report.ablation and (self.detectors.camera_2d is None
                                     or self.detectors.camera_3d is None):
            raise ValueError("report.ablation needs detectors.camera_2d and camera_3d")
        if not self.evaluation.presets:
            raise ValueError("evaluation.presets: expected at least one preset")
        for preset in self.evaluation.presets:
            load_preset(preset)
        return self

    def canonical_json(self) -> str:
        """Canonical JSON (sorted keys, no spaces): what the hash covers."""
        return json.dumps(self.model_dump(mode="json", by_alias=True), sort_keys=True,
                          separators=(",", ":"), allow_nan=False)

    def config_hash(self) -> str:
        """First 16 hex of the SHA-256 of :meth:`canonical_json`."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()[:16]

    def fusion_params(self, method: str) -> dict[str, Any]:
        """The fixed overrides of ``method`` (empty when none)."""
        return dict(self.fusion.params.get(method, {}))

    def with_changes(self, changes: dict[str, Any]) -> BenchmarkConfig:
        """A copy with dotted-path changes applied (``{"detectors.camera_2d.seed": 1}``)."""
        doc = self.model_dump(mode="json", by_alias=True)
        for path, value in changes.items():
            node = doc
            *parents, leaf = path.split(".")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = value
        return BenchmarkConfig.model_validate(doc)


def shipped_configs() -> list[str]:
    """Names of the configs shipped in ``lt3d/data/benchmarks``."""
    folder = resources.files("lt3d.data").joinpath("benchmarks")
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir()
                  if p.name.endswith(".toml"))


def config_source(name_or_path: str | Path) -> tuple[str, str]:
    """The TOML text and its origin (a shipped name, or a file path)."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        try:
            return path.read_text(), str(path)
        except OSError as exc:
            raise InputError(f"cannot read the benchmark config: {exc}", file=str(path)) from None
    name = str(name_or_path)
    if name not in shipped_configs():
        raise UnknownName(f"no benchmark config {name!r}: expected a .toml file or one of "
                          f"{shipped_configs()}")
    res = resources.files("lt3d.data").joinpath("benchmarks", f"{name}.toml")
    return res.read_text(), f"lt3d/data/benchmarks/{name}.toml"


def parse_config(text: str, origin: str) -> BenchmarkConfig:
    """Validate TOML text as a :class:`BenchmarkConfig`.

    Raises:
        InputError: bad TOML, or a field that does not validate (named with its path).
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"expected TOML, got an error: {exc}", file=origin) from None
    try:
        return BenchmarkConfig.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        raise InputError(f"{err['msg']} (input {err.get('input')!r})"[:400], file=origin,
                         field=where) from None
    except UnknownName as exc:
        raise InputError(str(exc), file=origin) from None


def load_config(name_or_path: str | Path = "synth") -> BenchmarkConfig:
    """Load and validate a benchmark config by shipped name or path."""
    return parse_config(*config_source(name_or_path))


def dump_toml(cfg: BenchmarkConfig) -> str:
    """The config as TOML (round-trips through :func:`parse_config`)."""
    return _toml_table(cfg.model_dump(mode="json", by_alias=True, exclude_none=True), ())


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _toml_table(doc: dict[str, Any], path: tuple[str, ...]) -> str:
    """Top-level tables as ``[sections]``; everything below them as inline values."""
    scalars = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in doc.items()
               if not isinstance(v, dict)]
    text = "\n".join(scalars) + ("\n" if scalars else "")
    for k, v in doc.items():
        if isinstance(v, dict):
            body = "\n".join(f"{json.dumps(kk)} = {_toml_value(vv)}" for kk, vv in v.items())
            text += f"\n[{json.dumps(k)}]\n" + body + ("\n" if body else "")
    return text
