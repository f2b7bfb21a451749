"""Schemas lt3d reads from MCAP recordings, their decoders, and field access on decoded messages.

Decoding uses the official decoder factories: ``mcap-protobuf-support`` (Foxglove protobuf),
``mcap-ros2-support`` (ROS 2 CDR with ``ros2msg`` schemas), ``mcap-ros1-support`` (ROS 1), and
``json`` for JSON-encoded channels (Foxglove JSON: ``bytes`` fields are base64 strings). One
:class:`Decoders` per file (the factories cache by schema id, which is per file).

Decoded messages differ by family: protobuf and ROS objects have attributes, JSON messages are
dicts; protobuf timestamps are ``seconds``/``nanos``, Foxglove JSON ``sec``/``nsec``, ROS 2
``sec``/``nanosec``, ROS 1 ``secs``/``nsecs``. :func:`get` and :func:`stamp_ns` read any of them.

Schema names are normalised (``sensor_msgs/msg/PointCloud2`` -> ``sensor_msgs/PointCloud2``) and
classified into the kinds ingestion uses (:data:`KINDS`); any other schema is skipped.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from typing import Any

from mcap.records import Channel, Schema

from lt3d.errors import InputError

#: Normalised schema name -> kind.
KINDS: dict[str, str] = {
    "foxglove.PointCloud": "pointcloud",
    "sensor_msgs/PointCloud2": "pointcloud",
    "foxglove.CompressedImage": "image",
    "foxglove.RawImage": "image",
    "sensor_msgs/CompressedImage": "image",
    "sensor_msgs/Image": "image",
    "foxglove.CameraCalibration": "calibration",
    "sensor_msgs/CameraInfo": "calibration",
    "foxglove.FrameTransform": "tf",
    "foxglove.FrameTransforms": "tf",
    "tf2_msgs/TFMessage": "tf",
    "foxglove.SceneUpdate": "boxes",
    "visualization_msgs/MarkerArray": "boxes",
    "vision_msgs/Detection3DArray": "boxes",
}

#: A decoder: message bytes (a memoryview too, for protobuf channels) -> the message.
Decoder = Callable[[Any], Any]

#: Message packages of schemas lt3d knows and does not read (standard ROS messages): channels
#: of these are skipped without a warning, as are every Foxglove schema's.
KNOWN_PACKAGES = (
    "foxglove.", "std_msgs/", "geometry_msgs/", "sensor_msgs/", "nav_msgs/", "tf2_msgs/",
    "visualization_msgs/", "vision_msgs/", "diagnostic_msgs/", "rosgraph_msgs/",
    "rcl_interfaces/", "builtin_interfaces/", "stereo_msgs/", "shape_msgs/", "radar_msgs/",
    "trajectory_msgs/", "actionlib_msgs/", "statistics_msgs/", "lifecycle_msgs/",
)


def schema_name(schema: Schema | None) -> str:
    """The normalised schema name ('' for a channel without schema)."""
    if schema is None:
        return ""
    return schema.name.replace("/msg/", "/")


def kind_of(schema: Schema | None) -> str | None:
    """The kind of a channel's schema (:data:`KINDS`), None when lt3d does not read it."""
    return KINDS.get(schema_name(schema))


def known_schema(name: str) -> bool:
    """Whether lt3d knows a (normalised) schema name.

    Known: the schemas it reads (:data:`KINDS`), and Foxglove and standard ROS schemas it does
    not use (:data:`KNOWN_PACKAGES`).
    """
    return name in KINDS or name.startswith(KNOWN_PACKAGES)


def family_of(channel: Channel) -> str:
    """``foxglove`` (protobuf or JSON), ``ros2`` or ``ros1``, by message encoding."""
    enc = channel.message_encoding
    if enc == "cdr":
        return "ros2"
    if enc == "ros1":
        return "ros1"
    return "foxglove"


def _json_decoder(data: bytes) -> Any:
    return json.loads(data)


class Decoders:
    """The decoder of each channel of one file (built on first use, cached per channel)."""

    def __init__(self, origin: str) -> None:
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
        from mcap_ros1.decoder import DecoderFactory as Ros1Factory
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self.origin = origin
        self._factories = [ProtobufFactory(), Ros2Factory(), Ros1Factory()]
        self._by_channel: dict[int, Decoder] = {}

    def decoder(self, channel: Channel, schema: Schema | None) -> Decoder:
        """The decoder of ``channel``.

        Raises:
            InputError: no decoder for its encoding, or its schema does not parse.
        """
        dec = self._by_channel.get(channel.id)
        if dec is not None:
            return dec
        if channel.message_encoding == "json":
            dec = _json_decoder
        else:
            for factory in self._factories:
                try:
                    dec = factory.decoder_for(channel.message_encoding, schema)
                except Exception as exc:  # a schema the factory cannot parse
                    raise InputError(
                        f"cannot parse schema {schema_name(schema)!r} "
                        f"({schema.encoding if schema else 'none'}): {exc}",
                        file=self.origin, record=channel.topic, field="schema") from None
                if dec is not None:
                    break
        if dec is None:
            raise InputError(
                f"no decoder for message encoding {channel.message_encoding!r} with schema "
                f"{schema_name(schema)!r} ({schema.encoding if schema else 'no schema'})",
                file=self.origin, record=channel.topic, field="message_encoding")
        self._by_channel[channel.id] = dec
        return dec

    def decode(self, channel: Channel, schema: Schema | None, data: bytes | memoryview,
               log_time: int) -> Any:
        """Decode one message.

        ``data``: the message's bytes; a memoryview only for protobuf channels (whose decoder
        reads any buffer).

        Raises:
            InputError: the bytes do not decode (naming the channel and the log time).
        """
        dec = self.decoder(channel, schema)
        try:
            return dec(data)
        except Exception as exc:  # every decoder raises its own types
            raise InputError(f"cannot decode the {schema_name(schema)} message logged at "
                             f"{log_time} ns: {type(exc).__name__}: {exc}"[:400],
                             file=self.origin, record=channel.topic) from None


