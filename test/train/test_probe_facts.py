"""tools/probe_facts.py (the supervised fact probe of MODEL.md) on the training tests' tiny shards and VQ."""

from __future__ import annotations

import importlib.util
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from doe_ros.data.shards import ShardDataset

TOOL = Path(__file__).resolve().parents[2] / "tools" / "probe_facts.py"


def _tool():
    spec = importlib.util.spec_from_file_location("probe_facts", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass resolves annotations through the module
    spec.loader.exec_module(module)
    return module


def test_windows_stay_inside_their_episode(shards):
    probe = _tool()
    ds = ShardDataset(shards["train"])
    window = probe._previous(ds, 2)
    for i in range(len(ds)):
        first = ds.episode_range(ds.episode_of(i)).start
        assert window[i, 1] == i
        assert window[i, 0] == (i if i == first else i - 1)


def test_the_probe_scores_every_held_out_frame_and_its_prior_is_the_commonest_train_value(shards, vq_dir, tmp_path):
    probe = _tool()
    out = tmp_path / "probe.json"
    assert probe.main(["--train", str(shards["train"]), "--heldout", str(shards["heldout"]), "--vq", str(vq_dir),
                       "--out", str(out), "--steps", "3", "--threads", "1"]) == 0
    result = json.loads(out.read_text())
    train = [ShardDataset(shards["train"]).sample(i, copy_image=False).facts for i in range(result["train_samples"])]
    held = [ShardDataset(shards["heldout"]).sample(i, copy_image=False).facts for i in range(result["heldout_scored"])]
    assert set(result["probes"]) == {"prior", "pixels", "codes"}
    lanes = Counter(f["lane_count"] for f in train).most_common(1)[0][0]
    prior = result["probes"]["prior"]["per_fact"]["lane_count"]
    assert prior["compared"] == len(held)
    assert prior["right"] == sum(f["lane_count"] == lanes for f in held)
    for name in ("pixels", "codes"):
        per_fact = result["probes"][name]["per_fact"]
        for key, cell in per_fact.items():  # the same GT facts are compared whatever the input
            assert cell["compared"] == result["probes"]["prior"]["per_fact"][key]["compared"]
            assert cell["compared"] == 0 or 0.0 <= cell["accuracy"] <= 1.0
        assert np.isfinite(result["probes"][name]["overall"])
