#!/usr/bin/env python3
"""Grow a saved model folder's decoder in depth without changing what it computes (block expansion, as in
LLaMA Pro): after each layer named in --after, a copy of that layer is inserted whose attention output
projection and MLP down projection are zero, so the new block adds nothing to the residual stream until it
is trained. The grown folder fine-tunes like any other (`doe-ros train lm --init GROWN` with the config's
`transformer.num_hidden_layers` set to the new depth); MODEL.md's depth experiment was made so.

    tools/grow_layers.py models/doe_builtin out/grown8 --after 2,5
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from safetensors.torch import load_file, save_file

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
LAYER = "model.layers.{}."
ZEROED = ("self_attn.o_proj.", "mlp.down_proj.")  # the two projections that write into the residual stream
NOT_COPIED = (WEIGHTS, CONFIG, "MODEL.md")  # the card describes the model it came with


def grow(src: Path, dst: Path, after: list[int]) -> int:
    """Write the grown copy of model folder `src` to `dst`; returns its number of layers."""
    if not (src / WEIGHTS).is_file() or not (src / CONFIG).is_file():
        raise SystemExit(f"grow_layers: {src} holds no {CONFIG} + {WEIGHTS} (a save_pretrained model folder)")
    config = json.loads((src / CONFIG).read_text(encoding="utf-8"))
    n = int(config["transformer"]["num_hidden_layers"])
    bad = [i for i in after if not 0 <= i < n]
    if bad or not after:
        raise SystemExit(f"grow_layers: --after needs layer indices in 0..{n - 1}, got {after}")
    weights = load_file(src / WEIGHTS)
    grown = {k: v for k, v in weights.items() if not k.startswith("model.layers.")}
    order = [(i, copy) for i in range(n) for copy in ((False, True) if i in after else (False,))]
    for new, (old, copy) in enumerate(order):
        prefix = LAYER.format(old)
        for key, value in weights.items():
            if key.startswith(prefix):
                name = key[len(prefix):]
                value = value.clone()
                if copy and name.startswith(ZEROED):
                    value.zero_()
                grown[LAYER.format(new) + name] = value
    dst.mkdir(parents=True, exist_ok=True)
    for item in src.iterdir():
        if item.name not in NOT_COPIED:
            (shutil.copytree if item.is_dir() else shutil.copy2)(item, dst / item.name)
    config["transformer"]["num_hidden_layers"] = len(order)
    (dst / CONFIG).write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    save_file(grown, dst / WEIGHTS)
    return len(order)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="a saved model folder (config.json + model.safetensors)")
    p.add_argument("dst", type=Path, help="the grown model folder to write")
    p.add_argument("--after", required=True, help="comma-separated layer indices to copy (e.g. 2,5)")
    args = p.parse_args(argv)
    after = sorted({int(a) for a in args.after.split(",") if a.strip()})
    layers = grow(args.src, args.dst, after)
    print(f"{args.dst}: {layers} layers (copies of {after}, their output projections zero)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
