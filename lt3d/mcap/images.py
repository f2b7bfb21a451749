"""Camera images and calibrations of a recording, as the files and intrinsics lt3d reads.

Compressed images (``foxglove.CompressedImage``, ``sensor_msgs/CompressedImage``) in JPEG or PNG
are written as their bytes, unchanged (``.jpg`` / ``.png``); another compressed format OpenCV
decodes (WebP, ...) is written as PNG. Raw images (``foxglove.RawImage``, ``sensor_msgs/Image``)
are written as lossless PNG: ``rgb8``/``bgr8``/``rgba8``/``bgra8``/``mono8`` (and the ``8UC1``,
``8UC3`` aliases) as 8-bit, ``mono16``/``16UC1`` as 16-bit, ``bayer_*8`` demosaiced to BGR.

Calibrations (``foxglove.CameraCalibration``, ``sensor_msgs/CameraInfo``) give the image size and
the intrinsic matrix ``K`` (row-major 3x3; ``P``'s left 3x3 when ``K`` is all zeros).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lt3d.errors import InputError
from lt3d.mcap.decode import frame_id, get, raw_bytes


@dataclass(frozen=True)
class Calibration:
    """One camera calibration message."""

    width: int
    height: int
    k: tuple[float, ...]  # 9 values, row-major
    frame_id: str


@dataclass(frozen=True)
class EncodedImage:
    """An image as the bytes of its file."""

    data: bytes
    ext: str  # "jpg" or "png"
    width: int  # 0 when not known without decoding
    height: int


_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3,
                 "8uc4": 4, "mono16": 1, "16uc1": 1}
_BAYER = {"bayer_rggb8": "COLOR_BayerRG2BGR", "bayer_bggr8": "COLOR_BayerBG2BGR",
          "bayer_gbrg8": "COLOR_BayerGB2BGR", "bayer_grbg8": "COLOR_BayerGR2BGR"}


def decode_calibration(msg: Any, origin: str, where: str) -> Calibration:
    """The size and intrinsic matrix of a calibration message.

    Raises:
        InputError: no 3x3 intrinsic (``K`` or ``P``), or a non-finite one.
    """
    if isinstance(msg, dict):
        k = [float(v) for v in (get(msg, "K", "k", default=[]) or [])]
        p = [float(v) for v in (get(msg, "P", "p", default=[]) or [])]
    else:  # protobuf (K, P) and ROS (K, P or k, p) objects: the attributes themselves
        kk = getattr(msg, "K", None)
        pp = getattr(msg, "P", None)
        k = list(map(float, kk if kk is not None else getattr(msg, "k", None) or []))
        p = list(map(float, pp if pp is not None else getattr(msg, "p", None) or []))
    if (len(k) != 9 or not any(k)) and len(p) == 12 and any(p):
        k = [p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]
    if len(k) != 9 or not any(k) or not all(map(math.isfinite, k)):
        raise InputError(f"expected a 3x3 intrinsic matrix K (or P), got K {k} and P {p}",
                         file=origin, record=where, field="K")
    return Calibration(int(get(msg, "width", default=0) or 0),
                       int(get(msg, "height", default=0) or 0), tuple(k), frame_id(msg))


def encode_image(msg: Any, schema: str, origin: str, where: str) -> EncodedImage:
    """The file bytes of an image message (module docstring).

    Raises:
        InputError: an undecodable compressed image, or a raw encoding lt3d cannot store.
    """
    data = raw_bytes(get(msg, "data"))
    if schema in ("foxglove.CompressedImage", "sensor_msgs/CompressedImage"):
        if data[:2] == b"\xff\xd8":  # JPEG and PNG as they are (no cv2 import)
            return EncodedImage(data, "jpg", 0, 0)
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            return EncodedImage(data, "png", 0, 0)
    import cv2

    if schema in ("foxglove.CompressedImage", "sensor_msgs/CompressedImage"):
        fmt = str(get(msg, "format", default="") or "").lower()
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot decode the compressed image (format {fmt!r}, "
                             f"{len(data)} bytes)", file=origin, record=where, field="data")
        ok, png = cv2.imencode(".png", img)
        if not ok:
            raise InputError("cannot store the image as PNG", file=origin, record=where)
        return EncodedImage(png.tobytes(), "png", int(img.shape[1]), int(img.shape[0]))
    width = int(get(msg, "width", default=0) or 0)
    height = int(get(msg, "height", default=0) or 0)
    encoding = str(get(msg, "encoding", default="") or "").lower()
    step = int(get(msg, "step", default=0) or 0)
    big = bool(get(msg, "is_bigendian", default=False))
    if encoding in _BAYER:
        chans, depth = 1, 1
    elif encoding in _RAW_CHANNELS:
        chans = _RAW_CHANNELS[encoding]
        depth = 2 if "16" in encoding else 1
    else:
        raise InputError(f"cannot store raw images of encoding {encoding!r}; expected one of "
                         f"{sorted([*_RAW_CHANNELS, *_BAYER])}", file=origin, record=where,
                         field="encoding")
    row = width * chans * depth
    step = step or row
    if width <= 0 or height <= 0 or step < row or len(data) < step * (height - 1) + row:
        raise InputError(f"expected {height} rows of {step} bytes ({width} x {chans} x {depth}), "
                         f"got {len(data)} bytes", file=origin, record=where, field="data")
    buf = np.frombuffer(data, dtype=np.uint8)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(height, row), strides=(step, 1),
                                           writeable=False)
    arr = np.ascontiguousarray(rows)
    if depth == 2:
        img = arr.view(">u2" if big else "<u2").astype(np.uint16).reshape(height, width)
    else:
        img = arr.reshape(height, width, chans) if chans > 1 else arr.reshape(height, width)
    if encoding in _BAYER:
        img = cv2.cvtColor(img, getattr(cv2, _BAYER[encoding]))
    elif encoding == "rgb8":
        img = img[:, :, ::-1]
    elif encoding == "rgba8":
        img = img[:, :, [2, 1, 0]]
    elif encoding in ("bgra8", "8uc4"):
        img = img[:, :, :3]
    ok, png = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise InputError("cannot store the image as PNG", file=origin, record=where)
    return EncodedImage(png.tobytes(), "png", width, height)


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of an encoded image, decoding it (0, 0 when it does not decode)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return 0, 0
    return int(img.shape[1]), int(img.shape[0])
