"""Closed-loop rollouts of a policy in the embedded tabletop benchmark (`ervla.envs.tabletop`).

    result = evaluate(ErvlaPolicy.load("runs/policy"), EvalConfig(tasks="drawer/basic", episodes=5))
    result = evaluate(ExpertPolicy, EvalConfig(tasks="clearing"))  # a factory: called with each env
    result = evaluate(policy, EvalConfig(tasks="drawer", num_envs=8))  # 8 envs, one batched forward

A policy has `reset()` and `infer({"images", "instruction", "state"}) -> {"actions": (T, 7)}`. Each chunk is
executed open-loop for `execute_steps` (<= T) steps, then the policy is queried again, until the simulator
reports success (the episode terminates), the step budget runs out, or the episode stalls (below). Success
and progress are decided by the simulator's goal tracker, never by the policy.

Early termination ("stalled"): an episode ends when, for `stall_steps` consecutive steps, the task's
progress and subtask states did not change, the TCP stayed within `stall_motion_m` of where the window
began and the jaw closure within `stall_gripper` of it (true simulator state, not the noisy observation).
Such an episode is a failure: it had not succeeded when it stopped and was not moving towards doing so.
The record says why each episode ended (`stop`: "success", "budget" or "stalled"). `stall_steps=0` turns
the rule off and every failing episode runs its whole budget.

Parallel environments: with `num_envs = N`, N episodes run in lockstep, one action each per iteration; the
episodes that need a new chunk are answered by ONE call of the policy's `infer_batch(observations,
states)` (`ErvlaPolicy` has it; per-episode states come from `episode_state()`). A policy without it is
queried one observation at a time; a factory gets one policy per episode. Records come back in job order
and equal the serial ones for a deterministic policy (each episode draws noise from its own generator).

Inference delay (`latency_ms` = D): the policy "thinks" for d = ceil(D / control period) steps; the env
keeps executing the previous chunk meanwhile and the new chunk takes effect d steps after the observation
it was asked with, its first d actions then stale (`ChunkExecutor(latency_steps=d)`: how each executor
spends those steps). The episode's first chunk is computed before its first step. D = 0 is the undelayed
loop; the references (expert, random) always act undelayed with the broker.

Cameras: `cameras` names the views the policy receives; only those are rendered, unless videos are asked
for (then every camera is rendered for the video and the policy still sees only its own).

Determinism: episode j of every task and every perturbation setting uses episode seed `cfg.seed + j`, so the
same config gives the same records (for a deterministic policy), and settings are paired: a perturbed
episode shows the same objects and layout as its unperturbed twin (perturbation streams are independent).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ervla.io_utils import atomic_write_json, read_json_object
from ervla.policy.protocol import PolicyLike, is_batched, is_policy
from ervla_client.executor import EXEC_MODES  # the chunk execution modes, defined once with them

INSTRUCTION_MODES = ("own", "shuffled")  # `EvalConfig.instructions`: the task's own, or the shuffled control

log = logging.getLogger(__name__)

ACTION_DIM = 7
STOP_REASONS = ("success", "budget", "stalled")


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
    seed: int = 0  # episode j uses episode seed `seed + j`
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

    def jobs(self) -> list[tuple[str, Any, int]]:
        """Every episode in report order: (perturbation setting text, task spec, episode seed)."""
        specs = self.task_specs()
        return [
            (s, spec, self.seed + j)
            for s in parse_perturbation_settings(self.perturbations)
            for spec in specs
            for j in range(self.episodes)
        ]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["max_steps"] = dict(self.max_steps) if isinstance(self.max_steps, Mapping) else self.max_steps
        d["video_dir"] = str(self.video_dir) if self.video_dir is not None else None
        d["image_size"] = list(self.image_size)
        d["cameras"] = list(self.cameras) if self.cameras is not None else None
        return d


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


class ExpertPolicy:
    """The scripted expert behind the policy interface (it reads privileged simulator state from `env`).

    Returns one-action chunks, so the expert stays closed loop whatever `execute_steps` is. `ExpertPolicy`
    itself is a valid policy factory: `evaluate(ExpertPolicy, cfg)`. It needs no images (`views = ()`).
    """

    views: tuple[str, ...] = ()  # cameras it consumes: none, it reads simulator state

    def __init__(self, env, config=None):
        self.env, self.config = env, config
        self._expert = None
        self._setup = None

    def reset(self) -> None:
        self._expert, self._setup = None, None
        if self.env.setup is not None:
            self._build()

    def _build(self) -> None:
        from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert

        e = self.env
        self._expert = ScriptedExpert(e.world, e.setup.task, e.setup.seed, self.config or ExpertConfig())
        self._setup = e.setup

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self._expert is None or self._setup is not self.env.setup:  # a new episode without reset()
            self._build()
        return {"actions": self._expert.act()[None].astype(np.float32)}


class RandomPolicy:
    """Uniform random actions within the env's action limits, seeded by the episode seed (a floor: what
    SR/PS look like without any skill). A factory like `ExpertPolicy`: `evaluate(RandomPolicy, cfg)`."""

    views: tuple[str, ...] = ()  # cameras it consumes: none

    def __init__(self, env, chunk: int = 1):
        self.env, self.chunk = env, chunk
        self._rng = np.random.default_rng(0)

    def reset(self) -> None:
        from ervla.envs.tabletop.perturb import stream

        seed = self.env.setup.seed if self.env.setup is not None else 0
        self._rng = stream(seed, "eval/random-policy")

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        lo, hi = self.env.action_space.low, self.env.action_space.high
        return {"actions": self._rng.uniform(lo, hi, (self.chunk, len(lo))).astype(np.float32)}


REFERENCE_POLICIES: dict[str, PolicyFactory] = {"expert": ExpertPolicy, "random": RandomPolicy}


def evaluate_references(
    cfg: EvalConfig, names: Sequence[str] = ("expert", "random")
) -> dict[str, EvalResult]:
    """The reference policies on the same tasks, seeds, settings, step budget and stop rule as `cfg`
    (without rendering: neither reads images; undelayed, with the broker: they answer one action)."""
    bad = [n for n in names if n not in REFERENCE_POLICIES]
    if bad:
        raise ValueError(f"--references {','.join(bad)} unknown; choose from {','.join(REFERENCE_POLICIES)}")
    ref_cfg = replace(cfg, render=False, save_videos=False, video_dir=None, cameras=None, progress=False,
                      executor="broker", latency_ms=0.0)  # fmt: skip
    out = {}
    for n in names:
        out[n] = evaluate(REFERENCE_POLICIES[n], ref_cfg)
        log.info("reference %s: SR %.2f", n, out[n].summary()["overall"]["success_rate"])
    return out


# a policy object (infer + reset), as opposed to a policy class that is built per env (`PolicyLike`)
is_policy_instance = is_policy


def policy_views(policy) -> tuple[str, ...] | None:
    """The camera views a policy (or factory) declares it consumes (`views`, else the views its
    `observation` spec records, as `ErvlaPolicy` has), or None when it does not say."""
    v = getattr(policy, "views", None)
    if v is None:
        v = getattr(getattr(policy, "observation", None), "views", None)
    return tuple(v) if v is not None else None


def checked_actions(out: Mapping[str, Any]) -> np.ndarray:
    """A policy output's "actions" as a finite (T, ACTION_DIM) chunk, or a ValueError saying what is wrong."""
    a = np.asarray(out["actions"], dtype=np.float32)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < ACTION_DIM:
        raise ValueError(f"policy returned actions of shape {a.shape}; expected (T >= 1, {ACTION_DIM})")
    if not np.isfinite(a[:, :ACTION_DIM]).all():
        raise ValueError("policy returned non-finite actions")
    return a[:, :ACTION_DIM]


