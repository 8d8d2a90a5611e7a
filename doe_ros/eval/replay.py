"""`doe-ros replay BAG --out DIR`: play a bag into the live nodes, record what they say, score it.

The three nodes (perception, planner, predictor) run in this process on one executor sharing one model,
through the ROS layer's own APIs (bringup's `create_nodes`, the demo's lockstep player or `BagPlayer`,
`BagRecorder`); this module never imports rclpy. Outputs go to the bag DIR/outputs, are read back with
rosbags and matched to the input frames by stamp (doe_ros/eval/align.py), then scored against whatever
ground truth the bag has (data layer `read_episode`):

- planning: every L2 / collision convention of `PlanningAccumulator` vs `/doe/gt/plan` and the agents of
  `/doe/gt/objects`, beside the constant-velocity baseline from the bag's odometry;
- description: captions (BLEU/ROUGE-L/CIDEr-D/METEOR) vs `/doe/gt/description`, and fact accuracy of
  `narrator.parse_facts` (as `eval vqa` reads them: `dataset.stated_facts`) vs the frame facts;
- imagined frames: PSNR/SSIM at +0.5 s and +1.5 s vs the bag's frames at those stamps, beside
  copy-last-frame.

`metrics.json` always holds every key: a value, or null with the reason in `null_reasons`. The report
(`report.md` + PNGs) shows per-frame bird's-eye plans, L2 vs horizon, frame strips and descriptions
side by side, and lists every output that could not be aligned with its stamp and why.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from doe_ros.errors import UserError
from doe_ros.eval.dataset import DESCRIPTION_FACTS, stated_facts

CAMERA_TOPICS = ("/camera/front/image_raw", "/camera/front/image_raw/compressed")
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
COMPRESSED_SUFFIX = "/compressed"
ODOM_TOPIC = "/odom"
TOPICS = {"description": "/doe/description", "plan": "/doe/plan", "markers": "/doe/plan_markers",
          "imagined": "/doe/imagined/image"}
RECORDED = (*TOPICS.values(), "/diagnostics")
IMAGINE_STEPS = (1, 3)         # +0.5 s and +1.5 s
HORIZON = max(IMAGINE_STEPS)   # frames the predictor imagines per input
CAPTION_KEYS = ("BLEU-1", "BLEU-2", "BLEU-3", "BLEU-4", "ROUGE-L", "CIDEr-D", "METEOR")
RECORDER_READY_S = 15.0
SETTLE_S = 10.0                # how long the recorder may lag behind the nodes' last publish
MATCH_S = 10.0
BEV_PANELS_PER_FIGURE = 8
BEV_FIGURES = 3
STRIP_COLUMNS = 6
TEXT_ROWS = 12


@dataclass(frozen=True)
class ReplayConfig:
    """One replay evaluation."""

    bag: str
    out: str
    model: str = ""
    rate: float = 0.0   # 0 = lockstep (every frame answered); else real time x rate
    meteor: bool = True
    device: str = "cpu"
    frame_timeout_s: float = 300.0


def planning_keys() -> list[str]:
    """Every key `PlanningAccumulator.compute()` reports with samples."""
    from doe_ros.eval.metrics.planning import CONVENTIONS, TRACK_CONVENTIONS

    keys = ["num_samples", "num_skipped"]
    for pattern in CONVENTIONS:
        keys += [pattern.replace("{k}s", f"{k}s") for k in (1, 2, 3)] + [pattern.replace("{k}s", "avg")]
    for pattern in TRACK_CONVENTIONS:
        keys += [pattern.replace("{k}s", f"{k}s") for k in (1, 2, 3)]
    return keys


def imagined_keys() -> list[str]:
    """PSNR/SSIM of the model and copy-last-frame at each compared horizon, with the counts."""
    keys = []
    for k in IMAGINE_STEPS:
        t = f"{0.5 * k:.1f}s"
        keys += [f"psnr_{t}", f"ssim_{t}", f"copy_last_psnr_{t}", f"copy_last_ssim_{t}", f"num_samples_{t}"]
    return keys


def description_keys() -> list[str]:
    """Caption metrics, fact accuracy (overall and per fact) and the count."""
    return [*CAPTION_KEYS, "fact_accuracy", *[f"fact_{f}" for f in DESCRIPTION_FACTS], "num_samples"]


class Metrics:
    """Sections of metrics where every key exists: a value or None with a reason."""

    def __init__(self):
        """Every section starts with all keys None."""
        self.sections = {"planning": dict.fromkeys(planning_keys()),
                         "planning_constant_velocity": dict.fromkeys(planning_keys()),
                         "description": dict.fromkeys(description_keys()),
                         "imagined": dict.fromkeys(imagined_keys())}
        self.reasons: dict[str, str] = {}

    def set(self, section: str, values: dict) -> None:
        """Fill known keys of `section` from `values` (NaN/inf become None without a reason yet)."""
        for key in self.sections[section]:
            if key in values:
                v = values[key]
                self.sections[section][key] = float(v) if v is not None and np.isfinite(v) else None

    def explain(self, section: str, reason: str, keys: list[str] | None = None) -> None:
        """Give every still-None key of `section` (or of `keys`) this reason."""
        for key in keys or list(self.sections[section]):
            if self.sections[section][key] is None:
                self.reasons.setdefault(f"{section}.{key}", reason)

    def to_dict(self) -> dict:
        """Sections + null_reasons (every None has one)."""
        for section, values in self.sections.items():
            for key, v in values.items():
                if v is None:
                    self.reasons.setdefault(f"{section}.{key}", "not computable from this run")
        return {**self.sections, "null_reasons": dict(sorted(self.reasons.items()))}


# ------------------------------------------------------------------------------------------- inputs


def bag_topics(bag: Path) -> dict[str, str]:
    """{topic: message type} of a bag (UserError naming the bag if it cannot be read)."""
    from doe_ros.ros.bagfile import summarize

    return {t.name: t.msgtype for t in summarize(bag).topics}


def camera_topic(bag: Path) -> tuple[str, str]:
    """(camera topic, its type) of a bag; UserError listing the bag's topics when it has none."""
    types = bag_topics(bag)
    for name in CAMERA_TOPICS:
        if types.get(name) in IMAGE_TYPES:
            return name, types[name]
    images = sorted(n for n, t in types.items() if t in IMAGE_TYPES)
    if not images:
        listing = ", ".join(f"{n} ({t})" for n, t in sorted(types.items())) or "none"
        raise UserError(f"bag {str(bag)!r} has no camera topic (sensor_msgs/msg/Image or CompressedImage); "
                        f"its topics: {listing}")
    return images[0], types[images[0]]


