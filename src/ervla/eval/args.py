"""The `ervla eval` arguments and what every benchmark's command reads from them (the tabletop's, LIBERO's,
LIBERO-Plus's): list flags, the output folder, the checkpoint policy. It sits below the commands so that
`ervla.eval.cli` can hand over to `ervla.eval.libero` without the two importing each other."""

from __future__ import annotations

import difflib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

DEFAULT_OUT_ROOT = Path("runs/eval")


@dataclass(frozen=True)
class EvalArgs:
    """Roll a policy out in the embedded MuJoCo benchmark and write SR/PS report, plot and videos.

    Each run writes to its own folder (runs/eval/<policy>-<time>) unless --out names one; an --out that
    already holds a report is refused without --overwrite, which replaces the whole folder (the new run is
    written first, then the old run's files, videos included, are removed). Before starting, a measured
    cost estimate is logged. The scripted expert and a random policy run on the same tasks, seeds and step
    budget as references (--references ""  skips them). Note: --expert reads simulator state, not images,
    so its results under perturbations say nothing about perception.
    """

    # "auto": the tabletop, or LIBERO / LIBERO-PRO when --tasks names libero_* suites; "libero-plus": the
    # LIBERO-Plus families (--perturbations camera=2,robot) of one suite (--tasks libero_object) through the
    # policy server, in LIBERO-Plus's own environment (ervla.eval.libero.plus)
    benchmark: Literal["auto", "libero-plus"] = "auto"
    # a policy folder written by ErvlaPolicy.save (or a training checkpoint), or a training run folder / its
    # checkpoints/latest pointer (the checkpoint it names), checked against its ervla_manifest.json before
    # it loads (one saved before manifests loads with an "unverified" warning)
    checkpoint: Path | None = None
    expert: bool = False  # evaluate the scripted expert instead (a sanity check of the benchmark)
    # "all", a family, "<family>/<tier>", task ids; several joined by ","; None = the tasks the checkpoint
    # was trained on (its trained_for.json), "all" where it records none
    tasks: str | None = None
    # episodes PER TASK and perturbation setting, as LIBERO's protocol and openpi count them (not a total
    # as in `ervla sim generate`): --tasks drawer/basic (5 tasks) --episodes 5 runs 25, twice that with
    # --perturbations "none;camera=1"; the total is logged first; None = 10 on the tabletop, 50 on LIBERO,
    # 1 on LIBERO-Plus (each benchmark's standard)
    episodes: int | None = None
    seed: int = 0  # first episode seed
    # tabletop: "distinct" = task k runs seeds seed + k * episodes + j (a layout range per task); "shared" =
    # every task seed + j, the protocol before 2026-12-25 (one seed placed the target alike in every task)
    task_seeds: Literal["distinct", "shared"] = "distinct"
    perturbations: str = ""  # e.g. "camera=0.5,lighting=1"; sweep settings joined by ";" ("none;camera=1")
    max_steps: str = ""  # "" = the env's budget; "400"; or per tier "basic=300,long_horizon=900"
    # broker/async/rtc: actions per chunk; ensemble: query period; None: the default (the whole chunk on the
    # tabletop, 5 on LIBERO and LIBERO-Plus: openpi's replan, their standard protocol)
    execute_steps: int | None = None
    # chunk execution (ervla.serve.executor); rtc = real-time chunking (the flow head inpaints the committed
    # prefix, the choice head picks the candidate most consistent with it)
    executor: Literal["broker", "ensemble", "async", "rtc"] = "broker"
    ensemble_decay: float = 0.01  # --executor ensemble: ACT's m in w_i = exp(-m i)
    # simulated inference delay (ms): the env keeps executing the previous chunk for ceil(D / control
    # period) steps while the policy thinks, then the new chunk acts, its first actions stale (0 = none)
    latency_ms: float = 0.0
    # action head: the DiT flow chunk or the best-scored choice; None = the checkpoint's (its recipe's
    # deploy.head: learn-cpu's is choice), flow for a checkpoint that records none
    head: Literal["flow", "choice"] | None = None
    cameras: str = "auto"  # views the policy gets: "auto" = those it was trained with (all if unknown)
    num_envs: int = 1  # episodes run in lockstep, their queries batched into one forward pass
    stall_steps: int = 50  # end an episode after this many steps without progress or motion (0 = never)
    references: str = "expert,random"  # reference policies on the same seeds and budget ("" = none)
    # (H, W) of the rendered cameras; None = 128 x 128 on the tabletop, 256 x 256 on LIBERO (its standard,
    # the resolution of its training frames)
    image_size: tuple[int, int] | None = None
    # object placement: 0 = one fixed layout per task (the demo's), 1 = random; None = the spread of the
    # checkpoint's training data (trained_for.json), 1 where it records none
    layout_spread: float | None = None
    # "shuffled": the instruction-shuffled control (each episode told another evaluated task's instruction,
    # success judged on its own task): an instruction-following policy should fall to chance
    instructions: Literal["own", "shuffled"] = "own"
    out: Path | None = None  # output folder (report.json, sr_ps_by_tier.png, videos/); default: a new one
    overwrite: bool = False  # replace an earlier run in --out (its old files go once the new run is written)
    save_videos: bool = False  # one mp4 per episode under <out>/videos
    device: str = "cpu"  # torch device for the checkpoint policy
    mode: str | None = None  # checkpoint policy mode override: "no_cot", "cot", "refresh=k"
    noise_scale: float | None = None  # flow noise temperature (PolicyConfig.noise_scale; None = saved, 1)
    # when the flow noise is drawn (PolicyConfig.noise_draw): "chunk" per call, "episode" once; None = saved
    noise_draw: Literal["chunk", "episode"] | None = None
    # torch.compile the DiT's Euler steps (PolicyConfig.compile; eager, with one warning, if it fails)
    compile: bool = False
    # snap two-valued action dims (a gripper's open / close) to the nearer value; None = as the checkpoint
    # saved (paper presets: off, as in the paper and openpi; the CPU recipes: on)
    snap_binary: bool | None = None
    clip_actions: bool | None = None  # clip chunks to the saved action limits; None = as the checkpoint saved
    # which embodiment of a multi-embodiment checkpoint acts (its stats, action layout, limits; None = the
    # default, the mixture's first corpus); `ervla serve --embodiment` picks the same way
    embodiment: str | None = None
    progress: bool = True  # show a progress bar
    # torch intra-op threads of the policy: "auto" = the cores this process may use minus those other
    # processes keep busy (1-min load average), at least 1 (ervla.threads); or a count
    threads: str = "auto"
    # episodes (tabletop, LIBERO or LIBERO-Plus) spread over this many worker processes, each loading its
    # own policy (Ray: a local one, or the cluster at --ray-address; LIBERO-Plus: each serves it to its own
    # client); every finished episode is recorded in <out>/episodes/ at once, and the same command rerun
    # after a kill continues from them
    workers: int = 1
    ray_address: str | None = None  # "auto" or "ray://host:10001": run the workers on that Ray cluster


