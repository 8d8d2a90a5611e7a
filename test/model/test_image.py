"""Frame fitting: centre crop + resize, validation (doe_ros/model/image.py)."""

import numpy as np
import pytest

from doe_ros.model.image import crop_box, fit_image


def _ramp(h, w):
    """An image whose red channel encodes the column and green the row (so crops can be located)."""
    x = np.linspace(0, 255, w)[None, :].repeat(h, 0)
    y = np.linspace(0, 255, h)[:, None].repeat(w, 1)
    return np.stack([x, y, np.full_like(x, 128)], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("src", [(900, 1600), (144, 256), (480, 640), (72, 128), (1000, 500), (37, 91)])
@pytest.mark.parametrize("dst", [(72, 128), (384, 672), (144, 256)])
def test_any_size_to_target(src, dst):
    out = fit_image(_ramp(*src), dst[1], dst[0])
    assert out.shape == (dst[0], dst[1], 3) and out.dtype == np.uint8


def test_centre_crop_is_centred_and_deterministic():
    img = _ramp(900, 1600)
    assert crop_box(1600, 900, 672, 384) == (12, 0, 1575, 900)  # 1600x900 -> 1575x900 (1.75), 12 px each side
    assert crop_box(640, 480, 128, 72) == (0, 60, 640, 360)
    a, b = fit_image(img, 672, 384), fit_image(img, 672, 384)
    assert np.array_equal(a, b)
    # symmetric crop: the red ramp (column) is mirrored around the centre column
    assert abs(int(a[0, 0, 0]) + int(a[0, -1, 0]) - 255) <= 2
    up = fit_image(_ramp(4, 4)[:, :, :], 8, 8)
    assert up.shape == (8, 8, 3)


def test_exact_size_is_a_copy():
    img = _ramp(72, 128)
    out = fit_image(img, 128, 72)
    assert np.array_equal(out, img) and not np.shares_memory(out, img)


def test_downscale_averages():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0, 0] = 255
    assert fit_image(np.kron(img, np.ones((8, 8, 1), np.uint8)), 2, 2)[0, 0, 0] == 255
    checker = (np.indices((64, 64)).sum(0) % 2 * 255).astype(np.uint8)
    out = fit_image(np.stack([checker] * 3, -1), 8, 8)
    assert np.abs(out.astype(int) - 127).max() <= 1  # INTER_AREA: no aliasing


@pytest.mark.parametrize("bad,match", [
    (np.zeros((10, 10), np.uint8), r"\(H, W, 3\), got \(10, 10\)"),
    (np.zeros((10, 10, 4), np.uint8), r"got \(10, 10, 4\)"),
    (np.zeros((10, 10, 3), np.float32), "expected dtype uint8, got float32"),
    ([[1, 2, 3]], "got list"),
])
def test_validation(bad, match):
    with pytest.raises(ValueError, match=match):
        fit_image(bad, 16, 9)