def resolve_model(spec: str, out: Path) -> tuple[Path, dict]:
    """A checkpoint folder for the nodes: given, the built-in one, or an untrained one written into `out`."""
    from doe_ros.eval.dataset import RANDOM_MODELS, RANDOM_SEED

    if spec in RANDOM_MODELS:
        from doe_ros.model.config import DoeConfig
        from doe_ros.model.world_model import DoeWorldModel

        preset = RANDOM_MODELS[spec]
        path = out / f"untrained_{preset}"
        if not (path / "config.json").is_file():
            DoeWorldModel.random_init(getattr(DoeConfig, preset)(), seed=RANDOM_SEED).save_pretrained(path)
        return path, {"name": f"random-init {preset} (seed {RANDOM_SEED})", "untrained": True, "path": str(path)}
    from doe_ros.ros.demo import resolve_model as demo_model

    path, untrained = demo_model(spec or None)
    if not (path / "config.json").is_file():
        raise UserError(f"model {str(path)!r} is not a checkpoint folder (no config.json); expected a folder written "
                        "by save_pretrained, or 'random' / 'random-tiny'")
    return path, {"name": path.name, "untrained": untrained, "path": str(path)}


# ------------------------------------------------------------------------------------------- the ROS run


def run_nodes(cfg: ReplayConfig, model: Path, camera: str, camera_type: str, outputs: Path) -> dict:
    """Play the bag into in-process nodes and record their outputs into `outputs`; returns node counters."""
    from doe_ros.ros.bag_play import BagPlayer, PlayOptions
    from doe_ros.ros.bag_record import BagRecorder
    from doe_ros.ros.bringup import create_nodes, executor_threads
    from doe_ros.ros.demo import LockstepReplay, frames_handled, node_idle
    from doe_ros.ros.env import RosProcess

    image_topic = camera[: -len(COMPRESSED_SUFFIX)] if camera_type.endswith("CompressedImage") else camera
    ros_args = ["--ros-args", "-p", f"model_path:={model}", "-p", f"horizon:={HORIZON}",
                "-p", f"image_topic:={image_topic}", "-p", f"device:={cfg.device}"]
    with RosProcess("doe_replay", num_threads=executor_threads(3) + 1) as proc:
        nodes = create_nodes(context=proc.context, cli_args=ros_args)
        for node in nodes:
            proc.adopt(node)  # destroyed when proc closes, after its executor stopped
        recorder = None
        try:
            recorder = BagRecorder(proc.node, outputs, list(RECORDED)).start()
            if not recorder.wait_ready(RECORDER_READY_S):
                raise UserError(f"the nodes' topics {recorder.missing} did not appear within {RECORDER_READY_S} s")
            _wait(lambda: all(s.get_publisher_count() > 0 for s in recorder.subscriptions), MATCH_S)
            if cfg.rate > 0:
                played = (camera, ODOM_TOPIC) if ODOM_TOPIC in bag_topics(Path(cfg.bag)) else (camera,)
                player = BagPlayer(cfg.bag, proc.node, PlayOptions(rate=cfg.rate, topics=played, match_all=True,
                                                                  match_timeout_s=MATCH_S))
                player.play()
                _wait(lambda: all(node_idle(n) for n in nodes), cfg.frame_timeout_s)
            else:
                replay = LockstepReplay(proc.node, Path(cfg.bag), camera_topic=camera)
                replay.wait_for_subscribers(len(nodes), timeout=MATCH_S)
                replay.play(lambda n: all(frames_handled(node) >= n for node in nodes), timeout=cfg.frame_timeout_s)
            counters = {n.get_name(): n.counters.snapshot() for n in nodes}
            planner, perception, predictor = (counters.get(k, {}) for k in ("planner", "perception", "predictor"))
            expected = {TOPICS["plan"]: planner.get("processed", 0), TOPICS["markers"]: planner.get("processed", 0),
                        TOPICS["description"]: perception.get("processed", 0),
                        TOPICS["imagined"]: predictor.get("processed", 0) * HORIZON}
            _wait(lambda: all(recorder.counts.get(t, 0) >= n for t, n in expected.items()), SETTLE_S)
            counts = recorder.stop()
            recorder = None
        finally:
            if recorder is not None:
                recorder.abort()
    return {"nodes": counters, "recorded": counts}


