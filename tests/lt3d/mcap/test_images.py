"""Images and calibrations: compressed bytes kept, raw images as lossless PNG, K (or P)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lt3d.errors import InputError
from lt3d.mcap.images import decode_calibration, encode_image


def test_compressed_bytes_are_kept() -> None:
    ok, jpg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    assert ok
    img = encode_image({"data": jpg.tobytes(), "format": "jpeg"}, "foxglove.CompressedImage",
                       "f", "w")
    assert img.data == jpg.tobytes() and img.ext == "jpg"
    ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    img = encode_image({"data": png.tobytes(), "format": "rgb8; png compressed"},
                       "sensor_msgs/CompressedImage", "f", "w")
    assert img.data == png.tobytes() and img.ext == "png"
    with pytest.raises(InputError, match="cannot decode the compressed image"):
        encode_image({"data": b"xx", "format": "h264"}, "foxglove.CompressedImage", "f", "w")


@pytest.mark.parametrize(("encoding", "chans", "dtype"), [
    ("rgb8", 3, np.uint8), ("bgr8", 3, np.uint8), ("mono8", 1, np.uint8),
    ("mono16", 1, np.uint16), ("rgba8", 4, np.uint8)])
def test_raw_images_become_lossless_png(encoding: str, chans: int, dtype: type) -> None:
    rng = np.random.default_rng(0)
    h, w = 5, 7
    arr = rng.integers(0, 250, size=(h, w, chans)).astype(dtype)
    row = w * chans * np.dtype(dtype).itemsize
    data = b"".join(arr[r].tobytes() + b"\x00" * 3 for r in range(h))  # padded rows
    img = encode_image({"width": w, "height": h, "encoding": encoding, "step": row + 3,
                        "data": data}, "sensor_msgs/Image", "f", "w")
    assert img.ext == "png" and (img.width, img.height) == (w, h)
    back = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if encoding == "rgb8":
        want = arr[:, :, ::-1]
    elif encoding == "rgba8":
        want = arr[:, :, [2, 1, 0]]
    else:
        want = arr if chans > 1 else arr[:, :, 0]
    assert np.array_equal(back, want)
    with pytest.raises(InputError, match="cannot store raw images of encoding 'yuv422'"):
        encode_image({"width": w, "height": h, "encoding": "yuv422", "data": data},
                     "foxglove.RawImage", "f", "w")


def test_calibration_k_else_p() -> None:
    k = [500.0, 0, 320, 0, 500, 240, 0, 0, 1]
    cal = decode_calibration({"K": k, "width": 640, "height": 480, "frame_id": "/cam"}, "f", "w")
    assert cal.k == tuple(k) and (cal.width, cal.height, cal.frame_id) == (640, 480, "cam")
    p = [400.0, 0, 300, 0, 0, 400, 200, 0, 0, 0, 1, 0]
    cal = decode_calibration({"k": [0.0] * 9, "p": p}, "f", "w")
    assert cal.k == (400.0, 0, 300, 0, 400, 200, 0, 0, 1)
    with pytest.raises(InputError, match="expected a 3x3 intrinsic matrix"):
        decode_calibration({"K": [1.0, 2.0]}, "f", "w")
