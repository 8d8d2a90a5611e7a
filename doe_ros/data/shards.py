"""Training shards: the format the training loop streams without decoding bags.

A shard folder holds raw `.npy` arrays (memory-mappable; images are one (N, H, W, 3) uint8 array) and one
`samples.jsonl` line per sample for text, QA, agents and facts. `manifest.json` at the top lists the
shards, the episodes (global start index and length, so windows never cross episodes), counts,
scenarios, seeds, image size, the split name and the generator config. Pure numpy: no torch here.

    out_dir/manifest.json
    out_dir/shard_00000/{images,stamps,poses,speeds,motions,motion_valid,plans,plan_valid}.npy
    out_dir/shard_00000/samples.jsonl
"""

from __future__ import annotations

import json
from bisect import bisect_right
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from doe_ros.data.schema import QA, Agent, EpisodeData, EpisodeMeta, Sample, dumps, rows_or_none
from doe_ros.data.splits import check_disjoint, is_eval_split
from doe_ros.errors import UserError

MANIFEST = "manifest.json"
FORMAT = "doe_ros.shards"
FORMAT_VERSION = 1
SAMPLES_FILE = "samples.jsonl"
# name -> dtype of the per-sample arrays of a shard (images handled on their own).
ARRAYS: dict[str, str] = {
    "stamps": "int64",
    "poses": "float64",
    "speeds": "float64",
    "motions": "float64",
    "motion_valid": "bool",
    "plans": "float64",
    "plan_valid": "bool",
}


class _ShardBuffer:
    """Samples collected for the shard being written."""

    def __init__(self) -> None:
        self.images: list[np.ndarray] = []
        self.arrays: dict[str, list] = {name: [] for name in ARRAYS}
        self.lines: list[str] = []

    def __len__(self) -> int:
        return len(self.images)

    def add(self, sample: Sample, episode_index: int) -> None:
        self.images.append(np.asarray(sample.image, dtype=np.uint8))
        a = self.arrays
        a["stamps"].append(sample.stamp_ns)
        a["poses"].append(np.full(3, np.nan) if sample.ego_pose is None else sample.ego_pose)
        a["speeds"].append(np.nan if sample.ego_speed is None else sample.ego_speed)
        a["motions"].append(np.zeros(3) if sample.ego_motion is None else sample.ego_motion)
        a["motion_valid"].append(sample.ego_motion is not None)
        a["plans"].append(sample.future_plan)
        a["plan_valid"].append(sample.future_valid)
        self.lines.append(dumps({
            "episode": episode_index,
            "episode_id": sample.episode_id,
            "scenario": sample.scenario,
            "frame_index": sample.frame_index,
            "description": sample.description,
            "action": sample.action_text,
            "qa": [{"kind": q.kind, "question": q.question, "answer": q.answer, "trajectory": q.trajectory,
                    "label": q.label, "probe": q.probe} for q in sample.qa],
            "agents": [{"id": g.agent_id, "x": g.x, "y": g.y, "yaw": g.yaw, "length": g.length, "width": g.width,
                        "height": g.height, "category": g.category, "speed": g.speed, "color": list(g.color),
                        "future": g.future} for g in sample.agents],
            "facts": sample.facts,
        }))

    def flush(self, folder: Path) -> None:
        folder.mkdir(parents=True)
        np.save(folder / "images.npy", np.stack(self.images))
        for name, dtype in ARRAYS.items():
            np.save(folder / f"{name}.npy", np.asarray(self.arrays[name], dtype=dtype))
        (folder / SAMPLES_FILE).write_text("".join(line + "\n" for line in self.lines), encoding="utf-8")


