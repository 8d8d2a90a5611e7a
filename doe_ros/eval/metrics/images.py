"""Image-generation metrics: PSNR, SSIM (Wang et al. 2004) and FID with a pluggable feature extractor.

- PSNR: `10 log10(255^2 / MSE)` per image on uint8 (data range 255), MSE over all pixels and channels,
  then averaged over images (identical images give +inf).
- SSIM: the Wang et al. (2004) definition as in their `ssim_index.m`: an 11x11 Gaussian window with
  sigma 1.5, K1 = 0.01, K2 = 0.03, L = 255, weighted (not sample-corrected) local moments, the map taken
  over the "valid" region (no padding) and averaged. Colour images are scored per RGB channel and the
  channel values averaged (skimage `channel_axis`, torchmetrics do the same); `channels="luma"` scores the
  BT.601 luminance instead, as Wang et al. did on grey images.
- FID: `||mu_r - mu_g||^2 + Tr(S_r + S_g - 2 (S_r S_g)^{1/2})` (reference/eval_conventions.md 3) on the
  features of a `FeatureExtractor`. Published numbers use the TF Inception-v3 2015-12-05 pool3 features;
  nothing here downloads them. `InceptionFeatures.from_file` loads a TorchScript export the user supplies
  (e.g. clean-fid's / NVlabs' `inception-2015-12-05.pt`); otherwise `RandomConvFeatures` gives a
  deterministic in-project extractor whose FID is *not* comparable with Inception FID. `fid` returns the
  extractor's name with the value so every report can say which one was used.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from doe_ros.errors import UserError

DATA_RANGE = 255.0
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1, SSIM_K2 = 0.01, 0.03
LUMA_BT601 = np.array([0.299, 0.587, 0.114])


def _as_batch(images: np.ndarray, name: str) -> np.ndarray:
    """uint8 (H, W, C) or (N, H, W, C) -> float64 (N, H, W, C)."""
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 images (data range 255), got dtype {images.dtype}")
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4:
        raise ValueError(f"{name} must be (H, W, C) or (N, H, W, C), got shape {images.shape}")
    return images.astype(np.float64)


def _pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate and batch two image arrays of the same shape."""
    a, b = _as_batch(a, "a"), _as_batch(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"images must have the same shape, got {a.shape} and {b.shape}")
    return a, b


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over images of 10 log10(255^2 / MSE); +inf when every pair is identical."""
    a, b = _pair(a, b)
    mse = ((a - b) ** 2).reshape(len(a), -1).mean(axis=1)
    with np.errstate(divide="ignore"):
        values = 10.0 * np.log10(DATA_RANGE**2 / mse)
    return float(values.mean())


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> np.ndarray:
    """Normalised 1-D Gaussian (the separable factor of Wang et al.'s `fspecial('gaussian', 11, 1.5)`)."""
    x = np.arange(size) - (size - 1) / 2.0
    g = np.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _filter_valid(img: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Separable 'valid' correlation of (N, H, W) with g along H and W (`filter2(w, img, 'valid')`)."""
    k = len(g)
    rows = sum(g[i] * img[:, i:img.shape[1] - k + 1 + i, :] for i in range(k))
    return sum(g[i] * rows[:, :, i:img.shape[2] - k + 1 + i] for i in range(k))


def ssim(a: np.ndarray, b: np.ndarray, channels: str = "rgb") -> float:
    """Mean SSIM (Wang et al. 2004; Gaussian 11/1.5, K1 0.01, K2 0.03) over images and RGB channels or luma."""
    a, b = _pair(a, b)
    if min(a.shape[1:3]) < SSIM_WINDOW:
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW}, got {a.shape[1:3]}")
    if channels == "luma":
        if a.shape[-1] != 3:
            raise ValueError("channels='luma' needs RGB images")
        a, b = (a @ LUMA_BT601)[..., None], (b @ LUMA_BT601)[..., None]
    elif channels != "rgb":
        raise ValueError(f"channels must be 'rgb' or 'luma', got {channels!r}")
    g = gaussian_window()
    c1, c2 = (SSIM_K1 * DATA_RANGE) ** 2, (SSIM_K2 * DATA_RANGE) ** 2
    # Channels become extra images: (N, H, W, C) -> (N*C, H, W).
    x = np.moveaxis(a, -1, 1).reshape(-1, *a.shape[1:3])
    y = np.moveaxis(b, -1, 1).reshape(-1, *b.shape[1:3])
    mu_x, mu_y = _filter_valid(x, g), _filter_valid(y, g)
    var_x = _filter_valid(x * x, g) - mu_x**2
    var_y = _filter_valid(y * y, g) - mu_y**2
    cov = _filter_valid(x * y, g) - mu_x * mu_y
    ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return float(ssim_map.mean())


@runtime_checkable
class FeatureExtractor(Protocol):
    """Maps uint8 images (N, H, W, 3) to float features (N, D); `name` goes into every FID report."""

    name: str

    def __call__(self, images: np.ndarray) -> np.ndarray: ...


def _to_nchw(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, H, W) in [0, 255]."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (N, H, W, 3), got {images.dtype} {images.shape}")
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()


class RandomConvFeatures:
    """A fixed-seed random conv net (deterministic); its FID is NOT comparable with Inception FID."""

    def __init__(self, dim: int = 64, seed: int = 0, size: int = 64, batch_size: int = 64):
        """Build `conv3x3/2 -> ReLU` x3 -> global mean + std pool; weights drawn from `seed` (He init)."""
        gen = torch.Generator().manual_seed(seed)
        widths = [3, 32, 64, dim // 2]
        if dim % 2:
            raise ValueError(f"dim must be even (mean and std pooling halves), got {dim}")
        self.weights = []
        for cin, cout in zip(widths[:-1], widths[1:]):
            w = torch.randn(cout, cin, 3, 3, generator=gen) * math.sqrt(2.0 / (cin * 9))
            self.weights.append((w, torch.randn(cout, generator=gen) * 0.1))
        self.size, self.batch_size = size, batch_size
        self.name = f"random-conv-d{dim}-s{seed}-r{size} (not Inception: not comparable to published FID)"

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> np.ndarray:
        """Features (N, dim): per-channel mean and std of the last activation map."""
        out = []
        for start in range(0, len(images), self.batch_size):
            x = _to_nchw(images[start:start + self.batch_size]) / 127.5 - 1.0
            x = torch.nn.functional.interpolate(x, size=(self.size, self.size), mode="bilinear",
                                                align_corners=False, antialias=True)
            for w, b in self.weights:
                x = torch.relu(torch.nn.functional.conv2d(x, w, b, stride=2, padding=1))
            out.append(torch.cat([x.mean(dim=(2, 3)), x.std(dim=(2, 3))], dim=1).double().numpy())
        return np.concatenate(out) if out else np.zeros((0, 2 * self.weights[-1][0].shape[0]))


class InceptionFeatures:
    """Inception-v3 pool features from a user-supplied TorchScript file (nothing is downloaded)."""

    def __init__(self, module: torch.jit.ScriptModule, name: str, batch_size: int = 32):
        """Wrap a loaded TorchScript module called as `module(x, return_features=True)`, x float NCHW in [0, 255]."""
        self.module, self.name, self.batch_size = module, name, batch_size

    @classmethod
    def from_file(cls, path: str | Path, batch_size: int = 32) -> "InceptionFeatures":
        """Load a TorchScript Inception (clean-fid / NVlabs `inception-2015-12-05.pt` call convention)."""
        path = Path(path)
        if not path.is_file():
            raise UserError(f"Inception weights {path}: no such file (expected a TorchScript .pt, e.g. "
                            "inception-2015-12-05.pt; it is never downloaded)")
        try:
            # TorchScript, not pickle: the full Inception-v3 graph is not re-implemented here, so a bare
            # state_dict (pytorch-fid's .pth) cannot be used; export it to TorchScript first.
            module = torch.jit.load(str(path), map_location="cpu").eval()
        except (RuntimeError, ValueError) as exc:
            raise UserError(f"Inception weights {path}: not a TorchScript file ({exc})") from exc
        return cls(module, name=f"inception-torchscript:{path.name}", batch_size=batch_size)

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> np.ndarray:
        """Features (N, D) from `module(x, return_features=True)` flattened per image."""
        out = []
        for start in range(0, len(images), self.batch_size):
            feats = self.module(_to_nchw(images[start:start + self.batch_size]), return_features=True)
            out.append(feats.reshape(feats.shape[0], -1).double().numpy())
        return np.concatenate(out)


def _sqrt_psd(m: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric PSD matrix via eigh (negative round-off eigenvalues clipped)."""
    w, v = np.linalg.eigh((m + m.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray) -> float:
    """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1 S2)^{1/2}), with Tr (S1 S2)^{1/2} = sum sqrt eig(S1^{1/2} S2 S1^{1/2})."""
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (len(mu1), len(mu1)):
        raise ValueError(f"mismatched statistics: mu {mu1.shape}/{mu2.shape}, sigma {s1.shape}/{s2.shape}")
    if not all(np.all(np.isfinite(v)) for v in (mu1, mu2, s1, s2)):
        raise ValueError("FID statistics contain NaN or inf (check the extracted features)")
    # S1 S2 is similar to the symmetric PSD A S2 A (A = S1^{1/2}), so its eigenvalues are real and >= 0 and
    # eigh is stable even for singular (rank < D) covariances. pytorch-fid instead calls scipy's sqrtm on
    # S1 S2, retries "adding eps to diagonal of cov estimates" when it is singular and drops a small
    # imaginary part; neither step is needed here.
    a = _sqrt_psd(s1)
    tr_covmean = float(np.sqrt(np.clip(np.linalg.eigvalsh(a @ s2 @ a), 0.0, None)).sum())
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)


def feature_statistics(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (D,) and unbiased covariance (D, D) of (N, D) features (pytorch-fid `np.cov(rowvar=False)`)."""
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or len(features) < 2:
        raise ValueError(f"need (N >= 2, D) features, got {features.shape}")
    return features.mean(axis=0), np.cov(features, rowvar=False)


def fid_from_features(real: np.ndarray, fake: np.ndarray) -> float:
    """FID between two feature sets (N, D) and (M, D)."""
    return frechet_distance(*feature_statistics(real), *feature_statistics(fake))


def fid(real: np.ndarray, fake: np.ndarray, extractor: FeatureExtractor) -> tuple[float, str]:
    """FID of uint8 image sets (N, H, W, 3) under `extractor`; returns (value, extractor name).

    FID is biased and unstable below about 1000 images (Kevin-thu/Epona#16): report the counts with it.
    """
    if len(real) < 2 or len(fake) < 2:
        raise ValueError(f"FID needs at least 2 images per set, got {len(real)} and {len(fake)}")
    return fid_from_features(extractor(real), extractor(fake)), extractor.name
