"""Stages the experiments share (the ablation study, the backbone study, the demo): a simulator corpus, a
checkpoint's closed-loop evaluation cached beside its run, and the summary of episode records."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Protocol

import numpy as np

from ervla.eval.cache import cache_path, cached
from ervla.eval.metrics import wilson
from ervla.eval.seeds import LEGACY_EVAL_SEED

# the full ERVLA learns CoT with reasoning dropout (learn-cpu alone trains without CoT text, for speed)
BASE_OVERRIDES = ("model.cot=true", "model.processor.p_cot=0.5")


class EvalSettings(Protocol):
    """What a study's evaluation reads from its arguments (`ervla.experiments.ablations.StudyArgs` has them
    all)."""

    tasks: str  # tasks of the evaluation: tabletop tasks, or LIBERO suites with a LIBERO benchmark
    layout_spread: float  # object placement: 0 one fixed layout, 1 fully randomized
    execute_steps: int | None  # actions executed per chunk before re-querying; None = `execute_steps_of`
    perturbations: str  # evaluation perturbations ("" = none)
    num_envs: int  # episodes run in lockstep
    noise_scale: float  # the DiT's flow sampling noise
    # first episode seed of the evaluations: the study folder's (`ervla.eval.seeds.folder_eval_seed`); None =
    # LEGACY_EVAL_SEED, the fixed range every study used before seeds were drawn per folder
    eval_seed: int | None


def task_seeds_of(args: EvalSettings) -> str:
    """A study evaluation's `EvalConfig.task_seeds`: the settings' own `task_seeds` (semantic.py's, from its
    folder record), else "shared", the protocol every study used before the field (their caches still hit)."""
    return getattr(args, "task_seeds", None) or "shared"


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
    from ervla.envs.tabletop.generate import GenerateArgs, generate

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
    cached_only: bool = False,
) -> list[dict] | None:
    """Episode records of one checkpoint in one mode, cached beside the run (keyed by every setting that
    changes them): a study that is stopped, or rerun with more rows, does not evaluate a run twice.
    cached_only: return the cached records, or None where this evaluation was never made (nothing runs).
    head: "flow" (the DiT) or "choice"; instructions: "own" or "shuffled" (the control, `EvalConfig`).
    The policy acts with what the checkpoint saved (its recipe's snapping / clipping: the paper presets
    neither, the CPU recipes both), with mode, noise scale and head overridden."""
    from dataclasses import replace

    from ervla.eval.runner import evaluate
    from ervla.policy import ErvlaPolicy, read_saved_config

    post = _saved_post_processing(ckpt)
    bench = benchmark_of(args)
    setting = evaluation_key(args, mode, episodes, max_steps, head, instructions, post)
    cache = cache_path(ckpt.parent.parent, mode, setting)
    if cached_only and not cache.exists():
        return None

    def run() -> dict:
        start = time.perf_counter()
        # fields of the saved PolicyConfig changed: a whole PolicyConfig here would replace the checkpoint's
        # snapping / clipping with PolicyConfig's defaults (both on) whatever its recipe saved
        acting = replace(read_saved_config(ckpt), mode=mode, noise_scale=args.noise_scale, head=head)
        policy = ErvlaPolicy.load(ckpt, cfg=acting)
        if bench == "tabletop":
            views = policy.processor.cfg.views
            cfg = study_eval_config(args, episodes, max_steps, instructions, tuple(views) if views else None)
            records = [r.to_dict() for r in evaluate(policy, cfg).records]
        else:  # the library calls behind `ervla eval --tasks libero_*` / `--benchmark libero-plus`
            records = _evaluate_libero(bench, policy, args, episodes, max_steps, cache.with_suffix(""))
        # the wall time, so a study can state what its table cost (`evaluation_wall_s`)
        wall = time.perf_counter() - start
        return {"setting": setting, "checkpoint": str(ckpt), "records": records, "wall_s": wall}

    return cached(cache, run)["records"]


def evaluation_key(
    args: EvalSettings,
    mode: str,
    episodes: int,
    max_steps: int | None,
    head: str = "flow",
    instructions: str = "own",
    post: dict | None = None,
) -> dict:
    """What a study evaluation's cache is keyed by (`evaluate_checkpoint`): every setting that changes its
    records. A field added later is keyed only off its former value, so caches written before it still hit.
    post: the checkpoint's saved snapping / clipping (None = both on, what every study evaluation used to
    act with)."""
    setting = {"mode": mode, "episodes": episodes, "seed": eval_seed_of(args), "tasks": args.tasks,
               "layout_spread": args.layout_spread, "max_steps": max_steps,
               "execute_steps": execute_steps_of(args), "perturbations": args.perturbations,
               "num_envs": args.num_envs}  # fmt: skip
    if benchmark_of(args) != "tabletop":
        setting["benchmark"] = benchmark_of(args)
    if args.noise_scale != 1.0:
        setting["noise_scale"] = args.noise_scale
    if head != "flow":
        setting["head"] = head
    if instructions != "own":
        setting["instructions"] = instructions
    if task_seeds_of(args) != "shared":
        setting["task_seeds"] = task_seeds_of(args)
    if post is not None and post != {"snap_binary": True, "clip_actions": True}:
        setting["post_processing"] = post
    return setting


def evaluation_wall_s(run: Path) -> tuple[float, int, int]:
    """The evaluations cached under a training run folder (`evaluate_checkpoint`'s, <run>/eval/*.json):
    their summed wall seconds, how many recorded one, and how many there are (caches written before the
    field have none)."""
    total, timed, files = 0.0, 0, sorted((run / "eval").glob("*.json"))
    for f in files:
        wall = json.loads(f.read_text()).get("wall_s")
        if wall is not None:
            total, timed = total + float(wall), timed + 1
    return total, timed, len(files)


def eval_seed_of(args: EvalSettings) -> int:
    """The first episode seed of a study's evaluations: its folder's (`args.eval_seed`), else the former fixed
    range (`ervla.eval.seeds.LEGACY_EVAL_SEED`: seeds no demonstration uses)."""
    return LEGACY_EVAL_SEED if args.eval_seed is None else int(args.eval_seed)


def study_eval_config(
    args: EvalSettings,
    episodes: int,
    max_steps: int | None,
    instructions: str = "own",
    cameras: tuple[str, ...] | None = None,
):
    """The `EvalConfig` of a study's evaluation (`evaluate_checkpoint`, `checkpoint_protocol`)."""
    from ervla.eval.config import EvalConfig

    return EvalConfig(tasks=args.tasks, episodes=episodes, seed=eval_seed_of(args),
                      layout_spread=args.layout_spread, max_steps=max_steps,
                      execute_steps=execute_steps_of(args), perturbations=args.perturbations,
                      num_envs=args.num_envs, cameras=cameras, progress=False,
                      instructions=instructions, task_seeds=task_seeds_of(args))  # fmt: skip


def _saved_post_processing(ckpt: Path) -> dict:
    """The snapping / clipping a checkpoint's policy.json saved (both on where it records none, as
    `PolicyConfig`'s defaults)."""
    from ervla.eval.protocol import checkpoint_facts

    return checkpoint_facts(ckpt)["saved"] or {"snap_binary": True, "clip_actions": True}


def checkpoint_protocol(
    args: EvalSettings,
    ckpt: Path,
    mode: str,
    episodes: int,
    max_steps: int | None,
    head: str = "flow",
    instructions: str = "own",
) -> dict:
    """The protocol record (`ervla.eval.protocol`) of `evaluate_checkpoint` with the same arguments, read
    from the checkpoint's files (nothing is loaded or run): the settings, the checkpoint's fingerprint,
    where its snapping / clipping came from, and "standard" or the deviations."""
    from ervla.eval.protocol import checkpoint_facts, protocol_record, saved_settings, with_policy

    acting = saved_settings(ckpt, mode, args.noise_scale, head)
    bench = benchmark_of(args)
    if bench == "tabletop":
        return protocol_record(study_eval_config(args, episodes, max_steps, instructions), acting,
                               checkpoint_facts(ckpt))  # fmt: skip
    cfg = _libero_config(bench, args, episodes, max_steps)
    if bench == "libero":
        own = cfg.protocol()  # LIBERO's record of its standard
    else:  # LIBERO-Plus's: the paper's run (every suite, family and task) and this one's departures
        from ervla.eval.libero.plus import plus_protocol

        own = plus_protocol(cfg)
    return with_policy(own, acting, checkpoint_facts(ckpt))


def benchmark_of(args: object) -> str:
    """The benchmark of a study's evaluation (`StudyArgs.benchmark`; settings without one: the tabletop)."""
    return getattr(args, "benchmark", "tabletop")


def execute_steps_of(args: EvalSettings) -> int:
    """Actions executed per query: the given count, else 4 on the tabletop (the studies' own setting) and
    5 on LIBERO / LIBERO-Plus (their standard protocol, openpi's replan)."""
    if args.execute_steps is not None:
        return args.execute_steps
    return 4 if benchmark_of(args) == "tabletop" else 5


def check_benchmark(args: EvalSettings, corpus: object) -> None:
    """Refuse, before anything trains, a LIBERO study that cannot run: no LIBERO corpus, tasks that are not
    LIBERO suites, or LIBERO not running here (named, with how to get it)."""
    bench = benchmark_of(args)
    if bench == "tabletop":
        return
    from ervla.envs.libero.suites import is_libero_selector

    if corpus is None:
        raise ValueError(
            f"--benchmark {bench} trains every row on LIBERO data: give --corpus (shards of LIBERO "
            "demonstrations, e.g. `ervla corpus build` of a LIBERO dataset); the study builds corpora only "
            "from the tabletop simulator"
        )
    if not is_libero_selector(args.tasks):
        raise ValueError(
            f"--tasks {args.tasks!r} is not a LIBERO selector; --benchmark {bench} evaluates LIBERO suites, "
            "e.g. --tasks libero_object (libero-plus: one base suite)"
        )
    if bench == "libero" and args.perturbations:
        raise ValueError(
            f"--perturbations {args.perturbations!r} does not apply to --benchmark libero; LIBERO-PRO "
            "perturbations are suites (--tasks libero_object_lan), LIBERO-Plus families need --benchmark "
            "libero-plus"
        )
    try:
        cfg = _libero_config(bench, args, 1, None)  # validates the suite / families
        if bench == "libero":
            cfg.task_list()  # lists them where LIBERO runs (this interpreter or .libero/venv)
        else:
            from ervla.eval.libero.plus import plus_python

            plus_python()
    except ValueError:
        raise
    except Exception as e:  # a missing side environment: a worker that cannot start or import LIBERO
        where = ".libero/venv (scripts/setup_libero.sh builds it) or $ERVLA_LIBERO_PYTHON"
        if bench == "libero-plus":
            where = ".libero/plus-venv or $ERVLA_LIBERO_PLUS_PYTHON (docs/libero.md)"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"--benchmark {bench}: LIBERO does not run in this environment ({first}); it needs its side "
            f"environment {where}"
        ) from None


