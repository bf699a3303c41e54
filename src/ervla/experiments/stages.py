"""Stages the experiments share (the ablation study, the backbone study, the demo): a simulator corpus, a
checkpoint's closed-loop evaluation cached beside its run, and the summary of episode records."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Protocol

import numpy as np

from ervla.eval.metrics import wilson
from ervla.io_utils import atomic_write_json

# the full ERVLA learns CoT with reasoning dropout (learn-cpu alone trains without CoT text, for speed)
BASE_OVERRIDES = ("model.cot=true", "model.processor.p_cot=0.5")


class EvalSettings(Protocol):
    """What a study's evaluation reads from its arguments (`ervla.study.StudyArgs` has them all)."""

    tasks: str  # simulator tasks of the evaluation
    layout_spread: float  # object placement: 0 one fixed layout, 1 fully randomized
    execute_steps: int  # actions executed per chunk before re-querying
    perturbations: str  # evaluation perturbations ("" = none)
    num_envs: int  # episodes run in lockstep
    noise_scale: float  # the DiT's flow sampling noise


def build_sim_corpus(
    out: Path,
    tasks: str,
    spread: float,
    demos: int,
    seed: int = 0,
    expert_seed: int | None = None,
    image_size: tuple[int, int] = (128, 128),
    workers: int = 1,
    action_noise: float = 0.0,
    perturbations: str = "",
) -> str:
    """Scripted-expert demonstrations -> Embodied-CoT annotations -> training shards (cached in `out`).
    action_noise: DART noise of the demonstrations (m); perturbations: e.g. "robot_init=0.1" (start-pose
    jitter), both ways to show a cloned policy states off the single demonstrated path."""
    from ervla.annotate.runner import annotate_dataset
    from ervla.annotate.schema import load_annotations
    from ervla.data.corpus import convert_dataset
    from ervla.sim.generate import GenerateArgs, generate

    shards = out / "corpus"
    if (shards / "corpus.json").exists():
        return str(shards)
    dataset = out / "demos"
    if not (dataset / "meta" / "info.json").exists():
        generate(GenerateArgs(tasks=tasks, layout_spread=spread, episodes=demos, seed=seed, out=dataset,
                              workers=workers, image_size=image_size, expert_seed=expert_seed,
                              action_noise=action_noise, perturbations=perturbations,
                              overwrite=True))  # fmt: skip
    s = annotate_dataset(dataset, workers=1, overwrite=True)
    if not s.complete:
        raise RuntimeError(f"annotation of {dataset} did not finish; see {s.out}/report.json")
    # our own expert's data: its rare saturated corrections (e.g. the wrist rolling back while a finger pushes
    # on a bottle, 0.15 rad/step in a column that is 0 in >99.5% of rows) are real motion, not corruption
    return convert_dataset(dataset, str(shards), dataset.name, annotations=load_annotations(s.out, by="id"),
                           accept_outliers=True)  # fmt: skip


def evaluate_checkpoint(
    args: EvalSettings,
    ckpt: Path,
    mode: str,
    episodes: int,
    max_steps: int | None,
    head: str = "flow",
    instructions: str = "own",
) -> list[dict]:
    """Episode records of one checkpoint in one mode, cached beside the run (keyed by every setting that
    changes them): a study that is stopped, or rerun with more rows, does not evaluate a run twice.
    head: "flow" (the DiT) or "choice"; instructions: "own" or "shuffled" (the control, `EvalConfig`)."""
    from ervla.eval.runner import EvalConfig, evaluate
    from ervla.policy import ErvlaPolicy, PolicyConfig

    setting = {"mode": mode, "episodes": episodes, "seed": 100_000, "tasks": args.tasks,
               "layout_spread": args.layout_spread, "max_steps": max_steps,
               "execute_steps": args.execute_steps, "perturbations": args.perturbations,
               "num_envs": args.num_envs}  # fmt: skip
    if args.noise_scale != 1.0:  # keyed only off its default, so caches written before the field still hit
        setting["noise_scale"] = args.noise_scale
    if head != "flow":  # the same: keyed only off the defaults
        setting["head"] = head
    if instructions != "own":
        setting["instructions"] = instructions
    key = hashlib.sha256(json.dumps(setting, sort_keys=True).encode()).hexdigest()[:16]
    cache = ckpt.parent.parent / "eval" / f"{re.sub(r'[^a-z0-9]+', '-', mode)}-{key}.json"
    if cache.exists():
        return json.loads(cache.read_text())["records"]
    policy = ErvlaPolicy.load(
        ckpt, cfg=PolicyConfig(mode=mode, noise_scale=args.noise_scale, use_choice=head == "choice")
    )
    views = policy.processor.cfg.views
    cfg = EvalConfig(tasks=args.tasks, episodes=episodes, seed=100_000, layout_spread=args.layout_spread,
                     max_steps=max_steps, execute_steps=args.execute_steps, perturbations=args.perturbations,
                     num_envs=args.num_envs, cameras=tuple(views) if views else None,
                     progress=False, instructions=instructions)  # fmt: skip
    records = [r.to_dict() for r in evaluate(policy, cfg).records]
    cache.parent.mkdir(parents=True, exist_ok=True)
    # atomic: a killed study leaves no half-written cache
    atomic_write_json(cache, {"setting": setting, "checkpoint": str(ckpt), "records": records}, indent=None)
    return records


def summarize(records: list[dict]) -> dict:
    """Episode records (all seeds) -> SR, its 95% interval, progress and SR per tier."""
    n, k = len(records), sum(bool(r["success"]) for r in records)
    tiers: dict[str, list[bool]] = {}
    for r in records:
        tiers.setdefault(r["tier"], []).append(bool(r["success"]))
    return {
        "episodes": n,
        "success_rate": k / n if n else 0.0,
        "ci95": wilson(k, n),
        "progress": float(np.mean([r["max_progress"] for r in records])) if n else 0.0,
        "by_tier": {t: float(np.mean(v)) for t, v in sorted(tiers.items())},
    }