def _frame(obs: Mapping[str, Any]) -> np.ndarray | None:
    imgs = obs.get("images") or {}
    return np.concatenate(list(imgs.values()), axis=1) if imgs else None


class _StallWatch:
    """The early-termination rule of the module docstring, fed true simulator state after each step."""

    def __init__(self, cfg: EvalConfig):
        self.k, self.eps_pos, self.eps_grip = cfg.stall_steps, cfg.stall_motion_m, cfg.stall_gripper
        self._anchor: tuple | None = None

    def update(self, step: int, env, info: Mapping[str, Any]) -> bool:
        """True when the episode has stalled for k steps."""
        if self.k <= 0:
            return False
        pos = env.world.ee_pose()[0]
        grip = env.world.gripper_closure()
        key = (float(info["progress"]), tuple(sorted(info["subtasks"].items())))
        a = self._anchor
        if (
            a is None
            or key != a[0]
            or float(np.linalg.norm(pos - a[1])) > self.eps_pos
            or abs(grip - a[2]) > self.eps_grip
        ):
            self._anchor = (key, pos, grip, step)
            return False
        return step - a[3] >= self.k


class _Episode:
    """One running episode in a slot: its env, its action queue, its counters."""

    ex = None  # a ChunkExecutor for the "ensemble"/"async" modes (set by `_Queries.start`)

    def __init__(self, index: int, setting: str, spec, seed: int, cfg: EvalConfig, env_kw: dict):
        import ervla.envs.tabletop as sim
        from ervla.envs.tabletop.perturb import Perturbations

        pz = Perturbations.parse(setting)
        self.index, self.spec, self.seed, self.cfg = index, spec, seed, cfg
        self.label = perturbation_label(pz)
        self.env = sim.make(
            spec,
            perturbations=pz,
            max_steps=cfg.steps_for(spec.tier),
            layout_spread=cfg.layout_spread,
            **env_kw,
        )
        self.obs, self.info = self.env.reset(seed=seed)
        self.steps = self.queries = 0
        self.best = float(self.info["progress"])
        self.reached = dict(self.info["subtasks"])
        self.queue: deque[np.ndarray] = deque()
        self.actions: list[np.ndarray] = []  # every executed action (for the seam jerk)
        self.seams: list[int] = []  # broker queue: steps at which a new chunk took effect
        self.stall = _StallWatch(cfg)
        self.stop: str | None = None
        self.video_path = None
        self.frames = None
        if cfg.save_videos:
            self.video_path = Path(cfg.video_dir) / _safe(self.label) / spec.task_id / f"seed{seed}.mp4"
            self.frames = [_frame(self.obs)]

    told: tuple[str, str] | None = None  # (task id, instruction) under the shuffled control (set by evaluate)

    def policy_obs(self) -> dict[str, Any]:
        imgs = self.obs.get("images", {})
        if self.cfg.cameras is not None:
            imgs = {c: imgs[c] for c in self.cfg.cameras if c in imgs}
        text = self.info["instruction"] if self.told is None else self.told[1]
        return {"images": imgs, "instruction": text, "state": self.obs["state"]}

    def give(self, out: Mapping[str, Any]) -> None:
        chunk = checked_actions(out)
        n = len(chunk) if self.cfg.execute_steps is None else min(self.cfg.execute_steps, len(chunk))
        self.queue.extend(chunk[:n])
        self.queries += 1
        if self.steps > 0:
            self.seams.append(self.steps)

    def step(self) -> None:
        action = self.queue.popleft() if self.ex is None else self.ex.step(self.policy_obs())
        self.actions.append(np.asarray(action, dtype=np.float64))
        obs, _, terminated, truncated, info = self.env.step(action)
        self.obs, self.info = obs, info
        self.steps += 1
        self.best = max(self.best, float(info["progress"]))
        for name, done in info["subtasks"].items():
            self.reached[name] = self.reached.get(name, False) or bool(done)
        if self.frames is not None:
            self.frames.append(_frame(obs))
        if terminated:
            self.stop = "success"
        elif truncated:
            self.stop = "success" if info["success"] else "budget"
        elif self.stall.update(self.steps, self.env, info):
            self.stop = "stalled"

    def finish(self) -> EpisodeRecord:
        video = None
        if self.frames is not None and self.frames[0] is not None:
            from ervla.data.video import encode_video

            self.video_path.parent.mkdir(parents=True, exist_ok=True)
            encode_video(np.stack(self.frames), self.video_path, fps=self.env.config.control.control_hz)
            video = str(self.video_path)
        budget = int(self.env.max_steps)
        self.env.close()
        seams = self.seams
        if self.ex is not None:
            self.ex.close()
            self.queries, seams = self.ex.queries, self.ex.seams
        told = ("", self.info["instruction"]) if self.told is None else self.told
        return EpisodeRecord(
            task_id=self.spec.task_id, family=self.spec.family, tier=self.spec.tier, seed=self.seed,
            success=bool(self.info["success"]), progress=float(self.info["progress"]), steps=self.steps,
            perturbations=self.label, instruction=told[1], told_task=told[0], max_progress=self.best,
            queries=self.queries, video=video, stop=self.stop or "budget", budget=budget,
            seam_jerk=seam_jerk(self.actions, seams), subtasks=dict(self.reached),
        )  # fmt: skip


