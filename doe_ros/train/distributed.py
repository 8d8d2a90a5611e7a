"""torchrun / DDP plumbing: process group from the environment, and deterministic global-batch sharding.

`torchrun --nproc_per_node N -m doe_ros.train.cli lm ...` sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and
MASTER_PORT; without them training runs as one process. The backend is gloo on CPU and nccl on CUDA.

Sharding (DistributedSampler-style, but per optimizer step): step s takes the global batch
`perm[s*G:(s+1)*G]` of an epoch-seeded permutation, cuts it into `G / micro` micro-batches and gives
micro-batch j to rank `j % world`. A single process with `world * accum` accumulation steps therefore
sees exactly the micro-batches that N ranks see together, so the two runs agree up to float rounding.
"""

from __future__ import annotations

import datetime
import logging
import os
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist

from doe_ros.errors import UserError

log = logging.getLogger("doe_ros.train")
TIMEOUT = datetime.timedelta(minutes=30)  # a collective of the training loop that waits longer is a hung rank
# Work rank 0 does alone while the others wait (generating episodes, tokenizing every frame) grows with the data:
# 1200 episodes took 31 min on 2 Zen 2 cores, and the waiting rank's barrier gave up at TIMEOUT. Those waits
# (`wait_for_main`) go through a gloo group of their own with this bound instead.
WAIT_TIMEOUT = datetime.timedelta(days=7)


@dataclass(frozen=True)
class DistEnv:
    """This process's place in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    wait_group: object = field(default=None, compare=False, repr=False)  # gloo group of `wait_for_main`

    @property
    def is_main(self) -> bool:
        """Rank 0 writes files, logs and progress bars."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one process."""
        return self.world_size > 1


def resolve_device(name: str) -> torch.device:
    """'auto' | 'cpu' | 'cuda' -> a device; UserError when CUDA is asked for but absent."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"device {name!r}: CUDA is not available on this machine; expected cpu or auto")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise UserError(f"device {name!r}: expected auto, cpu, cuda or cuda:N")
    return torch.device(name)


def init_distributed(device: str = "auto", timeout: datetime.timedelta = TIMEOUT) -> DistEnv:
    """Join the torchrun job described by the environment (or run alone); returns this process's DistEnv.
    `timeout` bounds every collective but the waits of `wait_for_main`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local if world > 1 else (dev.index or 0))
        torch.cuda.set_device(dev)
    wait_group = None
    if world > 1:
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend=backend, timeout=timeout)
            log.info("rank %d/%d joined (%s, %s)", rank, world, backend, dev)
        wait_group = dist.new_group(backend="gloo", timeout=WAIT_TIMEOUT)
    return DistEnv(rank=rank, world_size=world, local_rank=local, device=dev, wait_group=wait_group)


def shutdown(finished: bool = False) -> None:
    """Leave the process group (no-op when running alone). `finished`: every rank completed its work, so wait
    for the others first: a rank tearing gloo down while a peer still works (rank 0 saving the model) aborted
    at exit once in CI ("terminate called without an active exception" in rank 1 while rank 0 saved; 0 of 15
    runs alone reproduced it). After a failure, leave at once: a barrier would wait for ranks that may never
    come."""
    if dist.is_initialized():
        if finished:
            dist.barrier()
        dist.destroy_process_group()


def barrier(env: DistEnv) -> None:
    """Wait for every rank (no-op alone)."""
    if env.distributed:
        dist.barrier()


def wait_for_main(env: DistEnv) -> None:
    """Wait for every rank after work rank 0 did alone (data generation, tokenizing, saving a model), bounded by
    WAIT_TIMEOUT instead of the collective timeout: that work takes as long as the data makes it (no-op alone)."""
    if env.distributed:
        dist.barrier(group=env.wait_group)


def broadcast_object(env: DistEnv, obj):
    """Rank 0's `obj` on every rank."""
    if not env.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def all_reduce_sum(env: DistEnv, tensor: torch.Tensor) -> torch.Tensor:
    """Sum `tensor` over ranks in place (returned for chaining)."""
    if env.distributed:
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def mean_over_ranks(env: DistEnv, values: dict[str, float]) -> dict[str, float]:
    """The mean of each float over ranks (for logging; every rank must pass the same keys)."""
    if not env.distributed or not values:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64)
    if env.device.type == "cuda":
        t = t.to(env.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return {k: float(v) / env.world_size for k, v in zip(keys, t.tolist())}


@dataclass(frozen=True)
class BatchPlan:
    """How a global batch splits: micro-batch size, accumulation steps per rank, ranks."""

    global_batch: int
    micro_batch: int
    world_size: int

    def __post_init__(self) -> None:
        per_step = self.micro_batch * self.world_size
        if self.global_batch < 1 or self.micro_batch < 1 or self.global_batch % per_step:
            raise UserError(f"global_batch {self.global_batch} must be a positive multiple of "
                            f"micro_batch x world_size = {self.micro_batch} x {self.world_size} = {per_step}")

    @property
    def accum_steps(self) -> int:
        """Micro-batches each rank runs per optimizer step."""
        return self.global_batch // (self.micro_batch * self.world_size)


class GlobalBatchSampler:
    """Deterministic per-step example indices for one rank (same seed on every rank, disjoint shares)."""

    def __init__(self, n: int, plan: BatchPlan, rank: int, seed: int):
        if n < plan.global_batch:
            raise UserError(f"dataset has {n} examples, fewer than one global batch of {plan.global_batch}")
        self.n = n
        self.plan = plan
        self.rank = rank
        self.seed = seed
        self.steps_per_epoch = n // plan.global_batch  # the ragged tail of an epoch is dropped
        self._perm_epoch = -1
        self._perm = np.arange(n)

    def epoch_of(self, step: int) -> int:
        """The epoch optimizer step `step` belongs to."""
        return step // self.steps_per_epoch

    def _permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            self._perm_epoch = epoch
        return self._perm

    def global_indices(self, step: int) -> np.ndarray:
        """The whole global batch of optimizer step `step` (all ranks)."""
        g = self.plan.global_batch
        j = step % self.steps_per_epoch
        return self._permutation(self.epoch_of(step))[j * g:(j + 1) * g]

    def micro_batches(self, step: int) -> list[np.ndarray]:
        """This rank's micro-batches of optimizer step `step`, in order."""
        idx = self.global_indices(step)
        m, w = self.plan.micro_batch, self.plan.world_size
        chunks = [idx[k * m:(k + 1) * m] for k in range(len(idx) // m)]
        return [c for j, c in enumerate(chunks) if j % w == self.rank]
