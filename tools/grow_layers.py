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
import copy
import sys
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from doe_ros.errors import UserError
from doe_ros.model.checkpoint import WeightFiles
from doe_ros.model.world_model import DoeWorldModel


def grow(src: Path, dst: Path, after: list[int]) -> int:
    """Write the grown copy of model folder `src` to `dst` (weights stored in `src`'s dtype); returns its
    number of layers."""
    model = DoeWorldModel.from_pretrained(src, prefill_dtype=None, decode_weights=None)  # exact fp32
    net = model.transformer.set_decode_layout(False)  # plain q/k/v, gate/up: the layout that is stored
    layers = net.model.layers
    if not after or any(not 0 <= i < len(layers) for i in after):
        raise UserError(f"grow_layers: --after needs layer indices in 0..{len(layers) - 1}, got {after}")
    grown = []
    for i, layer in enumerate(layers):
        grown.append(layer)
        if i in after:
            block = copy.deepcopy(layer)
            for out in (block.self_attn.o_proj, block.mlp.down_proj):  # what writes into the residual stream
                for param in out.parameters():
                    param.data.zero_()
            grown.append(block)
    net.model.layers = nn.ModuleList(grown)
    net.config = replace(net.config, num_hidden_layers=len(grown))
    model.config = model.config.with_changes(transformer=net.config)
    files = WeightFiles(src)
    _, stored = next(files.iter_tensors({next(iter(files.files))}))
    model.save_pretrained(dst, dtype=stored.dtype if stored.dtype != torch.float32 else None)
    return len(grown)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="a saved model folder")
    p.add_argument("dst", type=Path, help="the grown model folder to write")
    p.add_argument("--after", required=True, help="comma-separated layer indices to copy (e.g. 2,5)")
    args = p.parse_args(argv)
    after = sorted({int(a) for a in args.after.split(",") if a.strip()})
    try:
        layers = grow(args.src, args.dst, after)
    except UserError as e:
        raise SystemExit(str(e)) from None
    print(f"{args.dst}: {layers} layers (copies of {after}, their output projections zero)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
