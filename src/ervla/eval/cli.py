"""`ervla eval`: evaluate a policy checkpoint (or the scripted expert) in the tabletop benchmark (LIBERO and
LIBERO-Plus hand over to `ervla.eval.libero`)."""

from __future__ import annotations

import logging

from ervla.eval.args import (
    EvalArgs,
    check_args,
    load_policy,
    output_dir,
    policy_key,
    policy_settings,
    split_list,
    total_episodes_line,
    with_benchmark_defaults,
    with_checkpoint_setting,
)
from ervla.locks import output_lock
from ervla.paths import files_of, remove_leftovers

log = logging.getLogger(__name__)


def run_eval(args: EvalArgs) -> int:
    """Run the evaluation of `args`; returns the exit code (0 ok; user errors raise ValueError/OSError).
    An --out folder has one writer at a time (`ervla.locks`), taken before --overwrite clears it; a
    default folder is new (timestamped)."""
    if args.out is None:
        return _run_eval(args)
    with output_lock(args.out, "ervla eval", flag="--out"):
        return _run_eval(args)


def _run_eval(args: EvalArgs) -> int:
    from ervla.envs.libero.suites import is_libero_selector
    from ervla.threads import set_inference_threads

    args = with_checkpoint_setting(args)  # a run folder / latest pointer; the trained-for defaults
    set_inference_threads(args.threads, "ervla eval")
    libero = args.benchmark == "libero-plus" or is_libero_selector(args.tasks)
    args = with_benchmark_defaults(args, libero)
    if args.benchmark == "libero-plus":  # LIBERO-Plus through the policy server: ervla.eval.libero.plus
        from ervla.eval.libero.cli import run_libero_plus_eval

        return run_libero_plus_eval(args)
    if is_libero_selector(args.tasks):  # LIBERO / LIBERO-PRO suites: ervla.eval.libero.cli
        from ervla.eval.libero.cli import run_libero_eval

        return run_libero_eval(args)
    from ervla.eval.args import policy_config
    from ervla.eval.config import EvalConfig, parse_max_steps
    from ervla.eval.distributed import CheckpointView
    from ervla.eval.references import ExpertPolicy, evaluate_references
    from ervla.eval.report import format_summary, write_report
    from ervla.eval.runner import estimate_cost, evaluate, policy_views

    check_args(args)
    max_steps = parse_max_steps(args.max_steps)
    out = output_dir(args)
    before = files_of(out) if args.overwrite else {}  # the old run's files, removed after the new one
    if args.expert:
        policy = ExpertPolicy
    elif args.workers > 1:  # the workers load the policy; the driver reads the checkpoint's small files
        policy = CheckpointView.read(args.checkpoint, policy_config(args), args.embodiment)
    else:
        policy = load_policy(args)
    if args.cameras != "auto":
        cameras: tuple[str, ...] | None = tuple(split_list(args.cameras))
    else:
        views = policy_views(policy)
        cameras = views if views else None  # () = needs none (rendering is then off); None = all
        if views is None:
            log.info("the policy does not record its camera views; rendering all (--cameras to choose)")
    render = not args.expert or args.save_videos  # the expert reads simulator state, not pixels
    cfg = EvalConfig(
        tasks=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        task_seeds=args.task_seeds,
        perturbations=args.perturbations,
        max_steps=max_steps,
        execute_steps=args.execute_steps,
        image_size=tuple(args.image_size),
        cameras=cameras,
        render=render,
        save_videos=args.save_videos,
        video_dir=out / "videos" if args.save_videos else None,
        progress=args.progress,
        stall_steps=args.stall_steps,
        num_envs=args.num_envs,
        executor=args.executor,
        ensemble_decay=args.ensemble_decay,
        latency_ms=args.latency_ms,
        layout_spread=args.layout_spread,
        instructions=args.instructions,
    )
    refs = [r for r in split_list(args.references) if not (args.expert and r == "expert")]
    jobs = cfg.jobs()  # --episodes counts per task and setting: say the total before the estimate
    n_tasks, n_settings = len({spec.task_id for _, spec, _ in jobs}), len({s for s, _, _ in jobs})
    log.info("%s", total_episodes_line(cfg.episodes, n_tasks, n_settings))
    if isinstance(policy, CheckpointView):  # nothing here can act: no query to time
        log.info("%d workers, each loading the policy; no cost probe in the driver", args.workers)
    else:
        est = estimate_cost(policy, cfg)
        log.info(
            "cost estimate: %d episodes, at most %d steps and %d queries; measured %.3f s/step, %.3f s/query "
            "-> at most %.1f min (successes and early stops end episodes sooner; references add little)",
            est["episodes"], est["max_steps"], est["max_queries"], est["step_s"], est["query_s"],
            est["max_s"] / 60,
        )  # fmt: skip
    records = out / "episodes"  # each finished episode at once: a killed run rerun continues from them
    if args.overwrite and records.is_dir():
        import shutil

        shutil.rmtree(records)  # --overwrite starts afresh: the earlier run's episodes are not resumed
    # the records' key names the checkpoint (fingerprint) and its PolicyConfig after the flags, read from
    # its files as the --workers driver must: a folder of another checkpoint or setting is refused, not mixed
    key = policy_key(args)
    if args.workers > 1:
        import functools

        from ervla.eval.distributed import evaluate_distributed

        source = ExpertPolicy if args.expert else functools.partial(load_policy, args)
        result = evaluate_distributed(
            source, cfg, records, args.workers, "ray", args.ray_address, policy_key=key
        )
    else:
        result = evaluate(policy, cfg, record_dir=records, policy_key=key)
    references = evaluate_references(cfg, refs) if refs else {}
    settings = policy_settings(policy)
    name = "scripted expert" if args.expert else f"{args.checkpoint} ({settings['head']} head)"
    from ervla.eval.protocol import protocol_line, tabletop_protocol

    protocol = tabletop_protocol(cfg, policy)  # the settings behind the number: standard, or its deviations
    paths = write_report(
        result, out, references=references, title=f"SR / PS: {name}", policy=settings, protocol=protocol
    )
    remove_leftovers(out, before)  # --overwrite replaces the whole folder: no old video stays beside it
    print(format_summary(result.summary(), {n: r.summary() for n, r in references.items()}))
    print(protocol_line(protocol))
    if cfg.instructions == "shuffled":
        print(
            "instruction-shuffled control: every episode was told another task's instruction (told_task in "
            "report.json) and judged on its own task; the references read simulator state, not instructions"
        )
    log.info("wrote %s and %s (%.1f s)", paths["report"], paths.get("plot"), result.wall_s)
    return 0
