"""Where episodes are annotated: in this process, in a local process pool (default), or on Ray.

Each executor maps a picklable function over tasks and yields results as they finish (any order). The
pool and Ray keep a bounded number of tasks in flight (2 per worker) so memory stays flat on datasets of
any size; scheduling itself is left to concurrent.futures and Ray.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

logger = logging.getLogger(__name__)


def die_with_parent(poll_s: float = 0.5) -> None:
    """Make this worker process exit when the process that started it dies (even by SIGKILL).

    A daemon thread polls the parent pid and exits on a change (a dead parent's children are re-parented
    to init or a subreaper), so workers never outlive a killed driver by more than `poll_s`. (Linux's
    PR_SET_PDEATHSIG is not used: it fires when the parent *thread* that forked exits, and pools start
    workers from helper threads.) With the workers gone, multiprocessing's resource tracker sees its pipe
    close and exits too.
    """
    parent = os.getppid()
    if parent <= 1:
        os._exit(1)  # the parent is already gone

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)  # nobody is left to collect our results; no cleanup handlers to run

    threading.Thread(target=watch, name="ervla-parent-watchdog", daemon=True).start()


def _init_worker() -> None:
    # One annotator per core: keep BLAS/torch from each starting a thread per core as well.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    die_with_parent()


class InlineExecutor:
    """Run every task in this process, in order (workers=1; easiest to debug)."""

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        for t in tasks:
            yield fn(t)

    def close(self) -> None:
        pass


class PoolExecutor:
    """A local `ProcessPoolExecutor`; a failing task stops the run (the next run resumes)."""

    def __init__(self, workers: int, start_method: str = "spawn"):
        self.workers = workers
        ctx = mp.get_context(start_method)  # spawn: no inherited threads, locks or GL/torch state
        self.pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker)

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        it = iter(tasks)
        pending: set[Future] = set()
        try:
            while True:
                while len(pending) < 2 * self.workers:
                    t = next(it, None)
                    if t is None:
                        break
                    pending.add(self.pool.submit(fn, t))
                if not pending:
                    return
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    yield f.result()
        finally:
            for f in pending:
                f.cancel()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def gpu_devices(cfg: Any) -> dict[str, str]:
    """The annotator's model devices that are GPUs: {config field: device} of the local planner VLM (plan
    backend "transformers") and the detector (ground backend "detector") where their device is CUDA."""
    used = {}
    if cfg.plan.backend == "transformers":
        used["plan.transformers.device"] = cfg.plan.transformers.device
    if cfg.ground.backend == "detector":
        used["ground.detector.device"] = cfg.ground.detector.device
    return {k: v for k, v in used.items() if str(v).startswith("cuda")}


def ray_gpus_per_task(cfg: Any) -> float:
    """GPUs each Ray task must request for `cfg`'s models: 1 where a planner or detector runs on CUDA, else 0.

    Why: Ray hides every GPU from a task that requests none (CUDA_VISIBLE_DEVICES=""), so a task that
    loads the planner on "cuda" would fail; a task that requests one sees its GPU as index 0, so a device
    naming another index would address a GPU the task cannot see, and is refused here by its field."""
    gpus = gpu_devices(cfg)
    for name, device in gpus.items():
        if device not in ("cuda", "cuda:0"):
            raise ValueError(
                f"{name}={device!r} with --executor ray: Ray gives each task its own GPU, visible to it as "
                f"cuda:0; use {name}=cuda (Ray places the tasks on the GPUs)"
            )
    return 1.0 if gpus else 0.0


class RayExecutor:
    """Ray tasks: a local Ray (address=None) or an existing cluster ("auto", "ray://host:10001").

    Workers read the dataset and write the planner cache themselves, so on a multi-node cluster the
    dataset (and the cache folder) must be on a filesystem every node can see; the driver writes outputs.
    gpus_per_task: GPUs each task requests (`ray_gpus_per_task`); tasks in flight are then bounded by the
    cluster's GPUs too, and a cluster without that many GPUs is refused instead of waiting forever.
    """

    def __init__(self, address: str | None, num_cpus: int | None, gpus_per_task: float = 0.0):
        try:
            import ray
        except ImportError as e:
            raise ImportError(
                "--executor ray needs Ray: pip install 'ray[data]>=2.40' (the `dist` extra)"
            ) from e
        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            kw: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": False}
            if address:
                kw["address"] = address
            else:
                kw["num_cpus"] = num_cpus
                kw["include_dashboard"] = False
            ray.init(**kw)
        self.gpus_per_task = float(gpus_per_task)
        self.slots = 2 * max(1, int(ray.available_resources().get("CPU", num_cpus or 1)))
        if self.gpus_per_task > 0:
            have = float(ray.cluster_resources().get("GPU", 0.0))
            if have < self.gpus_per_task:
                self.close()
                raise ValueError(
                    f"--executor ray: the annotator's models run on CUDA ({self.gpus_per_task:g} GPU per "
                    f"task) but the Ray cluster has {have:g} GPU(s); start Ray on GPU nodes, or set the "
                    "planner / detector device to cpu (plan.transformers.device, ground.detector.device)"
                )
            self.slots = min(self.slots, 2 * max(1, int(have // self.gpus_per_task)))

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        remote = self.ray.remote(num_cpus=1, num_gpus=self.gpus_per_task)(fn)
        it = iter(tasks)
        pending: list[Any] = []
        try:
            while True:
                while len(pending) < self.slots:
                    t = next(it, None)
                    if t is None:
                        break
                    pending.append(remote.remote(t))
                if not pending:
                    return
                done, pending = self.ray.wait(pending, num_returns=1)
                yield self.ray.get(done[0])
        finally:
            for ref in pending:
                self.ray.cancel(ref, force=True)

    def close(self) -> None:
        if self.started:
            self.ray.shutdown()


def make_executor(kind: str, workers: int | None, address: str | None = None, gpus_per_task: float = 0.0):
    """'local' -> inline (workers=1) or a process pool; 'ray' -> RayExecutor (gpus_per_task: its tasks')."""
    if kind == "ray":
        return RayExecutor(address, workers, gpus_per_task)
    if kind != "local":
        raise ValueError(f"executor is {kind!r}; use 'local' (process pool) or 'ray'")
    if address:
        raise ValueError("--address only applies to --executor ray; drop it or pass --executor ray")
    n = workers if workers is not None else max(1, (os.cpu_count() or 1))
    if n < 1:
        raise ValueError(f"workers is {n}; use 1 (in this process) or more")
    return InlineExecutor() if n == 1 else PoolExecutor(n)