def seam_jerk(actions: Sequence[np.ndarray], seams: Sequence[int]) -> float | None:
    """Mean ||a_s - 2 a_(s-1) + a_(s-2)|| over the arm dims (all but the last, the gripper command, whose
    open/close flips would swamp it) at the seams s >= 2 that were executed; None without one."""
    a = np.asarray(actions, dtype=np.float64)
    jumps = [np.linalg.norm((a[s] - 2 * a[s - 1] + a[s - 2])[:-1]) for s in seams if 2 <= s < len(a)]
    return float(np.mean(jumps)) if jumps else None


class _Queries:
    """Answers the policy queries of one lockstep iteration: one `infer_batch` for a batched policy,
    else one `infer` per episode (a factory gets its own policy per episode)."""

    def __init__(self, policy, num_envs: int):
        self.policy = policy
        self.batched = is_batched(policy)
        self.shared = is_policy(policy)
        if self.shared and not self.batched and num_envs > 1:
            raise ValueError(
                f"num_envs={num_envs} needs a policy with infer_batch/episode_state (ErvlaPolicy has them) "
                "or a factory env -> policy; use num_envs=1 for this policy"
            )
        self._state: dict[int, Any] = {}
        self._lock = threading.Lock()

    def start(self, ep: _Episode) -> None:
        if self.batched:
            st = self._state[ep.index] = self.policy.episode_state(ep.seed)  # own noise per episode
            fn = lambda obs: self.policy.infer_batch([obs], [st])[0]  # noqa: E731
            rtc_fn = lambda obs, rtc: self.policy.infer(obs, episode=st, rtc=rtc)  # noqa: E731
        else:
            pol = self.policy if self.shared else self.policy(ep.env)
            reset_policy(pol, ep.seed)
            self._state[ep.index] = pol
            fn = pol.infer
            rtc_fn = lambda obs, rtc: pol.infer(obs, rtc=rtc)  # noqa: E731
        cfg = ep.cfg
        asked = self.policy if self.batched else self._state[ep.index]
        if cfg.executor == "rtc" and not _takes_rtc(asked):
            raise ValueError(
                f"--executor rtc sends the committed prefix as infer(obs, rtc=...), which "
                f"{type(asked).__name__}.infer does not take; use an ErvlaPolicy or --executor async"
            )
        delay = cfg.latency_steps(ep.env.config.control.control_hz)
        # broker without a delay == the runner's own chunk queue (batched across envs)
        if cfg.executor != "broker" or delay > 0:
            from ervla_client.executor import ChunkExecutor

            def chunk_fn(obs, rtc=None, fn=fn, rtc_fn=rtc_fn):
                with self._lock:  # async/rtc requests run in worker threads; the policy runs one at a time
                    return checked_actions(fn(obs) if rtc is None else rtc_fn(obs, rtc))

            ep.ex = ChunkExecutor(
                chunk_fn, cfg.executor, execute_steps=cfg.execute_steps, ensemble_decay=cfg.ensemble_decay,
                latency_steps=delay,
            )  # fmt: skip

    def end(self, ep: _Episode) -> None:
        self._state.pop(ep.index, None)

    def answer(self, eps: list[_Episode]) -> None:
        if self.batched:
            outs = self.policy.infer_batch([e.policy_obs() for e in eps], [self._state[e.index] for e in eps])
            if len(outs) != len(eps):
                raise ValueError(f"infer_batch returned {len(outs)} results for {len(eps)} observations")
        else:
            outs = [self._state[e.index].infer(e.policy_obs()) for e in eps]
        for e, o in zip(eps, outs, strict=True):
            e.give(o)


