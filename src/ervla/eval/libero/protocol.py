"""Closed-loop evaluation on LIBERO / LIBERO-PRO with the standard protocol; records in `ervla eval`'s format.

    result = evaluate_libero(ErvlaPolicy.load("runs/policy"), LiberoEvalConfig(tasks="libero_object"))
    result = evaluate_libero(LiberoExpertPolicy, LiberoEvalConfig(tasks="libero_object/0", episodes=2))
    write_report(result, "runs/eval-libero")      # ervla.eval.report: SR/PS by suite, variant and task

Protocol (LIBERO's and openpi's scripts): episode j of a task starts from init state (first_init + j) mod 50,
then `settle_steps` no-op steps; each policy chunk runs open loop for `execute_steps` actions; an episode
ends at success (`check_success`) or at the suite's step cap (220 spatial / 280 object / 300 goal / 520
libero_10). The full protocol is 50 episodes per task; a CPU benchmark uses a few (`episodes=3`). Records
map LIBERO onto the report's groups: tier = base suite, family = suite (with its LIBERO-PRO variant),
perturbations = the LIBERO-PRO variant ("none", "lan", "object", "swap", "task").

Envs run in worker subprocesses (`num_workers`, each ~2 GB; they die with this process), so this module
itself needs only the core package: the workers need the `libero` extra (see `worker.default_python`).
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ervla.envs.libero.env import LiberoEnvConfig
from ervla.envs.libero.suites import LiberoTask, UnsupportedTask
from ervla.eval.libero.standards import STANDARD
from ervla.eval.records import policy_identity
from ervla.eval.runner import checked_actions, episode_outcome, is_policy_instance, reset_policy

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiberoEvalConfig:
    """What to evaluate on LIBERO and how episodes run."""

    tasks: str = "libero_object"  # suites / tasks: "libero_object", "libero_object/3", "libero_10_lan", ...
    episodes: int = 50  # episodes per task (the official protocol: 50; the CPU benchmark: a few)
    first_init: int = 0  # episode j starts from init state (first_init + j) mod 50
    image_size: int = 256  # H = W of the cameras the policy sees (the standard: 256, the training frames')
    cameras: tuple[str, ...] = ("agentview", "wrist")  # views rendered for the policy
    render: bool = True  # False for privileged policies (the scripted expert): ~10x faster steps
    reflections: bool = True  # floor reflections; False is faster (~1/255 pixel change), not for reports
    orientation: str = "pinhole"  # image orientation (`LiberoEnvConfig.orientation`)
    state: str = "ervla"  # obs["state"] layout (`LiberoEnvConfig.state`)
    instruction: str = "auto"  # instruction source (`LiberoEnvConfig.instruction`): bddl for PRO suites
    max_steps: int | None = None  # None = the suite's cap; an int overrides every suite's
    execute_steps: int | None = 5  # actions executed per chunk before re-querying (standard 5); None = all
    num_workers: int = 1  # env worker processes run in parallel (~2 GB each)
    python: str | None = None  # interpreter of the workers (None: $ERVLA_LIBERO_PYTHON, .libero/venv, this)
    save_videos: bool = False  # one mp4 per episode (cameras side by side)
    video_dir: Path | None = None  # where videos go (required with save_videos)
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes}; evaluate at least 1 episode per task")
        if self.num_workers < 1:
            raise ValueError(f"num_workers={self.num_workers}; use >= 1")
        if self.execute_steps is not None and self.execute_steps < 1:
            raise ValueError(f"execute_steps={self.execute_steps}; use None (whole chunk) or >= 1")
        if self.save_videos and (self.video_dir is None or not self.render):
            raise ValueError("save_videos needs video_dir and render=True")
        self.env_config()  # validates the env fields

    def env_config(self) -> LiberoEnvConfig:
        return LiberoEnvConfig(
            image_size=self.image_size,
            cameras=tuple(self.cameras),
            render_images=self.render,
            reflections=self.reflections,
            orientation=self.orientation,
            state=self.state,
            instruction=self.instruction,
            max_steps=self.max_steps,
        )

    def task_list(self) -> tuple[LiberoTask, ...]:
        """The selected tasks (listed by a worker process when LIBERO is not installed here)."""
        from ervla.envs.libero.worker import resolve_tasks_anywhere

        return resolve_tasks_anywhere(self.tasks, self.python)

    def deviations(self) -> list[str]:
        """How this run departs from the standard LIBERO protocol (`STANDARD`), in words; [] = standard."""
        out = []
        if self.episodes != STANDARD["episodes"]:
            out.append(f"{self.episodes} episodes per task (standard {STANDARD['episodes']})")
        if self.first_init != 0:
            out.append(f"init states from {self.first_init} (standard: the suite's fixed states from 0)")
        if self.image_size != STANDARD["image_size"]:
            out.append(
                f"{self.image_size} px cameras (standard {STANDARD['image_size']}, the training frames')"
            )
        if self.execute_steps != STANDARD["execute_steps"]:
            shown = "the whole chunk" if self.execute_steps is None else f"{self.execute_steps} actions"
            out.append(f"{shown} executed per query (standard {STANDARD['execute_steps']}, openpi's replan)")
        if self.max_steps is not None:
            out.append(f"a step cap of {self.max_steps} for every suite (standard: the suite's own cap)")
        if not self.reflections:
            out.append("floor reflections off")
        return out

    def protocol(self) -> dict:
        """The protocol record every LIBERO report carries: the settings that change a number, and whether
        they are the standard ones (else the list of deviations)."""
        dev = self.deviations()
        return {
            "benchmark": "libero", "tasks": self.tasks, "episodes_per_task": self.episodes,
            "init_states": f"the suite's fixed states from {self.first_init}", "image_size": self.image_size,
            "execute_steps": self.execute_steps, "max_steps": self.max_steps or "the suite's cap",
            "standard": not dev, "deviations": dev,
        }  # fmt: skip

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        d["video_dir"] = str(self.video_dir) if self.video_dir is not None else None
        d["benchmark"] = "libero"
        d["protocol"] = self.protocol()
        return d


def protocol_line(protocol: dict) -> str:
    """'standard protocol' or 'deviations from the standard protocol: ...' (for the printed report)."""
    if protocol.get("standard"):
        return "protocol: standard (" + ", ".join(f"{k} {v}" for k, v in STANDARD.items()) + ")"
    return "protocol: NOT the standard one: " + "; ".join(protocol.get("deviations", []))


PolicyFactory = Callable[[Any], Any]  # env -> policy, called once per task and worker


def run_libero_episode(
    env, policy, episode: int, cfg: LiberoEvalConfig, video_path: Path | None = None
) -> dict:
    """One episode of `policy` on an open LIBERO env (in process or a worker); -> record fields. The
    policy is reset with the episode's init state as its episode seed (`ErvlaPolicy` draws its flow
    noise from it), so an episode does not depend on the ones run before it: a resumed evaluation
    gives the uninterrupted one's records."""
    obs, info = env.reset(seed=cfg.first_init + episode)
    reset_policy(policy, cfg.first_init + episode)
    frames = [np.concatenate(list(obs["images"].values()), 1)] if video_path is not None else None
    steps = queries = 0
    best = float(info["progress"])
    stop = None
    while stop is None:
        imgs = {c: obs["images"][c] for c in cfg.cameras if c in obs.get("images", {})}
        chunk = checked_actions(
            policy.infer({"images": imgs, "instruction": info["instruction"], "state": obs["state"]})
        )
        queries += 1
        n = len(chunk) if cfg.execute_steps is None else min(cfg.execute_steps, len(chunk))
        for a in chunk[:n]:
            obs, _, terminated, truncated, info = env.step(a)
            steps += 1
            best = max(best, float(info["progress"]))
            if frames is not None:
                frames.append(np.concatenate(list(obs["images"].values()), 1))
            if terminated or (truncated and info["success"]):
                stop = "success"
            elif truncated:
                stop = "budget"
            if stop is not None:
                break
    out = episode_outcome(info, best, steps, queries, stop, int(env.max_steps), frames, video_path, fps=20)
    return {**out, "init_state": info.get("init_state")}


