"""One model, many connections: concurrent requests answered in one forward pass (a bounded wait).

The policy server hands every request that passed validation to one `Batcher` thread, the only thread
that runs the model. It takes the oldest request, then waits at most `BatchConfig.wait_ms` for more until
it holds `max_batch` of them or one from every open connection, and answers the batchable ones (ErvlaPolicy
sessions, see `BatchItem`) with one `infer_batch` call: one backbone pass and one set of Euler steps for all,
each request on its own connection's episode (CoT cache, refresh counter, noise generator) and in its own
mode. Everything else (a reset, a policy without `infer_batch`) runs alone, in arrival order.

Hostile clients: a request joins a batch only once it has been received whole and validated, so a slow
or silent client cannot hold a batch back beyond `wait_ms`; a request whose deadline passed is dropped
before it runs; a batch that fails (one observation's chunk came out non-finite, say) is answered again
one request at a time, so only the failing request gets the error (`infer_batch` is all or nothing: no
episode advanced). Each request's streamed CoT, its reply and its error stay its own.
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

logger = logging.getLogger(__name__)

MAX_WAIT_MS = 10_000.0  # the longest wait accepted: a batch must never hold a robot's request for long


@dataclass(frozen=True)
class BatchConfig:
    """How the policy server batches concurrent requests (`ervla serve --max-batch --batch-wait-ms`)."""

    max_batch: int = 8  # requests answered by one forward pass at most; 1 = one at a time (no batching)
    # after the first request of a batch, wait at most this long for others (ms); the batch starts sooner
    # once every open connection has a request in it, so a single client never waits
    wait_ms: float = 5.0

    def __post_init__(self) -> None:
        if isinstance(self.max_batch, bool) or not isinstance(self.max_batch, int) or self.max_batch < 1:
            raise ValueError(f"max_batch={self.max_batch!r}; use an integer >= 1 (1 = no batching)")
        if not 0 <= self.wait_ms <= MAX_WAIT_MS:  # also refuses NaN
            raise ValueError(f"batch_wait_ms={self.wait_ms!r}; use 0..{MAX_WAIT_MS:g} ms")


@dataclass(frozen=True, eq=False)
class BatchItem:
    """What a request is in a batch: `policy.infer_batch([obs], [episode], [mode], [on_cot], cots=[cot])`."""

    policy: Any  # the shared ErvlaPolicy (requests of one policy share a forward pass)
    episode: Any  # the connection's EpisodeState
    obs: Any  # the validated observation
    mode: str | None  # the request's mode (None = the start-up mode)
    on_cot: Callable[[str], None] | None  # streams the request's CoT (None = not asked)
    cot: str | None = None  # the request's given CoT, checked (None = the model writes its own per its mode)


@dataclass(eq=False)
class Job:
    """One request for the model thread; `future` gets (the policy's output, the forward's batch size)."""

    alone: Callable[[], Any]  # the request answered on its own (what the server ran under its lock before)
    item: BatchItem | None = None  # how to answer it in a batch; None = always alone
    cancelled: threading.Event | None = None  # set once the request gave up (its deadline passed)
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)

    def dropped(self) -> bool:
        """True when the request gave up before the job ran (its future is then cancelled)."""
        if self.cancelled is not None and self.cancelled.is_set():
            self.future.cancel()
        return self.future.cancelled()

    def claim(self) -> bool:
        """Mark the job running; False when its request gave up (it must not run then)."""
        return not self.dropped() and self.future.set_running_or_notify_cancel()

    def run_alone(self) -> None:
        try:
            self.future.set_result((self.alone(), 1))
        except Exception as e:  # the request's own error, sent to its client only
            self.future.set_exception(e)


def batch_item(
    session_policy: Any,
    obs: Any,
    mode: str | None,
    on_cot: Callable[[str], None] | None,
    cot: str | None = None,
) -> Any:
    """The BatchItem of a request to `session_policy`, or None when it cannot share a forward pass: only
    a session of a policy with `infer_batch` (an `ErvlaPolicy.new_session()`) holds its own episode."""
    shared = getattr(session_policy, "policy", None)
    episode = getattr(session_policy, "episode", None)
    if episode is None or not callable(getattr(shared, "infer_batch", None)):
        return None
    return BatchItem(shared, episode, obs, mode, on_cot, cot)


class Batcher:
    """The model's thread: runs submitted jobs, batching what it can (see the module docstring).

    open_connections: how many connections could send a request now (the batch stops waiting once it
    holds one per connection)."""

    def __init__(self, cfg: BatchConfig, open_connections: Callable[[], int]) -> None:
        self.cfg = cfg
        self._open = open_connections
        self._jobs: deque[Job] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="ervla-batcher", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> concurrent.futures.Future:
        with self._cond:
            if self._closed:
                raise RuntimeError("the policy server is stopping; no request is answered any more")
            self._jobs.append(job)
            self._cond.notify()
        return job.future

    def close(self) -> None:
        """Stop after the batch in progress; requests still waiting are cancelled."""
        with self._cond:
            self._closed = True
            for job in self._jobs:
                job.future.cancel()
            self._jobs.clear()
            self._cond.notify_all()

    def _loop(self) -> None:
        while (batch := self._next_batch()) is not None:
            try:
                self._run(batch)
            except Exception:  # never expected: every job catches its own; the thread must survive
                logger.exception("the batcher failed on a batch of %d request(s)", len(batch))
                for job in batch:
                    if not job.future.done():
                        job.future.set_exception(RuntimeError("the server failed to run this request"))

    def _next_batch(self) -> list[Job] | None:
        with self._cond:
            first = None
            while first is None:
                while not self._jobs and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return None
                first = self._jobs.popleft()
                first = None if first.dropped() else first  # timed out while queued: never waited for
            batch = [first]
            if batch[0].item is None or self.cfg.max_batch == 1:
                return batch  # nothing to share a pass with: run it now
            deadline = time.monotonic() + self.cfg.wait_ms / 1e3
            while len(batch) < min(self.cfg.max_batch, max(1, self._open())) and not self._closed:
                if self._jobs:
                    job = self._jobs.popleft()
                    if not job.dropped():  # timed out while queued: takes no place
                        batch.append(job)
                    continue
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            return batch

    def _run(self, batch: list[Job]) -> None:
        live = [job for job in batch if job.claim()]  # a request that timed out while queued never runs
        groups: dict[int, list[Job]] = {}
        for job in live:
            if job.item is not None:
                groups.setdefault(id(job.item.policy), []).append(job)
        for job in live:
            if job.item is None:
                job.run_alone()
            elif (group := groups.pop(id(job.item.policy), None)) is not None:  # at its first member
                self._run_group(group)

    def _run_group(self, group: list[Job]) -> None:
        if len(group) == 1:
            group[0].run_alone()  # exactly the unbatched call
            return
        items = [job.item for job in group]
        # given CoTs only where a request carries one: a batched policy without them keeps its signature
        given = {"cots": [i.cot for i in items]} if any(i.cot is not None for i in items) else {}
        try:
            outs = items[0].policy.infer_batch(
                [i.obs for i in items], [i.episode for i in items], [i.mode for i in items],
                [i.on_cot for i in items], **given,
            )  # fmt: skip
        except Exception as e:  # all or nothing: no episode advanced, so each is answered alone
            why = type(e).__name__
            logger.info("a batch of %d requests failed (%s); answering them one at a time", len(group), why)
            for job in group:
                job.run_alone()
            return
        for job, out in zip(group, outs, strict=True):
            job.future.set_result((out, len(group)))
