"""Robot-side execution of action chunks: one action per control step from a policy that predicts chunks.

    from ervla_client import ChunkExecutor, WebsocketClientPolicy

    client = WebsocketClientPolicy("localhost", 8000)            # or an in-process ErvlaPolicy
    ex = ChunkExecutor(lambda obs: client.infer(obs)["actions"], mode="broker", execute_steps=5)
    ex.reset()                                                   # every episode start (+ policy.reset())
    while not done:
        action = ex.step(obs)                                    # (D,) float32 for this control step
        obs, ... = env.step(action)
    ex.close()                                                   # ends the async worker thread (if any)

`chunk_fn(obs) -> (T, D)` is any callable: numpy arrays or (CPU) torch tensors, float dtypes. `step(obs)`
passes the observation of the current step to `chunk_fn` only when a query is due, so `obs` must not be
mutated after the call (the async mode reads it from a worker thread). Three modes:

  "broker"    openpi's action-chunk broker: query, execute the first `execute_steps` actions of the chunk
              (default: all T), then query again with the observation of that step.
  "ensemble"  temporal ensembling as in ACT (Zhao et al. 2023), which CogACT and the paper apply to
              continuous-action policies: query every `execute_steps` steps (default 1, i.e. every step);
              the action at step t is the weighted mean of every chunk's prediction for t, chunk i (i = 0 the
              OLDEST still covering t) weighted w_i = exp(-ensemble_decay * i) (ACT's convention and its
              default m = 0.01: older predictions weigh slightly more, which smooths the motion).
  "async"     asynchronous re-query: each chunk executes `execute_steps` steps (default T // 2). `async_lead`
              steps before the switch (default execute_steps // 2, at least 1) the next chunk is requested
              in a worker thread with that step's observation, while the current chunk goes on. At the
              switch the new chunk is entered at index `async_lead` (its index 0 is the request step), and
              for the first `blend_steps` steps the action is (1 - a_j) * current + a_j * new with
              a_j = (j + 1) / (blend_steps + 1) (a linear cross-fade; clipped to the actions the current
              chunk still has). If the request has not finished at the switch, `step` waits for it (counted
              in `stalls`): the robot never runs past a chunk it was not given. Needs async_lead +
              execute_steps <= T.

Counters: `queries` (chunk_fn calls), `steps` (actions returned), `stalls` (async waits at a switch).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal

import numpy as np

logger = logging.getLogger(__name__)

ExecMode = Literal["broker", "ensemble", "async"]
EXEC_MODES: tuple[str, ...] = ("broker", "ensemble", "async")
ChunkFn = Callable[[Any], Any]  # obs -> (T, D) action chunk


def as_chunk(chunk: Any, where: str = "chunk_fn") -> np.ndarray:
    """A (T, D) finite float32 array from a numpy array / torch tensor / nested list; ValueError otherwise."""
    if hasattr(chunk, "detach"):  # torch.Tensor, without importing torch
        chunk = chunk.detach().cpu().numpy()
    a = np.asarray(chunk)
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{where} returned a chunk of dtype {a.dtype}; expected a float (T, D) array")
    a = a.astype(np.float32)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{where} returned a chunk of shape {a.shape}; expected (T >= 1, D >= 1)")
    if not np.isfinite(a).all():
        raise ValueError(f"{where} returned non-finite actions (NaN/Inf); refusing to execute them")
    return a


class ChunkExecutor:
    """Turn a chunk-predicting policy into one action per step ("broker" | "ensemble" | "async")."""

    def __init__(
        self,
        chunk_fn: ChunkFn,
        mode: ExecMode = "broker",
        execute_steps: int | None = None,
        ensemble_decay: float = 0.01,
        async_lead: int | None = None,
        blend_steps: int = 3,
    ):
        if mode not in EXEC_MODES:
            raise ValueError(f"ChunkExecutor mode={mode!r}; use one of {list(EXEC_MODES)}")
        if execute_steps is not None and execute_steps < 1:
            raise ValueError(f"execute_steps={execute_steps}; use None (mode default) or >= 1")
        if not math.isfinite(ensemble_decay) or ensemble_decay < 0:
            raise ValueError(f"ensemble_decay={ensemble_decay}; use a finite value >= 0 (ACT: 0.01)")
        if async_lead is not None and async_lead < 1:
            raise ValueError(f"async_lead={async_lead}; use None (execute_steps // 2) or >= 1")
        if blend_steps < 0:
            raise ValueError(f"blend_steps={blend_steps}; use >= 0 (0 = switch without a cross-fade)")
        self.chunk_fn = chunk_fn  # obs -> (T, D) chunk
        self.mode = mode  # see the module docstring
        self.execute_steps = execute_steps  # steps per chunk (broker/async) or query period (ensemble)
        self.ensemble_decay = float(ensemble_decay)  # ACT's m in w_i = exp(-m i), i = 0 the oldest chunk
        self.async_lead = async_lead  # async: request the next chunk this many steps before the switch
        self.blend_steps = int(blend_steps)  # async: cross-fade length at the seam
        self._pool: ThreadPoolExecutor | None = None
        self.reset()

    # ---- public -------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget every chunk (start of an episode); a pending async request is waited for and dropped."""
        pending = getattr(self, "_pending", None)
        if pending is not None:
            try:
                pending.result()
            except Exception:  # its episode is over; the error belonged to that episode
                logger.debug("dropped a failed async chunk request at reset", exc_info=True)
        self._t = 0  # control steps taken this episode
        self._chunks: list[tuple[int, np.ndarray]] = []  # ensemble: (query step, chunk)
        self._cur: np.ndarray | None = None  # broker/async: the chunk being executed
        self._idx = 0  # broker/async: index of the next action in _cur
        self._left = 0  # broker/async: steps left before the next switch
        self._pending: Future | None = None  # async: the next chunk's request
        self._blend: list[np.ndarray] = []  # async: old-chunk actions still to fade out
        self._blend_j = 0  # async: steps since the last switch, while blending
        self._k = self._lead_steps = 0  # async: steps per chunk and request lead, fixed at the first chunk
        self.queries = 0  # chunk_fn calls this episode
        self.steps = 0  # actions returned this episode
        self.stalls = 0  # async switches that had to wait for the request

    def step(self, obs: Any) -> np.ndarray:
        """The action (D,) float32 to execute now, given this step's observation."""
        if self.mode == "broker":
            a = self._step_broker(obs)
        elif self.mode == "ensemble":
            a = self._step_ensemble(obs)
        else:
            a = self._step_async(obs)
        self._t += 1
        self.steps += 1
        return a

    def close(self) -> None:
        """Stop the async worker thread (waits for a pending request)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> ChunkExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- modes --------------------------------------------------------------------------------------

    def _query(self, obs: Any) -> np.ndarray:
        self.queries += 1
        return as_chunk(self.chunk_fn(obs))

    def _steps_for(self, chunk: np.ndarray, default: int) -> int:
        k = default if self.execute_steps is None else self.execute_steps
        if k > len(chunk):
            logger.debug("execute_steps=%d > chunk length %d: executing %d", k, len(chunk), len(chunk))
        return max(1, min(k, len(chunk)))

    def _step_broker(self, obs: Any) -> np.ndarray:
        if self._left == 0:
            self._cur, self._idx = self._query(obs), 0
            self._left = self._steps_for(self._cur, len(self._cur))
        assert self._cur is not None
        a = self._cur[self._idx]
        self._idx += 1
        self._left -= 1
        return a.copy()

    def _step_ensemble(self, obs: Any) -> np.ndarray:
        period = 1 if self.execute_steps is None else self.execute_steps
        if self._t % period == 0 or not self._chunks:
            self._chunks.append((self._t, self._query(obs)))
        # drop chunks that no longer cover this step; the rest are ordered oldest first
        self._chunks = [(s, c) for s, c in self._chunks if self._t - s < len(c)]
        preds = np.stack([c[self._t - s] for s, c in self._chunks]).astype(np.float64)
        if preds.shape[1:] != self._chunks[-1][1].shape[1:]:
            raise ValueError("chunk_fn returned chunks of different action widths within one episode")
        w = np.exp(-self.ensemble_decay * np.arange(len(preds)))
        return (w @ preds / w.sum()).astype(np.float32)

    def _lead(self, k: int) -> int:
        return max(1, k // 2) if self.async_lead is None else self.async_lead

    def _step_async(self, obs: Any) -> np.ndarray:
        if self._cur is None:  # first step of the episode: nothing to overlap with
            self._cur, self._idx = self._query(obs), 0
            k = self._steps_for(self._cur, max(1, len(self._cur) // 2))
            lead = self._lead(k)
            if lead + k > len(self._cur):
                raise ValueError(
                    f"async execution needs async_lead + execute_steps <= chunk length, got "
                    f"{lead} + {k} > {len(self._cur)}; lower execute_steps or async_lead"
                )
            self._k, self._lead_steps, self._left = k, lead, k
        if self._left == 0:  # switch to the chunk requested `lead` steps ago
            assert self._pending is not None and self._cur is not None
            if not self._pending.done():
                self.stalls += 1
            new = as_chunk(self._pending.result())
            self._pending = None
            if self._lead_steps + self._k > len(new):
                raise ValueError(
                    f"chunk_fn returned {len(new)} actions; async execution needs at least "
                    f"async_lead + execute_steps = {self._lead_steps + self._k}"
                )
            n_blend = min(self.blend_steps, len(self._cur) - self._idx)
            self._blend = [self._cur[self._idx + j] for j in range(n_blend)]
            self._blend_j = 0
            self._cur, self._idx, self._left = new, self._lead_steps, self._k
        if self._left == self._lead_steps and self._pending is None:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(1, thread_name_prefix="ervla-chunk-request")
            self.queries += 1
            self._pending = self._pool.submit(self.chunk_fn, obs)
        assert self._cur is not None
        a = self._cur[self._idx].astype(np.float32)
        if self._blend:
            self._blend_j += 1  # 1 on the first step after the switch
            alpha = self._blend_j / (self.blend_steps + 1)
            a = ((1.0 - alpha) * self._blend.pop(0) + alpha * a).astype(np.float32)
        self._idx += 1
        self._left -= 1
        return a.copy()


def policy_chunk_fn(policy: Any) -> ChunkFn:
    """`obs -> policy.infer(obs)["actions"]` for an ErvlaPolicy, a WebsocketClientPolicy or any `infer`."""
    return lambda obs: policy.infer(obs)["actions"]


__all__ = ["EXEC_MODES", "ChunkExecutor", "ExecMode", "as_chunk", "policy_chunk_fn"]
