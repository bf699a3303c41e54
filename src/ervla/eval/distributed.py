"""Evaluation spread over workers: the episodes of one tabletop `EvalConfig` (`evaluate_distributed`),
LIBERO `LiberoEvalConfig` (`evaluate_libero_distributed`) or LIBERO-Plus `LiberoPlusEvalConfig`
(`evaluate_libero_plus_distributed`: each worker serves its policy to its own client) run in Ray tasks
(a local Ray, or a cluster at an address) or local processes, each worker loading its own policy, and
merge into one result.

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

from ervla.eval.config import EvalConfig, EvalResult
from ervla.eval.records import policy_identity, recorded_episodes
from ervla.eval.runner import evaluate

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
    fingerprint: str  # its manifest's (`ervla.eval.records.checkpoint_fingerprint`), what a load gives
    embodiment: str  # the embodiment a load acts as
    observation: Any  # that embodiment's stored ObservationSpec (its camera views); None = not recorded
    model: ModelFace  # model.cfg, as a loaded policy's model has it

    @classmethod
    def read(cls, folder: str | Path, cfg: Any, embodiment: str | None = None) -> CheckpointView:
        """`ErvlaPolicy.load(folder, cfg=cfg, embodiment=embodiment)`'s report-facing attributes, read
        from policy.json, ervla_config.json and the manifest alone."""
        from ervla.eval.records import checkpoint_identity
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


def worker_source(args: Any, policy: Any, expert: type) -> tuple[dict, Any]:
    """(records key, what each worker builds its policy from) for an `ervla eval --workers N` run: the
    scripted `expert` class, or the checkpoint that each worker loads itself (`ervla.eval.args.load_policy`;
    `policy` is the driver's weightless `CheckpointView`). The key is the loaded policy's
    `policy_identity`, from its files, so a --workers 1 run's records resume here and back."""
    import functools

    from ervla.eval.args import load_policy
    from ervla.eval.records import checkpoint_identity

    if args.expert:
        return policy_identity(expert), expert
    key = checkpoint_identity(args.checkpoint, policy.cfg, args.embodiment)
    return key, functools.partial(load_policy, args)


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
    policy_key: the policy's identity in the records' key (`ervla.eval.records.checkpoint_identity(folder,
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


def _run_plus_shard(job: tuple[Any, Any, str, list[int], dict, list, float | None]) -> tuple[int, dict]:
    """One LIBERO-Plus worker: build the policy (a checkpoint loads here, once), serve it on a free port
    of this worker and run its own client over its share of the driver's plan (the rest is skipped),
    each episode recorded as it ends under the driver's key -> (episodes in its share, its client's
    report: this share's episodes, errors and unsupported tasks)."""
    import tempfile

    import torch

    from ervla.eval.libero import plus

    source, cfg, folder, indices, key, plan, timeout_s = job
    torch.set_num_threads(1)  # one core per worker (the executor gives each one CPU)
    policy = source()  # a policy class (the scripted expert's) or a loader: either builds one instance
    jobs = plus.PlusJobs(cfg, policy, Path(folder), key=key, only=indices, plan=plan)
    with tempfile.TemporaryDirectory() as tmp:  # the worker's client report travels back, not via disk
        report = plus.serve_client(policy, cfg, Path(tmp), jobs, timeout_s)
    return len(indices), report


def _by_task(entries: list[dict], where: dict[str, int]) -> list[dict]:
    """Each task's first entry, in plan order (a task split over two workers may fail in both)."""
    first: dict[str, dict] = {}
    for e in entries:
        first.setdefault(e["task"], e)
    return sorted(first.values(), key=lambda e: where[e["task"]])


def evaluate_libero_plus_distributed(
    policy_source: Callable[[], Any] | type,
    cfg: Any,
    work_dir: Path,
    record_dir: Path,
    workers: int = 2,
    executor: str = "ray",
    address: str | None = None,
    policy_key: Mapping[str, Any] | None = None,
    timeout_s: float | None = None,
) -> tuple[EvalResult, dict]:
    """`ervla.eval.libero.plus.evaluate_libero_plus` over `workers` Ray tasks (or local processes): the
    driver reads the client's task plan (`plus.read_plan`: no server, no episode; the record folder is
    keyed and checked there) and splits its missing (task, episode) jobs into contiguous runs; each worker
    loads the policy, serves it on its own free port and runs its own client over its run (every other job
    skipped), recording each finished episode in `record_dir` (shared; one file per job, atomically). The
    driver merges the records and the clients' reports as `PlusJobs.finish` merges a resumed run's, so the
    result and plus_report.json equal an in-process run's of the same config and policy, whatever the
    worker count: an episode's init state and noise seed are fixed by its place in the plan. Nothing left
    to run: one worker still runs the client (which skips every episode) for its report (assets, server).

    cfg: a `LiberoPlusEvalConfig`. policy_source / policy_key: as `evaluate_distributed`'s (a checkpoint's
    key is `checkpoint_identity(folder, cfg)`; a policy class, e.g. `PlusExpertPolicy`: its name).
    -> (EvalResult, the merged client report), as `evaluate_libero_plus`."""
    from ervla.eval.libero import plus

    if workers < 1:
        raise ValueError(f"workers={workers}; use >= 1")
    key = _key_of(policy_source, policy_key)
    record_dir, work_dir = Path(record_dir), Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    (work_dir / "plus_report.json").unlink(missing_ok=True)  # an earlier run's is not this one's
    t0 = time.perf_counter()
    jobs = plus.PlusJobs(cfg, None, record_dir, key=key)
    plan = plus.read_plan(cfg, jobs, timeout_s)  # started: another run's records are refused here
    todo = jobs.todo()
    log.info("LIBERO-Plus: %d of %d episodes to run over %d Ray workers", len(todo), len(jobs.book.keys),
             min(workers, max(1, len(todo))))  # fmt: skip
    folder = str(record_dir)
    shards = [(policy_source, cfg, folder, s, key, plan, timeout_s) for s in split(todo, workers, True)]
    shards = shards or [(policy_source, cfg, folder, [], key, plan, timeout_s)]
    reports = run_on_workers(_run_plus_shard, shards, workers, executor, address, len(todo))
    where = {t["task"]: i for i, t in enumerate(plan)}
    merged = dict(reports[0])  # suite, assets, server, plan: the same in every worker's
    for part in ("errors", "unsupported"):
        merged[part] = _by_task([e for r in reports for e in r.get(part, [])], where)
    jobs = plus.PlusJobs(cfg, None, record_dir, key=key)
    jobs.start(plan)  # every worker's records, read back
    failed = {e["task"] for e in merged["errors"] + merged["unsupported"]}
    n = cfg.episodes
    missing = [i for i in jobs.todo() if plan[i // n]["task"] not in failed]
    if missing:
        raise RuntimeError(
            f"{len(missing)} LIBERO-Plus episode(s) have no record in {record_dir} after the workers ended"
        )
    return plus.finish_plus(jobs, merged, work_dir, t0)
