"""doe_ros/train/distributed.py + the trainer under torchrun: 2 CPU ranks (gloo) agree with each other and
with one process on the same global batch."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

from doe_ros.errors import UserError
from doe_ros.train.distributed import BatchPlan, GlobalBatchSampler
from doe_ros.train.lm_train import LMTrainConfig, train_lm

REPO = Path(__file__).resolve().parents[2]
CFG = {"model": "tiny", "steps": 3, "global_batch": 4, "micro_batch": 1, "log_every": 1, "save_every": 0,
       "eval_every": 0, "device": "cpu", "threads": 1, "optim": {"lr": 3e-3, "warmup_steps": 1}}
TOLERANCE = 1e-5  # float summation order differs (all-reduce vs local accumulation); Adam keeps it small


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sampler_shards_each_global_batch_disjointly_and_like_one_process():
    one = GlobalBatchSampler(37, BatchPlan(8, 2, 1), rank=0, seed=5)
    ranks = [GlobalBatchSampler(37, BatchPlan(8, 2, 2), rank=r, seed=5) for r in range(2)]
    assert one.steps_per_epoch == 4
    for step in range(9):
        mine = [m.tolist() for m in one.micro_batches(step)]
        theirs = [[m.tolist() for m in r.micro_batches(step)] for r in ranks]
        assert len(mine) == 4 and all(len(t) == 2 for t in theirs)
        # micro-batch j of the single process is micro-batch j // 2 of rank j % 2
        assert mine == [theirs[j % 2][j // 2] for j in range(4)]
        flat = sum(mine, [])
        assert len(set(flat)) == 8
    epoch0 = np.concatenate([one.global_indices(s) for s in range(4)])
    assert len(set(epoch0.tolist())) == 32  # no repeats inside an epoch
    assert not np.array_equal(one.global_indices(0), one.global_indices(4))  # a new permutation per epoch
    with pytest.raises(UserError, match="multiple of micro_batch x world_size"):
        BatchPlan(6, 2, 2)
    with pytest.raises(UserError, match="fewer than one global batch"):
        GlobalBatchSampler(3, BatchPlan(4, 1, 1), 0, 0)


def test_torchrun_two_cpu_ranks_match_each_other_and_one_process(shards, vq_dir, tmp_path):
    cfg_file = tmp_path / "lm.json"
    cfg_file.write_text(json.dumps(CFG))
    ddp_out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "doe_ros.train.cli", "lm", "--data", str(shards["train"]),
           "--vq", str(vq_dir), "--out", str(ddp_out), "--config", str(cfg_file)]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "global batch 4 = 2 ranks x 2 accum x 1" in proc.stderr

    summary = json.loads((ddp_out / "model" / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["rank_param_max_abs_diff"] == 0.0  # ranks identical

    single = train_lm(LMTrainConfig.from_dict(CFG), shards["train"], tmp_path / "single", vq=vq_dir)
    a = load_file(ddp_out / "model" / "model.safetensors")
    b = load_file(single / "model.safetensors")
    assert a.keys() == b.keys()
    diff = max(float((a[k] - b[k]).abs().max()) for k in a)
    print(f"DDP (2 ranks) vs single process after {CFG['steps']} steps: max abs param diff {diff:.3g}")
    assert diff < TOLERANCE, diff
    ddp_loss = [float(r["loss"]) for r in csv.DictReader((ddp_out / "train_log.csv").open())]
    one_loss = [float(r["loss"]) for r in csv.DictReader((tmp_path / "single" / "train_log.csv").open())]
    np.testing.assert_allclose(ddp_loss, one_loss, rtol=1e-5)
    assert ddp_loss[-1] < ddp_loss[0]  # training happened (a no-op on both sides would also "match")


def test_torchrun_trains_the_vq_tokenizer_on_two_ranks(shards, tmp_path):
    out = tmp_path / "vq"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "doe_ros.train.cli", "vq", "--data", str(shards["train"]),
           "--out", str(out), "--model", "tiny", "--steps", "2", "--batch-size", "4", "--device", "cpu",
           "--threads", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "2 ranks" in proc.stderr
    from doe_ros.model.vq import VQGAN

    vq = VQGAN.from_pretrained(out)
    rows = list(csv.DictReader((out / "vq_log.csv").open()))
    assert rows[-1]["step"] == "2" and np.isfinite(float(rows[-1]["psnr"]))  # logged at the last step
    assert vq.cfg.n_embed == 64


# Rank 0 works alone until rank 1 has waited 3x the collective timeout, as in the recipe's data generation.
SOLO_WORK = """
import datetime, sys, time
from pathlib import Path
from doe_ros.train import distributed as d
TIMEOUT_S = 2.0
env = d.init_distributed("cpu", timeout=datetime.timedelta(seconds=TIMEOUT_S))
started = Path(sys.argv[2])
if env.is_main:
    deadline = time.monotonic() + 60
    while not started.is_file() and time.monotonic() < deadline:
        time.sleep(0.05)
    entered = float(started.read_text())  # when rank 1 began to wait (wall clock: another process's)
    while time.time() < entered + 3 * TIMEOUT_S:
        time.sleep(0.05)
else:
    tmp = started.with_suffix(".tmp")
    tmp.write_text(repr(time.time()))
    tmp.replace(started)
(d.wait_for_main if sys.argv[1] == "wait_for_main" else d.barrier)(env)
d.barrier(env)  # the ordinary collectives still work afterwards
print(f"rank {env.rank} through", flush=True)
d.shutdown(finished=True)
"""


@pytest.mark.parametrize("wait", ["wait_for_main", "barrier"])
def test_ranks_wait_for_rank0_solo_work_beyond_the_collective_timeout(wait, tmp_path):
    script = tmp_path / "solo.py"
    script.write_text(SOLO_WORK)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(script), wait, str(tmp_path / "started")]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    if wait == "wait_for_main":
        assert proc.returncode == 0, proc.stderr[-4000:]
        assert "rank 0 through" in proc.stdout and "rank 1 through" in proc.stdout
    else:  # a plain barrier gives up at the collective timeout: the failure wait_for_main exists for
        assert proc.returncode != 0 and "rank 1 through" not in proc.stdout
        assert "Timed out waiting 2000ms" in proc.stderr, proc.stderr[-4000:]
