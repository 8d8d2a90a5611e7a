"""Image tokenizer: a VQGAN in the taming-transformers layout, so Meta's Chameleon `vqgan.ckpt` loads by name.

encoder -> quant_conv -> nearest codebook entry (L2) = codes; codes -> codebook -> post_quant_conv -> decoder.
Parameter names follow taming's `VQModel` (`encoder.*`, `decoder.*`, `quant_conv`, `quantize.embedding`,
`post_quant_conv`; reference/doe1_lumina.md §4): GroupNorm(32, eps 1e-6), swish, pad(0,1,0,1) + stride-2 conv
downsampling, nearest x2 + conv upsampling, single-head 1x1-conv attention. The encoder matches HF
`ChameleonVQVAE` op for op, so codes agree exactly with transformers for the same weights.
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
import yaml
from safetensors.torch import load_file, save_file
from torch import nn

from doe_ros.errors import UserError

CONFIG_FILE = "vq_config.json"
WEIGHTS_FILE = "vq.safetensors"


@dataclass(frozen=True)
class VQConfig:
    """Architecture of the VQGAN (taming `ddconfig` + `embed_dim`/`n_embed`)."""

    ch: int = 64
    ch_mult: tuple[int, ...] = (1, 1, 2, 2)
    num_res_blocks: int = 2
    z_channels: int = 64
    embed_dim: int = 64
    n_embed: int = 1024
    attn_resolutions: tuple[int, ...] = ()
    resolution: int = 128  # nominal: only decides which levels get attention; any multiple of `downsample` works
    in_channels: int = 3
    out_ch: int = 3
    double_z: bool = False
    dropout: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "ch_mult", tuple(int(m) for m in self.ch_mult))
        object.__setattr__(self, "attn_resolutions", tuple(int(r) for r in self.attn_resolutions))
        bad = [self.ch * m for m in (1,) + self.ch_mult if (self.ch * m) % 32]
        if bad:
            raise ValueError(f"VQConfig: GroupNorm(32) needs channel counts divisible by 32, got {bad}")

    @property
    def downsample(self) -> int:
        """Pixels per code along each axis."""
        return 2 ** (len(self.ch_mult) - 1)

    @classmethod
    def chameleon(cls) -> VQConfig:
        """Meta's Chameleon / Lumina-mGPT tokenizer: /16, 8192 codes of dim 256."""
        return cls(ch=128, ch_mult=(1, 1, 2, 2, 4), num_res_blocks=2, z_channels=256, embed_dim=256,
                   n_embed=8192, attn_resolutions=(), resolution=512)

    @classmethod
    def builtin(cls) -> VQConfig:
        """The built-in model's tokenizer: /8, so a 128x72 frame is a 16x9 code grid; 1024 codes of dim 64.

        32 base channels and one residual block per level (1.2M parameters): the flat-shaded built-in frames
        need no more; it trains at ~20 images/s on 2 CPU cores and encodes a frame in a few ms.
        """
        return cls(ch=32, num_res_blocks=1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        d = asdict(self)
        d["ch_mult"], d["attn_resolutions"] = list(self.ch_mult), list(self.attn_resolutions)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VQConfig:
        """Inverse of `to_dict`; unknown keys are an error so a typo is not silently ignored."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise UserError(f"VQ config: unknown keys {sorted(unknown)}; expected a subset of {sorted(names)}")
        return cls(**d)


# ------------------------------------------------------------------------------------------ building blocks
def Normalize(channels: int) -> nn.GroupNorm:
    """The VQGAN's only norm."""
    return nn.GroupNorm(num_groups=32, num_channels=channels, eps=1e-6, affine=True)


def swish(x: torch.Tensor) -> torch.Tensor:
    """x * sigmoid(x), written out like taming so numerics match its checkpoints."""
    return x * torch.sigmoid(x)


class ResnetBlock(nn.Module):
    """norm-swish-conv twice, plus a 1x1 `nin_shortcut` when the width changes."""

    def __init__(self, in_ch: int, out_ch: int, dropout: float):
        super().__init__()
        self.norm1 = Normalize(in_ch)
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, 1, 1)
        self.norm2 = Normalize(out_ch)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, 1, 1)
        self.nin_shortcut = nn.Conv2d(in_ch, out_ch, 1) if in_ch != out_ch else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(swish(self.norm1(x)))
        h = self.conv2(self.dropout(swish(self.norm2(h))))
        return (x if self.nin_shortcut is None else self.nin_shortcut(x)) + h