def write_shards(
    episodes: Iterable[EpisodeData],
    out_dir: str | Path,
    shard_size: int = 1000,
    split: str = "train",
    generator: dict | None = None,
) -> Path:
    """Write episodes (streamed, in order) into shards of `shard_size` samples; returns the manifest path.

    A split other than an evaluation split must not contain evaluation (scenario, seed) pairs (UserError).
    """
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    out = Path(out_dir)
    if (out / MANIFEST).exists():
        raise UserError(f"{str(out / MANIFEST)!r} exists already; expected an empty or new output folder")
    out.mkdir(parents=True, exist_ok=True)
    shards: list[dict] = []
    records: list[dict] = []
    scenarios: dict[str, int] = {}
    seeds: dict[str, list[int]] = {}
    image_size: tuple[int, int] | None = None
    plan_steps: int | None = None
    buffer = _ShardBuffer()
    total = 0

    def flush() -> None:
        name = f"shard_{len(shards):05d}"
        buffer.flush(out / name)
        shards.append({"name": name, "start": total - len(buffer), "count": len(buffer)})

    for episode in episodes:
        meta = episode.meta
        if not is_eval_split(split) and meta.seed is not None:
            check_disjoint([meta.seed], scenario=meta.scenario, what=f"training split {split!r}")
        if not episode.samples:
            continue
        for sample in episode.samples:
            h, w = sample.image.shape[:2]
            if image_size is None:
                image_size, plan_steps = (w, h), len(sample.future_plan)
            if (w, h) != image_size or len(sample.future_plan) != plan_steps:
                raise ValueError(
                    f"episode {meta.episode_id!r}: image {w}x{h} / plan {len(sample.future_plan)} steps differ "
                    f"from the shards' {image_size[0]}x{image_size[1]} / {plan_steps}; resize before sharding")
        records.append({"start": total, "length": len(episode.samples), **meta.to_dict()})
        scenarios[meta.scenario] = scenarios.get(meta.scenario, 0) + 1
        if meta.seed is not None:
            seeds.setdefault(meta.scenario, []).append(int(meta.seed))
        for sample in episode.samples:
            buffer.add(sample, len(records) - 1)
            total += 1
            if len(buffer) == shard_size:
                flush()
                buffer = _ShardBuffer()
    if len(buffer):
        flush()
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "split": split,
        "counts": {"samples": total, "episodes": len(records), "shards": len(shards)},
        "scenarios": scenarios,
        "seeds": seeds,
        "image_size": list(image_size) if image_size else None,
        "plan_steps": plan_steps,
        "generator": generator or {},
        "shards": shards,
        "episodes": records,
    }
    path = out / MANIFEST
    path.write_text(dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return path


class ShardDataset:
    """Random access over a shard folder: `len`, `ds[i] -> Sample`, episode ranges and frame windows.

    Arrays are memory-mapped, so indexing reads only the touched images; `samples.jsonl` is parsed per
    shard on first use.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise UserError(f"{str(path)!r} does not exist; expected a shard folder written by write_shards "
                            "(`doe-ros world --format shards`)")
        try:
            self.manifest = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise UserError(f"{str(path)!r} is not JSON ({err}); expected a doe_ros shard manifest") from None
        if self.manifest.get("format") != FORMAT:
            raise UserError(f"{str(path)!r} has format {self.manifest.get('format')!r}; expected {FORMAT!r}")
        self.split: str = self.manifest["split"]
        self.episodes: list[EpisodeMeta] = [EpisodeMeta.from_dict(r) for r in self.manifest["episodes"]]
        self._episode_ranges = [(int(r["start"]), int(r["length"])) for r in self.manifest["episodes"]]
        self._shards = self.manifest["shards"]
        self._starts = [int(s["start"]) for s in self._shards]
        self._arrays: dict[int, dict[str, np.ndarray]] = {}
        self._lines: dict[int, list[str]] = {}

    def __len__(self) -> int:
        return int(self.manifest["counts"]["samples"])

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        if k not in self._arrays:
            folder = self.root / self._shards[k]["name"]
            arrays = {}
            for name in ("images", *ARRAYS):
                file = folder / f"{name}.npy"
                if not file.is_file():
                    raise UserError(f"shard file {str(file)!r} is missing; expected it next to {SAMPLES_FILE}")
                arrays[name] = np.load(file, mmap_mode="r")
            self._arrays[k] = arrays
        return self._arrays[k]

    def _locate(self, index: int) -> tuple[int, int]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self)} samples")
        index %= len(self)
        k = bisect_right(self._starts, index) - 1
        return k, index - self._starts[k]

    @property
    def images(self) -> list[np.ndarray]:
        """The memory-mapped (N, H, W, 3) image array of every shard."""
        return [self._shard(k)["images"] for k in range(len(self._shards))]

    def image(self, index: int) -> np.ndarray:
        """Only the image of sample `index` (a read-only memmap view, no JSON parsing)."""
        k, i = self._locate(index)
        return self._shard(k)["images"][i]

    def __getitem__(self, index: int) -> Sample:
        return self.sample(index)

    def sample(self, index: int, copy_image: bool = True) -> Sample:
        """Sample `index`; `copy_image=False` leaves its image a read-only memmap view (no pixels read until
        used: metadata scans of a whole dataset stay cheap)."""
        k, i = self._locate(index)
        a = self._shard(k)
        if k not in self._lines:
            file = self.root / self._shards[k]["name"] / SAMPLES_FILE
            self._lines[k] = file.read_text(encoding="utf-8").splitlines()
        info = json.loads(self._lines[k][i])
        meta = self.episodes[info["episode"]]
        speed = float(a["speeds"][i])
        pose = np.array(a["poses"][i])
        return Sample(
            image=np.array(a["images"][i]) if copy_image else a["images"][i],
            stamp_ns=int(a["stamps"][i]),
            ego_pose=None if np.isnan(pose).all() else pose,
            ego_speed=None if np.isnan(speed) else speed,
            ego_motion=np.array(a["motions"][i]) if a["motion_valid"][i] else None,
            future_plan=np.array(a["plans"][i]),
            future_valid=np.array(a["plan_valid"][i]),
            agents=tuple(_agent(g) for g in info["agents"]),
            description=info["description"],
            action_text=info["action"],
            qa=tuple(QA(kind=q["kind"], question=q["question"], answer=q["answer"],
                        trajectory=rows_or_none(q["trajectory"], 2), label=q["label"],
                        probe=q.get("probe")) for q in info["qa"]),
            facts=info["facts"],
            scenario=info["scenario"],
            episode_id=info["episode_id"],
            frame_index=int(info["frame_index"]),
            camera=meta.camera,
        )

    def episode_range(self, episode: int) -> range:
        """Global sample indices of episode number `episode` (manifest order)."""
        start, length = self._episode_ranges[episode]
        return range(start, start + length)

    def episode_of(self, index: int) -> int:
        """The episode number of sample `index`."""
        starts = [s for s, _ in self._episode_ranges]
        return bisect_right(starts, index % len(self)) - 1

    def windows(self, history: int, stride: int = 1) -> np.ndarray:
        """(M, history) global indices of every run of `history` consecutive frames inside one episode."""
        if history < 1:
            raise ValueError(f"history must be >= 1, got {history}")
        rows = [
            np.arange(start + j, start + j + history)
            for start, length in self._episode_ranges
            for j in range(0, length - history + 1, stride)
        ]
        return np.stack(rows) if rows else np.zeros((0, history), dtype=np.int64)


def _agent(g: dict) -> Agent:
    return Agent(agent_id=int(g["id"]), x=g["x"], y=g["y"], yaw=g["yaw"], length=g["length"], width=g["width"],
                 height=g["height"], category=g["category"],
                 speed=float("nan") if g["speed"] is None else float(g["speed"]),
                 color=tuple(g["color"]), future=rows_or_none(g["future"], 3))
