"""3D boxes of a recording: SceneUpdate cubes, MarkerArray cubes, Detection3DArray boxes.

Each box is read in its own frame at its own time (the entity's / marker's / detection's stamp,
else the message's log time) and carries what the message says about it:

* ``foxglove.SceneUpdate``: one box per cube of each entity; instance key = the entity ``id``
  (``id#k`` for the k-th cube after the first); category = the entity metadata ``category``
  (else ``class``, ``label``, ``category_name``, ``class_name``), else the first text primitive.
  Metadata ``num_lidar_pts``, ``num_radar_pts``, ``instance_token``, ``annotation_token``,
  ``visibility`` (a level such as ``v80-100``), ``visibility_token`` and ``attributes``
  (comma-separated names) are used when present (``lt3d export mcap`` writes them).
  ``size`` is (length, width, height) along the cube's x, y, z axes.
* ``visualization_msgs/MarkerArray``: markers of type CUBE (1) with action ADD (0); instance key
  ``ns/id``; category = ``text``, else ``ns``; ``scale`` = (length, width, height).
* ``vision_msgs/Detection3DArray``: one box per detection; category = the first result's
  ``hypothesis.class_id`` (ROS 2) or ``id`` (ROS 1); instance key = the detection's ``id`` (or
  ``tracking_id``) when not empty, else none (each box its own instance); ``bbox.size``.

Deletions, lifetimes and frame locking are not read: each message is the set of boxes at its
time.

The boxes are gathered into :class:`BoxColumns` (typed arrays and per-column lists, no object
per box); Foxglove protobuf SceneUpdates (the converter's and ``lt3d export mcap``'s files) are
read through their attributes directly, the other encodings through :func:`lt3d.mcap.decode.get`.
"""

from __future__ import annotations

import math
import operator
from array import array
from typing import Any

import numpy as np
import pyarrow as pa

from lt3d.mcap.decode import frame_id, get, quat_wxyz, stamp_ns, xyz
from lt3d.typing import NDArrayF64, NDArrayI64

_CATEGORY_KEYS = ("category", "class", "label", "category_name", "class_name")
_KEY_VALUE = operator.attrgetter("key", "value")
MARKER_CUBE = 1
MARKER_ADD = 0
#: ``num_lidar_pts`` / ``num_radar_pts`` of a box whose message does not carry it.
UNKNOWN_COUNT = -1


