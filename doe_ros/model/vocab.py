"""Every token id range of the world model in one place: specials, image codes, text, number/action bins, masks.

Two layouts (DESIGN.md "vocab.py"):

- `chameleon_layout()` — the 65536-id Chameleon / Lumina-mGPT / Doe-1 vocabulary
  (reference/doe1_lumina.md, "Implications" 4 and 6). Reserved text tokens `<reservedNNNNN>` have id NNNNN + 4.
- `compact_layout()` — a small contiguous vocabulary for the built-in model.

A layout is plain data (frozen dataclass, `to_dict/from_dict`) saved with every checkpoint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from doe_ros.errors import UserError

# Chameleon ids hard-wired by Lumina/Doe (reference/doe1_lumina.md §1.4, §1.5, §3; verified against
# text_tokenizer.json when one is given).
CHAMELEON_SIZE = 65536
CHAMELEON_NAMES = {  # attribute -> token name in Chameleon's text_tokenizer.json
    "bos": "<s>",
    "pad": "<pad>",
    "eos": "</s>",
    "eoi": "<eoss>",
    "boi": "<racm3:break>",
    "sep": "<reserved08706>",
    "img_newline": "<reserved08799>",
}
CHAMELEON_IDS = {"bos": 0, "pad": 1, "eos": 2, "eoi": 8196, "boi": 8197, "sep": 8710, "img_newline": 8803}
CHAMELEON_N_CODES = 8192
CHAMELEON_FIRST_CODE_ID = 4
CHAMELEON_SIZE_TOKEN_BASE = 8804  # `<reserved08800+n>` = 8804 + n grids (Lumina item processor)
CHAMELEON_SIZE_TOKEN_COUNT = 96   # up to 95 grids per side, far beyond Lumina's largest crops; ends below 8900
CHAMELEON_XY_START, CHAMELEON_XY_COUNT = 10504, 4000    # `<reserved10500..14499>`: (N - 10500)/50 - 20
CHAMELEON_YAW_START, CHAMELEON_YAW_COUNT = 15004, 340   # `<reserved15000..15339>`: (N - 15000)/100 - 1.7
CHAMELEON_MASK_BASE, CHAMELEON_MASK_COUNT = 14700, 5    # `<reserved14696+i>` for future step i
CHAMELEON_BOA = 10004  # `<reserved10000>`: the commented `input_tensor==10004` hint in Doe's released model
# EOA is not recoverable from the release (decode skips it); `<reserved10001>` sits next to BOA, outside every
# other range (sizes end below 8900, x/y bins start at 10504), so it can never be confused with a bin.
CHAMELEON_EOA = 10005
# Without a tokenizer file the BPE range is a best guess: the reserved block is taken to end at
# `<reserved16383>` (id 16387; `<reserved16300>` is known to exist). With a file it is derived from names.
CHAMELEON_TEXT_START_GUESS = 16388

IMAGE_NAME_PREFIX = "IMGIMG"
_IMG_LETTERS = {chr(ord("A") + i): str(i) for i in range(10)}


def reserved_name(token_id: int) -> str:
    """Chameleon's name for a reserved id: `<reservedNNNNN>` with NNNNN = id - 4."""
    return f"<reserved{token_id - 4:05d}>"


def image_name_to_code(name: str) -> int:
    """Codebook index of a Chameleon `IMGIMG...` token name (letters A..J are digits, last char a marker)."""
    body = name[len(IMAGE_NAME_PREFIX):-1]
    return int("".join(_IMG_LETTERS.get(c, c) for c in body))


def code_to_image_name(code: int) -> str:
    """Inverse of `image_name_to_code` (Chameleon-style name, used to write test vocabularies)."""
    return IMAGE_NAME_PREFIX + "".join(chr(ord("A") + int(d)) for d in str(code)) + "Z"