def make_record(task: LiberoTask, episode: int, out: dict):
    """An `ervla.eval.config.EpisodeRecord` of a LIBERO episode (fields it does not know are dropped)."""
    from ervla.eval.config import EpisodeRecord

    known = {f.name for f in dataclasses.fields(EpisodeRecord)}
    kw = {"task_id": task.task_id, "family": task.suite, "tier": task.base, "seed": episode}
    kw |= {"perturbations": task.variant, **out}
    return EpisodeRecord(**{k: v for k, v in kw.items() if k in known})


def record_settings(cfg, policy, key=None) -> dict:
    """What a recorded LIBERO or LIBERO-Plus episode ran under: every `cfg` field that changes an episode
    (not the progress bar, the worker count or the workers' interpreter path) and the acting policy (its
    identity `key` where given, as the Ray driver, which loads no policy, gives it; else
    `policy_identity(policy)`)."""
    d = cfg.to_dict()
    for k in ("progress", "num_workers", "python", "protocol"):
        d.pop(k, None)
    return d | {"policy": dict(key) if key is not None else policy_identity(policy)}


def job_keys(tasks, cfg, digest: str) -> list[dict]:
    """Every episode's record key (`ervla.eval.records.job_key`), task by task, episode j at ti * episodes
    + j; its seed is the init state it starts from. tasks: `LiberoTask`s, or (task id, setting) pairs
    (LIBERO-Plus: the setting is the perturbation family)."""
    from ervla.eval.records import job_key

    n = cfg.episodes
    pairs = [(t.task_id, t.variant) if isinstance(t, LiberoTask) else tuple(t) for t in tasks]
    return [
        job_key(ti * n + j, task_id, cfg.first_init + j, setting, digest)
        for ti, (task_id, setting) in enumerate(pairs)
        for j in range(n)
    ]