def _tabletop_defaults() -> dict:
    """The tabletop's left-out --episodes / --image-size / --execute-steps: its standard protocol's."""
    from ervla.eval.protocol import STANDARD

    return {k: getattr(STANDARD, k) for k in ("episodes", "image_size", "execute_steps")}


def with_benchmark_defaults(args: EvalArgs, libero: bool) -> EvalArgs:
    """--episodes / --image-size / --execute-steps left out -> the benchmark's own: the tabletop's,
    LIBERO's standard protocol (`ervla.eval.libero.protocol.STANDARD`) or LIBERO-Plus's
    (`ervla.eval.libero.standards`)."""
    from dataclasses import replace

    if args.benchmark == "libero-plus":  # one trial per task (LIBERO-Plus's README), 256 px, 5 steps
        from ervla.eval.libero.standards import PLUS_STANDARD as STANDARD

        want = {"episodes": STANDARD["episodes"], "image_size": (STANDARD["image_size"],) * 2,
                "execute_steps": STANDARD["execute_steps"]}  # fmt: skip
    elif libero:
        from ervla.eval.libero.standards import STANDARD

        want = {"episodes": STANDARD["episodes"], "image_size": (STANDARD["image_size"],) * 2,
                "execute_steps": STANDARD["execute_steps"]}  # fmt: skip
    else:
        want = _tabletop_defaults()
    return replace(args, **{k: v for k, v in want.items() if getattr(args, k) is None})