@dataclass(frozen=True)
class VocabLayout:
    """Where every kind of token lives in the model's vocabulary (ids are rows of embed_tokens / lm_head)."""

    name: str = "compact"
    size: int = 0
    bos: int = 0
    pad: int = 1
    eos: int = 2
    sep: int = 3
    boi: int = 4
    eoi: int = 5
    img_newline: int = 6
    boa: int = 7
    eoa: int = 8
    size_token_base: int = 9      # size token for n grids = size_token_base + n
    size_token_count: int = 0     # n in [0, size_token_count)
    image_code_ids: tuple[int, ...] = ()  # codebook index -> token id
    text_start: int = 0
    text_count: int = 0
    xy_start: int = 0             # displacement bins, shared by x, y and numbers in text
    xy_count: int = 0
    yaw_start: int = 0
    yaw_count: int = 0
    mask_base: int = 0            # future-motion mask id for future step i = mask_base + i
    mask_count: int = 0
    _code_to_id: np.ndarray = field(init=False, repr=False, compare=False)
    _id_to_code: np.ndarray = field(init=False, repr=False, compare=False)
    _torch_cache: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_code_ids", tuple(int(i) for i in self.image_code_ids))
        c2i = np.asarray(self.image_code_ids, dtype=np.int64)
        if c2i.size and (c2i.min() < 0 or c2i.max() >= self.size):
            raise ValueError(f"image code ids must lie in [0, {self.size}), got [{c2i.min()}, {c2i.max()}]")
        i2c = np.full(self.size, -1, dtype=np.int64)
        i2c[c2i] = np.arange(c2i.size)
        if c2i.size and len(np.unique(c2i)) != c2i.size:
            raise ValueError("image code ids must be distinct")
        # Lookup tables make codes<->ids one gather each; frozen dataclass, so set them behind its back.
        object.__setattr__(self, "_code_to_id", c2i)
        object.__setattr__(self, "_id_to_code", i2c)
        object.__setattr__(self, "_torch_cache", {})

    # ----------------------------------------------------------------- image codes
    @property
    def n_image_codes(self) -> int:
        """Codebook size the layout holds ids for."""
        return len(self.image_code_ids)

    def _table(self, which: str, device: torch.device) -> torch.Tensor:
        key = (which, str(device))
        if key not in self._torch_cache:
            src = self._code_to_id if which == "c2i" else self._id_to_code
            self._torch_cache[key] = torch.from_numpy(src).to(device)
        return self._torch_cache[key]

    def codes_to_ids(self, codes: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Codebook indices -> token ids (same type, shape and device as the input)."""
        if isinstance(codes, torch.Tensor):
            if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= self.n_image_codes):
                raise ValueError(f"image codes must lie in [0, {self.n_image_codes})")
            return self._table("c2i", codes.device)[codes.long()]
        codes = np.asarray(codes)
        if codes.size and (codes.min() < 0 or codes.max() >= self.n_image_codes):
            raise ValueError(f"image codes must lie in [0, {self.n_image_codes})")
        return self._code_to_id[codes.astype(np.int64)]

    def ids_to_codes(self, ids: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Token ids -> codebook indices; every id must be an image code (see `is_image_code`)."""
        if isinstance(ids, torch.Tensor):
            codes = self._table("i2c", ids.device)[ids.long().clamp(0, self.size - 1)]
            bad = (codes < 0) | (ids < 0) | (ids >= self.size)
            if bool(bad.any()):
                raise ValueError(f"ids_to_codes got non-image ids, e.g. {int(ids[bad].flatten()[0])}")
            return codes
        ids = np.asarray(ids, dtype=np.int64)
        codes = self._id_to_code[np.clip(ids, 0, self.size - 1)]
        bad = (codes < 0) | (ids < 0) | (ids >= self.size)
        if bad.any():
            raise ValueError(f"ids_to_codes got non-image ids, e.g. {int(ids[bad].flat[0])}")
        return codes

    def is_image_code(self, ids: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """Boolean mask: which ids are image codes."""
        if isinstance(ids, torch.Tensor):
            inside = (ids >= 0) & (ids < self.size)
            return inside & (self._table("i2c", ids.device)[ids.long().clamp(0, self.size - 1)] >= 0)
        ids = np.asarray(ids, dtype=np.int64)
        inside = (ids >= 0) & (ids < self.size)
        return inside & (self._id_to_code[np.clip(ids, 0, self.size - 1)] >= 0)

    # ----------------------------------------------------------------- other ranges
    def size_token(self, n_grids: int) -> int:
        """Id of the image size token for `n_grids` (rows or columns)."""
        if not 0 <= n_grids < self.size_token_count:
            raise ValueError(f"size token for {n_grids} grids: expected 0 <= n < {self.size_token_count}")
        return self.size_token_base + n_grids

    def text_ids(self) -> range:
        """Ids reserved for BPE text tokens."""
        return range(self.text_start, self.text_start + self.text_count)

    def number_ids(self) -> range:
        """Displacement bins (x, y and numbers in text share them)."""
        return range(self.xy_start, self.xy_start + self.xy_count)

    def yaw_ids(self) -> range:
        """Yaw bins."""
        return range(self.yaw_start, self.yaw_start + self.yaw_count)

    def mask_ids(self) -> range:
        """Future-motion mask ids, one per future step."""
        return range(self.mask_base, self.mask_base + self.mask_count)

    def specials(self) -> dict[str, int]:
        """Single special ids by name."""
        return {k: getattr(self, k) for k in ("bos", "pad", "eos", "sep", "boi", "eoi", "img_newline", "boa", "eoa")}

    def ranges(self) -> dict[str, tuple[int, int]]:
        """Every id block as name -> (start, count); image codes appear as one block only when contiguous."""
        out = {k: (v, 1) for k, v in self.specials().items()}
        out["size_tokens"] = (self.size_token_base, self.size_token_count)
        c = self._code_to_id
        if c.size and np.array_equal(c, np.arange(c[0], c[0] + c.size)):
            out["image_codes"] = (int(c[0]), int(c.size))
        out["text"] = (self.text_start, self.text_count)
        out["xy"] = (self.xy_start, self.xy_count)
        out["yaw"] = (self.yaw_start, self.yaw_count)
        out["mask"] = (self.mask_base, self.mask_count)
        return out

    # ----------------------------------------------------------------- (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict; a contiguous image-code block is stored as {start, count}."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        c = self._code_to_id
        if c.size and np.array_equal(c, np.arange(c[0], c[0] + c.size)):
            d["image_code_ids"] = {"start": int(c[0]), "count": int(c.size)}
        else:
            d["image_code_ids"] = list(self.image_code_ids)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VocabLayout:
        """Inverse of `to_dict` (unknown keys are an error, so a stale config is noticed)."""
        d = dict(d)
        known = {f.name for f in fields(cls) if f.init}
        unknown = set(d) - known
        if unknown:
            raise UserError(f"vocab layout: unknown keys {sorted(unknown)}; expected a subset of {sorted(known)}")
        codes = d.get("image_code_ids", ())
        if isinstance(codes, dict):
            codes = range(codes["start"], codes["start"] + codes["count"])
        d["image_code_ids"] = tuple(codes)
        return cls(**d)


def _check_disjoint(layout: VocabLayout) -> None:
    """Raise ValueError when two id blocks of `layout` overlap or leave [0, size)."""
    owner = np.full(layout.size, -1, dtype=np.int64)
    names = []
    blocks = [(k, range(v, v + 1)) for k, v in layout.specials().items()]
    blocks += [("size_tokens", range(layout.size_token_base, layout.size_token_base + layout.size_token_count)),
               ("text", layout.text_ids()), ("xy", layout.number_ids()), ("yaw", layout.yaw_ids()),
               ("mask", layout.mask_ids())]
    for name, r in blocks:
        if len(r) and (r.start < 0 or r.stop > layout.size):
            raise ValueError(f"vocab layout {layout.name}: block {name} {r} leaves [0, {layout.size})")
        idx = np.arange(r.start, r.stop)
        hit = owner[idx] >= 0
        if hit.any():
            raise ValueError(f"vocab layout {layout.name}: {name} overlaps {names[owner[idx][hit][0]]}")
        owner[idx] = len(names)
        names.append(name)
    codes = np.asarray(layout.image_code_ids, dtype=np.int64)
    hit = owner[codes] >= 0
    if hit.any():
        raise ValueError(f"vocab layout {layout.name}: image codes overlap {names[owner[codes][hit][0]]}")


def compact_layout(n_image_codes: int, n_text: int, n_xy: int = 4000, n_yaw: int = 340, n_mask: int = 5,
                   n_size_tokens: int = 64, pad_to: int = 1) -> VocabLayout:
    """Small contiguous vocabulary: specials, size tokens, image codes, text, number/xy bins, yaw bins, masks.

    `pad_to` rounds `size` up (e.g. 64 for faster matmuls); the padded tail ids are unused.
    """
    specials = VocabLayout()  # the defaults put bos..eoa at 0..8
    pos = specials.size_token_base + n_size_tokens
    img_start, pos = pos, pos + n_image_codes
    text_start, pos = pos, pos + n_text
    xy_start, pos = pos, pos + n_xy
    yaw_start, pos = pos, pos + n_yaw
    mask_base, pos = pos, pos + n_mask
    size = -(-pos // pad_to) * pad_to
    layout = VocabLayout(
        name="compact", size=size, size_token_count=n_size_tokens,
        image_code_ids=tuple(range(img_start, img_start + n_image_codes)),
        text_start=text_start, text_count=n_text, xy_start=xy_start, xy_count=n_xy,
        yaw_start=yaw_start, yaw_count=n_yaw, mask_base=mask_base, mask_count=n_mask)
    _check_disjoint(layout)
    return layout


def read_tokenizer_vocab(tokenizer_json: str | Path) -> dict[str, int]:
    """name -> id of a `tokenizers` JSON file (model vocab plus added tokens)."""
    path = Path(tokenizer_json)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        vocab = dict(data["model"]["vocab"])
    except FileNotFoundError:
        raise UserError(f"text tokenizer {path}: file not found") from None
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise UserError(f"text tokenizer {path}: not a tokenizers JSON file with model.vocab ({e})") from None
    for tok in data.get("added_tokens") or []:
        vocab.setdefault(tok["content"], int(tok["id"]))
    return vocab


def chameleon_layout(tokenizer_json: str | Path | None = None, boa: int = CHAMELEON_BOA,
                     eoa: int = CHAMELEON_EOA) -> VocabLayout:
    """The 65536-id Chameleon/Lumina/Doe-1 layout; with `tokenizer_json`, ids are checked against the file."""
    codes: tuple[int, ...] = tuple(range(CHAMELEON_FIRST_CODE_ID, CHAMELEON_FIRST_CODE_ID + CHAMELEON_N_CODES))
    text_start, text_count = CHAMELEON_TEXT_START_GUESS, CHAMELEON_SIZE - CHAMELEON_TEXT_START_GUESS
    if tokenizer_json is not None:
        codes, text_start, text_count = _verify_chameleon_vocab(Path(tokenizer_json), boa, eoa)
    layout = VocabLayout(
        name="chameleon", size=CHAMELEON_SIZE, boa=boa, eoa=eoa,
        size_token_base=CHAMELEON_SIZE_TOKEN_BASE, size_token_count=CHAMELEON_SIZE_TOKEN_COUNT,
        image_code_ids=codes, text_start=text_start, text_count=text_count,
        xy_start=CHAMELEON_XY_START, xy_count=CHAMELEON_XY_COUNT,
        yaw_start=CHAMELEON_YAW_START, yaw_count=CHAMELEON_YAW_COUNT,
        mask_base=CHAMELEON_MASK_BASE, mask_count=CHAMELEON_MASK_COUNT,
        **CHAMELEON_IDS)
    _check_disjoint_except_text(layout)
    return layout


def _check_disjoint_except_text(layout: VocabLayout) -> None:
    """Like `_check_disjoint`, but Chameleon's text range is an enclosing span that may hold reserved ids."""
    _check_disjoint(VocabLayout.from_dict({**layout.to_dict(), "text_count": 0}))


def _verify_chameleon_vocab(path: Path, boa: int, eoa: int) -> tuple[tuple[int, ...], int, int]:
    """Check every hard-wired Chameleon id against the tokenizer file; return (image code ids, text span)."""
    vocab = read_tokenizer_vocab(path)
    by_id = {v: k for k, v in vocab.items()}
    expected = {name: CHAMELEON_IDS[attr] for attr, name in CHAMELEON_NAMES.items()}
    for tid in (boa, eoa, CHAMELEON_SIZE_TOKEN_BASE, CHAMELEON_SIZE_TOKEN_BASE + CHAMELEON_SIZE_TOKEN_COUNT - 1,
                CHAMELEON_XY_START, CHAMELEON_XY_START + CHAMELEON_XY_COUNT - 1,
                CHAMELEON_YAW_START, CHAMELEON_YAW_START + CHAMELEON_YAW_COUNT - 1,
                CHAMELEON_MASK_BASE, CHAMELEON_MASK_BASE + CHAMELEON_MASK_COUNT - 1):
        expected[reserved_name(tid)] = tid
    wrong = []
    for name, tid in expected.items():
        if vocab.get(name) != tid:
            wrong.append(f"{name} expected id {tid}, file has {vocab.get(name)} (id {tid} is {by_id.get(tid)!r})")
    if wrong:
        raise UserError(f"text tokenizer {path} does not match the Chameleon layout: " + "; ".join(wrong))
    if max(vocab.values()) >= CHAMELEON_SIZE:
        raise UserError(f"text tokenizer {path}: ids up to {max(vocab.values())}, expected < {CHAMELEON_SIZE}")
    img = {image_name_to_code(n): i for n, i in vocab.items() if n.startswith(IMAGE_NAME_PREFIX)}
    if sorted(img) != list(range(CHAMELEON_N_CODES)):
        raise UserError(f"text tokenizer {path}: expected {CHAMELEON_N_CODES} IMGIMG tokens for codes "
                        f"0..{CHAMELEON_N_CODES - 1}, found {len(img)}")
    codes = tuple(img[c] for c in range(CHAMELEON_N_CODES))
    # Text = every name that is neither an image token nor a `<...>` special (Meta's VocabInfo rule).
    text = [i for n, i in vocab.items()
            if not n.startswith(IMAGE_NAME_PREFIX) and not (n.startswith("<") and n != "<")]
    lo, hi = (min(text), max(text)) if text else (CHAMELEON_SIZE, CHAMELEON_SIZE - 1)
    return codes, lo, hi - lo + 1