class EpisodeRecords:
    """One evaluation's record folder (LIBERO in process and LIBERO-Plus share it): the records an earlier,
    killed run of the same config and policy left there, and each finished episode written at once.

    folder None: nothing is written (records live in memory only). Records of another config or policy in
    the folder are a ValueError naming the folder, what differs and the fix
    (`ervla.eval.records.read_episode_records`), raised by the constructor, before any episode runs."""

    def __init__(self, folder, keys: list[dict], settings: dict):
        from ervla.eval.records import read_episode_records

        self.folder = Path(folder) if folder is not None else None
        self.keys, self.settings = keys, settings
        self.done: dict[int, Any] = {}  # job index -> EpisodeRecord
        if self.folder is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            found = read_episode_records(self.folder, keys, settings)
            self.done = {i: r for i, r in enumerate(found) if r is not None}

    def write(self, index: int, record) -> None:
        """Record job `index` as finished (one file, atomically: a kill leaves it whole or absent)."""
        from ervla.eval.records import write_episode_record

        if self.folder is not None:
            write_episode_record(self.folder, self.keys[index], record, self.settings)
        self.done[index] = record

    def drop(self, index: int) -> None:
        """Forget job `index` (its task turned out unsupported or unbuildable: a rerun asks again)."""
        from ervla.eval.records import record_file

        self.done.pop(index, None)
        if self.folder is not None:
            record_file(self.folder, index).unlink(missing_ok=True)

    def records(self) -> list:
        """The finished episodes' records in job order."""
        return [self.done[i] for i in sorted(self.done)]


def record_folder(out: Path, overwrite: bool) -> Path:
    """<out>/episodes, where `ervla eval` on LIBERO(-Plus) records each finished episode; --overwrite
    deletes it first (the earlier run's episodes are not resumed)."""
    import shutil

    folder = Path(out) / "episodes"
    if overwrite and folder.is_dir():
        shutil.rmtree(folder)
    return folder


def libero_records(tasks, cfg: LiberoEvalConfig, policy, record_dir, key=None) -> EpisodeRecords:
    """The record book of an evaluation of `policy` (or of the policy named by `key`, its identity) on
    `tasks` under `cfg`: the episodes already recorded in `record_dir`, each job's key (index ti *
    episodes + j). A folder of another config or policy is refused here (ValueError)."""
    from ervla.eval.records import settings_digest

    settings = record_settings(cfg, policy, key)
    return EpisodeRecords(record_dir, job_keys(tasks, cfg, settings_digest(settings)), settings)