class BoxColumns:
    """The boxes of a recording as columns (module docstring).

    Per box: its time (stamp, else the message's log time) and frame, centre, rotation
    (w, x, y, z), size (length, width, height), instance key (None: none), raw category (None:
    none), the counts and tokens its metadata carries (:data:`UNKNOWN_COUNT`, None when not),
    its detection score (NaN: none), visibility and attributes; and where it came from: the key
    frame (sample index) and its message's log time and position in the file, the order the
    boxes are sorted by (:meth:`order`).
    """

    def __init__(self) -> None:
        self.time_ns = array("q")
        self.sample = array("q")
        self.msg_log_ns = array("q")
        self.msg_pos = array("q")
        self.geometry = array("d")  # 10 per box: centre, wxyz, lwh
        self.num_lidar_pts = array("q")
        self.num_radar_pts = array("q")
        self.score = array("d")
        self.frame: list[str] = []
        self.key: list[str | None] = []
        self.category: list[str | None] = []
        self.instance_token: list[str | None] = []
        self.annotation_token: list[str | None] = []
        self.visibility: list[str | None] = []
        self.visibility_token: list[str | None] = []
        self.attributes: list[str | None] = []  # comma-separated names (metadata), as given

    def __len__(self) -> int:
        return len(self.time_ns)

    def add(self, time_ns: int, frame: str, geometry: tuple[float, ...], key: str | None,
            category: str | None, meta: dict[str, str] | None = None, first: bool = True,
            score: float = math.nan) -> None:
        """Append one box (``geometry``: centre, w x y z, l w h); ``meta``: its metadata."""
        self.time_ns.append(time_ns)
        self.frame.append(frame)
        self.geometry.extend(geometry)
        self.key.append(key)
        self.category.append(category)
        self.score.append(score)
        if meta:
            self.num_lidar_pts.append(_count(meta.get("num_lidar_pts")))
            self.num_radar_pts.append(_count(meta.get("num_radar_pts")))
            self.instance_token.append((meta.get("instance_token") or None) if first else None)
            self.annotation_token.append((meta.get("annotation_token") or None) if first
                                         else None)
            self.visibility.append(meta.get("visibility") or None)
            self.visibility_token.append(meta.get("visibility_token") or None)
            self.attributes.append(meta.get("attributes") or None)
        else:
            self.num_lidar_pts.append(UNKNOWN_COUNT)
            self.num_radar_pts.append(UNKNOWN_COUNT)
            self.instance_token.append(None)
            self.annotation_token.append(None)
            self.visibility.append(None)
            self.visibility_token.append(None)
            self.attributes.append(None)

    def tag(self, start: int, sample: int, log_ns: int, pos: int) -> None:
        """Give the boxes from ``start`` on their key frame and message (log time, position)."""
        n = len(self.time_ns) - start
        self.sample.extend([sample] * n)
        self.msg_log_ns.extend([log_ns] * n)
        self.msg_pos.extend([pos] * n)

    def order(self) -> NDArrayI64:
        """Box indices by key frame, message (log time, file position), in-message order.

        The order of a log-time-ordered read.
        """
        n = len(self)
        return np.lexsort((np.arange(n), self.ints("msg_pos"), self.ints("msg_log_ns"),
                           self.ints("sample"))).astype(np.int64)

    def ints(self, name: str) -> NDArrayI64:
        """An integer column as an int64 array."""
        return np.frombuffer(getattr(self, name), dtype=np.int64).copy() if len(self) else \
            np.zeros(0, dtype=np.int64)

    def geometry_array(self) -> NDArrayF64:
        """(N, 10) centre, w x y z, l w h."""
        return np.frombuffer(self.geometry, dtype=np.float64).reshape(-1, 10).copy()

    def attribute_lists(self, order: NDArrayI64) -> pa.ListArray:
        """The attribute names of each box (its comma-separated ``attributes``), in ``order``."""
        import pyarrow.compute as pc

        n = len(order)
        text = pc.fill_null(pa.array(self.attributes, pa.string()).take(pa.array(order)), "")
        parts = pc.split_pattern(text, ",")
        flat = pc.list_flatten(parts)
        keep = pc.not_equal(flat, "")
        owner = pc.list_parent_indices(parts).filter(keep).to_numpy(zero_copy_only=False)
        offsets = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(np.bincount(owner, minlength=n), out=offsets[1:])
        return pa.ListArray.from_arrays(pa.array(offsets), flat.filter(keep).cast(pa.string()))

    def scores(self) -> NDArrayF64:
        """(N,) detection scores (NaN: none)."""
        return np.frombuffer(self.score, dtype=np.float64).copy()


def _count(text: str | None) -> int:
    if text is None or text == "":
        return UNKNOWN_COUNT
    try:
        return int(float(text))
    except ValueError:
        return UNKNOWN_COUNT


def _metadata(entity: Any) -> dict[str, str]:
    out: dict[str, str] = {}
    for kv in get(entity, "metadata", default=[]) or []:
        out[str(get(kv, "key", default=""))] = str(get(kv, "value", default=""))
    return out


def decode_boxes(msg: Any, schema: str, log_time: int, out: BoxColumns) -> int:
    """Append the boxes of one box message to ``out`` (module docstring); their number."""
    n = len(out)
    if schema == "foxglove.SceneUpdate":
        if isinstance(msg, dict):
            _scene_update(msg, log_time, out)
        else:
            _scene_update_pb(msg, log_time, out)
    elif schema == "visualization_msgs/MarkerArray":
        _markers(msg, log_time, out)
    else:
        _detections(msg, log_time, out)
    return len(out) - n


def count_boxes(msg: Any, schema: str) -> int:
    """The number of boxes of a box message (without reading them)."""
    if schema == "foxglove.SceneUpdate":
        return sum(len(get(e, "cubes", default=[]) or [])
                   for e in get(msg, "entities", default=[]) or [])
    if schema == "visualization_msgs/MarkerArray":
        return sum(1 for m in get(msg, "markers", default=[]) or []
                   if int(get(m, "type", default=-1)) == MARKER_CUBE
                   and int(get(m, "action", default=MARKER_ADD)) == MARKER_ADD)
    return len(get(msg, "detections", default=[]) or [])


