"""``lt3d mcap inspect``: what a recording holds and how ``lt3d ingest mcap`` would read it.

:func:`inspect_file` returns one JSON document: the file (profile, library, size, whether the
log times came from message indexes), its channels (topic, schema, schema and message encodings,
message count, first/last log time, the kind lt3d reads it as and the role the mapping gives
it), the time span, metadata records, the transform tree (each link: parent, child, static or
dynamic, count, time span; the roots), the frame ids of the sensor messages, and the mapping
ingest would use (frames detected from the tree), with the problems that would refuse the file;
``metadata_only``: an ``lt3d export mcap`` of a dataset without its sensor files (ingested as a
metadata-only dataset).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lt3d.errors import InputError
from lt3d.mcap.decode import Decoders, frame_id, get, schema_name, transforms
from lt3d.mcap.mapping import Mapping, detect_frames, load_mapping_doc, resolve, to_toml
from lt3d.mcap.survey import open_reader, survey
from lt3d.mcap.tf import TfTree


def inspect_file(path: str | Path, mapping: str | Path | None = None) -> dict[str, Any]:
    """The inspection document of one file (module docstring).

    Raises:
        InputError: the file cannot be read.
    """
    from lt3d.mcap.ingest import check_mapping, key_times, metadata_only_export, scene_name_of

    path = Path(path)
    s = survey(path)
    doc = load_mapping_doc(mapping) if mapping is not None else None
    problems: list[str] = []
    m: Mapping | None = None
    metadata_only = metadata_only_export(s)
    try:
        m = resolve(s, doc, str(mapping or "mapping"))
        check_mapping(s, m, metadata_only=metadata_only)
    except InputError as exc:
        problems.append(exc.reason)
    roles = _roles(m)
    tree = TfTree(str(path))
    frames: dict[str, str] = {}
    sensor_topics = {c.topic for c in s.channels.values()
                     if c.kind in ("pointcloud", "image", "calibration", "boxes")}
    with open_reader(path) as reader:
        decoders = Decoders(str(path))
        tf_topics = set(s.topics_of("tf"))
        # The transform messages, and the first message of each sensor / box channel.
        for schema, channel, message in reader.iter_messages(
                topics=sorted(tf_topics | sensor_topics), log_time_order=False):
            topic = channel.topic
            sname = schema_name(schema)
            if topic in tf_topics:
                msg = decoders.decode(channel, schema, message.data, message.log_time)
                static = topic.rstrip("/").endswith("tf_static")
                for parent, child, ts, xyz, wxyz in transforms(msg, sname):
                    try:
                        tree.add(parent, child, ts or message.log_time, xyz, wxyz,
                                 static=static, where=topic)
                    except InputError as exc:
                        problems.append(exc.reason)
            elif topic not in frames:
                msg = decoders.decode(channel, schema, message.data, message.log_time)
                frames[topic] = _first_frame(msg, sname)
    tree.finalize()
    lidar_frame = frames.get(m.lidar.topic) if m is not None and m.lidar is not None else None
    mapping_doc: dict[str, Any] | None = None
    toml = None
    key_info: dict[str, Any] = {}
    if m is not None:
        g, ego = detect_frames(m, tree.frames, tree.root, lidar_frame)
        m = m.model_copy(update={"frames": m.frames.model_copy(
            update={"global_frame": g, "ego": ego})})
        mapping_doc = m.doc()
        toml = to_toml(m)
        if not problems:
            for topic, f in sorted(frames.items()):
                if roles.get(topic) and f and not tree.has_path(g, f) and f != g:
                    problems.append(f"frame {f!r} of {topic} has no path to the global "
                                    f"frame {g!r}")
            try:
                keys, rule = key_times(s, m)
                key_info = {"rule": rule, "count": len(keys)}
            except InputError as exc:
                problems.append(exc.reason)
    scene, meta = scene_name_of(s)
    channels = []
    for c in sorted(s.channels.values(), key=lambda c: (c.topic, c.id)):
        t = s.log_times.get(c.id)
        channels.append({
            "id": c.id, "topic": c.topic, "schema": c.schema,
            "schema_encoding": c.schema_encoding, "message_encoding": c.message_encoding,
            "messages": c.count,
            "first_log_time_ns": int(t[0]) if t is not None and len(t) else None,
            "last_log_time_ns": int(t[-1]) if t is not None and len(t) else None,
            "kind": c.kind,
            "role": roles.get(c.topic) or {"tf": "transforms",
                                           "image": "not a camera (uncalibrated)"}
            .get(c.kind or ""),
            "frame_id": frames.get(c.topic),
        })
    start, end = s.start_ns, s.end_ns
    links = [{"parent": li.parent, "child": li.child, "static": li.static, "count": li.count,
              "first_ns": li.first_ns, "last_ns": li.last_ns} for li in tree.links()]
    return {
        "file": str(path),
        "bytes": path.stat().st_size,
        "profile": s.profile,
        "library": s.library,
        "indexed": s.indexed,
        "scene_name": scene,
        "metadata": s.metadata,
        "messages": sum(c.count for c in s.channels.values()),
        "out_of_order_messages": s.out_of_order,
        "time": {"start_ns": start, "end_ns": end,
                 "duration_s": (end - start) / 1e9 if start is not None and end is not None
                 else None},
        "channels": channels,
        "tf": {"links": links, "roots": sorted({tree.root(f) for f in tree.frames})},
        "mapping": mapping_doc,
        "mapping_toml": toml,
        "key_frames": key_info,
        "problems": problems,
        "metadata_only": metadata_only,
        "scene_metadata": meta,
    }


def _first_frame(msg: Any, sname: str) -> str:
    if sname == "foxglove.SceneUpdate":
        ents = get(msg, "entities", default=[]) or []
        return frame_id(ents[0]) if ents else ""
    if sname in ("visualization_msgs/MarkerArray", "vision_msgs/Detection3DArray"):
        items = get(msg, "markers", "detections", default=[]) or []
        return frame_id(items[0]) if items else frame_id(msg)
    return frame_id(msg)


def _roles(m: Mapping | None) -> dict[str, str]:
    if m is None:
        return {}
    roles: dict[str, str] = {}
    if m.lidar is not None:
        roles[m.lidar.topic] = f"lidar {m.lidar.channel}"
    for cam in m.cameras:
        roles[cam.topic] = f"camera {cam.channel}"
        roles[cam.calibration] = f"calibration {cam.channel}"
    if m.boxes.topic:
        roles[m.boxes.topic] = "boxes"
    return roles
