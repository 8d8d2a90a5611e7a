"""Checkpoint folders: our own format and HF Chameleon / Lumina-mGPT / Doe-1 `save_pretrained` folders.

Our folder: `config.json` (a dict of sections: `transformer` plus whatever other components register),
`model.safetensors` (or shards `model-0000k-of-0000n.safetensors` + `model.safetensors.index.json`) and any
extra files (tokenizers). An HF folder has `config.json` with `model_type: chameleon` and the same weight
files. Nothing is ever unpickled: a `pytorch_model.bin` is read only with `torch.load(weights_only=True)`.
Weights stream one tensor at a time (the model is built on the meta device first), so loading a 7B
checkpoint needs the model's memory once, not twice.
"""

from __future__ import annotations

import json
import pickle
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from doe_ros.errors import UserError
from doe_ros.model.transformer import DoeTransformer, TransformerConfig

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
PICKLE_FILES = ("pytorch_model.bin", "model.pt", "model.pth")  # read with weights_only=True, never unpickled
TRANSFORMER_SECTION = "transformer"
TRANSFORMER_PREFIXES = ("model.", "lm_head.")  # keys outside belong to other components of the folder
HF_IGNORED_PREFIXES = ("model.vqmodel.",)  # HF keeps the VQ encoder inside; Doe/Lumina drop it
HF_IGNORED_SUFFIXES = ("rotary_emb.inv_freq",)  # a non-persistent buffer some old exports contain
QK_NORM_KEY = "model.layers.0.self_attn.q_norm.weight"


def load_config(path: str | Path) -> dict:
    """The folder's config.json as a dict (UserError naming the file if missing or not JSON)."""
    file = Path(path) / CONFIG_FILE
    if not Path(path).is_dir():
        raise UserError(f"checkpoint folder {path} does not exist or is not a folder")
    if not file.is_file():
        raise UserError(f"checkpoint {path}: missing {file}")
    try:
        cfg = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"checkpoint {file}: not valid JSON ({e})") from None
    if not isinstance(cfg, dict):
        raise UserError(f"checkpoint {file}: expected a JSON object, got {type(cfg).__name__}")
    return cfg


def is_hf_chameleon(config: Mapping) -> bool:
    """True for a transformers/Lumina/Doe Chameleon config.json (the Lumina subclass keeps the model_type)."""
    return str(config.get("model_type", "")) == "chameleon"


class WeightFiles:
    """The tensors of a checkpoint folder by key, readable one at a time without loading the rest."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self._pickled: dict[str, torch.Tensor] | None = None
        self.files: dict[str, Path] = self._find()

    def _find(self) -> dict[str, Path]:
        """Key -> file, from the shard index, the single safetensors file or a weights-only .bin."""
        index = self.folder / INDEX_FILE
        if index.is_file():
            try:
                weight_map = json.loads(index.read_text())["weight_map"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise UserError(f"checkpoint {index}: not a safetensors index with a 'weight_map' ({e})") from None
            files = {key: self.folder / name for key, name in weight_map.items()}
            for file in sorted(set(files.values())):
                if not file.is_file():
                    raise UserError(f"checkpoint {self.folder}: shard {file.name} listed in {INDEX_FILE} is missing")
            return files
        single = self.folder / WEIGHTS_FILE
        if single.is_file():
            with safe_open(single, framework="pt") as f:
                return {key: single for key in f.keys()}
        for name in PICKLE_FILES:
            if (self.folder / name).is_file():
                self._pickled = read_weights_only(self.folder / name)
                return {key: self.folder / name for key in self._pickled}
        raise UserError(
            f"checkpoint {self.folder}: missing weights, expected {WEIGHTS_FILE}, {INDEX_FILE} or {PICKLE_FILES[0]}"
        )

    def shape(self, key: str) -> tuple[int, ...]:
        """A tensor's shape, read from the file header only."""
        if self._pickled is not None:
            return tuple(self._pickled[key].shape)
        with safe_open(self.files[key], framework="pt") as f:
            return tuple(f.get_slice(key).get_shape())

    def iter_tensors(self, keys: set[str]) -> Iterator[tuple[str, torch.Tensor]]:
        """Yield (key, tensor) for `keys`, one shard open at a time, one tensor in memory at a time."""
        if self._pickled is not None:
            for key in sorted(keys):
                yield key, self._pickled.pop(key)
            return
        by_file: dict[Path, list[str]] = {}
        for key in sorted(keys):
            by_file.setdefault(self.files[key], []).append(key)
        for file, file_keys in sorted(by_file.items()):
            with safe_open(file, framework="pt") as f:
                for key in file_keys:
                    yield key, f.get_tensor(key)


