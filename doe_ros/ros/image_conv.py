"""sensor_msgs Image / CompressedImage <-> numpy RGB, without cv_bridge.

Incoming frames become `HxWx3 uint8 RGB` arrays (what `doe_ros.model.Frame` holds); outgoing frames are
rgb8 `Image` messages whose data is an `array.array('B', ...)` (fast with ROS_PYTHON_CHECK_FIELDS=1,
reference/ros2_conventions.md section 2). Every malformed input raises `ImageError` (a ValueError) with
one message naming what is wrong and what was expected, and a short `kind` for counting.
"""

from __future__ import annotations

import array
import sys
from dataclasses import dataclass

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

# Largest frame accepted: above a 8K camera, anything bigger is corrupt or hostile.
MAX_SIDE = 8192
MAX_PIXELS = 8192 * 4608
MAX_COMPRESSED_BYTES = 64 * 1024 * 1024

_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (they carry the image size); C4, C8 and CC are other segments.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class ImageError(ValueError):
    """A camera message that cannot be converted; `kind` is a short label for diagnostics."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class _Encoding:
    channels: int
    dtype: str  # numpy dtype without byte order
    to_rgb: int | None  # cv2 colour conversion code, None when already RGB (or mono handled apart)


_ENCODINGS: dict[str, _Encoding] = {
    "rgb8": _Encoding(3, "u1", None),
    "bgr8": _Encoding(3, "u1", cv2.COLOR_BGR2RGB),
    "8UC3": _Encoding(3, "u1", cv2.COLOR_BGR2RGB),  # OpenCV's default channel order
    "rgba8": _Encoding(4, "u1", cv2.COLOR_RGBA2RGB),
    "bgra8": _Encoding(4, "u1", cv2.COLOR_BGRA2RGB),
    "8UC4": _Encoding(4, "u1", cv2.COLOR_BGRA2RGB),
    "mono8": _Encoding(1, "u1", cv2.COLOR_GRAY2RGB),
    "8UC1": _Encoding(1, "u1", cv2.COLOR_GRAY2RGB),
    "mono16": _Encoding(1, "u2", cv2.COLOR_GRAY2RGB),
    "16UC1": _Encoding(1, "u2", cv2.COLOR_GRAY2RGB),
}
SUPPORTED_ENCODINGS = tuple(_ENCODINGS)


def _check_size(height: int, width: int, what: str) -> None:
    if height <= 0 or width <= 0:
        raise ImageError("zero_size", f"{what} has zero size ({width}x{height}); expected width and height > 0")
    if height > MAX_SIDE or width > MAX_SIDE or height * width > MAX_PIXELS:
        raise ImageError(
            "too_large",
            f"{what} is too large ({width}x{height}); expected at most {MAX_SIDE} per side and {MAX_PIXELS} pixels",
        )


def image_to_rgb(msg: Image) -> np.ndarray:
    """A sensor_msgs/Image as a contiguous HxWx3 uint8 RGB array (16-bit mono scaled to 8 bits)."""
    enc = _ENCODINGS.get(msg.encoding)
    if enc is None:
        raise ImageError(
            "unknown_encoding",
            f"unsupported image encoding {msg.encoding!r}; expected one of {', '.join(SUPPORTED_ENCODINGS)}",
        )
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(height, width, f"{msg.encoding} image")
    itemsize = np.dtype(enc.dtype).itemsize
    row = width * enc.channels * itemsize
    if step < row:
        raise ImageError("step_too_small", f"image step {step} is smaller than width*channels*bytes = {row}")
    if step % itemsize:
        raise ImageError("step_unaligned", f"image step {step} is not a multiple of the {itemsize}-byte pixel element")
    data = msg.data
    expected = step * height
    if len(data) < expected:
        raise ImageError("truncated", f"image data is truncated: {len(data)} bytes, expected step*height = {expected}")
    if len(data) > expected:
        raise ImageError("length_mismatch", f"image data has {len(data)} bytes, expected step*height = {expected}")
    dtype = np.dtype(enc.dtype).newbyteorder(">" if msg.is_bigendian else "<")
    flat = np.frombuffer(data, dtype=np.uint8)
    # Zero-copy view of the rows, then crop the padding at the end of each row.
    rows = flat.reshape(height, step)[:, :row]
    pixels = rows.view(dtype) if itemsize > 1 else rows
    pixels = pixels.reshape(height, width, enc.channels)
    if itemsize > 1:
        pixels = (pixels.astype(np.uint16) >> 8).astype(np.uint8)  # full 16-bit range onto 0..255
    if enc.to_rgb is None:
        return np.ascontiguousarray(pixels)
    src = pixels[:, :, 0] if enc.channels == 1 else pixels
    return cv2.cvtColor(np.ascontiguousarray(src), enc.to_rgb)


def _codec_of(fmt: str) -> str:
    """The codec named in a CompressedImage format ('bgr8; jpeg compressed bgr8', 'jpeg', 'png', '')."""
    text = fmt.lower()
    if "compresseddepth" in text:
        return "compressedDepth"
    for codec, names in (("jpeg", ("jpeg", "jpg")), ("png", ("png",))):
        if any(name in text for name in names):
            return codec
    return "" if not text.strip() else "unknown"


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a JPEG's start-of-frame segment, None when no SOF is found."""
    i = 2
    while i + 9 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in _JPEG_SOF:
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        if length < 2:
            return None
        i += 2 + length
    return None