class AttnBlock(nn.Module):
    """Single-head self-attention over all pixels with 1x1-conv q, k, v and proj_out."""

    def __init__(self, ch: int):
        super().__init__()
        self.norm = Normalize(ch)
        self.q = nn.Conv2d(ch, ch, 1)
        self.k = nn.Conv2d(ch, ch, 1)
        self.v = nn.Conv2d(ch, ch, 1)
        self.proj_out = nn.Conv2d(ch, ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm(x)
        q, k, v = self.q(h), self.k(h), self.v(h)
        b, c, hh, ww = q.shape
        # bmm + softmax in taming's order (not SDPA) so codes agree bit for bit with the reference encoders
        w = torch.bmm(q.reshape(b, c, hh * ww).permute(0, 2, 1), k.reshape(b, c, hh * ww)) * (int(c) ** -0.5)
        w = F.softmax(w, dim=2)
        out = torch.bmm(v.reshape(b, c, hh * ww), w.permute(0, 2, 1)).reshape(b, c, hh, ww)
        return x + self.proj_out(out)


class Downsample(nn.Module):
    """Stride-2 3x3 conv after padding right/bottom by one (taming's asymmetric padding)."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, 2, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.pad(x, (0, 1, 0, 1), mode="constant", value=0))


class Upsample(nn.Module):
    """Nearest-neighbour x2, then a 3x3 conv."""

    def __init__(self, ch: int):
        super().__init__()
        self.conv = nn.Conv2d(ch, ch, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class Level(nn.Module):
    """One resolution level: res blocks, optional attention after each, optional resampling."""

    def __init__(self, blocks: list[nn.Module], attn: list[nn.Module]):
        super().__init__()
        self.block = nn.ModuleList(blocks)
        self.attn = nn.ModuleList(attn)

    def run(self, h: torch.Tensor) -> torch.Tensor:
        """Blocks (each followed by its attention when the level has attention)."""
        for i, blk in enumerate(self.block):
            h = blk(h)
            if len(self.attn):
                h = self.attn[i](h)
        return h


class Mid(nn.Module):
    """block_1, attn_1, block_2 at the lowest resolution."""

    def __init__(self, ch: int, dropout: float):
        super().__init__()
        self.block_1 = ResnetBlock(ch, ch, dropout)
        self.attn_1 = AttnBlock(ch)
        self.block_2 = ResnetBlock(ch, ch, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block_2(self.attn_1(self.block_1(x)))


class Encoder(nn.Module):
    """Image [-1, 1] (B, 3, H, W) -> latent (B, z_channels, H/ds, W/ds)."""

    def __init__(self, cfg: VQConfig):
        super().__init__()
        self.conv_in = nn.Conv2d(cfg.in_channels, cfg.ch, 3, 1, 1)
        mults = (1,) + cfg.ch_mult
        res = cfg.resolution
        self.down = nn.ModuleList()
        for lvl, m in enumerate(cfg.ch_mult):
            c_in, c_out = cfg.ch * mults[lvl], cfg.ch * m
            blocks = [ResnetBlock(c_in if j == 0 else c_out, c_out, cfg.dropout) for j in range(cfg.num_res_blocks)]
            attn = [AttnBlock(c_out) for _ in blocks] if res in cfg.attn_resolutions else []
            level = Level(blocks, attn)
            if lvl != len(cfg.ch_mult) - 1:
                level.downsample = Downsample(c_out)
                res //= 2
            self.down.append(level)
        c = cfg.ch * cfg.ch_mult[-1]
        self.mid = Mid(c, cfg.dropout)
        self.norm_out = Normalize(c)
        self.conv_out = nn.Conv2d(c, 2 * cfg.z_channels if cfg.double_z else cfg.z_channels, 3, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)
        for level in self.down:
            h = level.run(h)
            if hasattr(level, "downsample"):
                h = level.downsample(h)
        return self.conv_out(swish(self.norm_out(self.mid(h))))


class Decoder(nn.Module):
    """Latent (B, z_channels, h, w) -> image (B, 3, h*ds, w*ds), unclamped."""

    def __init__(self, cfg: VQConfig):
        super().__init__()
        n = len(cfg.ch_mult)
        c = cfg.ch * cfg.ch_mult[-1]
        res = cfg.resolution // 2 ** (n - 1)
        self.conv_in = nn.Conv2d(cfg.z_channels, c, 3, 1, 1)
        self.mid = Mid(c, cfg.dropout)
        levels: list[Level] = []
        for lvl in reversed(range(n)):
            c_out = cfg.ch * cfg.ch_mult[lvl]
            blocks = [ResnetBlock(c if j == 0 else c_out, c_out, cfg.dropout) for j in range(cfg.num_res_blocks + 1)]
            attn = [AttnBlock(c_out) for _ in blocks] if res in cfg.attn_resolutions else []
            level = Level(blocks, attn)
            c = c_out
            if lvl != 0:
                level.upsample = Upsample(c_out)
                res *= 2
            levels.insert(0, level)  # stored by resolution level like taming: up.{n-1} runs first
        self.up = nn.ModuleList(levels)
        self.norm_out = Normalize(c)
        self.conv_out = nn.Conv2d(c, cfg.out_ch, 3, 1, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(z))
        for level in reversed(self.up):
            h = level.run(h)
            if hasattr(level, "upsample"):
                h = level.upsample(h)
        return self.conv_out(swish(self.norm_out(h)))


class VectorQuantizer(nn.Module):
    """Nearest-codebook-entry quantizer; `embedding` is the codebook (the trainer may EMA/restart it)."""

    def __init__(self, n_embed: int, embed_dim: int):
        super().__init__()
        self.embedding = nn.Embedding(n_embed, embed_dim)
        nn.init.uniform_(self.embedding.weight, -1.0 / n_embed, 1.0 / n_embed)

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> codes (B, h, w) by L2 argmin over the codebook."""
        flat = z.permute(0, 2, 3, 1).reshape(-1, z.shape[1]).float()
        e = self.embedding.weight.float()
        # |z - e|^2 = |z|^2 + |e|^2 - 2 z.e, the expansion Meta and HF use (so ties break the same way);
        # fp32 so bf16 models still pick the true nearest entry
        d = flat.pow(2).sum(1, keepdim=True) + e.pow(2).sum(1) - 2 * torch.einsum("bd,dn->bn", flat, e.t())
        return d.argmin(dim=1).reshape(z.shape[0], z.shape[2], z.shape[3])

    def lookup(self, codes: torch.Tensor) -> torch.Tensor:
        """codes (B, h, w) -> codebook vectors (B, C, h, w)."""
        return self.embedding(codes).permute(0, 3, 1, 2).contiguous()

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(straight-through quantized z, codebook loss, commitment loss, codes)."""
        codes = self.nearest(z)
        zq = self.lookup(codes).to(z.dtype)
        codebook_loss = F.mse_loss(zq, z.detach())  # pulls the codebook towards the encoder
        commit_loss = F.mse_loss(z, zq.detach())    # keeps the encoder near its codes (scaled by beta outside)
        return z + (zq - z).detach(), codebook_loss, commit_loss, codes


# ------------------------------------------------------------------------------------------ the model
class VQGAN(nn.Module):
    """The image tokenizer: `encode(uint8 images) -> codes`, `decode(codes) -> uint8 images`."""

    def __init__(self, cfg: VQConfig = VQConfig()):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.quant_conv = nn.Conv2d(cfg.z_channels * (2 if cfg.double_z else 1), cfg.embed_dim, 1)
        self.quantize = VectorQuantizer(cfg.n_embed, cfg.embed_dim)
        self.post_quant_conv = nn.Conv2d(cfg.embed_dim, cfg.z_channels, 1)

    @property
    def downsample(self) -> int:
        """Pixels per code along each axis."""
        return self.cfg.downsample

    def code_grid(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) of the code grid of a height x width image."""
        return height // self.downsample, width // self.downsample

    # -------------------------------------------------------------- training path
    def encode_latent(self, x: torch.Tensor) -> torch.Tensor:
        """Pixels [-1, 1] (B, 3, H, W) -> pre-quantization latent (B, embed_dim, h, w)."""
        return self.quant_conv(self.encoder(x))

    def decode_latent(self, zq: torch.Tensor) -> torch.Tensor:
        """Quantized latent (B, embed_dim, h, w) -> pixels, about [-1, 1], unclamped."""
        return self.decoder(self.post_quant_conv(zq))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Pixels [-1, 1] -> (reconstruction, codebook loss, commitment loss, codes (B, h, w))."""
        zq, codebook_loss, commit_loss, codes = self.quantize(self.encode_latent(x))
        return self.decode_latent(zq), codebook_loss, commit_loss, codes

    # -------------------------------------------------------------- inference path
    def _pixels(self, images: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, bool]:
        """uint8 (H, W, 3) or (B, H, W, 3) -> float [-1, 1] (B, 3, H, W) on the model; also 'was batched'."""
        if isinstance(images, np.ndarray):
            if images.dtype != np.uint8:
                raise ValueError(f"VQGAN.encode: expected dtype uint8, got {images.dtype}")
            images = torch.from_numpy(np.ascontiguousarray(images))
        elif not isinstance(images, torch.Tensor):
            raise ValueError(f"VQGAN.encode: expected a uint8 numpy array or tensor, got {type(images).__name__}")
        if images.dtype != torch.uint8:
            raise ValueError(f"VQGAN.encode: expected dtype uint8, got {images.dtype}")
        batched = images.ndim == 4
        if images.ndim not in (3, 4) or images.shape[-1] != self.cfg.in_channels:
            raise ValueError(f"VQGAN.encode: expected shape (H, W, {self.cfg.in_channels}) or "
                             f"(B, H, W, {self.cfg.in_channels}), got {tuple(images.shape)}")
        h, w = images.shape[-3], images.shape[-2]
        ds = self.downsample
        if h % ds or w % ds or h == 0 or w == 0:
            raise ValueError(f"VQGAN.encode: expected height and width divisible by {ds}, got {h}x{w} "
                             f"(fit the frame first, doe_ros.model.image.fit_image)")
        p = self.quant_conv.weight
        x = images.to(p.device).reshape(-1, h, w, images.shape[-1]).permute(0, 3, 1, 2)
        return x.to(p.dtype) / 127.5 - 1.0, batched

    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 RGB (H, W, 3) or (B, H, W, 3) -> codes LongTensor (h, w) or (B, h, w), on the model's device."""
        x, batched = self._pixels(images)
        codes = self.quantize.nearest(self.encode_latent(x))
        return codes if batched else codes[0]

    @torch.no_grad()
    def decode(self, codes: torch.Tensor | np.ndarray) -> np.ndarray:
        """codes (h, w) or (B, h, w) -> uint8 RGB numpy (H, W, 3) or (B, H, W, 3)."""
        codes = torch.as_tensor(codes)
        if codes.ndim not in (2, 3) or codes.dtype.is_floating_point:
            raise ValueError(f"VQGAN.decode: expected integer codes of shape (h, w) or (B, h, w), "
                             f"got {codes.dtype} {tuple(codes.shape)}")
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.cfg.n_embed):
            raise ValueError(f"VQGAN.decode: codes must lie in [0, {self.cfg.n_embed}), "
                             f"got [{int(codes.min())}, {int(codes.max())}]")
        batched = codes.ndim == 3
        codes = codes.reshape(-1, *codes.shape[-2:]).to(self.quant_conv.weight.device, torch.long)
        zq = self.quantize.lookup(codes).to(self.quant_conv.weight.dtype)
        x = self.decode_latent(zq).float().clamp(-1.0, 1.0)
        img = ((x + 1.0) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
        return img if batched else img[0]

    # -------------------------------------------------------------- weights
    def load_weights(self, state_dict: dict[str, torch.Tensor], source: str) -> None:
        """Strict by-name load; one UserError naming every missing/unexpected key and shape mismatch."""
        own = self.state_dict()
        missing = sorted(set(own) - set(state_dict))
        unexpected = sorted(set(state_dict) - set(own))
        shapes = [f"{k}: checkpoint {tuple(state_dict[k].shape)}, model {tuple(own[k].shape)}"
                  for k in sorted(set(own) & set(state_dict)) if tuple(state_dict[k].shape) != tuple(own[k].shape)]
        problems = []
        if missing:
            problems.append(f"missing keys {_some(missing)}")
        if unexpected:
            problems.append(f"unexpected keys {_some(unexpected)}")
        if shapes:
            problems.append(f"shape mismatches {_some(shapes)}")
        if problems:
            raise UserError(f"VQGAN weights {source} do not fit the config: " + "; ".join(problems))
        self.load_state_dict(state_dict, strict=True)

    @classmethod
    def from_chameleon(cls, ckpt_path: str | Path, yaml_path: str | Path, device: str | torch.device = "cpu",
                       dtype: torch.dtype | None = None) -> VQGAN:
        """Meta's `vqgan.ckpt` + `vqgan.yaml` (Chameleon / Lumina-mGPT / Doe-1 tokenizer)."""
        cfg = read_chameleon_yaml(yaml_path)
        sd = load_weights_only(ckpt_path)
        # A taming training checkpoint may carry the loss module (discriminator, LPIPS): not part of the tokenizer.
        sd = {k: v for k, v in sd.items() if not k.startswith("loss.")}
        model = cls(cfg)
        model.load_weights(sd, str(ckpt_path))
        return model.to(device=device, dtype=dtype).eval()

    def save_pretrained(self, folder: str | Path) -> None:
        """Write `vq_config.json` and `vq.safetensors` into `folder`."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / CONFIG_FILE).write_text(json.dumps(self.cfg.to_dict(), indent=2), encoding="utf-8")
        save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()},
                  str(folder / WEIGHTS_FILE))

    @classmethod
    def from_pretrained(cls, folder: str | Path, device: str | torch.device = "cpu",
                        dtype: torch.dtype | None = None) -> VQGAN:
        """Inverse of `save_pretrained`."""
        folder = Path(folder)
        try:
            cfg = VQConfig.from_dict(json.loads((folder / CONFIG_FILE).read_text(encoding="utf-8")))
            sd = load_file(str(folder / WEIGHTS_FILE))
        except FileNotFoundError as e:
            raise UserError(f"VQGAN folder {folder}: missing {Path(e.filename).name}") from None
        except (json.JSONDecodeError, TypeError, OSError) as e:
            raise UserError(f"VQGAN folder {folder}: unreadable ({e})") from None
        except Exception as e:  # safetensors raises its own SafetensorError on a corrupt file
            raise UserError(f"VQGAN folder {folder}: {WEIGHTS_FILE} unreadable ({e})") from None
        model = cls(cfg)
        model.load_weights(sd, str(folder / WEIGHTS_FILE))
        return model.to(device=device, dtype=dtype).eval()


def _some(items: list[str], n: int = 8) -> str:
    """The first `n` items, and how many more."""
    more = f" (+{len(items) - n} more)" if len(items) > n else ""
    return ", ".join(items[:n]) + more


def read_chameleon_yaml(path: str | Path) -> VQConfig:
    """VQConfig from Meta's `vqgan.yaml` (`model.params.{embed_dim, n_embed, ddconfig}`; lossconfig ignored)."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
        params = doc["model"]["params"]
        dd = params["ddconfig"]
        kw = {f.name: dd[f.name] for f in fields(VQConfig) if f.name in dd}
        kw.update(embed_dim=int(params["embed_dim"]), n_embed=int(params["n_embed"]))
        kw["attn_resolutions"] = tuple(dd.get("attn_resolutions") or ())
        required = ("ch", "ch_mult", "num_res_blocks", "z_channels", "resolution")
        absent = [k for k in required if k not in dd]
        if absent:
            raise KeyError(f"ddconfig.{absent[0]}")
        return VQConfig(**kw)
    except FileNotFoundError:
        raise UserError(f"VQGAN config {path}: file not found") from None
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise UserError(f"VQGAN config {path}: expected taming's model.params.{{embed_dim, n_embed, ddconfig}} "
                        f"({type(e).__name__}: {e})") from None


def load_weights_only(path: str | Path) -> dict[str, torch.Tensor]:
    """State dict of a torch checkpoint, never unpickling code: `torch.load(weights_only=True)` or a UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"VQGAN checkpoint {path}: file not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError for both refused globals and corrupt files
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if found:
            raise UserError(f"VQGAN checkpoint {path}: refused, it is not loadable with "
                            f"torch.load(weights_only=True): it pickles {found.group(1)}, and unpickling objects "
                            f"other than tensors and plain containers could run code. Re-save its state_dict "
                            f"(tensors only) from a trusted environment.") from None
        raise UserError(f"VQGAN checkpoint {path}: not a readable torch checkpoint "
                        f"({type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''})") from None
    sd = obj.get("state_dict", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise UserError(f"VQGAN checkpoint {path}: expected a dict of tensors under 'state_dict'")
    return sd
