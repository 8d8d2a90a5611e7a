"""Fixtures of the training tests: real built-in world shards (tiny) and a tiny trained VQ, built once per run."""

from __future__ import annotations

from pathlib import Path

import pytest

from doe_ros.data.schema import from_world
from doe_ros.data.shards import write_shards

IMAGE = {"width": 64, "height": 36}  # rendered small; the tiny model fits it to 64x32
# 1 intra-op thread: on the shared 2-core CI machine two threads per process are several times slower
THREADS = 1


def _world_shards(out: Path, scenario: str, seeds: list[int], frames: int, split: str) -> Path:
    from doe_ros.world.episode import generate_episode

    episodes = [from_world(generate_episode(scenario, s, {"frames": frames, "camera": IMAGE}), split=split)
                for s in seeds]
    write_shards(episodes, out, shard_size=4, split=split)
    return out


@pytest.fixture(scope="session")
def shards(tmp_path_factory) -> dict[str, Path]:
    """{'train': 2 highway episodes x 6 frames, 'heldout': 1 held-out merge episode x 4 frames}."""
    root = tmp_path_factory.mktemp("shards")
    return {"train": _world_shards(root / "train", "highway", [1, 2], 6, "train"),
            "heldout": _world_shards(root / "heldout", "merge", [900_000], 4, "heldout-v1")}


@pytest.fixture(scope="session")
def vq_dir(shards, tmp_path_factory) -> Path:
    """A tiny VQ trained for two steps on the train shards (enough to tokenize; quality is not the point)."""
    from doe_ros.train.distributed import DistEnv
    from doe_ros.train.vq_train import VQTrainConfig, train_vq

    out = tmp_path_factory.mktemp("vq")
    cfg = VQTrainConfig(model="tiny", steps=2, batch_size=4, warmup_steps=1, log_every=1, device="cpu",
                        threads=THREADS)
    return train_vq(shards["train"], out, cfg, env=DistEnv())
