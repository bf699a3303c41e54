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

Determinism: episode j of task k uses episode seed `cfg.episode_seed(k, j)` (`EvalConfig.task_seeds`: a
range of its own per task by default) in every perturbation setting, so the same config gives the same
records (for a deterministic policy), and settings are paired: a perturbed episode shows the same objects and
layout as its unperturbed twin (perturbation streams are independent).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ervla.eval.config import (
    COT_CHARS,
    COT_KEPT,
    EpisodeRecord,
    EvalConfig,
    EvalResult,
    PolicyFactory,
    perturbation_label,
)
from ervla.eval.records import (
    jobs_key,
    policy_identity,
    record_settings,
    recorded_episodes,
    settings_digest,
    write_episode_record,
)
from ervla.policy.protocol import PolicyLike, is_batched, is_policy

log = logging.getLogger(__name__)

# the tabletop world's action width (`ervla.envs.tabletop.world.ACTION_DIM`), not imported from it: the
# world imports mujoco, which a runner driving another benchmark's env need not load (a test keeps them equal)
ACTION_DIM = 7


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
        self.lifted = note_lifted([], self.info)
        self.queue: deque[np.ndarray] = deque()
        self.actions: list[np.ndarray] = []  # every executed action (for the seam jerk)
        self.seams: list[int] = []  # broker queue: steps at which a new chunk took effect
        self.stall = _StallWatch(cfg)
        self.cots: list[str] = []  # the CoT texts the policy wrote (note_cot)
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

    def note_cot(self, out: Mapping[str, Any]) -> None:
        """Keep a CoT text the policy wrote when it is new (a refreshed CoT often repeats the last one)."""
        text = out.get("cot") if isinstance(out, Mapping) else None
        if isinstance(text, str) and text and len(self.cots) < COT_KEPT:
            text = text[:COT_CHARS]
            if not self.cots or self.cots[-1] != text:
                self.cots.append(text)

    def give(self, out: Mapping[str, Any]) -> None:
        self.note_cot(out)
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
        note_lifted(self.lifted, info)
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
            seam_jerk=seam_jerk(self.actions, seams), subtasks=dict(self.reached), cot=list(self.cots),
            lifted=list(self.lifted),
        )  # fmt: skip


def note_lifted(lifted: list[str], info: Mapping[str, Any]) -> list[str]:
    """Append to `lifted` the objects of `info["lifted"]` (held above their start height now) not yet in it:
    the objects an episode picked up, in the order first lifted. An env without the field (LIBERO) adds
    nothing."""
    for name in info.get("lifted", ()):
        if name not in lifted:
            lifted.append(str(name))
    return lifted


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

            def chunk_fn(obs, rtc=None, fn=fn, rtc_fn=rtc_fn, ep=ep):
                with self._lock:  # async/rtc requests run in worker threads; the policy runs one at a time
                    out = fn(obs) if rtc is None else rtc_fn(obs, rtc)
                    ep.note_cot(out)
                    return checked_actions(out)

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
    cfg: EvalConfig = EvalConfig(),  # noqa: B008 (frozen: one shared default is safe)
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
                    write_episode_record(Path(record_dir), jobs_key(jobs, e.index, digest), rec, settings)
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
    lifted = note_lifted([], info)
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
            note_lifted(lifted, info)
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
    return {**out, "subtasks": reached, "lifted": lifted}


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