def compressed_to_rgb(msg: CompressedImage) -> np.ndarray:
    """A JPEG or PNG sensor_msgs/CompressedImage as an HxWx3 uint8 RGB array."""
    data = bytes(msg.data)
    codec = _codec_of(msg.format)
    if codec == "compressedDepth":
        raise ImageError("compressed_depth", f"format {msg.format!r} is a depth image; expected a JPEG/PNG camera image")
    if codec == "unknown":
        raise ImageError("unknown_format", f"unsupported compressed format {msg.format!r}; expected 'jpeg' or 'png'")
    if not data:
        raise ImageError("empty", "compressed image has no data; expected a JPEG or PNG stream")
    if len(data) > MAX_COMPRESSED_BYTES:
        raise ImageError("too_large", f"compressed image has {len(data)} bytes; expected at most {MAX_COMPRESSED_BYTES}")
    actual = "jpeg" if data.startswith(_JPEG_MAGIC) else "png" if data.startswith(_PNG_MAGIC) else None
    if actual is None:
        raise ImageError("corrupt", f"compressed image data starts with {data[:4].hex()}; expected a JPEG or PNG stream")
    if codec and codec != actual:
        raise ImageError("format_mismatch", f"format {msg.format!r} says {codec} but the data is a {actual} stream")
    if actual == "png":
        size = (int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")) if len(data) >= 24 else None
    else:
        size = _jpeg_size(data)
    if size is None:
        raise ImageError("corrupt", f"corrupt {actual} header ({len(data)} bytes): no image size found")
    _check_size(size[0], size[1], f"{actual} image")
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape[:2] != size:
        raise ImageError("corrupt", f"corrupt {actual} data ({len(data)} bytes): the decoder could not read it")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def rgb_to_image(rgb: np.ndarray, stamp: Time, frame_id: str) -> Image:
    """An HxWx3 uint8 RGB array as an rgb8 sensor_msgs/Image (step = width*3, no padding)."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an HxWx3 uint8 RGB array, got shape {rgb.shape} dtype {rgb.dtype}")
    return array_to_image(rgb, "rgb8", stamp, frame_id)


def array_to_image(pixels: np.ndarray, encoding: str, stamp: Time, frame_id: str, big_endian: bool | None = None) -> Image:
    """Pack an array (HxW or HxWxC of the encoding's dtype) into an Image of `encoding`.

    `big_endian` defaults to the host order; multi-byte pixels are written in the order it names.
    """
    enc = _ENCODINGS.get(encoding)
    if enc is None:
        raise ValueError(f"unsupported image encoding {encoding!r}; expected one of {', '.join(SUPPORTED_ENCODINGS)}")
    pixels = pixels.reshape(pixels.shape[0], pixels.shape[1], -1)
    if pixels.shape[2] != enc.channels or pixels.dtype.kind != "u" or pixels.dtype.itemsize != np.dtype(enc.dtype).itemsize:
        raise ValueError(f"{encoding} needs {enc.channels} channel(s) of {enc.dtype}, got {pixels.shape} {pixels.dtype}")
    big = sys.byteorder == "big" if big_endian is None else big_endian
    ordered = pixels.astype(np.dtype(enc.dtype).newbyteorder(">" if big else "<"), copy=False)
    height, width = pixels.shape[:2]
    return Image(
        header=Header(stamp=stamp, frame_id=frame_id),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=int(big),
        step=width * enc.channels * ordered.dtype.itemsize,
        data=array.array("B", np.ascontiguousarray(ordered).tobytes()),
    )


def rgb_to_compressed(rgb: np.ndarray, stamp: Time, frame_id: str, codec: str = "jpeg", quality: int = 90) -> CompressedImage:
    """An RGB array as a CompressedImage in the image_transport convention ('rgb8; jpeg compressed bgr8')."""
    if codec not in ("jpeg", "png"):
        raise ValueError(f"codec must be 'jpeg' or 'png', got {codec!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if codec == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if codec == "jpeg" else ".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {rgb.shape} image as {codec}")
    return CompressedImage(
        header=Header(stamp=stamp, frame_id=frame_id),
        format=f"rgb8; {codec} compressed bgr8",
        data=array.array("B", buf.tobytes()),
    )

