"""Description tokenizer: BPE (the `tokenizers` library) for words, number tokens for numbers (paper eq. 5).

Every number in the text (ints, decimals, negatives: `12`, `-1.50`, the parts of `(12.34, -1.50)`, the `24`
of `24 m/s`) is cut out before BPE and becomes one number token, `round(x / 0.02) + bias` in the layout's
x/y bins (shared with the action tokenizer), so the BPE never sees its digits.

Canonical number form (what `decode` writes): a value that is a whole number is written as an integer
(`24`, `-3`, `0`), any other value with exactly two decimals (`12.34`, `-1.50`, `0.02`). Text whose numbers are
on the 0.02 grid and written this way round-trips exactly; other spellings come back canonical (`1.5` ->
`1.50`, `3.00` -> `3`, `+2` -> `2`), off-grid values come back rounded, out-of-range values clipped (counted in
`clip_count`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Iterable, Iterator, Sequence

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from doe_ros.errors import UserError
from doe_ros.model.action import ActionConfig, ActionTokenizer
from doe_ros.model.vocab import (CHAMELEON_FIRST_CODE_ID, CHAMELEON_IDS, CHAMELEON_N_CODES, CHAMELEON_NAMES,
                                 CHAMELEON_TEXT_START_GUESS, VocabLayout, code_to_image_name, reserved_name)

# A number: optional sign, digits with an optional fraction (or a bare fraction). Not when glued to a word or
# a dot before it ("A1", "v2", "3.5.2"), so identifiers keep their digits; units after it are fine ("24m").
NUMBER_RE = re.compile(r"(?<![\w.])[-+]?(?:[0-9]+(?:\.[0-9]+)?|\.[0-9]+)")
TOKENIZER_FILE = "text_tokenizer.json"
CONFIG_FILE = "text_tokenizer_config.json"


def format_number(v: float) -> str:
    """Canonical spelling of a grid value: integer form for whole numbers, else two decimals."""
    if abs(v - round(v)) < 1e-9:
        return str(int(round(v)))
    return f"{v:.2f}"


def split_numbers(text: str) -> Iterator[tuple[str, float | None]]:
    """Yield (text piece, None) and (number string, value) in order; empty pieces are skipped."""
    pos = 0
    for m in NUMBER_RE.finditer(text):
        if m.start() > pos:
            yield text[pos:m.start()], None
        yield m.group(), float(m.group())
        pos = m.end()
    if pos < len(text):
        yield text[pos:], None


def _byte_level_bpe(corpus: Iterable[str], vocab_size: int) -> Tokenizer:
    """Train a byte-level BPE (every byte encodable, exact decode) on the number-free pieces of `corpus`."""
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  special_tokens=[], show_progress=False)
    pieces = (p for text in corpus for p, v in split_numbers(text) if v is None)
    tok.train_from_iterator(pieces, trainer=trainer)
    return tok


class TextTokenizer:
    """Text <-> ids: BPE ids shifted by `offset` into the layout's text range, numbers as number tokens."""

    def __init__(self, tokenizer: Tokenizer, layout: VocabLayout, offset: int = 0, kind: str = "trained",
                 action_cfg: ActionConfig = ActionConfig()):
        self.tokenizer = tokenizer
        self.layout = layout
        self.offset = offset
        self.kind = kind
        self.numbers = ActionTokenizer(action_cfg, layout)
        self.bpe_size = tokenizer.get_vocab_size(with_added_tokens=True)
        # Layout ids that never decode as text (Chameleon's BPE file also names them, as reserved tokens).
        sizes = range(layout.size_token_base, layout.size_token_base + layout.size_token_count)
        self._not_text = frozenset(set(layout.specials().values()) | set(layout.image_code_ids)
                                   | set(layout.yaw_ids()) | set(layout.mask_ids()) | set(sizes))
        if offset + self.bpe_size > layout.size:
            raise UserError(f"text tokenizer has {self.bpe_size} ids at offset {offset}, more than the "
                            f"{layout.name} layout's {layout.size}")
        if kind == "trained" and (offset != layout.text_start or self.bpe_size > layout.text_count):
            raise UserError(f"trained text tokenizer ({self.bpe_size} ids at offset {offset}) does not fit the "
                            f"{layout.name} layout's text range {layout.text_ids()}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_chameleon(cls, path: str | Path, layout: VocabLayout,
                       action_cfg: ActionConfig = ActionConfig()) -> TextTokenizer:
        """Chameleon's `text_tokenizer.json` (ids already in the 65536-id layout)."""
        path = Path(path)
        if not path.is_file():
            raise UserError(f"text tokenizer {path}: file not found")
        try:
            tok = Tokenizer.from_file(str(path))
        except Exception as e:  # tokenizers raises a bare Exception on a malformed file
            raise UserError(f"text tokenizer {path}: not a tokenizers JSON file ({e})") from None
        return cls(tok, layout, offset=0, kind="chameleon", action_cfg=action_cfg)

    @classmethod
    def train(cls, corpus: Iterable[str], vocab_size: int, layout: VocabLayout,
              action_cfg: ActionConfig = ActionConfig()) -> TextTokenizer:
        """A small byte-level BPE for the built-in model; needs vocab_size <= layout.text_count."""
        if not 256 <= vocab_size <= layout.text_count:
            raise ValueError(f"vocab_size: expected 256 (the byte alphabet) .. {layout.text_count} "
                             f"(the layout's text range), got {vocab_size}")
        return cls(_byte_level_bpe(corpus, vocab_size), layout, offset=layout.text_start, action_cfg=action_cfg)

    def save(self, folder: str | Path) -> None:
        """Write `text_tokenizer.json` and `text_tokenizer_config.json` into `folder`."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save(str(folder / TOKENIZER_FILE))
        cfg = {"kind": self.kind, "offset": self.offset, "action": self.numbers.cfg.to_dict()}
        (folder / CONFIG_FILE).write_text(json.dumps(cfg, indent=2), encoding="utf-8")

    @classmethod
    def load(cls, folder: str | Path, layout: VocabLayout) -> TextTokenizer:
        """Inverse of `save`."""
        folder = Path(folder)
        try:
            cfg = json.loads((folder / CONFIG_FILE).read_text(encoding="utf-8"))
            tok = Tokenizer.from_file(str(folder / TOKENIZER_FILE))
        except FileNotFoundError as e:
            raise UserError(f"text tokenizer folder {folder}: missing {Path(e.filename).name}") from None
        except Exception as e:
            raise UserError(f"text tokenizer folder {folder}: unreadable ({e})") from None
        return cls(tok, layout, offset=int(cfg["offset"]), kind=cfg.get("kind", "trained"),
                   action_cfg=ActionConfig.from_dict(cfg.get("action", {})))

    # ------------------------------------------------------------------ encode / decode
    @property
    def clip_count(self) -> int:
        """Numbers clipped to the bin range so far."""
        return self.numbers.clip_count

    def encode(self, text: str) -> list[int]:
        """Text -> ids (no BOS/SEP: the sequence builder adds those)."""
        ids: list[int] = []
        for piece, value in split_numbers(text):
            if value is None:
                ids.extend(i + self.offset for i in self.tokenizer.encode(piece, add_special_tokens=False).ids)
            else:
                ids.append(self.numbers.value_to_number_id(value))
        return ids

    def decode(self, ids: Sequence[int]) -> str:
        """Ids -> text; number tokens in canonical form; image, action, mask and special ids are dropped."""
        out: list[str] = []
        run: list[int] = []
        for i in (int(i) for i in ids):
            if self.numbers.is_number(i):
                if run:
                    out.append(self.tokenizer.decode(run, skip_special_tokens=False))
                    run = []
                out.append(format_number(self.numbers.number_value(i)))
            elif i not in self._not_text and 0 <= i - self.offset < self.bpe_size:
                run.append(i - self.offset)
        if run:
            out.append(self.tokenizer.decode(run, skip_special_tokens=False))
        return "".join(out)


def write_chameleon_standin(path: str | Path, corpus: Iterable[str], vocab_size: int = 512) -> Path:
    """Write a Chameleon-shaped `text_tokenizer.json`: Meta's special, IMGIMG and reserved names at their ids,
    and a small byte-level BPE (trained on `corpus`) where the text tokens start.

    Stands in for Meta's licensed file in tests and offline runs; `chameleon_layout(path)` accepts it.
    """
    bpe = json.loads(_byte_level_bpe(corpus, vocab_size).to_str())
    vocab: dict[str, int] = {"<unk>": 3}
    vocab.update({CHAMELEON_NAMES[k]: v for k, v in CHAMELEON_IDS.items()})
    for code in range(CHAMELEON_N_CODES):
        vocab[code_to_image_name(code)] = CHAMELEON_FIRST_CODE_ID + code
    for tid in range(CHAMELEON_FIRST_CODE_ID + CHAMELEON_N_CODES + 2, CHAMELEON_TEXT_START_GUESS):
        vocab.setdefault(reserved_name(tid), tid)
    vocab.update({name: CHAMELEON_TEXT_START_GUESS + i for name, i in bpe["model"]["vocab"].items()})
    bpe["model"]["vocab"] = vocab
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Tokenizer.from_str(json.dumps(bpe)).save(str(path))
    return path
