"""The mapping of a recording's topics and frames to a dataset, as data (a TOML file).

``lt3d mcap inspect FILE`` prints the mapping that ``lt3d ingest mcap`` would use for a file;
``--mapping FILE.toml`` gives it (or parts of it: a section left out is detected per file)::

    layout = "nuscenes-converter"       # informational: how the defaults were found
    raw_taxonomy = "nuscenes"           # how raw categories map to classes (lt3d.taxonomy)
    sweeps = false                      # also ingest non-key-frame LiDAR / camera messages
    max_extrapolation_ms = 1000.0       # TF extrapolation limit past a dynamic link's ends

    [frames]
    global = "map"                      # the global frame of the poses and boxes
    ego = "base_link"                   # the ego (vehicle) frame

    [lidar]
    topic = "/lidar_top"                # PointCloud / PointCloud2 channel
    channel = "LIDAR_TOP"               # sensor channel name in the tables
    drop_origin_points = false          # also drop points at exactly (0, 0, 0)

    [[cameras]]
    topic = "/cam_front/image_rect_compressed"
    calibration = "/cam_front/camera_info"
    channel = "CAM_FRONT"

    [boxes]
    topic = "/markers/annotations"      # SceneUpdate / MarkerArray / Detection3DArray
    categories = {}                     # text or class id -> raw category ("1" = "vehicle.car")

    [keyframes]
    rule = "auto"                       # auto | boxes | lidar | rate
    rate_hz = 2.0                       # for rule = "rate"
    tolerance_ms = 50.0                 # a sensor message's log time within this of a key frame

Detection (no mapping file, or a section left out):

* the nuScenes-converter layout (``/lidar_top``, ``/cam_<c>/image_rect_compressed`` with
  ``/cam_<c>/camera_info``, ``/markers/annotations``, Foxglove schemas): frames ``map`` and
  ``base_link``, channels ``LIDAR_TOP`` and ``CAM_<C>`` (the nuScenes names, so the official
  scene-name splits and every stage apply);
* otherwise: the point-cloud channel with most messages is the LiDAR (``LIDAR_TOP``); a camera
  is an image channel with a calibration channel in the same namespace (``/a/b/camera_info``
  calibrates ``/a/b/...``), named after that namespace (``/cam_left`` -> ``CAM_LEFT``); images
  without calibration (e.g. LiDAR range images) are not cameras; the box channel with most
  messages gives the boxes; the global frame is ``map`` (else ``world``, ``odom``, ``earth``) when
  the tree has it, else the root of the LiDAR's tree; the ego frame is ``base_link`` (else
  ``base_footprint``, ``ego``, ``vehicle``), else the global frame (no ego motion).

Key frames (``rule = "auto"``): the box messages' log times when the file has boxes, else every
LiDAR message; ``rate``: LiDAR messages at most ``rate_hz`` apart. Each key frame takes, per
sensor, the message whose log time is nearest to it within ``tolerance_ms``.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from lt3d.errors import InputError
from lt3d.mcap.survey import Survey

_CFG = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)
LIDAR_CHANNEL = "LIDAR_TOP"
GLOBAL_FRAMES = ("map", "world", "odom", "earth")
EGO_FRAMES = ("base_link", "base_footprint", "ego", "vehicle")
SECTIONS = ("frames", "lidar", "cameras", "boxes", "keyframes")
_CHANNEL_RE = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"


class FramesMapping(BaseModel):
    """The global and ego frame ids (None: detected from the transform tree after reading)."""

    model_config = _CFG
    global_frame: str | None = Field(default=None, alias="global", min_length=1)
    ego: str | None = Field(default=None, min_length=1)


class LidarMapping(BaseModel):
    """The LiDAR channel."""

    model_config = _CFG
    topic: str = Field(min_length=1)
    channel: str = Field(default=LIDAR_CHANNEL, pattern=_CHANNEL_RE)
    drop_origin_points: bool = False


class CameraMapping(BaseModel):
    """One camera: its image topic, its calibration topic, its channel name."""

    model_config = _CFG
    topic: str = Field(min_length=1)
    calibration: str = Field(min_length=1)
    channel: str = Field(pattern=_CHANNEL_RE)


class BoxesMapping(BaseModel):
    """The box topic ('' for none) and the category names of texts or class ids."""

    model_config = _CFG
    topic: str = ""
    categories: dict[str, str] = Field(default_factory=dict)


class KeyframesMapping(BaseModel):
    """The key-frame rule (module docstring)."""

    model_config = _CFG
    rule: Literal["auto", "boxes", "lidar", "rate"] = "auto"
    rate_hz: float | None = Field(default=None, gt=0)
    tolerance_ms: float = Field(default=50.0, ge=0)


class Mapping(BaseModel):
    """What ingestion reads from a file, and as what (module docstring)."""

    model_config = _CFG
    layout: str = "generic"
    raw_taxonomy: str = "nuscenes"
    sweeps: bool = False
    max_extrapolation_ms: float = Field(default=1000.0, ge=0)
    frames: FramesMapping = FramesMapping()
    lidar: LidarMapping | None = None
    cameras: tuple[CameraMapping, ...] = ()
    boxes: BoxesMapping = BoxesMapping()
    keyframes: KeyframesMapping = KeyframesMapping()

    def doc(self) -> dict[str, Any]:
        """The mapping as a JSON document (the TOML file's keys)."""
        return self.model_dump(mode="json", by_alias=True, exclude_none=True)


def load_mapping_doc(path: str | Path) -> dict[str, Any]:
    """A mapping file's document, validated (unknown keys refused).

    Raises:
        InputError: unreadable, not TOML, or a field that does not validate (named).
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"cannot read the mapping file: {exc.strerror or exc}",
                         file=str(path)) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"expected TOML, got an error: {exc}", file=str(path)) from None
    _validate(doc, str(path))
    return doc


def _validate(doc: dict[str, Any], origin: str) -> Mapping:
    try:
        return Mapping.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        raise InputError(f"{err['msg']} (input {err.get('input')!r})"[:400], file=origin,
                         field=where) from None


_GENERIC = {"sensors", "sensor", "camera", "cameras", "cam", "image", "images", "vehicle"}


def camera_channel_name(namespace: str) -> str:
    """A channel name from a topic namespace, nuScenes-like.

    The namespace's components less generic ones (``sensors``, ``camera``, ...), upper-cased,
    ``CAM_`` in front unless they start so: ``/cam_front`` -> ``CAM_FRONT``, ``/camera/front``
    -> ``CAM_FRONT``, ``/sensors/cam_left`` -> ``CAM_LEFT``.
    """
    parts = [p for p in namespace.strip("/").split("/") if p and p.lower() not in _GENERIC]
    name = re.sub(r"[^A-Za-z0-9]+", "_", "_".join(parts)).strip("_").upper()
    if not name.startswith("CAM"):
        name = f"CAM_{name}" if name else "CAM"
    return name


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0] if "/" in topic.strip("/") else ""


def _nuscenes_layout(s: Survey) -> bool:
    lidar = s.by_topic("/lidar_top")
    if lidar is None or lidar.schema != "foxglove.PointCloud":
        return False
    return any(re.fullmatch(r"/cam_[a-z_]+/image_rect_compressed", t)
               for t in s.topics_of("image"))


def detect(s: Survey) -> Mapping:
    """The default mapping of a surveyed file (module docstring); frames stay undetected."""
    counts: dict[str, int] = {}
    for c in s.channels.values():
        counts[c.topic] = counts.get(c.topic, 0) + c.count
    clouds = sorted(s.topics_of("pointcloud"), key=lambda t: (-counts[t], t))
    boxes = sorted(s.topics_of("boxes"), key=lambda t: (t != "/markers/annotations",
                                                       -counts[t], t))
    calibs = s.topics_of("calibration")
    images = s.topics_of("image")
    if _nuscenes_layout(s):
        cams = []
        for t in images:
            m = re.fullmatch(r"/(cam_[a-z_]+)/image_rect_compressed", t)
            if m and f"/{m.group(1)}/camera_info" in calibs:
                cams.append(CameraMapping(topic=t, calibration=f"/{m.group(1)}/camera_info",
                                          channel=m.group(1).upper()))
        return Mapping(
            layout="nuscenes-converter",
            frames=FramesMapping.model_validate({"global": "map", "ego": "base_link"}),
            lidar=LidarMapping(topic="/lidar_top"),
            cameras=tuple(cams),
            boxes=BoxesMapping(topic="/markers/annotations" if "/markers/annotations" in boxes
                               else ""),
        )
    cams = []
    used: set[str] = set()
    for cal in calibs:
        ns = _namespace(cal)
        cands = [t for t in images if t.startswith(ns + "/") and t not in used] if ns else []
        if not cands:
            continue
        # Prefer rectified, then compressed, then the shortest topic.
        best = min(cands, key=lambda t: ("rect" not in t, "compressed" not in t, len(t), t))
        used.add(best)
        cams.append(CameraMapping(topic=best, calibration=cal, channel=camera_channel_name(ns)))
    return Mapping(
        lidar=LidarMapping(topic=clouds[0]) if clouds else None,
        cameras=tuple(cams),
        boxes=BoxesMapping(topic=boxes[0] if boxes else ""),
    )


def resolve(s: Survey, doc: dict[str, Any] | None, origin: str = "mapping") -> Mapping:
    """The mapping of one file: the sections of ``doc`` over the detected ones.

    A section (or top-level key) present in ``doc`` replaces the detected one whole; ``cameras``
    as a list (``[]`` for none).

    Raises:
        InputError: a field that does not validate.
    """
    base = detect(s).doc()
    if doc:
        for key, value in doc.items():
            base[key] = value
    return _validate(base, origin)


def detect_frames(mapping: Mapping, frames: set[str], root_of: Any, lidar_frame: str | None
                  ) -> tuple[str, str]:
    """The global and ego frame ids: the mapping's, else detected (module docstring).

    Args:
        mapping: the mapping.
        frames: the frames of the transform tree.
        root_of: ``frame -> root`` of the tree.
        lidar_frame: the LiDAR's (or first sensor's) frame id, if any.
    """
    g = mapping.frames.global_frame
    if g is None:
        g = next((f for f in GLOBAL_FRAMES if f in frames), None)
        if g is None:
            if lidar_frame and lidar_frame in frames:
                g = root_of(lidar_frame)
            elif lidar_frame:
                g = lidar_frame
            else:
                g = next(iter(sorted(frames)), "map")
    e = mapping.frames.ego
    if e is None:
        e = next((f for f in EGO_FRAMES if f in frames), g)
    return str(g), str(e)


def to_toml(mapping: Mapping) -> str:
    """The mapping as a TOML file (what ``inspect`` prints and ``--mapping`` reads)."""
    doc = mapping.doc()
    lines = []
    for key in ("layout", "raw_taxonomy", "sweeps", "max_extrapolation_ms"):
        lines.append(f"{key} = {_toml(doc[key])}")
    for section in ("frames", "lidar", "boxes", "keyframes"):
        if section not in doc:
            continue
        lines.append("")
        lines.append(f"[{section}]")
        for k, v in doc[section].items():
            lines.append(f"{k} = {_toml(v)}")
    for cam in doc.get("cameras", []):
        lines.append("")
        lines.append("[[cameras]]")
        for k, v in cam.items():
            lines.append(f"{k} = {_toml(v)}")
    if not doc.get("cameras"):
        lines.insert(4, "cameras = []")
    return "\n".join(lines) + "\n"


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + " }" \
            if v else "{}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")