def _scene_update_pb(msg: Any, log_time: int, out: BoxColumns) -> None:
    """A protobuf SceneUpdate, through its attributes (the fields always exist).

    The same boxes as :func:`_scene_update`, appended column by column (bound methods, no call
    per box).
    """
    time_ns, frames, geometry = out.time_ns.append, out.frame.append, out.geometry.extend
    keys, cats, scores = out.key.append, out.category.append, out.score.append
    lidar, radar = out.num_lidar_pts.append, out.num_radar_pts.append
    inst, ann = out.instance_token.append, out.annotation_token.append
    vis, vis_tok, attrs = out.visibility.append, out.visibility_token.append, out.attributes.append
    nan = math.nan
    for ent in msg.entities:
        cubes = ent.cubes
        if not cubes:
            continue
        meta = dict(map(_KEY_VALUE, ent.metadata))
        category = next((meta[k] for k in _CATEGORY_KEYS if meta.get(k)), None)
        if category is None and ent.texts:
            category = ent.texts[0].text or None
        ts = ent.timestamp
        t = ts.seconds * 1_000_000_000 + ts.nanos or log_time
        ident = ent.id or None
        frame = ent.frame_id.lstrip("/")
        n_lidar = _count(meta.get("num_lidar_pts"))
        n_radar = _count(meta.get("num_radar_pts"))
        v, vt, at = (meta.get("visibility") or None, meta.get("visibility_token") or None,
                     meta.get("attributes") or None)
        for k, cube in enumerate(cubes):
            pose = cube.pose
            p, o, sz = pose.position, pose.orientation, cube.size
            time_ns(t)
            frames(frame)
            geometry((p.x, p.y, p.z, o.w, o.x, o.y, o.z, sz.x, sz.y, sz.z))
            keys(None if ident is None else (ident if k == 0 else f"{ident}#{k}"))
            cats(category)
            scores(nan)
            lidar(n_lidar)
            radar(n_radar)
            inst((meta.get("instance_token") or None) if k == 0 else None)
            ann((meta.get("annotation_token") or None) if k == 0 else None)
            vis(v)
            vis_tok(vt)
            attrs(at)


def _scene_update(msg: Any, log_time: int, out: BoxColumns) -> None:
    for ent in get(msg, "entities", default=[]) or []:
        meta = _metadata(ent)
        category = next((meta[k] for k in _CATEGORY_KEYS if meta.get(k)), None)
        if category is None:
            texts = get(ent, "texts", default=[]) or []
            if texts:
                category = str(get(texts[0], "text", default="")) or None
        t = stamp_ns(get(ent, "timestamp")) or log_time
        ident = str(get(ent, "id", default="") or "") or None
        for k, cube in enumerate(get(ent, "cubes", default=[]) or []):
            pose = get(cube, "pose")
            key = None if ident is None else (ident if k == 0 else f"{ident}#{k}")
            out.add(t, frame_id(ent), (*xyz(get(pose, "position")),
                                       *quat_wxyz(get(pose, "orientation")),
                                       *xyz(get(cube, "size"))), key, category, meta, k == 0)


def _markers(msg: Any, log_time: int, out: BoxColumns) -> None:
    for m in get(msg, "markers", default=[]) or []:
        if int(get(m, "type", default=-1)) != MARKER_CUBE:
            continue
        if int(get(m, "action", default=MARKER_ADD)) != MARKER_ADD:
            continue
        header = get(m, "header")
        t = stamp_ns(get(header, "stamp")) or log_time
        ns = str(get(m, "ns", default="") or "")
        text = str(get(m, "text", default="") or "")
        pose = get(m, "pose")
        out.add(t, frame_id(m), (*xyz(get(pose, "position")), *quat_wxyz(get(pose, "orientation")),
                                 *xyz(get(m, "scale"))),
                f"{ns}/{get(m, 'id', default=0)}", text or ns or None)


def _detections(msg: Any, log_time: int, out: BoxColumns) -> None:
    array_frame = frame_id(msg)
    array_t = stamp_ns(get(get(msg, "header"), "stamp")) if get(msg, "header") else 0
    for d in get(msg, "detections", default=[]) or []:
        header = get(d, "header")
        t = (stamp_ns(get(header, "stamp")) if header is not None else 0) or array_t or log_time
        frame = (frame_id(d) if header is not None else "") or array_frame
        category: str | None = None
        score = math.nan
        results = get(d, "results", default=[]) or []
        if results:
            hyp = get(results[0], "hypothesis")
            cid = get(hyp, "class_id") if hyp is not None else get(results[0], "id")
            category = None if cid is None or str(cid) == "" else str(cid)
            sc = get(hyp, "score") if hyp is not None else get(results[0], "score")
            score = math.nan if sc is None else float(sc)
        ident = str(get(d, "id", "tracking_id", default="") or "") or None
        bbox = get(d, "bbox")
        centre = get(bbox, "center")
        out.add(t, frame, (*xyz(get(centre, "position")), *quat_wxyz(get(centre, "orientation")),
                           *xyz(get(bbox, "size"))), ident, category, score=score)
