"""PSNR, SSIM (Wang et al.) and FID (Frechet distance, extractors) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from doe_ros.errors import UserError
from doe_ros.eval.metrics.images import (
    FeatureExtractor,
    InceptionFeatures,
    RandomConvFeatures,
    fid,
    fid_from_features,
    frechet_distance,
    gaussian_window,
    psnr,
    ssim,
)

C1, C2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2


def test_psnr_of_known_mse():
    a = np.zeros((2, 4, 4, 3), np.uint8)
    b = a.copy()
    b[0] = 10                     # MSE 100 -> 10 log10(255^2 / 100) = 28.1308 dB
    b[1, :2] = 20                 # half the pixels off by 20 -> MSE 200 -> 25.1205 dB
    expected = (10 * math.log10(65025 / 100) + 10 * math.log10(65025 / 200)) / 2
    assert psnr(a, b) == pytest.approx(expected)
    assert psnr(a[0], b[0]) == pytest.approx(28.130803608679106)
    assert psnr(a, a) == math.inf
    with pytest.raises(ValueError):
        psnr(a.astype(np.float32), b)


def test_ssim_identical_and_constant_images():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (2, 24, 20, 3), dtype=np.uint8)
    assert ssim(x, x) == pytest.approx(1.0)
    # Constant images: no variance, so the contrast-structure term is C2 / C2 = 1 and SSIM is the
    # luminance term (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1) everywhere.
    a, b = np.full((16, 16, 3), 100, np.uint8), np.full((16, 16, 3), 150, np.uint8)
    assert ssim(a, b) == pytest.approx((2 * 100 * 150 + C1) / (100**2 + 150**2 + C1))
    assert ssim(a, b, channels="luma") == pytest.approx(ssim(a, b))


def test_ssim_known_contrast_case():
    # One 11x11 window. x = 128 + 64 s, y = 128 + 32 s with s = sign(column - 5): s is antisymmetric about
    # the window centre, so both Gaussian-weighted means are exactly 128 (luminance term 1). Only the
    # centre column (weight mass g5 of the separable window) has s = 0, hence
    # var_x = 64^2 (1 - g5), var_y = 32^2 (1 - g5), cov = 64 * 32 (1 - g5), and
    # SSIM = (2 cov + C2) / (var_x + var_y + C2).
    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    g5 = 1.0 / g.sum()
    np.testing.assert_allclose(gaussian_window()[5], g5)
    s = np.sign(np.arange(11) - 5)[None, :].repeat(11, axis=0)
    x = np.repeat((128 + 64 * s)[..., None], 3, axis=-1).astype(np.uint8)
    y = np.repeat((128 + 32 * s)[..., None], 3, axis=-1).astype(np.uint8)
    m = 1 - g5
    expected = (2 * 64 * 32 * m + C2) / ((64**2 + 32**2) * m + C2)
    assert ssim(x, y) == pytest.approx(expected, rel=1e-9)
    assert ssim(x, y, channels="luma") == pytest.approx(expected, rel=1e-9)
    with pytest.raises(ValueError):
        ssim(x[:10], y[:10])


def test_frechet_distance_closed_forms():
    # Diagonal covariances: ||dmu||^2 + sum (sqrt(a_i) - sqrt(b_i))^2.
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 4.0, 1.0])
    assert frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(5 + 1 + 0 + 4)
    # Non-commuting 2x2 pair: for 2x2 M with positive eigenvalues Tr sqrt(M) = sqrt(tr M + 2 sqrt(det M)).
    s1 = np.array([[2.0, 1.0], [1.0, 2.0]])
    s2 = np.array([[1.0, 0.0], [0.0, 3.0]])
    # tr(S1 S2) = 2*1 + 2*3 = 8, det S1 = det S2 = 3 -> Tr sqrt(S1 S2) = sqrt(8 + 2 * 3) = sqrt(14).
    tr_sqrt = math.sqrt(np.trace(s1 @ s2) + 2 * math.sqrt(np.linalg.det(s1) * np.linalg.det(s2)))
    assert tr_sqrt == pytest.approx(math.sqrt(14))
    assert frechet_distance(np.zeros(2), s1, np.ones(2), s2) == pytest.approx(2 + 4 + 4 - 2 * tr_sqrt)
    # Identity vs S = [[2, 1], [1, 2]] (eigenvalues 3, 1): 2 + 4 - 2 (sqrt 3 + 1) = 4 - 2 sqrt 3.
    assert frechet_distance(np.zeros(2), np.eye(2), np.zeros(2), s1) == pytest.approx(4 - 2 * math.sqrt(3))
    assert frechet_distance(mu1, np.diag(a), mu1, np.diag(a)) == pytest.approx(0.0, abs=1e-9)


def test_fid_from_gaussian_samples_matches_closed_form():
    rng = np.random.default_rng(1)
    s1 = np.array([[2.0, 1.0], [1.0, 2.0]])
    s2 = np.array([[1.0, 0.0], [0.0, 3.0]])
    f1 = rng.multivariate_normal([0.0, 0.0], s1, size=20000)
    f2 = rng.multivariate_normal([1.0, 1.0], s2, size=20000)
    closed = 2 + 4 + 4 - 2 * math.sqrt(14)  # as in test_frechet_distance_closed_forms
    # Sampling error of the moments at 20000 samples is a few hundredths (fixed seed).
    assert fid_from_features(f1, f2) == pytest.approx(closed, abs=0.1)


def test_fid_with_random_conv_features():
    rng = np.random.default_rng(2)
    base = rng.integers(40, 180, (24, 32, 32, 3)).astype(np.uint8)
    extractor = RandomConvFeatures(dim=32, seed=0, size=32)
    assert isinstance(extractor, FeatureExtractor)
    value, name = fid(base, base, extractor)
    assert value == pytest.approx(0.0, abs=1e-6) and "not comparable" in name
    shifted = [fid(base, (base + d).astype(np.uint8), extractor)[0] for d in (10, 40, 75)]
    assert 0 < shifted[0] < shifted[1] < shifted[2]
    # Deterministic per seed, different across seeds.
    np.testing.assert_array_equal(extractor(base[:3]), RandomConvFeatures(dim=32, seed=0, size=32)(base[:3]))
    assert not np.allclose(extractor(base[:3]), RandomConvFeatures(dim=32, seed=1, size=32)(base[:3]))


class _TinyDetector(torch.nn.Module):
    """A TorchScript-able stand-in with the clean-fid/NVlabs call signature `(x, return_features)`."""

    def forward(self, x: torch.Tensor, return_features: bool = False) -> torch.Tensor:
        return x.mean(dim=(2, 3))  # per-channel mean intensity in [0, 255]


def test_inception_features_loads_torchscript(tmp_path):
    path = tmp_path / "detector.pt"
    torch.jit.script(_TinyDetector()).save(str(path))
    extractor = InceptionFeatures.from_file(path)
    assert extractor.name == "inception-torchscript:detector.pt"
    images = np.zeros((2, 8, 8, 3), np.uint8)
    images[1, ..., 0] = 200
    np.testing.assert_allclose(extractor(images), [[0, 0, 0], [200, 0, 0]])
    with pytest.raises(UserError, match="no such file"):
        InceptionFeatures.from_file(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a torchscript archive")
    with pytest.raises(UserError, match="not a TorchScript"):
        InceptionFeatures.from_file(tmp_path / "bad.pt")