def evaluate(
    policy: PolicyLike | PolicyFactory,
    cfg: EvalConfig = EvalConfig(),
    record_dir: Path | None = None,
    only: Sequence[int] | None = None,
    policy_key: Mapping[str, Any] | None = None,
) -> EvalResult:
    """Roll `policy` out on every task x perturbation setting x episode of `cfg`.

    policy: a policy (reused for every episode, `reset()` between them; with `num_envs > 1` it needs
    `infer_batch` + `episode_state`) or a factory `env -> policy`, called once per episode (for policies
    that need the env, like `ExpertPolicy`).
    record_dir: where each finished episode's record is written at once (atomically, one file per job);
    episodes already recorded there are not run again, so a killed evaluation rerun with the same config
    continues where it stopped (records of another config or policy there are a named error).
    only: run just these job indices (a shard of `ervla.eval.distributed`); the result holds those.
    policy_key: which policy acts, as the records' key holds it (`policy_identity`, `checkpoint_identity`);
    None = `policy_identity(policy)`. Give it where two objects stand for one policy (the workers of
    `ervla.eval.distributed`, a test's factories) or to name a checkpoint the way the CLI does.
    """
    from ervla.envs.tabletop.scene import CAMERAS

    jobs = cfg.jobs()
    env_kw: dict[str, Any] = {"image_size": tuple(cfg.image_size), "render_images": cfg.render}
    if cfg.save_videos:
        env_kw["cameras"] = CAMERAS  # the video shows every camera; the policy still gets cfg.cameras
    elif cfg.cameras is not None:
        env_kw["cameras"] = tuple(cfg.cameras)
    told = shuffled_instructions(jobs) if cfg.instructions == "shuffled" else {}
    queries = _Queries(policy, cfg.num_envs)
    records: list[EpisodeRecord | None] = [None] * len(jobs)
    key = dict(policy_key) if policy_key is not None else policy_identity(policy)
    settings = record_settings(cfg, key)
    digest = settings_digest(settings)  # the recorded episodes' key, hashed once per evaluation
    if record_dir is not None:
        records = recorded_episodes(Path(record_dir), jobs, cfg, key)
    keep = set(range(len(jobs))) if only is None else set(only)
    pending = deque((i, job) for i, job in enumerate(jobs) if records[i] is None and i in keep)
    active: list[_Episode] = []
    result = EvalResult(cfg)
    t0 = time.perf_counter()
    bar = _bar(len(pending), cfg.progress)
    n_ok = n_done = 0
    try:
        while pending or active:
            while pending and len(active) < cfg.num_envs:
                i, (setting, spec, seed) = pending.popleft()
                ep = _Episode(i, setting, spec, seed, cfg, env_kw)
                ep.told = told.get(i)
                active.append(ep)
                queries.start(ep)
            need = [e for e in active if e.ex is None and not e.queue]
            if need:
                queries.answer(need)
            for e in active:
                e.step()
            for e in [e for e in active if e.stop is not None]:
                active.remove(e)
                queries.end(e)
                rec = records[e.index] = e.finish()
                if record_dir is not None:
                    write_episode_record(Path(record_dir), _job_key(jobs, e.index, digest), rec, settings)
                log.debug("%s seed %d [%s]: %s", rec.task_id, rec.seed, rec.perturbations, rec)
                n_done, n_ok = n_done + 1, n_ok + rec.success
                if bar is not None:
                    bar.set_postfix_str(f"SR {n_ok}/{n_done}")
                    bar.update(1)
    finally:
        for e in active:
            e.env.close()
            if e.ex is not None:
                e.ex.close()
        if bar is not None:
            bar.close()
    result.records = [r for i, r in enumerate(records) if r is not None and i in keep]
    result.wall_s = time.perf_counter() - t0
    return result