_MISSING = object()


def get(msg: Any, *names: str, default: Any = None) -> Any:
    """The first of ``names`` present on a decoded message (attribute or dict key)."""
    if isinstance(msg, dict):
        for n in names:
            if n in msg:
                return msg[n]
        return default
    for n in names:
        v = getattr(msg, n, _MISSING)
        if v is not _MISSING:
            return v
    return default


def stamp_ns(stamp: Any) -> int:
    """A timestamp of any family in nanoseconds (0 when absent)."""
    if stamp is None:
        return 0
    if isinstance(stamp, int | float):
        return int(stamp)
    sec = get(stamp, "seconds", "sec", "secs", default=0) or 0
    nsec = get(stamp, "nanos", "nanosec", "nsec", "nsecs", default=0) or 0
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamp_ns(msg: Any) -> int:
    """The capture time of a message: ``timestamp`` (Foxglove) or ``header.stamp`` (ROS)."""
    ts = get(msg, "timestamp")
    if ts is not None:
        return stamp_ns(ts)
    header = get(msg, "header")
    return stamp_ns(get(header, "stamp")) if header is not None else 0


def frame_id(msg: Any) -> str:
    """The frame id of a message (``frame_id`` or ``header.frame_id``), without a leading /."""
    f = get(msg, "frame_id")
    if f is None:
        header = get(msg, "header")
        f = get(header, "frame_id", default="") if header is not None else ""
    return str(f or "").lstrip("/")


def raw_bytes(value: Any) -> bytes:
    """A ``bytes`` field: bytes as they are, base64 text (JSON), or a list of ints."""
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value)
    if isinstance(value, str):
        return base64.b64decode(value)
    if value is None:
        return b""
    return bytes(value)


def xyz(v: Any) -> tuple[float, float, float]:
    """``(x, y, z)`` of a vector-like message (missing components are 0)."""
    return (float(get(v, "x", default=0.0) or 0.0), float(get(v, "y", default=0.0) or 0.0),
            float(get(v, "z", default=0.0) or 0.0))


def quat_wxyz(q: Any) -> tuple[float, float, float, float]:
    """A Foxglove / ROS quaternion (``x, y, z, w``) as lt3d's scalar-first ``(w, x, y, z)``.

    An absent quaternion (or JSON without ``w``) is the identity.
    """
    if q is None:
        return (1.0, 0.0, 0.0, 0.0)
    w = get(q, "w", default=None)
    x, y, z = xyz(q)
    if w is None:
        w = 1.0 if (x, y, z) == (0.0, 0.0, 0.0) else 0.0
    return (float(w), x, y, z)


def transforms(msg: Any, schema: str) -> list[tuple[str, str, int, tuple[float, float, float],
                                                    tuple[float, float, float, float]]]:
    """The transforms of a TF message: ``(parent, child, time_ns, translation, wxyz)``."""
    if schema.startswith("foxglove.") and not isinstance(msg, dict):  # protobuf: attributes
        return [_pb_transform(tr) for tr in
                ((msg,) if schema == "foxglove.FrameTransform" else msg.transforms)]
    out = []
    if schema == "foxglove.FrameTransform":
        items = [msg]
    else:
        items = list(get(msg, "transforms", default=[]) or [])
    for tr in items:
        if schema.startswith("foxglove."):
            parent = str(get(tr, "parent_frame_id", default=""))
            child = str(get(tr, "child_frame_id", default=""))
            t = stamp_ns(get(tr, "timestamp"))
            trans, rot = get(tr, "translation"), get(tr, "rotation")
        else:
            header = get(tr, "header")
            parent = str(get(header, "frame_id", default=""))
            t = stamp_ns(get(header, "stamp"))
            child = str(get(tr, "child_frame_id", default=""))
            body = get(tr, "transform")
            trans, rot = get(body, "translation"), get(body, "rotation")
        out.append((parent.lstrip("/"), child.lstrip("/"), t, xyz(trans), quat_wxyz(rot)))
    return out


def _pb_transform(tr: Any) -> tuple[str, str, int, tuple[float, float, float],
                                    tuple[float, float, float, float]]:
    """One protobuf ``foxglove.FrameTransform``, its fields read directly.

    Every field is present: an unset rotation is all zeros, which the tree reads as the identity.
    """
    ts, p, q = tr.timestamp, tr.translation, tr.rotation
    return (tr.parent_frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"),
            ts.seconds * 1_000_000_000 + ts.nanos, (p.x, p.y, p.z), (q.w, q.x, q.y, q.z))
