"""Evaluation spread over workers: the episodes of one tabletop `EvalConfig` (`evaluate_distributed`) or
LIBERO `LiberoEvalConfig` (`evaluate_libero_distributed`) run in Ray tasks (a local Ray, or a cluster at an
address) or local processes, each worker loading its own policy, and merge into one result.

The full LIBERO protocol is ~13 h on 2 cores and LIBERO-Plus has 10,030 tasks, so episodes are the unit of
work: each worker runs a shard of the job list and writes every finished episode's record at once into
the shared record folder (`evaluate(record_dir=...)`, atomic, one file per job); the driver reads them
back in job order. A killed evaluation rerun continues from the episodes recorded, and the merged result
equals a one-process run of the same config wherever the policy's episodes are independent of their order
(`ErvlaPolicy` seeds its noise per episode; one episode per worker step, `num_envs=1`, keeps the batch
rounding of one-at-a-time evaluation). On a cluster the record folder must be on storage every node sees.

The driver does not load the policy, so the records' key names it as given: `policy_key`, a checkpoint's
`checkpoint_identity` (its fingerprint from the manifest, its PolicyConfig, its embodiment) or a policy
class's name; a record folder of another checkpoint or policy setting is refused, never mixed in. What the
report needs of the checkpoint (its camera views, acting settings, folder and fingerprint) the driver
reads from the folder's small files too (`CheckpointView`); only the workers load weights.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ervla.eval.runner import EvalConfig, EvalResult, evaluate, policy_identity, recorded_episodes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelFace:
    cfg: Any  # the checkpoint's ERVLAConfig (ervla_config.json): model type, flow steps


@dataclass(frozen=True)
class CheckpointView:
    """A checkpoint as the driver of a distributed evaluation sees it, read from its small files (no weights
    loaded: the workers load the policy). It has what the report reads of a loaded `ErvlaPolicy`
    (`policy_views`, `policy_settings`, `ervla.eval.protocol.tabletop_protocol`), with the same values; it
    cannot act (no `infer`)."""

    cfg: Any  # the PolicyConfig the workers act with (the saved one with the command's flags over it)
    source: str  # the checkpoint folder
    fingerprint: str  # its manifest's (`ervla.eval.runner.checkpoint_fingerprint`), what a load gives
    embodiment: str  # the embodiment a load acts as
    observation: Any  # that embodiment's stored ObservationSpec (its camera views); None = not recorded
    model: ModelFace  # model.cfg, as a loaded policy's model has it

    @classmethod
    def read(cls, folder: str | Path, cfg: Any, embodiment: str | None = None) -> CheckpointView:
        """`ErvlaPolicy.load(folder, cfg=cfg, embodiment=embodiment)`'s report-facing attributes, read
        from policy.json, ervla_config.json and the manifest alone."""
        from ervla.eval.runner import checkpoint_identity
        from ervla.io_utils import read_json_object
        from ervla.model.base import CONFIG_FILE
        from ervla.model.config import ERVLAConfig
        from ervla.policy.artifact import ObservationSpec

        folder = Path(folder)
        ident = checkpoint_identity(folder, cfg, embodiment)
        meta = read_json_object(folder / "policy.json")
        name = ident["embodiment"]
        per = meta.get("embodiments") or {}  # a folder from before embodiments: one spec at the top
        entry = per.get(name, {}) if per else {"observation": meta.get("observation")}
        obs = entry.get("observation")
        spec = ObservationSpec.from_dict(obs, str(folder / "policy.json")) if obs is not None else None
        return cls(cfg=cfg, source=str(folder), fingerprint=ident["fingerprint"], embodiment=name,
                   observation=spec, model=ModelFace(ERVLAConfig.load(folder / CONFIG_FILE)))  # fmt: skip


def split(todo: list[int], workers: int, contiguous: bool = False) -> list[list[int]]:
    """`todo` (job indices) in at most `workers` non-empty shards: dealt round-robin (the tabletop: an env
    per episode, so any mix balances), or in contiguous runs (LIBERO: a worker opens one env per task it
    touches, ~2 GB and seconds each, so a run of a task's episodes shares one)."""
    if contiguous:
        n = len(todo)
        parts = [todo[k * n // workers : (k + 1) * n // workers] for k in range(workers)]
    else:
        parts = [todo[k::workers] for k in range(workers)]
    return [p for p in parts if p]


def run_on_workers(
    fn: Callable[[Any], tuple[int, Any]],
    jobs: list[Any],
    workers: int,
    executor: str,
    address: str | None,
    total: int,
) -> list[Any]:
    """`fn` over `jobs` (one shard each) in `workers` Ray tasks ("ray": a local Ray started here with
    `workers` CPUs, or the cluster at `address` joined) or local processes ("local"); fn(job) -> (episodes
    it ran, payload); -> the payloads in the order the shards finished. The executor is closed on every
    way out: a failing shard, or the driver interrupted, cancels the others (Ray's with force) and a Ray
    started here shuts down with them; the LIBERO env processes die with their worker."""
    from ervla.annotate.executors import make_executor

    out: list[Any] = []
    if not jobs:
        return out
    ex = make_executor(executor, workers, address)
    try:
        done = 0
        for n, payload in ex.map_unordered(fn, jobs):
            done += n
            out.append(payload)
            log.info("evaluation: %d of %d episodes done (%d workers)", done, total, len(jobs))
    finally:
        ex.close()
    return out


def _policy_of(source: Any) -> Any:
    """A worker's policy: a policy class stays a per-episode / per-task factory; else source() loads it."""
    import torch

    torch.set_num_threads(1)  # one core per worker (the executor gives each one CPU)
    return source if isinstance(source, type) else source()


def _run_shard(job: tuple[Any, EvalConfig, str, list[int], dict]) -> tuple[int, None]:
    """One worker: build the policy, run its episodes (records written as they finish, under the driver's
    key) -> (episodes run, None)."""
    source, cfg, folder, indices, key = job
    evaluate(_policy_of(source), cfg, record_dir=Path(folder), only=indices, policy_key=key)
    return len(indices), None


def _key_of(policy_source: Any, policy_key: Mapping[str, Any] | None) -> dict:
    """The records' key of the policy the workers build: `policy_key`, or a policy class's name."""
    if policy_key is None:
        if not isinstance(policy_source, type):
            raise ValueError(
                f"evaluate_distributed({policy_source!r}) needs policy_key: the driver does not load the "
                "policy, so give its identity for the records' key, e.g. checkpoint_identity(folder, cfg) "
                "(ervla.eval.runner) for a checkpoint"
            )
        policy_key = policy_identity(policy_source)
    return dict(policy_key)


def evaluate_distributed(
    policy_source: Callable[[], Any] | type,
    cfg: EvalConfig,
    record_dir: Path,
    workers: int = 2,
    executor: str = "ray",
    address: str | None = None,
    policy_key: Mapping[str, Any] | None = None,
) -> EvalResult:
    """`evaluate` over `workers` Ray tasks ("ray": a local Ray, or the cluster at `address`) or local
    processes ("local").

    policy_source: a picklable callable that returns the policy (e.g. functools.partial(ErvlaPolicy.load,
    path)), or a policy class used as a per-episode factory (`ExpertPolicy`). Episodes already recorded in
    `record_dir` are not run again.
    policy_key: the policy's identity in the records' key (`ervla.eval.runner.checkpoint_identity(folder,
    cfg)` for a checkpoint, what `ervla eval` passes); None is allowed for a policy class only (its name)."""
    if workers < 1:
        raise ValueError(f"workers={workers}; use >= 1")
    key = _key_of(policy_source, policy_key)
    record_dir = Path(record_dir)
    record_dir.mkdir(parents=True, exist_ok=True)
    jobs = cfg.jobs()
    todo = [i for i, r in enumerate(recorded_episodes(record_dir, jobs, cfg, key)) if r is None]
    shard_cfg = replace(cfg, progress=False)  # workers write no bars
    t0 = time.perf_counter()
    shards = [(policy_source, shard_cfg, str(record_dir), s, key) for s in split(todo, workers)]
    run_on_workers(_run_shard, shards, workers, executor, address, len(todo))
    records = recorded_episodes(record_dir, jobs, cfg, key)
    missing = [i for i, r in enumerate(records) if r is None]
    if missing:
        raise RuntimeError(
            f"{len(missing)} episode(s) have no record in {record_dir} after the workers ended"
        )
    return EvalResult(cfg, records=list(records), wall_s=time.perf_counter() - t0)


def _run_libero_shard(job: tuple[Any, Any, str, list[int], dict, tuple]) -> tuple[int, dict[str, str]]:
    """One LIBERO worker: build the policy (a checkpoint loads here, once; the scripted expert's class is
    a factory per task), run its (task, episode) jobs with envs in the LIBERO venv, each record written as
    it finishes under the driver's key -> (episodes run, {task id: why unsupported})."""
    from ervla.eval.libero import protocol

    source, cfg, folder, indices, key, tasks = job
    result = protocol.evaluate_libero(
        _policy_of(source), cfg, record_dir=Path(folder), only=indices, policy_key=key, tasks=tasks
    )
    return len(result.records), dict(result.unsupported)


def evaluate_libero_distributed(
    policy_source: Callable[[], Any] | type,
    cfg: Any,
    record_dir: Path,
    workers: int = 2,
    executor: str = "ray",
    address: str | None = None,
    policy_key: Mapping[str, Any] | None = None,
) -> EvalResult:
    """`ervla.eval.libero.protocol.evaluate_libero` over `workers` Ray tasks (or local processes), as
    `evaluate_distributed` spreads the tabletop's: each worker loads the policy and runs a contiguous run
    of the missing (task, episode) jobs, recording each finished episode in `record_dir` (shared; one file
    per job, atomically); the driver reads the records back in job order into the one result, which equals
    an in-process `evaluate_libero` of the same config and policy (its `unsupported` too). Episodes already
    recorded are not run again, so a killed run rerun continues from them (with any worker count).

    cfg: a `LiberoEvalConfig` (its `num_workers` env processes run inside each worker: >1 for factories
    only, as in process). policy_source / policy_key: as `evaluate_distributed`'s (a checkpoint's key is
    `checkpoint_identity(folder, cfg)`; the expert's class: its name)."""
    from ervla.eval.libero.protocol import libero_records

    if workers < 1:
        raise ValueError(f"workers={workers}; use >= 1")
    key = _key_of(policy_source, policy_key)
    record_dir = Path(record_dir)
    tasks = cfg.task_list()
    n_ep = cfg.episodes
    book = libero_records(tasks, cfg, None, record_dir, key)  # refuses another config's folder up front
    todo = [i for i in range(len(book.keys)) if i not in book.done]
    shard_cfg = replace(cfg, progress=False)  # workers write no bars
    t0 = time.perf_counter()
    folder = str(record_dir)  # the driver's task list travels with each shard: no worker lists them again
    shards = [(policy_source, shard_cfg, folder, s, key, tasks) for s in split(todo, workers, True)]
    said: dict[str, str] = {}
    for unsupported in run_on_workers(_run_libero_shard, shards, workers, executor, address, len(todo)):
        said |= unsupported
    book = libero_records(tasks, cfg, None, record_dir, key)
    skipped = {ti for ti, t in enumerate(tasks) if t.task_id in said}
    for i in [i for i in book.done if i // n_ep in skipped]:  # another worker's episodes of such a task
        book.drop(i)  # (in process a task's are dropped together): a rerun asks the policy again
    missing = [i for i in range(len(book.keys)) if i not in book.done and i // n_ep not in skipped]
    if missing:
        raise RuntimeError(
            f"{len(missing)} LIBERO episode(s) have no record in {record_dir} after the workers ended"
        )
    result = EvalResult(cfg, records=book.records(), wall_s=time.perf_counter() - t0)
    result.unsupported = {t.task_id: said[t.task_id] for t in tasks if t.task_id in said}
    return result