RECORD_NAME = re.compile(r"episode-(\d+)\.json")  # one finished episode's record file (job index)


def record_file(folder: Path, index: int) -> Path:
    """Where job `index`'s record lives in a record folder."""
    return Path(folder) / f"episode-{index:06d}.json"


def settings_digest(settings: Mapping[str, Any]) -> str:
    """A short hash of the settings that change an episode (the key every recorded episode carries)."""
    conf = json.dumps(dict(settings), sort_keys=True, default=str)
    return hashlib.sha256(conf.encode()).hexdigest()[:16]


def record_settings(cfg: EvalConfig, policy: Mapping[str, Any]) -> dict[str, Any]:
    """Every setting of `cfg` that changes an episode (the progress bar does not) and the acting policy
    (`policy_identity` / `checkpoint_identity`), as the digest hashes them."""
    d = cfg.to_dict()
    if not d["latency_ms"]:  # as before the field existed
        del d["latency_ms"]
    return d | {"progress": None, "policy": dict(policy)}


def config_digest(cfg: EvalConfig, policy: Mapping[str, Any]) -> str:
    """`settings_digest` of a tabletop `EvalConfig` run by `policy` (its identity)."""
    return settings_digest(record_settings(cfg, policy))


def policy_identity(policy: Any) -> dict[str, Any]:
    """Which policy acts, as a record key holds it: a checkpoint policy's fingerprint, PolicyConfig and
    embodiment (`checkpoint_identity` gives the same from the folder alone); else the class or factory's
    qualified name (the scripted expert, `ExpertPolicy`)."""
    cfg = getattr(policy, "cfg", None)
    if is_policy(policy) and dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return _identity(type(policy).__name__, getattr(policy, "fingerprint", None), cfg,
                         getattr(policy, "embodiment", None), getattr(policy, "source", None))  # fmt: skip
    kind = policy if callable(policy) and hasattr(policy, "__qualname__") else type(policy)
    return {"policy": f"{kind.__module__}.{kind.__qualname__}"}


def _identity(kind: str, fingerprint: str | None, cfg: Any, embodiment: str | None, source: Any) -> dict:
    conf = {k: v for k, v in asdict(cfg).items() if k != "compile"}  # compile changes no action
    out = {"policy": kind, "fingerprint": fingerprint, "config": conf, "embodiment": embodiment}
    if fingerprint is None:  # a policy built in memory: its folder (if any) is all that names it
        out["source"] = str(source)
    return out


