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
    """The synthetic world (``lt3d synth``), generated into the store.

    ``val_scenes``: how many of the ``scenes`` are nuScenes val scenes (default: the generator's
    share, 15 % above 10 scenes). ``instances_per_scene``: the mean number of tracked objects per
    scene (default: the catalog's, 32). ``metadata_only``: tables and calibration only, no
    sensor files (``lt3d synth --metadata-only``): the same tables, so the same dataset, but
    stages that read images or points cannot run. These are left out of the config's JSON (and
    so of its hash and the ingest key) when not given, so configs without them keep their keys;
    given, they are part of both (the two modes never share a source or an ingest record).
    """

    model_config = _FROZEN
    kind: Literal["synth"] = "synth"
    scenes: int = Field(10, ge=1)
    samples_per_scene: int = Field(20, ge=1)
    seed: int = Field(0, ge=0)
    val_scenes: int | None = Field(default=None, ge=1,
                                   description="val scenes among the scenes (default: 15 %)")
    instances_per_scene: int | None = Field(default=None, ge=1,
                                            description="tracked objects per scene (default 32)")
    metadata_only: bool = Field(default=False, description="no sensor files (tables only)")
    format: Literal["nuscenes", "av2"] = Field(
        default="nuscenes", description="nuscenes (v1.0 tables) or av2 (the Argoverse 2 "
        "sensor-dataset layout, lt3d synth --format av2: a scene is a log, a sample a sweep, "
        "ingested with lt3d ingest av2; left out of the JSON when nuscenes)")

    @model_serializer(mode="wrap")
    def _without_defaults(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        doc: dict[str, Any] = handler(self)
        for name in ("val_scenes", "instances_per_scene"):
            if doc.get(name) is None:
                doc.pop(name, None)
        if not doc.get("metadata_only"):
            doc.pop("metadata_only", None)
        if doc.get("format") == "nuscenes":
            doc.pop("format", None)  # nuScenes configs keep their hash and ingest key
        return doc


def _check_metadata_only(cfg: BenchmarkConfig) -> None:
    """Refuse what a metadata-only synthetic world cannot run: it has no images, no points.

    Raises:
        ValueError: a registered detector that is not simulated (it reads the sensor files), a
            fusion method that reads the LiDAR points, or the ablation (its matching grid does).
    """
    src = cfg.dataset.source
    if not isinstance(src, SynthSource) or not src.metadata_only:
        return
    from lt3d.detectors.registry import DETECTORS
    from lt3d.fusion.params import resolve_params

    why = "dataset.source.metadata_only: the world has no sensor files"
    for role in ROLES:
        det = getattr(cfg.detectors, role)
        reg = DETECTORS.get(det.name) if det is not None and det.import_ is None else None
        if reg is not None and not reg.simulated:
            raise ValueError(f"{why}, but detectors.{role} ({det.name}) reads them: use a "
                             "simulated detector or an import, or the full world")
    for method in cfg.fusion.methods:
        if resolve_params(method, cfg.fusion_params(method) or None).needs_points:
            raise ValueError(f"{why}, but fusion method {method!r} inflates the 2D boxes with "
                             "the LiDAR points: leave it out of fusion.methods")
    if cfg.report.ablation:
        raise ValueError(f"{why}, but report.ablation's matching grid fuses with the LiDAR "
                         "points: set report.ablation = false (lt3d benchmark --metadata-only "
                         "does)")


#: The splits of an Argoverse 2 sensor dataset, in the order ``lt3d ingest av2`` keeps them.
AV2_SPLITS = ("train", "val", "test")


def av2_splits(cfg: BenchmarkConfig) -> tuple[str, ...]:
    """The AV2 splits a config names (calibrate, evaluate, train), in :data:`AV2_SPLITS` order.

    The benchmark ingests all of them into one dataset (``lt3d ingest av2 --split A --split B``;
    the scenes' ``splits`` say which log is in which), so calibration runs on train logs and
    evaluation on val logs, and the ``av2-lt3d`` groups come from the train logs' counts.
    """
    named = {cfg.splits.calibrate, cfg.splits.evaluate}
    if cfg.splits.train is not None:
        named.add(cfg.splits.train)
    return tuple(s for s in AV2_SPLITS if s in named)


def _check_av2(cfg: BenchmarkConfig) -> None:
    """What an Argoverse 2 dataset needs: AV2 splits, AV2 presets, av2-lt3d fusion presets.

    Raises:
        ValueError: a split that is not an AV2 one (train, val, test), a preset that is not of
            kind ``av2``, a fusion method whose preset is for another taxonomy than
            ``av2-lt3d``, or the ablation (it runs the nuScenes presets). A calibrated method
            (``mmlf-av2``) is tuned on the AV2 per-class AP of the ``av2-lt3d`` preset
            (:mod:`lt3d.fusion.calibrate`).
    """
    from lt3d.fusion.params import resolve_params
    from lt3d.metrics.presets import preset_kind

    for name, split in (("calibrate", cfg.splits.calibrate), ("evaluate", cfg.splits.evaluate),
                        ("train", cfg.splits.train)):
        if split is not None and split not in AV2_SPLITS:
            raise ValueError(f"splits.{name}: expected an AV2 split {list(AV2_SPLITS)}, got "
                             f"{split!r}")
    for preset in cfg.evaluation.presets:
        if preset_kind(preset) != "av2":
            raise ValueError(f"evaluation.presets: {preset!r} is not an AV2 preset; an AV2 "
                             "dataset is evaluated with av2 or av2-lt3d")
    for method in cfg.fusion.methods:
        resolved = resolve_params(method, cfg.fusion_params(method) or None)
        if resolved.method != "identity" and resolved.taxonomy != "av2-lt3d":
            raise ValueError(f"fusion method {method!r} is for taxonomy {resolved.taxonomy}: "
                             "an AV2 dataset needs an av2-lt3d preset (e.g. mmf-av2, mmlf-av2)")
    if cfg.report.ablation:
        raise ValueError("report.ablation: the ablation fuses with the nuScenes presets (mmf, "
                         "mmlf); set report.ablation = false on an AV2 dataset")


def metadata_only_config(cfg: BenchmarkConfig) -> tuple[BenchmarkConfig, list[str]]:
    """``cfg`` on its synthetic world without sensor files (``lt3d benchmark --metadata-only``).

    Sets ``dataset.source.metadata_only`` (a new source and config hash: the two modes never
    share a source) and leaves out the ablation, whose matching grid reads the LiDAR points.

    Returns:
        The config and a note per thing left out.

    Raises:
        InputError: the source is not synthetic, or the config needs the sensor files otherwise
            (a detector that reads them, a fusion method that reads the points).
    """
    if not isinstance(cfg.dataset.source, SynthSource):
        raise InputError("--metadata-only: expected a config with a synthetic source "
                         f"(kind \"synth\"), got kind {cfg.dataset.source.kind!r}; a nuScenes "
                         "metadata download is ingested as it is",
                         field="dataset.source.kind")
    changes: dict[str, Any] = {"dataset.source.metadata_only": True}
    notes: list[str] = []
    if cfg.report.ablation:
        changes["report.ablation"] = False
        notes.append("--metadata-only: the ablation is left out (its matching grid fuses with "
                     "the LiDAR points, which a metadata-only world has not)")
    if cfg.dataset.source.format == "av2":
        notes.append("--metadata-only: an AV2 world without sensor files has no camera frames "
                     "(AV2 names a frame by its image file), so the camera-2D detections are "
                     "empty and late fusion keeps the LiDAR boxes as they are")
    try:
        return cfg.with_changes(changes), notes
    except ValidationError as exc:
        msg = str(exc.errors()[0]["msg"]).removeprefix("Value error, ")
        raise InputError(f"--metadata-only: {msg}"[:400]) from None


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


class McapSource(BaseModel):
    """MCAP recordings (``lt3d ingest mcap``): files, or folders standing for their ``*.mcap``.

    One scene per file. ``mapping``: a mapping TOML (``lt3d mcap inspect FILE`` prints the
    defaults; sections left out are detected per file). ``splits``: a split-lists JSON file
    (default: the official nuScenes lists, by scene name). The files' content digests, and the
    mapping's and the split lists', are part of the ingest key.
    """

    model_config = _FROZEN
    kind: Literal["mcap"] = "mcap"
    paths: tuple[str, ...] = Field(min_length=1, description="MCAP files or folders of them")
    mapping: str | None = Field(default=None, min_length=1, description="mapping TOML file")
    splits: str | None = Field(default=None, min_length=1,
                               description="split-lists JSON file (default: the official lists)")


class Av2Source(BaseModel):
    """An Argoverse 2 sensor dataset on disk (``lt3d ingest av2 DATAROOT --split SPLIT``).

    The benchmark ingests every split its ``splits`` name (calibrate, evaluate, train) into
    one dataset (:func:`av2_splits`), e.g. calibration on the train logs and evaluation on the
    val logs. ``logs``: the log ids to ingest (default every log of the
    split; left out of the JSON when not given). The annotation, pose, calibration and map files
    of the splits' logs are digested into the ingest key (the sensor files are referenced).
    """

    model_config = _FROZEN
    kind: Literal["av2"] = "av2"
    dataroot: str
    logs: tuple[str, ...] | None = Field(default=None, min_length=1,
                                         description="log ids (default: every log)")

    @model_serializer(mode="wrap")
    def _without_default_logs(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        doc: dict[str, Any] = handler(self)
        if doc.get("logs") is None:
            doc.pop("logs", None)
        return doc


def is_av2_source(source: Any) -> bool:
    """Whether a dataset source gives an Argoverse 2 dataset (an AV2 source or synth world)."""
    return isinstance(source, Av2Source) or (
        isinstance(source, SynthSource) and source.format == "av2")


class DatasetConfig(BaseModel):
    """The dataset: its name in the store and where it comes from."""

    model_config = _FROZEN
    name: str = Field(pattern=_NAME)
    source: Annotated[SynthSource | NuScenesSource | McapSource | Av2Source,
                      Field(discriminator="kind")]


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
        _check_metadata_only(self)
        if not self.evaluation.presets:
            raise ValueError("evaluation.presets: expected at least one preset")
        if is_av2_source(self.dataset.source):
            _check_av2(self)
        else:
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