def _wait(predicate, timeout: float) -> bool:
    import threading

    deadline = time.monotonic() + timeout
    event = threading.Event()
    while not predicate():
        if time.monotonic() > deadline:
            return False
        event.wait(0.02)
    return True


# ------------------------------------------------------------------------------------------- reading outputs


def read_outputs(outputs: Path) -> dict:
    """The recorded outputs in recording order: plans, marker texts, descriptions, imagined frames."""
    from rosbags.typesys import Stores, get_typestore

    from doe_ros.data.bag import decode_image, yaw_of
    from doe_ros.ros.bagfile import read_messages

    ts = get_typestore(Stores.ROS2_JAZZY)
    out: dict = {"plans": [], "markers": [], "descriptions": [], "imagined": []}
    for msg in read_messages(outputs):
        m = ts.deserialize_cdr(msg.data, msg.msgtype)
        if msg.topic == TOPICS["plan"]:
            poses = [(p.pose.position.x, p.pose.position.y, yaw_of(p.pose.orientation)) for p in m.poses]
            out["plans"].append((_ns(m.header.stamp), np.array(poses, dtype=np.float64).reshape(-1, 3)))
        elif msg.topic == TOPICS["markers"]:
            for marker in m.markers:
                if marker.text:
                    out["markers"].append((_ns(marker.header.stamp), marker.text))
        elif msg.topic == TOPICS["description"]:
            out["descriptions"].append(m.data)
        elif msg.topic == TOPICS["imagined"]:
            out["imagined"].append((_ns(m.header.stamp), decode_image(m, msg.msgtype, f"{outputs} {msg.topic}")))
    return out


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# ------------------------------------------------------------------------------------------- scoring


