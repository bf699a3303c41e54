"""`make demo` / `ervla demo`: the end-to-end path that exists today, on the embedded default.

scripted-expert demonstrations in the MuJoCo tabletop (`ervla.envs.tabletop`, written as LeRobot v3 by
parallel workers) -> read back through `open_source` -> validate and inspect -> normalization stats -> an
overlay picture of GT boxes and the projected gripper path, drawn from the *re-read* dataset so that the
picture checks the round trip and the calibration too -> Embodied-CoT annotation of every frame
(`ervla.annotate`) -> a contact sheet of the annotations -> training shards that join frames with their CoT ->
a tiny ERVLA (a random tiny Qwen3-VL built locally) trained with the learn-cpu recipe on scripted
demonstrations of one fixed-layout task (clearing/basic/red_can) -> the checkpoint loaded as a policy and run
closed loop on unseen episode seeds, beside the scripted expert and a random policy under the same step budget
and stop rule; success and progress decided by the simulator. With the default 1500 steps the policy places
the can in some of its unseen, start-jittered episodes (measured on 2 cores: 5/10, SR 0.50 [0.24, 0.76], 17.7
min end to end; benchmarks/learning.py measures the same recipe at other budgets). `--source synthetic` swaps
the simulator for pinhole-drawn synthetic episodes (debug-cpu for 20 steps, no rollout then)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from ervla.annotate.project import tool_points
from ervla.annotate.viz import draw_overlay
from ervla.data.episode import Episode, validate
from ervla.data.report import InspectArgs, inspect_dataset
from ervla.data.source import open_source
from ervla.data.synthetic import make_episode
from ervla.geometry import project_points
from ervla.io_utils import atomic_path
from ervla.progress import progress_bar

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoArgs:
    """End to end on the embedded default: simulate -> LeRobot v3 -> inspect -> stats -> overlay ->
    annotate -> shards -> train a tiny ERVLA (learn-cpu) on a fixed-layout task -> closed-loop evaluation
    against the scripted expert and a random policy on the same budget."""

    out: Path = Path("runs/demo")  # output folder (dataset, stats, pictures, corpus, backbone, train, eval)
    # "sim": MuJoCo tabletop scripted experts; "synthetic": pinhole-drawn episodes (no rollout then)
    source: Literal["sim", "synthetic"] = "sim"
    family: str = "drawer"  # sim task family ("drawer", "clearing", "all")
    tier: str = "basic"  # sim tier ("basic", "distractors", "semantic", "long_horizon", "all")
    episodes: int = 4  # number of episodes to generate
    workers: int = 2  # parallel simulator processes
    length: int = 40  # steps per synthetic episode (the simulator's experts decide their own length)
    seed: int = 0  # seed of the first episode; episode i uses seed + i
    overwrite: bool = True  # replace an earlier demo output
    # steps of the learn-cpu recipe on the fixed-layout task (sim source; ~0.3 s each on one CPU core: by
    # 1500 the policy places the can) or of debug-cpu on the synthetic corpus (capped at 20);
    # 0 = stop after annotation
    train_steps: int = 1500
    eval_episodes: int = 10  # closed-loop episodes of the trained policy and of the reference policies


def overlay_sheet(ep: Episode, steps: int = 4, scale: int = 3) -> np.ndarray:
    """Static-camera frames at evenly spaced steps with GT boxes, gripper point and its future path."""
    from ervla.viz.pictures import colours_for, sheet

    tiles, captions = [], []
    ts = np.linspace(0, ep.length - 1, steps).round().astype(int)
    arm = next(iter(ep.arms.values()))
    tool = tool_points(arm.ee_pos, arm.ee_rot, np.asarray(arm.tcp_offset, dtype=np.float64))
    cams = [c for c in ep.cameras.values() if not c.is_wrist and c.calibrated]
    shown = {
        c.name: [{o: b[t] for o, b in (ep.boxes or {}).get(c.name, {}).items()} for t in ts] for c in cams
    }
    objects = sorted(
        {o for per_t in shown.values() for bs in per_t for o, b in bs.items() if np.isfinite(b).all()}
    )
    colours = colours_for(objects)  # one colour per object in every tile and the legend
    for cam in cams:
        uv, _ = project_points(tool, cam.K, cam.T_world_cam)
        for t, boxes in zip(ts, shown[cam.name], strict=True):
            frame = ep.frames[cam.name][t]
            tiles.append(
                draw_overlay(frame, boxes, points=uv[t:], gripper=uv[t], scale=scale, colours=colours)
            )
            captions.append(f"{cam.name}  t={t}/{ep.length - 1}  ({t / ep.fps:.1f} s)")
    title = f"episode {ep.episode_id}: {ep.instruction} -- ground-truth boxes and the projected gripper path"
    return sheet(tiles, columns=steps, captions=captions, title=title, objects=objects, colours=colours)


def _write_source(args: DemoArgs, root: Path) -> Path:
    if args.source == "sim":
        from ervla.envs.tabletop.generate import GenerateArgs, generate

        gen = GenerateArgs(
            family=args.family,
            tier=args.tier,
            episodes=args.episodes,
            seed=args.seed,
            out=root,
            workers=args.workers,
            overwrite=args.overwrite,
        )
        return generate(gen)
    from ervla.data.lerobot import write_lerobot_dataset

    episodes = [
        validate(make_episode(args.seed + i, length=args.length, episode_id=str(i)))
        for i in progress_bar(range(args.episodes), desc="generate episodes")
    ]
    return write_lerobot_dataset(episodes, root, overwrite=args.overwrite)


def run_demo(args: DemoArgs) -> None:
    """Run every stage; raise on the first failure (a demo that half-works is worse than none)."""
    from ervla.data.stats import compute_stats

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    root = _write_source(args, out / "dataset")  # the writer logs where it wrote

    src = open_source(root)
    if inspect_dataset(InspectArgs(dataset=root, episodes=args.episodes, require_calibration=True)) != 0:
        raise RuntimeError(f"the demo dataset {root} has invalid episodes; see the problems listed above")
    stats = compute_stats(iter(src), progress=True)
    stats.save(out / "norm_stats.json")
    log.info("normalization stats written to %s", out / "norm_stats.json")

    with atomic_path(out / "overlay.png", suffix=".png") as tmp:
        Image.fromarray(overlay_sheet(src.episode(0))).save(tmp, format="PNG")
    log.info("overlay of GT boxes and projected gripper path written to %s", out / "overlay.png")

    from ervla.annotate.runner import annotate_dataset
    from ervla.annotate.viz import write_episode_pictures

    s = annotate_dataset(root, workers=args.workers, overwrite=True)
    if not s.complete:
        raise RuntimeError(f"annotation of {root} did not finish; see {s.out}/report.json")
    write_episode_pictures(root, episodes=(0,), mp4=False, out=out / "annotations")
    log.info("annotation contact sheet written to %s", out / "annotations")

    if args.train_steps > 0:
        from ervla.annotate.schema import load_annotations
        from ervla.data.corpus import convert_dataset

        # the showcase dataset's shards: what the README's `ervla train --preset debug-cpu` reads
        corpus = convert_dataset(
            root, str(out / "corpus"), "demo", annotations=load_annotations(s.out, by="id")
        )
        if args.source == "sim":
            learn_and_evaluate(args)
        else:
            train_tiny(args, corpus)


# the fixed-layout task the demo's policy learns: one layout, one demonstration style (benchmarks/learning.py
# measures the same recipe, and a randomized variant)
LEARN_TASK, LEARN_DEMOS, LEARN_STYLE = "clearing/basic/red_can", 8, 7
DEMO_START_JITTER = "robot_init=0.03"  # evaluation starts within ~3 mm / 0.9 deg of the demonstrated one


def learn_and_evaluate(args: DemoArgs) -> None:
    """Scripted demonstrations of one fixed-layout task -> learn-cpu for `train_steps` -> the checkpoint
    (choice head, gripper snapped) closed loop on unseen seeds beside the scripted expert and a random
    policy under the same step budget and stop rule; report.json + plot under out/eval, with the protocol
    record (`ervla.eval.protocol.tabletop_protocol`) and its line printed after the table."""
    from ervla.eval.args import policy_settings
    from ervla.eval.config import EvalConfig
    from ervla.eval.protocol import protocol_line, tabletop_protocol
    from ervla.eval.references import evaluate_references
    from ervla.eval.report import write_report
    from ervla.eval.runner import evaluate
    from ervla.experiments.stages import build_sim_corpus
    from ervla.model.vlm.tiny import build_tiny_checkpoint
    from ervla.policy import ErvlaPolicy, read_saved_config
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.trainer import Trainer

    backbone = args.out / "tiny-backbone"
    if not (backbone / "config.json").exists():
        build_tiny_checkpoint(backbone)
    corpus = build_sim_corpus(args.out / "learn", LEARN_TASK, 0.0, LEARN_DEMOS, args.seed, LEARN_STYLE,
                              workers=args.workers)  # fmt: skip
    steps = args.train_steps
    cfg = get_train_preset(
        "learn-cpu",
        [f"model.backbone.model_id={backbone}", f"output_dir={args.out / 'train'}", f"steps={steps}",
         f"checkpoint.every={steps}", "checkpoint.keep_last=1", "val.every=0"],
    )  # fmt: skip
    cfg = replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("learn", corpus, 1.0),)))
    log.info("training learn-cpu for %d steps on %s (fixed layout): ~0.4-0.6 s per step on 2 cores", steps,
             LEARN_TASK)  # fmt: skip
    records = Trainer(cfg).fit()
    log.info("trained %d steps: loss %.3f -> %.3f", len(records), records[0]["loss"], records[-1]["loss"])
    ckpt = resolve_checkpoint("latest", cfg.output_dir)
    # the choice head: at this CPU scale its best-scored candidate is a little more precise than the DiT's
    # flow samples (benchmarks/learning.py measures both). It is deterministic, so from one fixed start
    # every episode would replay one rollout: the starts are jittered by ~3 mm (robot_init=0.03) to make
    # the episodes, and the interval, independent
    # the saved PolicyConfig's head changed (a fresh PolicyConfig would drop the recipe's snapping / clipping)
    policy = ErvlaPolicy.load(ckpt, cfg=replace(read_saved_config(ckpt), head="choice"))
    ecfg = EvalConfig(tasks=LEARN_TASK, episodes=args.eval_episodes, seed=100_000, layout_spread=0.0,
                      perturbations=DEMO_START_JITTER, cameras=policy.processor.cfg.views,
                      progress=True)  # fmt: skip
    result = evaluate(policy, ecfg)
    refs = evaluate_references(ecfg)
    # the settings behind the number (one task, fixed layout, choice head, the recipe's snapping): every
    # departure from the tabletop's standard protocol, recorded and printed as `ervla eval` does
    protocol = tabletop_protocol(ecfg, policy)
    paths = write_report(result, args.out / "eval", references=refs, title=f"demo: {LEARN_TASK}",
                         policy=policy_settings(policy), protocol=protocol)  # fmt: skip
    report_rollout(result, refs)
    print(protocol_line(protocol), flush=True)
    log.info("evaluation report and SR/PS plot written to %s", paths["report"].parent)


def report_rollout(result, refs) -> None:
    """The table of the trained policy beside the references, on stdout, then one log line of the result."""
    from ervla.eval.metrics import wilson
    from ervla.eval.report import format_summary

    ref_summaries = {n: r.summary() for n, r in refs.items()}
    # a table goes to stdout whole: inside a log line it was prefixed, wrapped at 80 columns and unreadable
    print(f"closed-loop rollout of the trained policy (SR = success rate, PS = progress score):\n"
          f"{format_summary(result.summary(), ref_summaries)}", flush=True)  # fmt: skip
    ok = sum(r.success for r in result.records)
    n = len(result.records)
    lo, hi = wilson(ok, n)
    log.info(
        "trained policy: %d/%d successes on unseen seeds with starts jittered by %s (SR %.2f, 95%% CI "
        "[%.2f, %.2f]); scripted expert on the same tasks and seeds: success rate %.2f; random policy: %.2f",
        ok, n, DEMO_START_JITTER, ok / n, lo, hi, ref_summaries["expert"]["overall"]["success_rate"],
        ref_summaries["random"]["overall"]["success_rate"],
    )  # fmt: skip


def train_tiny(args: DemoArgs, corpus: str) -> Path:
    """debug-cpu for at most 20 steps on the synthetic demo corpus (no simulator to evaluate it in)."""
    from ervla.model.vlm.tiny import build_tiny_checkpoint
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import apply_overrides, get_train_preset
    from ervla.train.trainer import Trainer

    backbone = args.out / "tiny-backbone"
    if not (backbone / "config.json").exists():
        build_tiny_checkpoint(backbone)
    steps = min(args.train_steps, 20)
    cfg = apply_overrides(
        get_train_preset("debug-cpu"),
        [
            f"model.backbone.model_id={backbone}",
            f"output_dir={args.out / 'train'}",
            f"steps={steps}",
            f"checkpoint.every={steps}",
            f"val.every={steps}",
        ],
    )
    cfg = replace(cfg, data=replace(cfg.data, corpora=(replace(cfg.data.corpora[0], path=corpus),)))
    records = Trainer(cfg).fit()
    log.info("trained %d steps: loss %.3f -> %.3f", len(records), records[0]["loss"], records[-1]["loss"])
    return resolve_checkpoint("latest", cfg.output_dir)