def total_episodes_line(per_task: int, tasks: int, settings: int | None = None) -> str:
    """'50 episodes in all: --episodes 5 per task and perturbation setting x 5 tasks x 2 settings' (logged
    before a run: --episodes counts per task here, a total in `ervla sim generate`); settings None: LIBERO,
    whose variants are tasks."""
    per = "per task" if settings is None else "per task and perturbation setting"
    total = per_task * tasks * (settings or 1)
    line = f"{total} episode{'s' * (total != 1)} in all: --episodes {per_task} {per} x {tasks} task"
    line += "s" * (tasks != 1)
    return line + (f" x {settings} settings" if settings and settings > 1 else "")


def task_error(text: str) -> str | None:
    """A one-line message for the first unknown name in a --tasks value (None when all resolve)."""
    from ervla.envs.tabletop.tasks import FAMILIES, TASKS, TIERS, resolve_tasks

    for name in filter(None, (n.strip() for n in text.split(","))):
        try:
            resolve_tasks(name)
        except KeyError:
            known = ["all", *FAMILIES, *(f"{f}/{t}" for f in FAMILIES for t in TIERS), *TASKS]
            close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]!r}? " if close else ""
            return (
                f"--tasks {name!r} is not a task: {hint}use 'all', a family ({', '.join(FAMILIES)}), "
                f"'<family>/<tier>' (tiers {', '.join(TIERS)}) or a task id (`ervla sim tasks` lists them)"
            )
    if not text.strip():
        return "--tasks is empty; use 'all', a family, '<family>/<tier>' or task ids joined by ','"
    return None


def check_args(args: EvalArgs) -> None:
    """Every user mistake as one ValueError naming the flag, its value and the fix (before any work)."""
    from ervla.envs.tabletop.scene import CAMERAS

    if args.expert == (args.checkpoint is not None):
        raise ValueError("give exactly one of --checkpoint PATH or --expert")
    if args.expert and args.mode is not None:
        raise ValueError(
            f"--mode {args.mode} applies to a checkpoint; the scripted expert (--expert) reads simulator "
            "state and has no reasoning mode: drop --mode or evaluate --checkpoint PATH"
        )
    if args.expert and args.embodiment is not None:
        raise ValueError(f"--embodiment {args.embodiment} applies to a checkpoint; drop it with --expert")
    if args.expert and args.head not in (None, "flow"):
        raise ValueError(f"--head {args.head} applies to a checkpoint; drop it with --expert")
    if args.expert and args.noise_scale is not None:
        raise ValueError(f"--noise-scale {args.noise_scale} applies to a checkpoint; drop it with --expert")
    if args.expert and args.noise_draw is not None:
        raise ValueError(f"--noise-draw {args.noise_draw} applies to a checkpoint; drop it with --expert")
    if (err := task_error(args.tasks)) is not None:
        raise ValueError(err)
    for flag, v, lo in (("--episodes", args.episodes, 1), ("--num-envs", args.num_envs, 1),
                        ("--stall-steps", args.stall_steps, 0), ("--workers", args.workers, 1)):  # fmt: skip
        if v < lo:
            raise ValueError(f"{flag} {v}: use an integer >= {lo}")
    if args.execute_steps is not None and args.execute_steps < 1:
        raise ValueError(f"--execute-steps {args.execute_steps}: use an integer >= 1 (or leave it out)")
    if not 0 <= args.latency_ms <= 60_000:  # NaN fails both comparisons
        raise ValueError(f"--latency-ms {args.latency_ms}: use a delay in ms from 0 to 60000 (0 = none)")
    if args.expert and args.executor == "rtc":
        raise ValueError(
            "--executor rtc guides a checkpoint's chunks; the scripted expert answers one action"
        )
    if min(args.image_size) < 1:
        raise ValueError(f"--image-size {args.image_size[0]} {args.image_size[1]}: use H W >= 1")
    if args.cameras != "auto":
        bad = [c for c in split_list(args.cameras) if c not in CAMERAS]
        if bad or not split_list(args.cameras):
            raise ValueError(f"--cameras {args.cameras!r}: unknown views {bad}; use 'auto' or of {CAMERAS}")
    from ervla.eval.references import REFERENCE_POLICIES

    bad = [r for r in split_list(args.references) if r not in REFERENCE_POLICIES]
    if bad:
        raise ValueError(
            f"--references {','.join(bad)}: unknown; use some of {','.join(REFERENCE_POLICIES)} or ''"
        )