def score(episode, alignment, metrics: Metrics, meteor: bool) -> dict:
    """Fill `metrics` from the aligned outputs; returns per-frame details for the report."""
    from doe_ros.data.schema import FRAME_PERIOD_NS
    from doe_ros.eval.align import match_stamp
    from doe_ros.eval.dataset import constant_velocity_baseline
    from doe_ros.eval.metrics import PlanningAccumulator, caption_scores, fact_accuracy, psnr, ssim
    from doe_ros.eval.metrics.facts import DEFAULT_FACTS
    from doe_ros.eval.metrics.planning import l2_errors
    from doe_ros.model.image import fit_image

    samples = {s.stamp_ns: s for s in episode.samples}
    detail: dict = {"l2_per_frame": {}}
    # planning
    acc, cv_acc = PlanningAccumulator(), PlanningAccumulator()
    has_gt = [s for s in episode.samples if s.future_valid.any()]
    for stamp, plan in sorted(alignment.plans.items()):
        s = samples[stamp]
        steps = len(s.future_plan)
        if len(plan) < steps:
            continue
        pred = plan[None, :steps]
        acc.add(pred, s.future_plan[None], s.future_valid[None], [list(s.agents)])
        cv_acc.add(constant_velocity_baseline(s, steps)[None], s.future_plan[None], s.future_valid[None],
                   [list(s.agents)])
        if s.future_valid.all():
            detail["l2_per_frame"][stamp] = l2_errors(pred, s.future_plan[None])[0].tolist()
    if not has_gt:
        reason = "the bag has no ground-truth plan (/doe/gt/plan)"
    elif not alignment.plans:
        reason = "no plan of the planner could be aligned to an input frame"
    else:
        reason = "no frame with a plan has all 6 future gt waypoints (VAD rule: such samples are skipped)"
    metrics.set("planning", acc.compute())
    metrics.set("planning_constant_velocity", cv_acc.compute())
    metrics.explain("planning", reason)
    metrics.explain("planning_constant_velocity", reason if has_gt else "the bag has no ground-truth plan")
    # descriptions
    pairs = {k: (t, samples[k].description) for k, t in alignment.descriptions.items() if samples[k].description}
    metrics.sections["description"]["num_samples"] = float(len(pairs))
    if pairs:
        scores = caption_scores({str(k): t for k, (t, _) in pairs.items()},
                                {str(k): [r] for k, (_, r) in pairs.items()}, meteor=meteor)
        metrics.set("description", scores)
        for key, why in scores["skipped"].items():
            metrics.explain("description", why, [key])
        specs = [s for s in DEFAULT_FACTS if s.key in DESCRIPTION_FACTS]
        truth = [samples[k].facts for k in pairs]
        if any(any(t.get(s.key) is not None for s in specs) for t in truth):
            facts = fact_accuracy([stated_facts(t) for t, _ in pairs.values()], truth, specs)
            metrics.set("description", {"fact_accuracy": facts["overall"],
                                        **{f"fact_{k}": v["accuracy"] for k, v in facts["per_fact"].items()}})
            metrics.explain("description", "the ground truth never states this fact in the evaluated frames")
        else:
            metrics.explain("description", "the bag has no frame facts (/doe/gt/frame)",
                            ["fact_accuracy", *[f"fact_{f}" for f in DESCRIPTION_FACTS]])
    else:
        metrics.explain("description", "the bag has no ground-truth description (/doe/gt/description)"
                        if not any(s.description for s in episode.samples)
                        else "no description could be aligned to an input frame")
    # imagined frames
    stamps = sorted(samples)
    step_ns = FRAME_PERIOD_NS  # imagined frame k is stamped +k * 0.5 s
    detail["imagined"] = {}
    for k in IMAGINE_STEPS:
        t = f"{0.5 * k:.1f}s"
        model_p, model_s, last_p, last_s = [], [], [], []
        for stamp, frames in sorted(alignment.imagined.items()):
            target = match_stamp(stamps, stamp + k * step_ns)
            if k not in frames or target is None:
                continue
            img = frames[k]
            h, w = img.shape[:2]
            real = fit_image(samples[target].image, w, h)
            last = fit_image(samples[stamp].image, w, h)
            model_p.append(psnr(img, real))
            model_s.append(ssim(img, real))
            last_p.append(psnr(last, real))
            last_s.append(ssim(last, real))
            detail["imagined"].setdefault(stamp, {})[k] = real
        metrics.set("imagined", {f"psnr_{t}": _finite_mean(model_p), f"ssim_{t}": _finite_mean(model_s),
                                 f"copy_last_psnr_{t}": _finite_mean(last_p),
                                 f"copy_last_ssim_{t}": _finite_mean(last_s), f"num_samples_{t}": float(len(model_p))})
        if not alignment.imagined:
            why = "no imagined frame could be aligned to an input frame"
        elif not model_p:
            why = f"no input frame has a bag frame {0.5 * k:.1f} s later to compare with"
        else:
            why = "every compared pair was identical (PSNR +inf)"
        metrics.explain("imagined", why, [f"psnr_{t}", f"ssim_{t}", f"copy_last_psnr_{t}", f"copy_last_ssim_{t}"])
    return detail