def evaluate_libero(
    policy,
    cfg: LiberoEvalConfig = LiberoEvalConfig(),
    env_factory=None,
    record_dir=None,
    policy_key=None,
    only=None,
    tasks=None,
):
    """Roll `policy` (a policy, or a factory `env -> policy`) out on every task x episode of `cfg`.

    A shared policy object needs num_workers=1 (it is reset between episodes); with several workers give a
    factory. env_factory(task, env_config) overrides how envs are made (default: worker subprocesses).
    A task whose policy raises `UnsupportedTask` has no records; its reason is in `result.unsupported`
    {task id: reason} (report.json's "unsupported") and the other tasks run as usual.
    record_dir: where each finished episode's record is written at once (atomically, one file per episode,
    `ervla.eval.records.write_episode_record`, as the tabletop's); episodes recorded there are not run again,
    so a killed evaluation rerun with the same config and policy continues where it stopped and gives the
    uninterrupted report. Records of another config or policy there are a ValueError naming the folder.
    policy_key: the policy's identity in the records' key (None = `policy_identity(policy)`); the Ray
    workers of `ervla.eval.distributed` give the driver's, so that their factories key as one policy.
    only: run just these job indices (ti * episodes + j; a worker's shard); the result holds those.
    tasks: `cfg.task_list()` as the caller resolved it (the Ray driver's, so no worker lists them again).
    -> `ervla.eval.config.EvalResult` (write it with `ervla.eval.report.write_report`).
    """
    from ervla.envs.libero.worker import LiberoWorkerEnv
    from ervla.eval.config import EvalResult

    if is_policy_instance(policy) and cfg.num_workers > 1:
        raise ValueError("a shared policy object needs num_workers=1; pass a factory env -> policy instead")
    tasks = cfg.task_list() if tasks is None else tuple(tasks)
    make = env_factory or (lambda t, c: LiberoWorkerEnv(t, c, python=cfg.python))
    n_ep = cfg.episodes
    book = libero_records(tasks, cfg, policy, record_dir, policy_key)
    keys = book.keys
    keep = set(range(len(keys))) if only is None else set(only)
    results: dict[tuple[int, int], Any] = {
        divmod(i, n_ep): r for i, r in book.done.items() if i in keep
    }  # (task index, episode) -> record
    jobs: queue.Queue = queue.Queue()
    for ti in range(len(tasks)):
        if any((ti, j) not in results and ti * n_ep + j in keep for j in range(n_ep)):
            jobs.put(ti)  # a finished task (or one outside this shard) needs no env
    unsupported: dict[str, str] = {}  # task id -> why its policy cannot attempt it
    errors: list[BaseException] = []
    lock = threading.Lock()
    bar = _bar(len(keep) - len(results), cfg.progress)
    t0 = time.perf_counter()

    def work() -> None:
        while not errors:
            try:
                ti = jobs.get_nowait()
            except queue.Empty:
                return
            task = tasks[ti]
            env = make(task, cfg.env_config())
            try:
                pol = policy if is_policy_instance(policy) else policy(env)
                for j in range(n_ep):
                    if (ti, j) in results or ti * n_ep + j not in keep:  # recorded by a killed run
                        continue
                    vp = None
                    if cfg.save_videos:
                        vp = Path(cfg.video_dir) / task.suite / f"task{task.index}" / f"episode{j}.mp4"
                    rec = make_record(task, j, run_libero_episode(env, pol, j, cfg, vp))
                    with lock:
                        book.write(ti * n_ep + j, rec)
                        results[ti, j] = rec
                        if bar is not None:
                            n_ok = sum(r.success for r in results.values())
                            bar.set_postfix_str(f"SR {n_ok}/{len(results)}")
                            bar.update(1)
                    log.debug("%s episode %d: %s", task.task_id, j, rec)
            except UnsupportedTask as e:  # a property of the task, not of an episode: skip all of them
                log.warning("%s unsupported: %s", task.task_id, e)
                with lock:
                    unsupported[task.task_id] = str(e)
                    done = [k for k in results if k[0] == ti]
                    for k in done:
                        del results[k]
                        book.drop(ti * n_ep + k[1])  # a rerun asks the policy again, as this run did
                    if bar is not None:
                        bar.update(sum(ti * n_ep + j in keep for j in range(n_ep)) - len(done))
            except BaseException as e:
                errors.append(e)
            finally:
                env.close()

    try:
        threads = [
            threading.Thread(target=work, daemon=True) for _ in range(min(cfg.num_workers, jobs.qsize()))
        ]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    finally:
        if bar is not None:
            bar.close()
    if errors:
        raise errors[0]
    result = EvalResult(cfg, [results[k] for k in sorted(results)])
    result.wall_s = time.perf_counter() - t0
    result.unsupported = {t.task_id: unsupported[t.task_id] for t in tasks if t.task_id in unsupported}
    return result


def _bar(total: int, enabled: bool):
    from ervla.progress import progress_bar

    return progress_bar(total=total, desc="libero", unit="ep") if enabled else None