def checkpoint_identity(folder: str | Path, cfg: Any, embodiment: str | None = None) -> dict[str, Any]:
    """`policy_identity(ErvlaPolicy.load(folder, cfg=cfg, embodiment=embodiment))` from the folder's small
    files alone, no weights loaded (the Ray driver's: its workers load the policy): the fingerprint its
    manifest lists (`checkpoint_fingerprint`) and the embodiment the loader would pick."""
    folder = Path(folder)
    return _identity("ErvlaPolicy", checkpoint_fingerprint(folder), cfg, _embodiment_of(folder, embodiment),
                     folder)  # fmt: skip


def checkpoint_fingerprint(folder: str | Path) -> str:
    """The fingerprint a load of `folder` gives it (`ervla.integrity.verify_manifest`'s: over the sha256
    its manifest lists; the loading worker checks the files against them), without hashing the weights;
    a folder without a readable manifest: computed over its files as they are (`build_manifest`)."""
    from ervla.integrity import MANIFEST_FILE, build_manifest, fingerprint_of

    try:
        files = json.loads((Path(folder) / MANIFEST_FILE).read_text())["files"]
        return fingerprint_of({rel: e["sha256"] for rel, e in files.items()})
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return build_manifest(folder)["fingerprint"]


def _embodiment_of(folder: Path, embodiment: str | None) -> str:
    """The embodiment `ervla.policy.artifact.read_policy_folder` acts as: the one asked for, policy.json's,
    embodiments.json's default, or (a folder of one unnamed embodiment) its observation's or "default"."""
    from ervla.data.embodiments import DEFAULT_EMBODIMENT, EMBODIMENTS_FILE

    if embodiment:
        return embodiment
    meta = read_json_object(folder / "policy.json")
    if meta.get("embodiment"):
        return str(meta["embodiment"])
    if (folder / EMBODIMENTS_FILE).is_file():
        return str(read_json_object(folder / EMBODIMENTS_FILE).get("default"))
    obs = meta.get("observation")
    return str((obs.get("embodiment") if isinstance(obs, dict) else None) or DEFAULT_EMBODIMENT)


def _job_key(jobs: list[tuple[str, Any, int]], index: int, digest: str) -> dict[str, Any]:
    """What makes a recorded episode this job's: its place, task, seed, setting and the config's digest."""
    setting, spec, seed = jobs[index]
    return job_key(index, spec.task_id, seed, setting, digest)


def job_key(index: int, task_id: str, seed: int, setting: str, digest: str) -> dict[str, Any]:
    """The key of one recorded episode (every benchmark's): its place in the job list, its task, seed and
    setting, and the digest of the settings it ran under (`settings_digest`)."""
    return {"index": index, "task_id": task_id, "seed": seed, "setting": setting, "config": digest}


def write_episode_record(
    folder: Path, key: Mapping[str, Any], record: EpisodeRecord, settings: Mapping[str, Any] | None = None
) -> None:
    """Write one finished episode's record at once (atomically; `key` from `job_key`). `settings`, the
    dict behind the key's digest, is stored beside it so a refusal can name the settings that differ."""
    entry: dict[str, Any] = {"job": dict(key), "record": record.to_dict()}
    if settings is not None:
        entry["settings"] = json.loads(json.dumps(dict(settings), default=str))
    atomic_write_json(record_file(folder, int(key["index"])), entry)


def read_episode_records(
    folder: Path, keys: Sequence[Mapping[str, Any]], settings: Mapping[str, Any] | None = None
) -> list[EpisodeRecord | None]:
    """The records a killed evaluation left in `folder`, by job (None where an episode has to run).

    Every record file there must be one of `keys` (this evaluation's jobs, `job_key`): one written under
    other settings, another task list or seed is a ValueError naming the file, the folder, what differs and
    the fix, so episodes of two configs are never mixed into one report."""
    folder = Path(folder)
    out: list[EpisodeRecord | None] = [None] * len(keys)
    if not folder.is_dir():
        return out
    for f in sorted(folder.iterdir()):
        m = RECORD_NAME.fullmatch(f.name)
        if m is None:
            continue
        i, entry = int(m.group(1)), json.loads(f.read_text())
        if i >= len(keys) or entry.get("job") != dict(keys[i]):
            why = _mismatch(entry, keys[i] if i < len(keys) else None, settings, len(keys))
            raise ValueError(
                f"{f} records another evaluation ({why}): the record folder {folder} was written under "
                "another config and is not mixed into this one; rerun with that config to continue it, "
                "use another --out, or --overwrite to start this one afresh (its episodes are then deleted)"
            )
        out[i] = EpisodeRecord(**entry["record"])
    done = sum(r is not None for r in out)
    if done:
        log.info("resuming: %d of %d episodes already recorded in %s", done, len(keys), folder)
    return out


