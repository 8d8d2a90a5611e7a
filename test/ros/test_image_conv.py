"""doe_ros/ros/image_conv.py: every supported encoding, padding, byte order, JPEG/PNG, and each bad input."""

from __future__ import annotations

import array

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

from builtin_interfaces.msg import Time  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402

from doe_ros.ros.image_conv import (  # noqa: E402
    MAX_SIDE,
    ImageError,
    array_to_image,
    compressed_to_rgb,
    image_to_rgb,
    rgb_to_compressed,
    rgb_to_image,
)

STAMP = Time(sec=12, nanosec=345)
H, W = 6, 10


@pytest.fixture
def rgb() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


def test_rgb8_round_trip_keeps_pixels_header_and_packing(rgb):
    msg = rgb_to_image(rgb, STAMP, "camera_front")
    assert (msg.encoding, msg.height, msg.width, msg.step) == ("rgb8", H, W, W * 3)
    assert msg.header.frame_id == "camera_front" and msg.header.stamp == STAMP
    assert isinstance(msg.data, array.array)
    out = image_to_rgb(msg)
    assert out.dtype == np.uint8 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, rgb)


@pytest.mark.parametrize(
    "encoding, make",
    [
        ("bgr8", lambda rgb: rgb[:, :, ::-1]),
        ("8UC3", lambda rgb: rgb[:, :, ::-1]),
        ("rgba8", lambda rgb: np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])),
        ("bgra8", lambda rgb: np.dstack([rgb[:, :, ::-1], np.full(rgb.shape[:2], 7, np.uint8)])),
        ("8UC4", lambda rgb: np.dstack([rgb[:, :, ::-1], np.full(rgb.shape[:2], 7, np.uint8)])),
    ],
)
def test_colour_encodings_become_rgb(rgb, encoding, make):
    np.testing.assert_array_equal(image_to_rgb(array_to_image(np.ascontiguousarray(make(rgb)), encoding, STAMP, "c")), rgb)


@pytest.mark.parametrize("encoding", ["mono8", "8UC1"])
def test_mono8_is_replicated_to_three_channels(rgb, encoding):
    gray = rgb[:, :, 0].copy()
    out = image_to_rgb(array_to_image(gray, encoding, STAMP, "c"))
    assert out.shape == (H, W, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[:, :, c], gray)


@pytest.mark.parametrize("encoding", ["mono16", "16UC1"])
@pytest.mark.parametrize("big_endian", [False, True])
def test_mono16_either_byte_order_scaled_to_8_bit(encoding, big_endian):
    values = np.array([[0, 255, 256, 1000], [32768, 40000, 65280, 65535]], dtype=np.uint16)
    msg = array_to_image(values, encoding, STAMP, "c", big_endian=big_endian)
    assert msg.is_bigendian == int(big_endian)
    raw = bytes(msg.data)
    assert raw[:4] == (b"\x00\x00\x00\xff" if big_endian else b"\x00\x00\xff\x00")
    out = image_to_rgb(msg)
    np.testing.assert_array_equal(out[:, :, 1], (values >> 8).astype(np.uint8))


@pytest.mark.parametrize("encoding, channels, itemsize", [("rgb8", 3, 1), ("mono8", 1, 1), ("mono16", 1, 2), ("bgra8", 4, 1)])
def test_row_padding_is_cropped(encoding, channels, itemsize):
    rng = np.random.default_rng(1)
    dtype = np.uint16 if itemsize == 2 else np.uint8
    pixels = rng.integers(0, 256 if itemsize == 1 else 65536, (H, W, channels)).astype(dtype)
    tight = array_to_image(pixels, encoding, STAMP, "c")
    pad = 6  # bytes of garbage at the end of every row
    rows = np.frombuffer(bytes(tight.data), np.uint8).reshape(H, tight.step)
    padded = np.hstack([rows, np.full((H, pad), 0xAB, np.uint8)])
    msg = Image(height=H, width=W, encoding=encoding, is_bigendian=tight.is_bigendian, step=tight.step + pad,
                data=array.array("B", padded.tobytes()))
    np.testing.assert_array_equal(image_to_rgb(msg), image_to_rgb(tight))


@pytest.mark.parametrize("codec", ["jpeg", "png"])
def test_compressed_round_trip(rgb, codec):
    smooth = cv2.resize(rgb, (64, 48), interpolation=cv2.INTER_LINEAR)
    msg = rgb_to_compressed(smooth, STAMP, "cam", codec=codec, quality=95)
    assert msg.format == f"rgb8; {codec} compressed bgr8"
    out = compressed_to_rgb(msg)
    assert out.shape == smooth.shape
    if codec == "png":
        np.testing.assert_array_equal(out, smooth)
    else:
        assert np.abs(out.astype(int) - smooth.astype(int)).mean() < 12