def read_weights_only(file: Path) -> dict[str, torch.Tensor]:
    """A plain tensor dict from a torch pickle, refusing anything that needs arbitrary unpickling."""
    try:
        obj = torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0]
        raise UserError(
            f"checkpoint {file}: refusing to unpickle; it holds objects other than tensors, which only a "
            f"full (unsafe) unpickle could load ({first}). Convert it to {WEIGHTS_FILE}."
        ) from None
    except (RuntimeError, EOFError, OSError) as e:
        raise UserError(f"checkpoint {file}: not a readable torch file ({e})") from None
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise UserError(f"checkpoint {file}: expected a dict of tensors (a state dict)")
    return obj


def save_folder(
    path: str | Path,
    config: Mapping,
    state_dict: Mapping[str, torch.Tensor],
    extra_files: Mapping[str, bytes | str | Path] | None = None,
    max_shard_bytes: int | None = None,
) -> Path:
    """Write config.json, the weights (one file, or HF-style shards + index past `max_shard_bytes`) and extras.

    An `extra_files` value is the file's bytes, its text, or a Path to copy.
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CONFIG_FILE).write_text(json.dumps(dict(config), indent=2, sort_keys=True) + "\n")
    # safetensors refuses views sharing storage; detach + contiguous copies only where needed
    tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    shards = _split_shards(tensors, max_shard_bytes)
    for stale in [folder / WEIGHTS_FILE, folder / INDEX_FILE, *folder.glob("model-*-of-*.safetensors")]:
        stale.unlink(missing_ok=True)
    if len(shards) == 1:
        save_file(tensors, folder / WEIGHTS_FILE, metadata={"format": "pt"})
    else:
        weight_map = {}
        for i, shard in enumerate(shards, start=1):
            name = f"model-{i:05d}-of-{len(shards):05d}.safetensors"
            save_file(shard, folder / name, metadata={"format": "pt"})
            weight_map.update({key: name for key in shard})
        total = sum(t.numel() * t.element_size() for t in tensors.values())
        index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
        (folder / INDEX_FILE).write_text(json.dumps(index, indent=2) + "\n")
    for name, content in (extra_files or {}).items():
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, Path):
            shutil.copyfile(content, target)
        elif isinstance(content, bytes):
            target.write_bytes(content)
        else:
            target.write_text(content)
    return folder


def _split_shards(tensors: dict[str, torch.Tensor], max_bytes: int | None) -> list[dict[str, torch.Tensor]]:
    """Greedy split in key order into shards of at most max_bytes (a bigger single tensor gets its own)."""
    if max_bytes is None:
        return [tensors]
    shards: list[dict[str, torch.Tensor]] = [{}]
    size = 0
    for key, t in tensors.items():
        n = t.numel() * t.element_size()
        if shards[-1] and size + n > max_bytes:
            shards.append({})
            size = 0
        shards[-1][key] = t
        size += n
    return shards


def save_transformer(
    path: str | Path,
    model: DoeTransformer,
    config: Mapping | None = None,
    extra_state: Mapping[str, torch.Tensor] | None = None,
    extra_files: Mapping[str, bytes | str | Path] | None = None,
    dtype: torch.dtype | None = None,
) -> Path:
    """Save a model in our format: `config` sections + `transformer`, its weights + `extra_state` (other prefixes).

    `dtype` converts the transformer's floating-point weights on the way out (None: as they are).
    """
    cfg = {**(config or {}), TRANSFORMER_SECTION: model.config.to_dict()}
    state = {k: v.to(dtype) if dtype is not None and v.is_floating_point() else v
             for k, v in model.state_dict().items()}
    for key in extra_state or {}:
        if key.startswith(TRANSFORMER_PREFIXES):
            raise ValueError(f"extra_state key {key!r} collides with the transformer's {TRANSFORMER_PREFIXES}")
    state.update(extra_state or {})
    return save_folder(path, cfg, state, extra_files)


def load_tensors(
    path: str | Path, prefix: str, device: torch.device | str = "cpu", dtype: torch.dtype | None = None
) -> dict[str, torch.Tensor]:
    """All tensors under `prefix` (stripped) from a folder's weights: how other components read their part."""
    weights = WeightFiles(path)
    keys = {k for k in weights.files if k.startswith(prefix)}
    return {
        key[len(prefix) :]: t.to(device=device, dtype=dtype if t.is_floating_point() else None)
        for key, t in weights.iter_tensors(keys)
    }