def _mismatch(
    entry: Mapping[str, Any], key: Mapping[str, Any] | None, settings: Mapping[str, Any] | None, n: int
) -> str:
    """What differs between a record file and this evaluation's job, in words."""
    job = entry.get("job") or {}
    if key is None:
        return f"job {job.get('index')} of {job.get('task_id')}, beyond this evaluation's {n} episodes"
    theirs = entry.get("settings")
    if isinstance(theirs, Mapping) and settings is not None and job.get("config") != key.get("config"):
        ours = json.loads(json.dumps(dict(settings), default=str))
        old = "policy" in ours and "policy" not in theirs  # written before the key held the policy
        a, b = _flat({k: v for k, v in theirs.items() if k != "policy" or not old}), _flat(ours)
        diff = [
            f"{k} {json.dumps(a.get(k))} there, {json.dumps(b.get(k))} here"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k) and not (old and k.startswith("policy."))
        ]
        if old:  # which checkpoint ran those episodes is unknown: they cannot be trusted to be this one's
            diff.insert(0, "written before a record named its policy (checkpoint fingerprint and policy "
                           "settings), so the checkpoint it ran is unknown")  # fmt: skip
        if diff:
            return "; ".join(diff[:4]) + (f"; and {len(diff) - 4} more" if len(diff) > 4 else "")
    diff = [f"{k} {job.get(k)!r} there, {key.get(k)!r} here" for k in key if job.get(k) != key.get(k)]
    return "another config, task or seed: " + "; ".join(diff)


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested settings as dotted keys ("policy.config.noise_scale"), so a difference names its field."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def recorded_episodes(
    folder: Path, jobs: list[tuple[str, Any, int]], cfg: EvalConfig, policy: Mapping[str, Any]
) -> list[EpisodeRecord | None]:
    """The records a killed tabletop evaluation of `policy` (its identity, `policy_identity`) left in
    `folder` (None where an episode has to run)."""
    settings = record_settings(cfg, policy)
    digest = settings_digest(settings)  # once, not per episode
    return read_episode_records(folder, [_job_key(jobs, i, digest) for i in range(len(jobs))], settings)


def shuffled_instructions(jobs: list[tuple[str, Any, int]]) -> dict[int, tuple[str, str]]:
    """The instruction-shuffled control: job index -> (task id, canonical instruction) of another evaluated
    task whose instruction text differs, drawn uniformly from the job's episode seed and task id (the same
    episode gets the same instruction in every run). Raises when no job has such a task."""
    import zlib

    specs = {spec.task_id: spec for _, spec, _ in jobs}
    out: dict[int, tuple[str, str]] = {}
    for i, (_, spec, seed) in enumerate(jobs):
        others = sorted(
            (t.task_id, t.instruction)
            for t in specs.values()
            if t.instruction.strip() != spec.instruction.strip()
        )
        if not others:
            raise ValueError(
                f"instructions='shuffled' needs another evaluated task with a different instruction than "
                f"{spec.task_id!r}; evaluate several tasks (e.g. --tasks clearing/distractors)"
            )
        rng = np.random.default_rng([seed, zlib.crc32(spec.task_id.encode())])
        out[i] = others[int(rng.integers(len(others)))]
    return out


