"""`ervla eval --tasks libero_...`: the same command and report for LIBERO / LIBERO-PRO suites, and
`ervla eval --benchmark libero-plus` (`run_libero_plus_eval`: the library is `ervla.eval.libero.plus`).

    ervla eval --expert --tasks libero_object/0-2 --episodes 3         # scripted expert, reduced protocol
    ervla eval --checkpoint runs/policy --tasks libero_10_lan --episodes 50

`ervla eval` hands over here when every --tasks entry starts with "libero_". --seed is the first init
state, --num-envs the number of env worker processes (~2 GB each), --image-size the square camera size;
tabletop-only flags (--perturbations, --max-steps per tier, --executor, --stall-steps, --references) are
refused rather than ignored. Workers run in $ERVLA_LIBERO_PYTHON or the checkout's .libero/venv.

--workers N spreads the episodes over N Ray tasks (a local Ray, or the cluster at --ray-address), each
loading the policy and opening its own env workers (`ervla.eval.distributed.evaluate_libero_distributed`);
the driver loads no weights (`CheckpointView` gives the report the checkpoint's settings) and merges the
records into the report a --workers 1 run writes.

Every finished episode is recorded in <out>/episodes/ at once (one file each, atomically, the tabletop's
record format), so the same command rerun after a kill runs only the missing episodes and writes the
uninterrupted report; records of another config or checkpoint there are refused by name (--overwrite
starts afresh). The report records the protocol with the policy's acting settings and the checkpoint's
fingerprint (`ervla.eval.protocol.benchmark_protocol`) and prints "standard" or every deviation.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


def run_libero_eval(args) -> int:
    """Evaluate `args` (an `ervla.eval.args.EvalArgs`) on LIBERO; returns the exit code."""
    from ervla.envs.libero.env import CAMERAS
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.eval.args import (
        load_policy,
        output_dir,
        policy_config,
        policy_settings,
        split_list,
        total_episodes_line,
    )
    from ervla.eval.distributed import CheckpointView
    from ervla.eval.libero.protocol import LiberoEvalConfig, evaluate_libero, record_folder
    from ervla.eval.protocol import benchmark_protocol, protocol_line
    from ervla.eval.report import format_summary, write_report
    from ervla.paths import files_of, remove_leftovers

    if args.expert == (args.checkpoint is not None):
        raise ValueError("give exactly one of --checkpoint PATH or --expert")
    if args.expert and args.embodiment is not None:
        raise ValueError(f"--embodiment {args.embodiment} applies to a checkpoint; drop it with --expert")
    # the action head applies here as on the tabletop (the protocol record names a choice head as a
    # deviation): a CPU recipe's checkpoint deploys its choice head (trained_for.json) on LIBERO too
    for flag, value, default in (
        ("--perturbations", args.perturbations, ""),
        ("--executor", args.executor, "broker"),
        ("--latency-ms", args.latency_ms, 0.0),  # the tabletop loop simulates it
    ):
        if value != default:
            raise ValueError(
                f"{flag} {value!r} does not apply to LIBERO suites; LIBERO-PRO perturbations are suites "
                "(e.g. --tasks libero_object_lan): drop the flag"
            )
    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: use an integer >= 1")
    if args.ray_address is not None and args.workers == 1:
        raise ValueError(f"--ray-address {args.ray_address} runs --workers there; add --workers N (N > 1)")
    if not args.expert and args.num_envs > 1:  # before any weight is read
        raise ValueError("--num-envs > 1 with a checkpoint: LIBERO workers share one policy; use 1")
    if args.image_size[0] != args.image_size[1]:
        raise ValueError(f"--image-size {args.image_size[0]} {args.image_size[1]}: LIBERO cameras are square")
    max_steps = int(args.max_steps) if args.max_steps.strip() else None
    cameras = tuple(CAMERAS) if args.cameras == "auto" else tuple(split_list(args.cameras))
    cfg = LiberoEvalConfig(
        tasks=args.tasks,
        episodes=args.episodes,
        first_init=args.seed,
        image_size=int(args.image_size[0]),
        cameras=cameras,
        render=not args.expert or args.save_videos,  # the expert reads simulator state
        max_steps=max_steps,
        execute_steps=args.execute_steps,
        num_workers=args.num_envs,
        save_videos=args.save_videos,
        progress=args.progress,
    )
    tasks = cfg.task_list()  # fails on an unknown suite before loading a model
    out = output_dir(args)
    before = files_of(out) if args.overwrite else {}  # the old run's files, removed after the new one
    if args.save_videos:
        from dataclasses import replace

        cfg = replace(cfg, video_dir=out / "videos")
    if args.workers > 1:  # the workers load the policy; the driver reads the checkpoint's small files
        policy = LiberoExpertPolicy if args.expert else CheckpointView.read(
            args.checkpoint, policy_config(args), args.embodiment
        )  # fmt: skip
    else:
        policy = LiberoExpertPolicy if args.expert else load_policy(args)
    log.info("LIBERO: %s (step caps by suite)", total_episodes_line(cfg.episodes, len(tasks)))
    # each finished episode at once: a killed run rerun continues from them (--overwrite starts afresh)
    records = record_folder(out, args.overwrite)
    if args.workers > 1:
        from ervla.eval.distributed import evaluate_libero_distributed, worker_source

        key, source = worker_source(args, policy, LiberoExpertPolicy)
        log.info("%d Ray workers, each loading the policy and its own LIBERO envs", args.workers)
        result = evaluate_libero_distributed(
            source, cfg, records, args.workers, "ray", args.ray_address, policy_key=key
        )
    else:
        result = evaluate_libero(policy, cfg, record_dir=records)
    skipped = [f"{t}: unsupported: {why}" for t, why in result.unsupported.items()]
    if not result.records:  # every task unsupported: nothing ran, so there is no report to write
        raise ValueError(f"none of the {len(tasks)} task(s) ran; " + "; ".join(skipped))
    name = "LIBERO scripted expert" if args.expert else f"LIBERO {args.checkpoint}"
    protocol = benchmark_protocol(cfg.protocol(), policy)  # LIBERO's standard and the policy's settings
    settings = policy_settings(policy)
    paths = write_report(result, out, title=f"SR / PS: {name}", policy=settings, protocol=protocol)
    remove_leftovers(out, before)  # --overwrite replaces the whole folder: no old video stays beside it
    print(format_summary(result.summary()))
    if skipped:  # reported and counted, outside SR / PS (report.json: "unsupported")
        print(f"{len(skipped)} of {len(tasks)} tasks unsupported, not in SR / PS:", *skipped, sep="\n  ")
    print(protocol_line(protocol))  # "standard" or every deviation, as report.json records it
    log.info("wrote %s (%.1f s)", paths["report"], result.wall_s)
    return 0


def run_libero_plus_eval(args) -> int:
    """`ervla eval --benchmark libero-plus` (args: an `ervla.eval.args.EvalArgs`); returns the exit code."""
    from ervla.eval.args import load_policy, output_dir, policy_config
    from ervla.eval.distributed import CheckpointView
    from ervla.eval.libero.plus import (
        LiberoPlusEvalConfig,
        PlusExpertPolicy,
        asset_lines,
        evaluate_libero_plus,
        parse_families,
        policy_layout,
        write_plus_report,
    )
    from ervla.eval.libero.plus_table import paper_comparison
    from ervla.eval.libero.protocol import record_folder
    from ervla.eval.libero.standards import SUITES
    from ervla.eval.protocol import protocol_line
    from ervla.eval.report import format_summary
    from ervla.paths import files_of, remove_leftovers

    if args.checkpoint is None and not args.expert:
        raise ValueError(
            "--benchmark libero-plus evaluates a checkpoint through the policy server: give --checkpoint "
            "PATH, or --expert for the scripted expert (the client then sends the simulator's state)"
        )
    if args.checkpoint is not None and args.expert:
        raise ValueError("--benchmark libero-plus: give --checkpoint PATH or --expert, not both")
    for flag, value, default in (("--executor", args.executor, "broker"), ("--num-envs", args.num_envs, 1),
                                 ("--save-videos", args.save_videos, False),
                                 ("--latency-ms", args.latency_ms, 0.0)):  # fmt: skip
        if value != default:
            raise ValueError(f"{flag} {value!r} does not apply to --benchmark libero-plus: drop the flag")
    if args.image_size[0] != args.image_size[1]:
        raise ValueError(f"--image-size {args.image_size[0]} {args.image_size[1]}: LIBERO cameras are square")
    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: use an integer >= 1")
    if args.ray_address is not None and args.workers == 1:
        raise ValueError(f"--ray-address {args.ray_address} runs --workers there; add --workers N (N > 1)")
    if args.tasks == "all":
        raise ValueError(f"--benchmark libero-plus needs --tasks SUITE, one of {', '.join(SUITES)}")
    max_steps = int(args.max_steps) if args.max_steps.strip() else None
    base = dict(suite=args.tasks.strip(), families=parse_families(args.perturbations), episodes=args.episodes,
                first_init=args.seed, image_size=int(args.image_size[0]),
                execute_steps=args.execute_steps or 5, max_steps=max_steps)  # fmt: skip
    LiberoPlusEvalConfig(**base)  # flag errors before loading a model
    out = output_dir(args)
    before = files_of(out) if args.overwrite else {}  # the old run's files, removed after the new one
    if args.expert:  # acts on privileged state; one camera is sent because every request carries images
        policy, views, state = PlusExpertPolicy(), (("agentview", "agentview"),), "ervla"
    elif args.workers > 1:  # the workers load the policy; the driver reads the checkpoint's small files
        policy = CheckpointView.read(args.checkpoint, policy_config(args), args.embodiment)
        views, state = policy_layout(policy)
    else:
        policy = load_policy(args)
        views, state = policy_layout(policy)
    if args.cameras != "auto":
        from ervla.eval.args import split_list

        views = tuple(p for p in views if p[0] in split_list(args.cameras))
    cfg = LiberoPlusEvalConfig(**base, views=views, state=state, expert=bool(args.expert))
    log.info(
        "LIBERO-Plus %s: families %s, %d episode(s) per task", cfg.suite, cfg.families_arg(), cfg.episodes
    )
    records = record_folder(out, args.overwrite)  # each finished episode at once: a rerun continues
    if args.workers > 1:
        from ervla.eval.distributed import evaluate_libero_plus_distributed, worker_source

        key, source = worker_source(args, policy, PlusExpertPolicy)
        log.info("%d Ray workers, each serving the policy to its own LIBERO-Plus client", args.workers)
        result, report = evaluate_libero_plus_distributed(
            source, cfg, out, records, args.workers, "ray", args.ray_address, policy_key=key
        )
    else:
        result, report = evaluate_libero_plus(policy, cfg, out, record_dir=records)
    who = "scripted expert" if args.expert else args.checkpoint
    paths, protocol = write_plus_report(result, report, cfg, policy, out,
                                        f"SR / PS: LIBERO-Plus {cfg.suite}, {who}")  # fmt: skip
    remove_leftovers(out, before)  # --overwrite replaces the whole folder
    print(format_summary(result.summary()))
    print(paper_comparison(cfg.suite, report["by_family"]))
    for line in asset_lines(report):
        print(line)
    print(protocol_line(protocol))  # "standard" or every deviation, as report.json records it
    log.info("wrote %s (%.1f s)", paths["report"], result.wall_s)
    return 0 if result.records else 1