def split_list(text: str) -> list[str]:
    """A comma-joined flag value (--cameras, --references) as its non-empty, stripped entries."""
    return [p.strip() for p in text.split(",") if p.strip()]


def output_dir(args: EvalArgs) -> Path:
    """--out, checked against overwriting; or a fresh runs/eval/<policy>-<YYYYmmdd-HHMMSS> folder."""
    from ervla.eval.report import REPORT_FILE

    if args.out is not None:
        if (args.out / REPORT_FILE).exists() and not args.overwrite:
            raise FileExistsError(
                f"--out {args.out} already holds {REPORT_FILE} from an earlier run; pass --overwrite to "
                f"replace it, or leave --out out to get a new folder under {DEFAULT_OUT_ROOT}/"
            )
        return args.out
    name = "expert" if args.expert else (args.checkpoint.name or "policy")
    base = DEFAULT_OUT_ROOT / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = base.with_name(f"{base.name}-{k}")
    return out


def policy_config(args: EvalArgs):
    """The PolicyConfig the --checkpoint acts with: its saved one with the --head / --mode / --noise-scale /
    --compile / --snap-binary / --clip-actions given (`with_flags`)."""
    from ervla.policy import read_saved_config, with_flags

    return with_flags(read_saved_config(args.checkpoint), args)


def load_policy(args: EvalArgs):
    """The --checkpoint policy, acting with `policy_config(args)` as --embodiment."""
    from ervla.policy import ErvlaPolicy

    # a checkpoint without a choice head refuses --head choice itself (ErvlaPolicy names the folder)
    return ErvlaPolicy.load(args.checkpoint, cfg=policy_config(args), device=args.device,
                            embodiment=args.embodiment)  # fmt: skip


def policy_key(args: EvalArgs) -> dict:
    """Which policy `args` evaluates, as the tabletop's episode records are keyed by it, from the
    checkpoint's small files alone (the --workers driver loads no policy): its fingerprint, its
    `policy_config(args)` and its embodiment (`ervla.eval.records.checkpoint_identity`, equal to the loaded
    policy's `policy_identity`); --expert: the scripted expert's name."""
    from ervla.eval.records import checkpoint_identity, policy_identity
    from ervla.eval.references import ExpertPolicy

    if args.expert:
        return policy_identity(ExpertPolicy)
    return checkpoint_identity(args.checkpoint, policy_config(args), args.embodiment)


DEFAULT_TASKS, DEFAULT_LAYOUT_SPREAD = "all", 1.0  # where neither a flag nor the checkpoint says