def estimate_cost(
    policy: PolicyLike | PolicyFactory, cfg: EvalConfig, probe_steps: int = 5
) -> dict[str, float]:
    """A measured upper bound of what `evaluate(policy, cfg)` costs, for a log line before it starts.

    Probes the first job: one warm-up query, then one timed query and `probe_steps` timed env steps
    (rendering included), and multiplies by every episode's full step budget. Early termination and
    success end episodes sooner, so the real cost is usually lower. -> {"episodes", "max_steps",
    "step_s", "query_s", "max_queries", "max_s"}.
    """
    from ervla.envs.tabletop.env import step_budget
    from ervla.envs.tabletop.layout import sample_episode
    from ervla.envs.tabletop.perturb import Perturbations
    from ervla.envs.tabletop.scene import CAMERAS

    jobs = cfg.jobs()
    total = 0
    for setting, spec, seed in jobs:
        b = cfg.steps_for(spec.tier)
        total += b if b is not None else step_budget(sample_episode(spec, seed, Perturbations.parse(setting)))
    env_kw: dict[str, Any] = {"image_size": tuple(cfg.image_size), "render_images": cfg.render}
    if cfg.save_videos:
        env_kw["cameras"] = CAMERAS
    elif cfg.cameras is not None:
        env_kw["cameras"] = tuple(cfg.cameras)
    probe_cfg = replace(cfg, save_videos=False, video_dir=None, executor="broker", num_envs=1)
    q = _Queries(policy, 1)
    ep = _Episode(0, *jobs[0], probe_cfg, env_kw)
    try:
        q.start(ep)
        q.answer([ep])  # warm-up (first-call allocations)
        ep.queue.clear()
        t0 = time.perf_counter()
        q.answer([ep])
        query_s = time.perf_counter() - t0
        chunk = max(1, len(ep.queue))
        n, spent = 0, 0.0
        while n < probe_steps and ep.stop is None:
            if not ep.queue:
                q.answer([ep])
            t0 = time.perf_counter()
            ep.step()
            spent += time.perf_counter() - t0
            n += 1
        step_s = spent / max(1, n)
    finally:
        ep.env.close()
        if ep.ex is not None:
            ep.ex.close()
    per_query = chunk if cfg.execute_steps is None else min(chunk, cfg.execute_steps)
    if cfg.executor == "ensemble":
        per_query = cfg.execute_steps or 1
    max_queries = -(-total // per_query)
    return {
        "episodes": len(jobs),
        "max_steps": total,
        "step_s": step_s,
        "query_s": query_s,
        "max_queries": max_queries,
        "max_s": total * step_s + max_queries * query_s,
    }


def _takes_rtc(policy) -> bool:
    """Whether `policy.infer` takes the rtc executor's prefix (`ErvlaPolicy.infer(obs, rtc=...)`)."""
    import inspect

    params = inspect.signature(policy.infer).parameters
    return "rtc" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def reset_policy(policy, seed: int) -> None:
    """policy.reset(), handing over the episode seed when the policy takes one (`ErvlaPolicy` seeds its
    flow noise with it: without it every episode of a fixed layout would replay the same sample)."""
    import inspect

    if "episode_seed" in inspect.signature(policy.reset).parameters:
        policy.reset(episode_seed=seed)
    else:
        policy.reset()


def run_episode(env, policy: PolicyLike, seed: int, cfg: EvalConfig, video_path: Path | None = None) -> dict:
    """One closed-loop episode of `policy` in an existing `env` from `env.reset(seed=seed)` (same stop rules
    as `evaluate`); -> outcome dict (the fields of `EpisodeRecord` that do not name the task)."""
    obs, info = env.reset(seed=seed)
    reset_policy(policy, seed)
    frames = [_frame(obs)] if video_path is not None else None
    steps = queries = 0
    best = float(info["progress"])
    reached = dict(info["subtasks"])
    stall, stop = _StallWatch(cfg), None
    while stop is None:
        imgs = obs.get("images", {})
        if cfg.cameras is not None:
            imgs = {c: imgs[c] for c in cfg.cameras if c in imgs}
        obs_p = {"images": imgs, "instruction": info["instruction"], "state": obs["state"]}
        chunk = checked_actions(policy.infer(obs_p))
        queries += 1
        n = len(chunk) if cfg.execute_steps is None else min(cfg.execute_steps, len(chunk))
        for a in chunk[:n]:
            obs, _, terminated, truncated, info = env.step(a)
            steps += 1
            best = max(best, float(info["progress"]))
            reached = {k: reached.get(k, False) or bool(v) for k, v in info["subtasks"].items()}
            if frames is not None:
                frames.append(_frame(obs))
            if terminated or (truncated and info["success"]):
                stop = "success"
            elif truncated:
                stop = "budget"
            elif stall.update(steps, env, info):
                stop = "stalled"
            if stop is not None:
                break
    out = episode_outcome(info, best, steps, queries, stop, int(env.max_steps), frames, video_path,
                          env.config.control.control_hz)  # fmt: skip
    return {**out, "subtasks": reached}


def episode_outcome(
    info: Mapping[str, Any],
    best: float,
    steps: int,
    queries: int,
    stop: str,
    budget: int,
    frames: list | None,
    video_path: Path | None,
    fps: float,
) -> dict:
    """The record fields every closed-loop episode loop returns (this one and `ervla.eval.libero`'s),
    writing the episode's video first when frames were collected."""
    video = None
    if frames is not None and frames and frames[0] is not None:
        from ervla.data.video import encode_video

        video_path.parent.mkdir(parents=True, exist_ok=True)
        encode_video(np.stack(frames), video_path, fps=fps)
        video = str(video_path)
    return {
        "success": bool(info["success"]),
        "progress": float(info["progress"]),
        "max_progress": best,
        "steps": steps,
        "queries": queries,
        "instruction": info["instruction"],
        "video": video,
        "stop": stop,
        "budget": budget,
    }


def _safe(label: str) -> str:
    return label.replace(",", "_").replace("=", "-")


def _bar(total: int, enabled: bool):
    from ervla.progress import progress_bar

    return progress_bar(total=total, desc="eval", unit="ep") if enabled else None