@pytest.mark.parametrize("fmt", ["jpeg", "", "bgr8; jpeg compressed bgr8"])
def test_compressed_format_variants_accepted(rgb, fmt):
    msg = rgb_to_compressed(rgb, STAMP, "cam", codec="jpeg")
    msg.format = fmt
    assert compressed_to_rgb(msg).shape == (H, W, 3)


def _image(**fields) -> Image:
    base = dict(height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3)
    base.update(fields)
    if "data" not in base:
        base["data"] = array.array("B", bytes(base["step"] * base["height"]))
    return Image(**base)


def _jpeg(rgb) -> bytes:
    return bytes(rgb_to_compressed(rgb, STAMP, "c").data)


@pytest.mark.parametrize(
    "make, kind, words",
    [
        (lambda: _image(encoding="yuv422"), "unknown_encoding", "unsupported image encoding 'yuv422'"),
        (lambda: _image(encoding=""), "unknown_encoding", "unsupported image encoding ''"),
        (lambda: _image(encoding="32FC1", step=W * 4), "unknown_encoding", "32FC1"),
        (lambda: _image(height=0, step=W * 3, data=array.array("B")), "zero_size", "zero size"),
        (lambda: _image(width=0, step=0, data=array.array("B")), "zero_size", "zero size"),
        (lambda: _image(height=MAX_SIDE + 1, width=1, step=3, data=array.array("B")), "too_large", "too large"),
        (lambda: _image(step=W * 3 - 1), "step_too_small", "step 29 is smaller"),
        (lambda: _image(encoding="mono16", step=W * 2 + 1), "step_unaligned", "not a multiple"),
        (lambda: _image(data=array.array("B", bytes(W * 3 * H - 1))), "truncated", "truncated: 179 bytes"),
        (lambda: _image(data=array.array("B", bytes(W * 3 * H + 5))), "length_mismatch", "185 bytes, expected"),
    ],
)
def test_malformed_raw_images_raise_specific_errors(make, kind, words):
    with pytest.raises(ImageError) as err:
        image_to_rgb(make())
    assert err.value.kind == kind
    assert words in str(err.value)
    assert isinstance(err.value, ValueError)


def _compressed(data: bytes, fmt: str = "jpeg") -> CompressedImage:
    return CompressedImage(format=fmt, data=array.array("B", data))


@pytest.mark.parametrize(
    "make, kind, words",
    [
        (lambda rgb: _compressed(b""), "empty", "no data"),
        (lambda rgb: _compressed(b"GIF89a" + bytes(40)), "corrupt", "starts with 47494638"),
        (lambda rgb: _compressed(_jpeg(rgb), "tiff"), "unknown_format", "'tiff'"),
        (lambda rgb: _compressed(_jpeg(rgb), "16UC1; compressedDepth png"), "compressed_depth", "depth image"),
        (lambda rgb: _compressed(_jpeg(rgb), "png"), "format_mismatch", "says png but the data is a jpeg"),
        (lambda rgb: _compressed(_jpeg(rgb)[:4]), "corrupt", "no image size"),
        (lambda rgb: _compressed(_jpeg(rgb)[: len(_jpeg(rgb)) // 3]), "corrupt", "decoder could not read"),
        (lambda rgb: _compressed(b"\x89PNG\r\n\x1a\n" + bytes(8), "png"), "corrupt", "no image size"),
    ],
)
def test_malformed_compressed_images_raise_specific_errors(rgb, make, kind, words):
    with pytest.raises(ImageError) as err:
        compressed_to_rgb(make(rgb))
    assert err.value.kind == kind
    assert words in str(err.value)


def test_png_claiming_huge_size_is_rejected_before_decoding():
    png = bytearray(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    png[16:24] = (100_000).to_bytes(4, "big") + (100_000).to_bytes(4, "big")  # IHDR width, height
    with pytest.raises(ImageError) as err:
        compressed_to_rgb(_compressed(bytes(png), "png"))
    assert err.value.kind == "too_large" and "100000x100000" in str(err.value)


def test_outgoing_image_needs_rgb_uint8():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        rgb_to_image(np.zeros((4, 4), np.uint8), STAMP, "c")
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        rgb_to_image(np.zeros((4, 4, 3), np.float32), STAMP, "c")
