"""`ervla sim generate`: scripted-expert demonstrations -> a LeRobot v3 dataset, in parallel processes.

Episode i of a run uses seed `seed + i` and task number i mod (number of tasks selected), so the dataset
is balanced over the tier's instructions and identical for any worker count: every episode is a pure
function of (task, seed, settings), computed by whichever worker gets it, and episodes are written in
index order. A seed whose demonstration fails (rare) is replaced by a derived seed, deterministically.
Each worker process builds its own environment (MuJoCo models and GL contexts are not shareable).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from ervla.envs.tabletop.tasks import FAMILIES, TIERS, TaskSpec, tier_tasks

if TYPE_CHECKING:  # the simulator itself loads on first use (this module is the CLI's argument type)
    from ervla.data.episode import Episode
    from ervla.envs.tabletop.env import TabletopEnv

log = logging.getLogger(__name__)
RETRY_SEED_STRIDE = 1_000_003  # attempt k of episode seed s uses s + k * stride (far from other episodes)


@dataclass(frozen=True)
class GenerateArgs:
    """Generate scripted-expert demonstrations of one family/tier and write them as a LeRobot v3 dataset."""

    family: str = "drawer"  # task family: "drawer", "clearing", or "all"
    tier: str = "basic"  # tier: "basic", "distractors", "semantic", "long_horizon", or "all"
    # demonstrations in total: the dataset's size, as LeRobot's record counts it (the selected tasks take
    # turns, so each gets about episodes / tasks); `ervla eval --episodes` counts per task and setting instead
    episodes: int = 10
    seed: int = 0  # seed of episode 0; episode i uses seed + i
    out: Path = Path("runs/sim/dataset")  # output folder (a LeRobot v3 dataset)
    workers: int = 1  # parallel worker processes (1 = run in this process)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every camera
    overwrite: bool = False  # replace an existing output folder
    perturbations: str = ""  # e.g. "lighting=0.5,table=0.3" (training data is normally unperturbed)
    masks: bool = False  # also store per-step segmentation masks (large)
    shadows: bool = False  # render shadows and reflections (slower on a CPU)
    max_attempts: int = 3  # seeds tried per episode before giving up on it
    layout_spread: float = 1.0  # object placement: 0 = one fixed layout per task, 1 = fully randomized
    tasks: str = ""  # task ids / "<family>/<tier>" joined by ","; when set it replaces family and tier
    # one motion style (speeds, heights, pauses, tremor) for every demonstration: the expert's random
    # stream of this seed instead of each episode's own; None = a new style per episode
    expert_seed: int | None = None
    # std (m) of correlated noise on the executed TCP motion while the clean expert action is recorded
    # (DART): demonstrations that show how to return to the plan; 0 = demonstrations replay exactly
    action_noise: float = 0.0


def selected_tasks(family: str, tier: str) -> tuple[TaskSpec, ...]:
    """The suite tasks of `family`/`tier` ("all" allowed for either), in suite order."""
    fams = FAMILIES if family == "all" else (family,)
    tiers = TIERS if tier == "all" else (tier,)
    for name, val, allowed in (("family", family, FAMILIES), ("tier", tier, TIERS)):
        if val != "all" and val not in allowed:
            raise ValueError(f"{name} {val!r} is unknown; use one of {(*allowed, 'all')}")
    return tuple(t for f in fams for tr in tiers for t in tier_tasks(f, tr))


def args_tasks(args: GenerateArgs) -> tuple[TaskSpec, ...]:
    """The tasks a generation run cycles through: `args.tasks` if given, else family x tier."""
    if not args.tasks:
        return selected_tasks(args.family, args.tier)
    from ervla.envs.tabletop.tasks import resolve_tasks

    found: list[TaskSpec] = []
    for name in (n.strip() for n in args.tasks.split(",") if n.strip()):
        try:
            found += [t for t in resolve_tasks(name) if t not in found]
        except KeyError as e:
            raise ValueError(f"--tasks: {e.args[0]}") from None
    return tuple(found)


# --- worker side -------------------------------------------------------------------------------------
_ENV: TabletopEnv | None = None
_ENV_KEY: tuple | None = None


def _init_worker() -> None:
    from ervla.annotate.executors import die_with_parent

    # Mesa's software rasteriser would otherwise start one thread per core in every worker.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    die_with_parent()  # a killed `ervla sim generate` leaves no simulator processes behind


def _env_for(args: GenerateArgs) -> TabletopEnv:
    from ervla.envs.tabletop.env import EnvConfig, TabletopEnv
    from ervla.envs.tabletop.perturb import Perturbations

    global _ENV, _ENV_KEY
    key = (args.image_size, args.perturbations, args.shadows, args.layout_spread, args.tasks)
    if _ENV is None or key != _ENV_KEY:
        if _ENV is not None:
            _ENV.close()
        cfg = EnvConfig(
            image_size=tuple(args.image_size),
            shadows=args.shadows,
            terminate_on_success=False,
            layout_spread=args.layout_spread,
        )
        _ENV = TabletopEnv(args_tasks(args), Perturbations.parse(args.perturbations), None, cfg)
        _ENV_KEY = key
    return _ENV


def demonstrate(args: GenerateArgs, index: int) -> Episode:
    """Episode `index` of a generation run: a successful, validated expert demonstration."""
    from ervla.data.episode import validate
    from ervla.envs.tabletop.expert import ExpertConfig
    from ervla.envs.tabletop.record import RecordConfig, rollout_expert

    tasks = args_tasks(args)
    task = tasks[index % len(tasks)]
    env = _env_for(args)
    rec = RecordConfig(masks=args.masks)
    for attempt in range(args.max_attempts):
        seed = args.seed + index + attempt * RETRY_SEED_STRIDE
        ep, info = rollout_expert(
            env,
            seed,
            task=task.task_id,
            episode_id=str(index),
            expert=ExpertConfig(),
            config=rec,
            expert_seed=args.expert_seed,
            action_noise=args.action_noise,
        )
        if info["success"]:
            return validate(ep, require_calibration=True)
        log.warning(
            "expert failed on %s seed %d (progress %.2f); trying another seed",
            task.task_id,
            seed,
            info["progress"],
        )
    raise RuntimeError(
        f"the scripted expert failed {args.max_attempts} times on {task.task_id!r} for episode {index} "
        f"(seeds {args.seed + index} + k*{RETRY_SEED_STRIDE}); raise max_attempts or report the task"
    )


# --- driver side -------------------------------------------------------------------------------------
def _check(args: GenerateArgs) -> None:
    from ervla.envs.tabletop.perturb import Perturbations

    if args.episodes < 1:
        raise ValueError(f"episodes is {args.episodes}; generate at least 1")
    if args.workers < 1:
        raise ValueError(f"workers is {args.workers}; use 1 (in-process) or more")
    if Perturbations.parse(args.perturbations).camera > 0:
        raise ValueError(
            "perturbations: 'camera' cannot be written to one LeRobot dataset (it stores one static "
            "calibration per camera); evaluate camera perturbations online with ervla.envs.tabletop.make "
            "instead"
        )
    if not args_tasks(args):
        raise ValueError(f"tasks={args.tasks!r} selects no task; see `ervla sim tasks`")
    if not 0.0 <= args.action_noise <= 0.02:
        raise ValueError(
            f"action_noise is {args.action_noise!r} m; give a std in [0, 0.02], e.g. 0.004 (0 = off)"
        )


def episodes_line(episodes: int, tasks: int) -> str:
    """'5 demonstrations in total (--episodes is the dataset's size, not a count per task: its 3 tasks take
    turns, 2 or 1 each)': what --episodes means here, where `ervla eval --episodes` counts per task."""
    lo, extra = divmod(episodes, tasks)
    each = f"{lo} each" if not extra else f"{lo + 1} or {lo} each" if lo else f"1 for {extra} of them"
    turns = "its one task" if tasks == 1 else f"its {tasks} tasks take turns, {each}"
    plural = "s" if episodes != 1 else ""
    why = "--episodes is the dataset's size, not a count per task"
    return f"{episodes} demonstration{plural} in total ({why}: {turns})"