def with_checkpoint_setting(args: EvalArgs) -> EvalArgs:
    """`args` with --checkpoint resolved (a training run folder or its checkpoints/latest pointer -> the
    checkpoint it names) and --tasks / --layout-spread / --head left out filled with the setting the
    checkpoint was trained for (its trained_for.json; logged in one line); a given flag that departs from
    that setting is a warning. The scripted expert, and a checkpoint that records nothing, get the old
    defaults (all tasks, spread 1, the flow head)."""
    import logging
    from dataclasses import replace

    log = logging.getLogger("ervla.eval")
    if args.expert or args.checkpoint is None:
        spread = DEFAULT_LAYOUT_SPREAD if args.layout_spread is None else args.layout_spread
        return replace(args, tasks=DEFAULT_TASKS if args.tasks is None else args.tasks, layout_spread=spread)
    from ervla.train.checkpoint import resolve_policy_folder
    from ervla.train.trained_for import read_trained_for

    folder = resolve_policy_folder(args.checkpoint)
    setting = read_trained_for(folder) or {}
    tasks, spread, head = setting.get("tasks"), setting.get("layout_spread"), setting.get("head")
    used, departs = [], []
    if args.tasks is None and tasks:
        used.append(f"--tasks {','.join(tasks)}")
    elif tasks and (err := _untrained_tasks(args.tasks or DEFAULT_TASKS, tasks)):
        departs.append(err)
    if args.layout_spread is None and spread is not None:
        used.append(f"--layout-spread {spread:g}")
    elif spread is not None and args.layout_spread is not None and args.layout_spread != spread:
        departs.append(f"--layout-spread {args.layout_spread:g} (trained at {spread:g})")
    if args.head is None and head is not None:
        used.append(f"--head {head}")
    elif head is not None and args.head is not None and args.head != head:
        departs.append(f"--head {args.head} (its recipe deploys {head})")
    if used:
        perturbed = [
            ",".join(f"{k}={v:g}" for k, v in p.items() if v) for p in setting.get("perturbations") or []
        ]
        perturbed = [p for p in perturbed if p]
        note = f"; its data was generated under perturbations {';'.join(perturbed)}" if perturbed else ""
        log.info("using the checkpoint's training setting: %s (flags override)%s", " ".join(used), note)
    if departs:
        log.warning(
            "evaluating outside the setting %s was trained for: %s; expect lower success (leave the flags "
            "out to evaluate its own setting)", folder, "; ".join(departs),
        )  # fmt: skip
    return replace(
        args,
        checkpoint=folder,
        tasks=args.tasks if args.tasks is not None else ",".join(tasks) if tasks else DEFAULT_TASKS,
        layout_spread=args.layout_spread if args.layout_spread is not None
        else spread if spread is not None else DEFAULT_LAYOUT_SPREAD,
        head=args.head if args.head is not None else head,
    )  # fmt: skip


def _untrained_tasks(selector: str, trained: list[str]) -> str | None:
    """'--tasks X (N of its M tasks were not trained on, e.g. ...)' or None when all were trained on."""
    from ervla.envs.tabletop.tasks import resolve_tasks

    try:
        ids = [t.task_id for n in split_list(selector) for t in resolve_tasks(n)]
    except KeyError:  # a typo: check_args names it
        return None
    new = [t for t in dict.fromkeys(ids) if t not in trained]
    if not new:
        return None
    n = len(set(ids))
    return f"--tasks {selector} ({len(new)} of its {n} tasks were not in its training data, e.g. {new[0]})"


def policy_settings(policy) -> dict:
    """What a policy acts with, for the report: an ErvlaPolicy's head, mode, noise scale, snapping and
    clipping (from its PolicyConfig, after the CLI's overrides); the scripted expert's name otherwise."""
    cfg = getattr(policy, "cfg", None)
    if cfg is None:
        return {"policy": getattr(policy, "__name__", type(policy).__name__)}
    return {
        "head": cfg.head,
        "mode": cfg.mode,
        "noise_scale": cfg.noise_scale,
        "noise_draw": cfg.noise_draw,
        "snap_binary": cfg.snap_binary,
        "clip_actions": cfg.clip_actions,
    }