def _is_ours(path: str | Path, cfg: Mapping) -> bool:
    """True for our format, False for an HF Chameleon folder, UserError for anything else."""
    if TRANSFORMER_SECTION in cfg:
        return True
    if is_hf_chameleon(cfg):
        return False
    raise UserError(
        f"checkpoint {Path(path) / CONFIG_FILE}: neither a '{TRANSFORMER_SECTION}' section nor "
        f"model_type 'chameleon' (got model_type {cfg.get('model_type')!r})"
    )


def transformer_config(
    path: str | Path, cfg: Mapping | None = None, weights: WeightFiles | None = None
) -> TransformerConfig:
    """The TransformerConfig of our folder or of an HF Chameleon folder (qk-norm shape from the tensors)."""
    cfg = load_config(path) if cfg is None else cfg
    if _is_ours(path, cfg):
        return TransformerConfig.from_dict(cfg[TRANSFORMER_SECTION])
    weights = weights or WeightFiles(path)
    heads = cfg.get("num_attention_heads")
    if QK_NORM_KEY not in weights.files:
        raise UserError(f"checkpoint {path}: missing key {QK_NORM_KEY}")
    rows = weights.shape(QK_NORM_KEY)[0]
    if rows == 1:
        shape = "single"  # Lumina-mGPT / Doe-1: [model_parallel_size=1, head_dim]
    elif rows == heads:
        shape = "heads"  # transformers' conversion: [heads, head_dim]
    else:
        raise UserError(
            f"checkpoint {path}: {QK_NORM_KEY} has {rows} rows; "
            f"expected 1 (Lumina/Doe) or {heads} (num_attention_heads)"
        )
    return TransformerConfig.from_hf_config(cfg, qk_norm_shape=shape)


def load_transformer(
    path: str | Path,
    device: torch.device | str = "cpu",
    dtype: torch.dtype | None = None,
    decode_layout: bool = True,
) -> tuple[DoeTransformer, TransformerConfig]:
    """Load our folder or an HF Chameleon/Lumina/Doe folder into an eval-mode DoeTransformer.

    dtype None keeps the checkpoint's float dtype on accelerators and uses fp32 on CPU. `decode_layout`
    stores linear weights input-major for fast one-token steps (see DoeTransformer.set_decode_layout);
    pass False when loading to train.
    """
    folder = Path(path)
    cfg = load_config(folder)
    hf = not _is_ours(folder, cfg)
    weights = WeightFiles(folder)
    config = transformer_config(folder, cfg, weights)
    with torch.device("meta"):
        model = DoeTransformer(config)
    expected = dict(model.named_parameters())
    present = {k for k in weights.files if k.startswith(TRANSFORMER_PREFIXES)}
    if hf:
        present = {k for k in present if not k.startswith(HF_IGNORED_PREFIXES) and not k.endswith(HF_IGNORED_SUFFIXES)}
    tied = hf and "lm_head.weight" not in present and bool(cfg.get("tie_word_embeddings"))
    missing = sorted(set(expected) - present - ({"lm_head.weight"} if tied else set()))
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise UserError(f"checkpoint {folder}: missing key {missing[0]}{more}")
    unexpected = sorted(present - set(expected))
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise UserError(f"checkpoint {folder}: unexpected key {unexpected[0]}{more} for this transformer config")
    device = torch.device(device)
    for key, tensor in weights.iter_tensors(present):
        want = tuple(expected[key].shape)
        if tuple(tensor.shape) != want:
            raise UserError(
                f"checkpoint {folder}: {key} has shape {tuple(tensor.shape)}, the config expects {want}"
            )
        target = dtype or (torch.float32 if device.type == "cpu" else tensor.dtype)
        _assign(model, key, tensor.to(device=device, dtype=target))
    if tied:
        model.lm_head.weight = model.model.embed_tokens.weight
    if decode_layout:
        model.set_decode_layout()
    return model.eval(), config


def _assign(model: nn.Module, key: str, tensor: torch.Tensor) -> None:
    """Replace a meta parameter by the loaded tensor (no second copy of the weights is ever made)."""
    module_name, _, attr = key.rpartition(".")
    module = model.get_submodule(module_name)
    setattr(module, attr, nn.Parameter(tensor, requires_grad=getattr(module, attr).requires_grad))