def _episodes(args: GenerateArgs, bar) -> Iterator[Episode]:
    """Episodes 0..N-1 in order; with workers > 1 at most 2 per worker are in flight (bounded memory)."""
    if args.workers == 1:
        for i in range(args.episodes):
            yield demonstrate(args, i)
            bar.update(1)
        return
    ctx = mp.get_context("spawn")  # GL contexts and MuJoCo state must not be forked
    with ProcessPoolExecutor(args.workers, mp_context=ctx, initializer=_init_worker) as pool:
        pending: deque = deque()
        nxt = 0
        while nxt < args.episodes or pending:
            while nxt < args.episodes and len(pending) < 2 * args.workers:
                pending.append(pool.submit(demonstrate, args, nxt))
                nxt += 1
            yield pending.popleft().result()
            bar.update(1)


def generate(args: GenerateArgs) -> Path:
    """Write `args.episodes` expert demonstrations as a LeRobot v3 dataset at `args.out`; returns the path."""
    from ervla.data.lerobot import write_lerobot_dataset
    from ervla.envs.tabletop.record import ROBOT_TYPE
    from ervla.progress import progress_bar

    _check(args)
    args = replace(args, out=Path(args.out), image_size=tuple(args.image_size))
    noise = f", action noise {args.action_noise * 1000:g} mm" if args.action_noise else ""
    log.info(
        "generating %s of %s (seed %d, %d worker(s)%s) -> %s",
        episodes_line(args.episodes, len(args_tasks(args))), args.tasks or f"{args.family}/{args.tier}",
        args.seed, args.workers, noise, args.out,
    )  # fmt: skip
    with progress_bar(
        total=args.episodes, desc=f"sim {args.tasks or args.family + '/' + args.tier}", unit="ep"
    ) as bar:
        out = write_lerobot_dataset(
            _episodes(args, bar), args.out, overwrite=args.overwrite, robot_type=ROBOT_TYPE, progress=False
        )
    return Path(out)
