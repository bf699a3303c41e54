"""What a tabletop evaluation runs and what it records: `EvalConfig` (tasks, episodes, seeds, perturbations,
step budget, execution), one `EpisodeRecord` per episode and the `EvalResult` of a run (`ervla.eval.runner`
runs them; `ervla.eval.records` keeps them on disk; `ervla.eval.report` aggregates them)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ervla.policy.protocol import PolicyLike
from ervla_client.executor import EXEC_MODES  # the chunk execution modes, defined once with them

TASK_SEED_MODES = ("distinct", "shared")  # `EvalConfig.task_seeds`: a seed range per task, or one for all
INSTRUCTION_MODES = ("own", "shuffled")  # `EvalConfig.instructions`: the task's own, or the shuffled control
STOP_REASONS = ("success", "budget", "stalled")  # `EpisodeRecord.stop`: why an episode ended

PolicyFactory = Callable[[Any], PolicyLike]  # env -> policy (called once per episode, with its env)


def parse_perturbation_settings(text: str | tuple[str, ...]) -> tuple[str, ...]:
    """Sweep settings: "" -> ("",); "none;camera=0.5" -> ("", "camera=0.5") ("none" = unperturbed)."""
    parts = text.split(";") if isinstance(text, str) else list(text)
    out = tuple("" if p.strip().lower() in ("", "none") else p.strip() for p in parts)
    return out or ("",)


def perturbation_label(p) -> str:
    """Canonical name of a `Perturbations` setting: "none" or "camera=0.5,lighting=1" (axis order)."""
    act = p.active
    return ",".join(f"{k}={v:g}" for k, v in act.items()) if act else "none"


def parse_max_steps(text: str) -> int | dict[str, int] | None:
    """Step budget text: "" -> None (the env's); "400" -> 400; "basic=300,long_horizon=900" -> per tier."""
    text = text.strip()
    if not text:
        return None
    fix = "use a number of steps like 400, or per tier like basic=300,long_horizon=900"
    if "=" not in text:
        if not text.isdigit():
            raise ValueError(f"--max-steps {text!r} is not a step count; {fix}")
        return int(text)
    out: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep or not v.strip().isdigit():
            raise ValueError(f"--max-steps entry {part!r} needs the form tier=steps; {fix}")
        out[k.strip()] = int(v)
    return out


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate and how episodes run."""

    tasks: str = "all"  # "all", a family, "<family>/<tier>", a task id, or several joined by ","
    episodes: int = 1  # episodes per task (and per perturbation setting)
    seed: int = 0  # first episode seed (`task_seeds` says how the tasks share them out)
    # "distinct": task k of the evaluated set (in report order) runs episode seeds seed + k * episodes + j,
    # so each task has layouts of its own. "shared" (the protocol before 2026-12-25): every task runs
    # seed + j; an episode seed places the target at the same spot and heading in every task (the layout is
    # drawn from the seed alone), so 5 tasks x 6 seeds were 6 layouts and intervals over tasks too narrow
    task_seeds: str = "distinct"
    perturbations: str = ""  # "" = none; "camera=0.5,lighting=1"; settings joined by ";" sweep them
    max_steps: int | Mapping[str, int] | None = None  # None = the env's budget; or {tier: steps}
    execute_steps: int | None = None  # actions executed per chunk before re-querying; None = whole chunk
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every rendered camera
    cameras: tuple[str, ...] | None = None  # views the policy gets (the only ones rendered); None = all
    render: bool = True  # False skips rendering ("images" is then {}): for privileged/blind policies
    save_videos: bool = False  # write one mp4 per episode (every camera tiled side by side)
    video_dir: Path | None = None  # where videos go (required with save_videos)
    progress: bool = True  # show a progress bar
    layout_spread: float = 1.0  # object placement (`EnvConfig.layout_spread`): 0 fixed layout, 1 random
    stall_steps: int = 50  # early stop after this many steps without progress or motion; 0 = never
    stall_motion_m: float = 0.005  # TCP displacement (m) within a stall window that counts as no motion
    stall_gripper: float = 0.05  # jaw closure change (0..1) within a stall window that counts as none
    num_envs: int = 1  # episodes run in lockstep; their policy queries share one batched forward
    executor: str = "broker"  # chunk execution (`ervla.serve.executor`): broker, ensemble, async or rtc
    ensemble_decay: float = 0.01  # "ensemble": ACT's m in w_i = exp(-m i) over overlapping chunks
    # simulated inference delay in ms: each chunk takes effect ceil(D / control period) steps after the
    # observation it was asked with, the env executing the previous chunk meanwhile (0 = none)
    latency_ms: float = 0.0
    # "own": each episode's policy is told its task's instruction. "shuffled": the instruction-shuffled
    # control: told the canonical instruction of another evaluated task (one whose instruction differs),
    # drawn from the episode seed, while success is still judged on the real task. A policy that follows
    # its instruction then drops to the rate of one that ignores it (`shuffled_instructions`)
    instructions: str = "own"

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes}; evaluate at least 1 episode per task")
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"execute_steps={self.execute_steps}; use None (whole chunk) or >= 1")
        if self.save_videos and self.video_dir is None:
            raise ValueError("save_videos needs video_dir (the CLI sets it to <out>/videos)")
        if self.save_videos and not self.render:
            raise ValueError("save_videos needs render=True")
        if self.stall_steps < 0 or self.stall_motion_m < 0 or self.stall_gripper < 0:
            raise ValueError(
                f"stall_steps={self.stall_steps}, stall_motion_m={self.stall_motion_m}, stall_gripper="
                f"{self.stall_gripper}; use values >= 0 (stall_steps=0 turns early termination off)"
            )
        if self.executor not in EXEC_MODES:
            raise ValueError(f"--executor {self.executor!r} unknown; choose from {', '.join(EXEC_MODES)}")
        if not (math.isfinite(self.latency_ms) and 0 <= self.latency_ms <= 60_000):
            raise ValueError(f"--latency-ms {self.latency_ms}: use a delay in ms from 0 to 60000 (0 = none)")
        if self.num_envs < 1:
            raise ValueError(f"num_envs={self.num_envs}; run at least 1 environment")
        if self.task_seeds not in TASK_SEED_MODES:
            raise ValueError(
                f"task_seeds={self.task_seeds!r} unknown; choose from {', '.join(TASK_SEED_MODES)}"
            )
        if self.instructions not in INSTRUCTION_MODES:
            raise ValueError(
                f"instructions={self.instructions!r} unknown; choose from {', '.join(INSTRUCTION_MODES)}"
            )
        if self.cameras is not None:
            from ervla.envs.tabletop.scene import CAMERAS

            bad = [c for c in self.cameras if c not in CAMERAS]
            if bad or not self.cameras:
                raise ValueError(f"cameras={self.cameras} has unknown views {bad}; choose from {CAMERAS}")
        ms = self.max_steps
        if isinstance(ms, Mapping):
            from ervla.envs.tabletop.tasks import TIERS

            bad = [k for k in ms if k not in TIERS]
            if bad:
                raise ValueError(f"max_steps names unknown tiers {bad}; tiers are {TIERS}")
            if any(v < 1 for v in ms.values()):
                raise ValueError(f"max_steps {dict(ms)} must be >= 1 per tier")
        elif ms is not None and ms < 1:
            raise ValueError(f"max_steps={ms}; use None (the env's budget) or >= 1")
        for s in parse_perturbation_settings(self.perturbations):
            from ervla.envs.tabletop.perturb import Perturbations

            Perturbations.parse(s)  # validates early

    def latency_steps(self, control_hz: float) -> int:
        """The simulated delay in control steps: ceil(latency_ms / control period), 0 without a delay."""
        return math.ceil(self.latency_ms * control_hz / 1000.0 - 1e-9) if self.latency_ms > 0 else 0

    def steps_for(self, tier: str) -> int | None:
        """The step budget for a tier (None = the env's own)."""
        if isinstance(self.max_steps, Mapping):
            return self.max_steps.get(tier)
        return self.max_steps

    def task_specs(self):
        from ervla.envs.tabletop.tasks import resolve_tasks

        seen: dict[str, Any] = {}
        for name in filter(None, (n.strip() for n in self.tasks.split(","))):
            for t in resolve_tasks(name):
                seen.setdefault(t.task_id, t)
        if not seen:
            raise ValueError(f"tasks={self.tasks!r} selects no tasks")
        return tuple(seen.values())

    def episode_seed(self, task_index: int, j: int) -> int:
        """The episode seed of episode j of the task_index-th evaluated task (`task_seeds`); every
        perturbation setting runs the same seeds, so settings stay paired."""
        return task_episode_seed(self.seed, self.episodes, self.task_seeds, task_index, j)

    def jobs(self) -> list[tuple[str, Any, int]]:
        """Every episode in report order: (perturbation setting text, task spec, episode seed)."""
        specs = self.task_specs()
        return [
            (s, spec, self.episode_seed(k, j))
            for s in parse_perturbation_settings(self.perturbations)
            for k, spec in enumerate(specs)
            for j in range(self.episodes)
        ]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["max_steps"] = dict(self.max_steps) if isinstance(self.max_steps, Mapping) else self.max_steps
        d["video_dir"] = str(self.video_dir) if self.video_dir is not None else None
        d["image_size"] = list(self.image_size)
        d["cameras"] = list(self.cameras) if self.cameras is not None else None
        return d


def task_episode_seed(seed: int, episodes: int, task_seeds: str, task_index: int, j: int) -> int:
    """Episode j of the task_index-th task of an evaluation from `seed` with `episodes` per task:
    seed + task_index * episodes + j ("distinct": consecutive blocks, never overlapping), or seed + j for
    every task ("shared")."""
    if task_seeds not in TASK_SEED_MODES:
        raise ValueError(f"task_seeds={task_seeds!r} unknown; choose from {', '.join(TASK_SEED_MODES)}")
    return seed + j + (task_index * episodes if task_seeds == "distinct" else 0)


COT_KEPT, COT_CHARS = 8, 500  # an episode record keeps this many distinct CoT texts, each cut to this length


@dataclass(frozen=True)
class EpisodeRecord:
    """The outcome of one closed-loop episode."""

    task_id: str
    family: str
    tier: str
    seed: int  # episode seed
    success: bool  # the simulator's verdict at the end
    progress: float  # fraction of subtasks done at the end (1.0 on success)
    steps: int  # environment steps taken
    perturbations: str  # canonical setting label, "none" or "camera=0.5,..."
    instruction: str = ""  # what the policy was told (paraphrased under the language perturbation)
    # under the instruction-shuffled control: the task whose instruction the policy was told ("" = its own)
    told_task: str = ""
    max_progress: float = 0.0  # best progress reached during the episode
    queries: int = 0  # policy.infer calls
    video: str | None = None  # path of the episode's mp4, if saved
    stop: str = "budget"  # why it ended: "success", "budget" (step limit) or "stalled" (early termination)
    budget: int = 0  # the episode's step budget
    # mean ||a_s - 2 a_(s-1) + a_(s-2)|| over the arm dims (all but the last, the gripper command) at the
    # chunk seams s (the steps a new chunk took effect): how hard the motion jerks where chunks meet;
    # None without a seam (`seam_jerk`)
    seam_jerk: float | None = None
    # each subtask of the task (goal tracker order, e.g. "open the drawer", "pick up the red toy car", "put
    # ...") -> whether it was achieved at any step: where a failing episode got to, which the end-of-episode
    # progress hides once an object is dropped again; {} in records written before the field
    subtasks: dict[str, bool] = field(default_factory=dict)
    # the CoT texts the policy wrote (its "cot" output), each new one once, in order, at most COT_KEPT of
    # at most COT_CHARS characters: what a /cot policy reasoned (did it name the object the instruction
    # means?); [] for /no_cot and in records written before the field
    cot: list[str] = field(default_factory=list)
    # the scene's objects the gripper picked up (held above their start height) at some step, in the order
    # first lifted, targets and distractors alike: which object the policy went for, the one its
    # instruction or CoT meant or another; [] in records written before the field and for envs without it
    lifted: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class EvalResult:
    config: EvalConfig
    records: list[EpisodeRecord] = field(default_factory=list)
    wall_s: float = 0.0

    def summary(self) -> dict:
        from ervla.eval.report import aggregate

        return aggregate(self.records)

    def to_dict(self) -> dict:
        return {
            "config": self.config.to_dict(),
            "records": [r.to_dict() for r in self.records],
            "summary": self.summary(),
            "wall_s": self.wall_s,
        }
