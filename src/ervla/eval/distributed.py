"""Evaluation spread over workers: the episodes of one `EvalConfig` run in Ray tasks (a local Ray, or a
cluster at an address) or local processes, each worker loading its own policy, and merge into one result.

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


def _run_shard(job: tuple[Any, EvalConfig, str, list[int], dict]) -> int:
    """One worker: build the policy, run its episodes (records written as they finish, under the driver's
    key) -> episodes run."""
    import torch

    source, cfg, folder, indices, key = job
    torch.set_num_threads(1)  # one core per worker (the executor gives each one CPU)
    policy = source if isinstance(source, type) else source()
    evaluate(policy, cfg, record_dir=Path(folder), only=indices, policy_key=key)
    return len(indices)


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
    from ervla.annotate.executors import make_executor

    if workers < 1:
        raise ValueError(f"workers={workers}; use >= 1")
    if policy_key is None:
        if not isinstance(policy_source, type):
            raise ValueError(
                f"evaluate_distributed({policy_source!r}) needs policy_key: the driver does not load the "
                "policy, so give its identity for the records' key, e.g. checkpoint_identity(folder, cfg) "
                "(ervla.eval.runner) for a checkpoint"
            )
        policy_key = policy_identity(policy_source)
    key = dict(policy_key)
    record_dir = Path(record_dir)
    record_dir.mkdir(parents=True, exist_ok=True)
    jobs = cfg.jobs()
    todo = [i for i, r in enumerate(recorded_episodes(record_dir, jobs, cfg, key)) if r is None]
    shards = [todo[k::workers] for k in range(workers) if todo[k::workers]]
    shard_cfg = replace(cfg, progress=False)  # workers write no bars
    t0 = time.perf_counter()
    if shards:
        ex = make_executor(executor, workers, address)
        try:
            done = 0
            for n in ex.map_unordered(
                _run_shard, [(policy_source, shard_cfg, str(record_dir), s, key) for s in shards]
            ):
                done += n
                log.info("evaluation: %d of %d episodes done (%d workers)", done, len(todo), len(shards))
        finally:
            ex.close()
    records = recorded_episodes(record_dir, jobs, cfg, key)
    missing = [i for i, r in enumerate(records) if r is None]
    if missing:
        raise RuntimeError(
            f"{len(missing)} episode(s) have no record in {record_dir} after the workers ended"
        )
    return EvalResult(cfg, records=list(records), wall_s=time.perf_counter() - t0)