def _finite_mean(values: list[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else None


# ------------------------------------------------------------------------------------------- report


def write_report(out: Path, result: dict, episode, alignment, detail: dict) -> Path:
    """report.md with the metric tables, bird's-eye plans, L2 vs horizon, frame strips and descriptions."""
    from doe_ros.eval.plots import bev_grid_figure, horizon_figure, strip_figure
    from doe_ros.eval.report import MarkdownReport

    rep = MarkdownReport(out, f"doe-ros replay: {Path(result['bag']).name}")
    model = result["model"]
    rep.text(f"Model `{model['name']}`" + (" — UNTRAINED (random init): a floor, not a result" if model["untrained"]
                                           else "") + f"; {result['counts']['inputs']} input frames; mode "
             f"{result['mode']}; outputs recorded to `outputs/`.")
    m = result["metrics"]
    rep.heading("Planning")
    rows = [[name, *[m[sec][f"l2_{k}s"] for k in (1, 2, 3)], m[sec]["l2_avg"], m[sec]["l2_3s_uniad"],
             m[sec]["collision_avg"], m[sec]["collision_doe1_avg"], m[sec]["num_samples"]]
            for name, sec in (("model", "planning"), ("constant-velocity", "planning_constant_velocity"))]
    rep.table(["policy", "L2 1s", "L2 2s", "L2 3s", "L2 avg", "L2 3s (UniAD)", "coll. avg (ST-P3)",
               "coll. avg (Doe-1)", "samples"], rows)
    rep.text("L2 columns use the averaged ST-P3/VAD/Doe-1 convention unless marked UniAD (per-step).")
    series = {"model": {f"{k}s": m["planning"][f"l2_{k}s"] for k in (1, 2, 3)},
              "constant-velocity": {f"{k}s": m["planning_constant_velocity"][f"l2_{k}s"] for k in (1, 2, 3)}}
    rep.figure(horizon_figure(series, "L2 (m, averaged)", "L2 vs horizon"), "l2_vs_horizon")
    samples = {s.stamp_ns: s for s in episode.samples}
    t0 = alignment.inputs[0] if alignment.inputs else 0
    panels = [dict(plan=alignment.plans.get(k), gt=samples[k].future_plan, gt_valid=samples[k].future_valid,
                   agents=samples[k].agents, title=f"t={(k - t0) / 1e9:.1f}s")
              for k in alignment.inputs if k in alignment.plans or samples[k].future_valid.any()]
    per = BEV_PANELS_PER_FIGURE
    picks = panels[:: max(1, len(panels) // (per * BEV_FIGURES) + 1)] if len(panels) > per * BEV_FIGURES else panels
    for i in range(0, len(picks), per):
        rep.figure(bev_grid_figure(picks[i:i + per]), f"bev_{i // per:02d}",
                   "plan (green) vs gt (blue), ego red, agents grey with dotted futures (x forward = up)")
    rep.heading("Imagined frames")
    im = m["imagined"]
    rep.table(["horizon", "PSNR", "SSIM", "copy-last PSNR", "copy-last SSIM", "pairs"],
              [[f"+{0.5 * k:.1f}s", im[f"psnr_{0.5 * k:.1f}s"], im[f"ssim_{0.5 * k:.1f}s"],
                im[f"copy_last_psnr_{0.5 * k:.1f}s"], im[f"copy_last_ssim_{0.5 * k:.1f}s"],
                im[f"num_samples_{0.5 * k:.1f}s"]] for k in IMAGINE_STEPS])
    keys = [k for k in alignment.inputs if k in alignment.imagined]
    keys = keys[:: max(1, len(keys) // STRIP_COLUMNS + (len(keys) % STRIP_COLUMNS > 0))][:STRIP_COLUMNS]
    if keys:
        rows = [("input", [samples[k].image for k in keys])]
        for step in IMAGINE_STEPS:
            rows.append((f"imagined +{0.5 * step:.1f}s", [alignment.imagined[k].get(step) for k in keys]))
            rows.append((f"bag +{0.5 * step:.1f}s", [detail["imagined"].get(k, {}).get(step) for k in keys]))
        rep.figure(strip_figure(rows, [f"t={(k - t0) / 1e9:.1f}s" for k in keys]), "frames")
    rep.heading("Descriptions")
    d = m["description"]
    rep.table(["BLEU-4", "ROUGE-L", "CIDEr-D", "METEOR", "fact accuracy", "frames"],
              [[d["BLEU-4"], d["ROUGE-L"], d["CIDEr-D"], d["METEOR"], d["fact_accuracy"], d["num_samples"]]])
    shown = [k for k in alignment.inputs if k in alignment.descriptions][:TEXT_ROWS]
    rep.table(["t", "generated", "ground truth"],
              [[f"{(k - t0) / 1e9:.1f}s", alignment.descriptions[k], samples[k].description or "—"] for k in shown])
    rep.heading("Alignment")
    if alignment.unaligned:
        rep.text(f"{len(alignment.unaligned)} outputs/inputs could not be aligned:")
        rep.table(["topic", "stamp (ns)", "why"], [[u.topic, u.stamp_ns, u.reason] for u in alignment.unaligned])
    else:
        rep.text("Every input frame got a plan and every output matched an input frame.")
    if m["null_reasons"]:
        rep.heading("Metrics not computed")
        rep.table(["metric", "why"], list(m["null_reasons"].items()))
    return rep.save()


# ------------------------------------------------------------------------------------------- entry points


def replay(cfg: ReplayConfig) -> dict:
    """The whole replay evaluation; returns what metrics.json holds."""
    from doe_ros.data.bag import read_episode
    from doe_ros.data.schema import FRAME_PERIOD_NS
    from doe_ros.eval.align import align
    from doe_ros.eval.report import write_json
    from doe_ros.ros.env import prepare_ros_environment

    bag, out = Path(cfg.bag), Path(cfg.out)
    if cfg.rate < 0:
        raise UserError(f"--rate {cfg.rate} is negative; expected 0 (lockstep) or a speed factor > 0")
    camera, camera_type = camera_topic(bag)            # one line naming the bag's topics if it has none
    episode = read_episode(bag, camera_topic=camera)
    outputs = out / "outputs"
    if outputs.exists():
        raise UserError(f"{outputs} exists already; pass another --out or remove it")
    out.mkdir(parents=True, exist_ok=True)
    model, model_info = resolve_model(cfg.model, out)
    prepare_ros_environment()
    started = time.perf_counter()
    run_info = run_nodes(cfg, model, camera, camera_type, outputs)
    seconds = time.perf_counter() - started
    recorded = read_outputs(outputs)
    alignment = align([s.stamp_ns for s in episode.samples], recorded["plans"], recorded["markers"],
                      recorded["descriptions"], recorded["imagined"], step_ns=FRAME_PERIOD_NS, horizon=HORIZON)
    _explain_drops(alignment, run_info["nodes"], cfg.rate)
    metrics = Metrics()
    detail = score(episode, alignment, metrics, cfg.meteor)
    result = {
        "bag": str(bag), "camera_topic": camera, "model": model_info, "config": asdict(cfg),
        "mode": "lockstep" if cfg.rate <= 0 else f"real time x {cfg.rate:g}", "seconds": seconds,
        "counts": {"inputs": len(episode.samples), "plans": len(alignment.plans),
                   "descriptions": len(alignment.descriptions), "imagined_sets": len(alignment.imagined),
                   "recorded": run_info["recorded"]},
        "nodes": run_info["nodes"], "frames_per_s": len(episode.samples) / seconds if seconds > 0 else None,
        "metrics": metrics.to_dict(),
        "unaligned": [u.to_dict() for u in alignment.unaligned],
        "l2_per_frame": {str(k): v for k, v in detail["l2_per_frame"].items()},
    }
    write_json(out / "metrics.json", result)
    write_report(out, result, episode, alignment, detail)
    return result


def _explain_drops(alignment, nodes: dict, rate: float) -> None:
    """Say why an input has no output when a node dropped frames (a model slower than the playback)."""
    from doe_ros.eval.align import Unaligned

    planner = nodes.get("planner", {})
    if not planner.get("dropped"):
        return
    note = (f" (the planner dropped {planner['dropped']} of {planner['received']} frames: the model is slower "
            f"than real time x {rate:g}; --rate 0 answers every frame)")
    alignment.unaligned = [Unaligned(u.topic, u.stamp_ns, u.reason + note) if u.reason.startswith("no plan") else u
                           for u in alignment.unaligned]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros replay BAG --out DIR [--rate R] [--model M]`."""
    parser.add_argument("bag", help="bag with a camera topic (ground-truth topics optional)")
    parser.add_argument("--out", required=True, help="output folder (outputs bag, metrics.json, report.md)")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="0 (default) = lockstep, every frame answered; R > 0 = real time x R (frames may drop)")
    parser.add_argument("--model", default="", help="checkpoint folder, 'random' / 'random-tiny' (untrained); "
                        "default: the built-in model")
    parser.add_argument("--no-meteor", action="store_true", help="skip METEOR (saves the JVM start)")
    parser.add_argument("--device", default="cpu", help="the nodes' torch device (cpu, cuda, cuda:N, mps)")


def run(args: argparse.Namespace) -> int:
    """Replay, score, report; prints a one-line JSON summary."""
    from doe_ros.eval.report import jsonable

    result = replay(ReplayConfig(bag=args.bag, out=args.out, model=args.model, rate=args.rate,
                                 meteor=not args.no_meteor, device=args.device))
    m = result["metrics"]
    print(json.dumps(jsonable({"report": str(Path(args.out) / "report.md"), "counts": result["counts"],
                               "l2_avg": m["planning"]["l2_avg"], "collision_avg": m["planning"]["collision_avg"],
                               "ROUGE-L": m["description"]["ROUGE-L"],
                               "fact_accuracy": m["description"]["fact_accuracy"],
                               "psnr_0.5s": m["imagined"]["psnr_0.5s"], "unaligned": len(result["unaligned"])}),
                     sort_keys=True))
    return 0