def _libero_config(bench: str, args: EvalSettings, episodes: int, max_steps: int | None):
    """The LIBERO (LiberoEvalConfig) or LIBERO-Plus (LiberoPlusEvalConfig) config of a study's evaluation:
    the benchmark's standard init states and image size, the study's episodes and executed steps."""
    steps = execute_steps_of(args)
    if bench == "libero":
        from ervla.eval.libero.protocol import LiberoEvalConfig

        return LiberoEvalConfig(tasks=args.tasks, episodes=episodes, max_steps=max_steps, execute_steps=steps,
                                progress=False)  # fmt: skip
    from ervla.eval.libero.plus import LiberoPlusEvalConfig, parse_families

    return LiberoPlusEvalConfig(suite=args.tasks.strip(), families=parse_families(args.perturbations),
                                episodes=episodes, execute_steps=steps, max_steps=max_steps)  # fmt: skip


def _evaluate_libero(bench: str, policy, args: EvalSettings, episodes: int, max_steps: int | None,
                     work: Path) -> list[dict]:  # fmt: skip
    """Episode records of `policy` on LIBERO (`evaluate_libero`) or LIBERO-Plus (`evaluate_libero_plus`,
    through the policy server; its client's files under `work`)."""
    from dataclasses import replace as _replace

    cfg = _libero_config(bench, args, episodes, max_steps)
    if bench == "libero":
        from ervla.eval.libero.protocol import evaluate_libero

        result = evaluate_libero(policy, cfg)
        if getattr(result, "unsupported", None):
            raise ValueError(f"LIBERO tasks the policy cannot attempt: {result.unsupported}")
    else:
        from ervla.eval.libero.plus import evaluate_libero_plus, policy_layout

        views, state = policy_layout(policy)
        result, _ = evaluate_libero_plus(policy, _replace(cfg, views=views, state=state), work)
    return [r.to_dict() for r in result.records]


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


def study_protocol(runs: dict[str, dict[str, list[dict]]]) -> dict:
    """A study's protocol from its evaluations' records (`checkpoint_protocol`, {row: {mode: [one per
    seed]}}) -> {"benchmark", "standard", "deviations" (each once over every evaluation), "line" (what the
    table prints), "runs"}."""
    from ervla.eval.protocol import BENCHMARK, merged_deviations, protocol_line

    records = [r for modes in runs.values() for recs in modes.values() for r in recs]
    dev = merged_deviations(records)
    line = protocol_line({**records[0], "standard": not dev, "deviations": dev}) if records else ""
    bench = records[0].get("benchmark", BENCHMARK) if records else BENCHMARK
    return {"benchmark": bench, "standard": not dev, "deviations": dev, "line": line, "runs": runs}


def protocol_footer(result: dict) -> list[str]:
    """The table's last lines: the study's protocol line ([] for a result without one)."""
    line = (result.get("protocol") or {}).get("line")
    return ["", line] if line else []
