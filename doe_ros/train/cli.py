"""Train the image tokenizer and the world model (runs alone or under torchrun).

    doe-ros train vq --data SHARDS --out DIR [--model builtin|tiny] [--steps N] [--config vq.json]
    doe-ros train lm --data SHARDS --vq DIR --out DIR [--eval-data SHARDS] [--resume DIR] [--config lm.json]
    doe-ros train builtin --out DIR [--scale small|full] [--device cpu|cuda]
    torchrun --nproc_per_node 2 -m doe_ros.train.cli lm ...      (gloo on CPU, nccl on CUDA)

A JSON `--config` holds any field of the run's config dataclass (unknown keys are an error); command-line
options override it. Every run saves its full config beside its outputs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from doe_ros.errors import UserError, run_reporting
from doe_ros.train.config_file import read_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register `vq`, `lm` and `builtin`."""
    sub = parser.add_subparsers(dest="train_command", metavar="STAGE", required=True)

    vq = sub.add_parser("vq", help="train the VQ image tokenizer on shards")
    vq.add_argument("--data", type=Path, required=True, help="training shards (doe-ros world --format shards)")
    vq.add_argument("--out", type=Path, required=True, help="output folder (vq_config.json, vq.safetensors, logs)")
    vq.add_argument("--config", type=Path, help="JSON with VQTrainConfig fields")
    vq.add_argument("--model", choices=("builtin", "tiny"), help="model preset whose tokenizer is trained")
    vq.add_argument("--steps", type=int)
    vq.add_argument("--batch-size", type=int, help="images per step over all ranks")
    vq.add_argument("--lr", type=float)
    vq.add_argument("--codebook", choices=("ema", "straight_through"))
    vq.add_argument("--device", choices=("auto", "cpu", "cuda"))
    vq.add_argument("--seed", type=int)
    vq.add_argument("--threads", type=int, help="intra-op CPU threads per process (default: torch's)")

    lm = sub.add_parser("lm", help="train the world model on tokenized shards")
    lm.add_argument("--data", type=Path, required=True, help="training shards")
    lm.add_argument("--vq", type=Path, help="trained VQ folder (needed unless resuming)")
    lm.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, logs, final model/)")
    lm.add_argument("--eval-data", type=Path, help="held-out shards for periodic evaluation")
    lm.add_argument("--resume", type=Path, help="checkpoint folder, or a run folder (its latest checkpoint)")
    lm.add_argument("--init", type=Path, help="fine-tune: start from the weights (and VQ, BPE) of a saved model "
                    "folder, e.g. models/doe_builtin; optimizer and schedule start afresh")
    lm.add_argument("--config", type=Path, help="JSON with LMTrainConfig fields")
    lm.add_argument("--model", choices=("builtin", "tiny"))
    lm.add_argument("--steps", type=int)
    lm.add_argument("--global-batch", type=int)
    lm.add_argument("--micro-batch", type=int)
    lm.add_argument("--eval-every", type=int)
    lm.add_argument("--save-every", type=int)
    lm.add_argument("--log-every", type=int)
    lm.add_argument("--device", choices=("auto", "cpu", "cuda"))
    lm.add_argument("--seed", type=int)
    lm.add_argument("--threads", type=int, help="intra-op CPU threads per process (default: torch's)")

    bi = sub.add_parser("builtin", help="reproduce the shipped built-in model (data, VQ, tokens, LM)")
    bi.add_argument("--out", type=Path, required=True,
                    help="writes OUT/doe_builtin (work files in OUT/doe_builtin_work)")
    bi.add_argument("--scale", choices=("small", "full"), default="small")
    bi.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    bi.add_argument("--config", type=Path, help="JSON with RecipeConfig fields applied over the --scale preset")


def _read_json(path: Path | None) -> dict:
    if path is None:
        return {}
    d = read_json(path, "config")
    if not isinstance(d, dict):
        raise UserError(f"config {path}: expected a JSON object")
    return d


def run(args: argparse.Namespace) -> int:
    """Dispatch to the stage; returns the exit code."""
    from doe_ros.train.distributed import shutdown
    from doe_ros.train.logs import setup_logging

    setup_logging()
    try:
        if args.train_command == "vq":
            from doe_ros.train.vq_train import load_vq_config, train_vq

            cfg = load_vq_config(args.config, model=args.model, steps=args.steps, batch_size=args.batch_size,
                                 lr=args.lr, codebook=args.codebook, device=args.device, seed=args.seed,
                                 threads=args.threads)
            train_vq(args.data, args.out, cfg)
        elif args.train_command == "lm":
            from doe_ros.train.lm_train import load_lm_config, train_lm

            cfg = load_lm_config(args.config, model=args.model, steps=args.steps, global_batch=args.global_batch,
                                 micro_batch=args.micro_batch, eval_every=args.eval_every,
                                 save_every=args.save_every, log_every=args.log_every, device=args.device,
                                 seed=args.seed, threads=args.threads)
            train_lm(cfg, args.data, args.out, vq=args.vq, eval_data=args.eval_data, resume=args.resume,
                     init=args.init)
        else:
            from doe_ros.train.recipe import RecipeConfig, run_recipe

            base = RecipeConfig.preset(args.scale)
            cfg = RecipeConfig.from_dict(_read_json(args.config), base).on_device(args.device)
            run_recipe(args.out, cfg)
    except BaseException:
        shutdown()
        raise
    shutdown(finished=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m doe_ros.train.cli STAGE ...` (what torchrun runs on every rank)."""
    parser = argparse.ArgumentParser(prog="doe-ros train", description=(__doc__ or "").strip(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run_reporting("doe-ros train", lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
