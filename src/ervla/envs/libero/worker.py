"""LIBERO envs in worker subprocesses that die with their parent.

    env = LiberoWorkerEnv(task, LiberoEnvConfig(), python=".libero/venv/bin/python")
    obs, info = env.reset(seed=0)          # same interface as LiberoEnv

Why a subprocess: LIBERO needs mujoco<4 and robosuite 1.4 (its own venv), ~2 GB per env, and a crash in its
renderer should not take the evaluator down. The child is `python -m ervla.envs.libero.worker` in any
interpreter that has the `libero` extra (default: `$ERVLA_LIBERO_PYTHON`, else this one); the policy stays
in the parent. Messages are length-prefixed msgpack frames (`ervla.serve.msgpack_numpy`: arrays as raw
bytes, never pickle) over the child's stdin/stdout; the child's own prints go to its stderr.

Lifetime: the child asks the kernel for SIGKILL when its parent dies (Linux `PR_SET_PDEATHSIG`) and also
exits when its stdin closes, so no worker outlives the evaluator, even after `kill -9`.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import struct
import subprocess
import sys
import threading
from collections import deque
from pathlib import Path

from ervla.envs.libero.env import LiberoEnvConfig
from ervla.envs.libero.suites import LiberoTask
from ervla_client import msgpack_numpy

log = logging.getLogger(__name__)

PYTHON_ENV = "ERVLA_LIBERO_PYTHON"  # interpreter with the `libero` extra for worker processes
_HEADER = struct.Struct("<I")
_PR_SET_PDEATHSIG = 1


class WorkerError(RuntimeError):
    """The worker process failed: an exception in the env (its type and message) or the process died."""


def default_python() -> str:
    """Worker interpreter: $ERVLA_LIBERO_PYTHON, else the checkout's .libero/venv, else this one."""
    if os.environ.get(PYTHON_ENV):
        return os.environ[PYTHON_ENV]
    here = Path(__file__).resolve()
    for root in here.parents:
        cand = root / ".libero" / "venv" / "bin" / "python"
        if cand.exists() and (root / "pyproject.toml").exists():
            return str(cand)
    return sys.executable


def preexec_die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError):  # not Linux: the stdin-EOF rule still ends the child
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def _write(f, obj) -> None:
    data = msgpack_numpy.packb(obj)
    f.write(_HEADER.pack(len(data)) + data)
    f.flush()


def _read(f):
    head = f.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    data = f.read(n)
    if len(data) < n:
        return None
    return msgpack_numpy.unpackb(data, strict_map_key=False)


class LiberoWorkerEnv:
    """A `LiberoEnv` living in a child process; method calls cross a pipe (see the module docstring)."""

    def __init__(
        self,
        task: LiberoTask,
        config: LiberoEnvConfig | None = None,
        python: str | None = None,
        cpus: tuple[int, ...] | None = None,
    ):
        self.task, self.config = task, config or LiberoEnvConfig()
        self.python = python or default_python()
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        self._stderr_tail: deque[str] = deque(maxlen=40)
        self._proc = subprocess.Popen(
            [self.python, "-m", "ervla.envs.libero.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            preexec_fn=preexec_die_with_parent,
        )
        if cpus is not None:
            os.sched_setaffinity(self._proc.pid, cpus)
        threading.Thread(target=self._drain, daemon=True).start()
        self.max_steps = self.task.max_steps if self.config.max_steps is None else self.config.max_steps
        info = self._call("make", task=task.to_dict(), config=self.config.to_dict())
        self.instruction, self.bddl_instruction = info["instruction"], info["bddl_instruction"]
        self.goal = [tuple(g) for g in info["goal"]]
        self.max_steps = int(info["max_steps"])

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _drain(self) -> None:
        for line in iter(self._proc.stderr.readline, b""):
            text = line.decode("utf-8", "replace").rstrip()
            self._stderr_tail.append(text)
            log.debug("libero worker %d: %s", self._proc.pid, text)

    def _call(self, op: str, **kw):
        if self._proc.poll() is not None:
            raise WorkerError(self._died())
        try:
            _write(self._proc.stdin, {"op": op, **kw})
            reply = _read(self._proc.stdout)
        except (BrokenPipeError, OSError) as e:
            raise WorkerError(self._died()) from e
        if reply is None:
            self._proc.wait(timeout=10)
            raise WorkerError(self._died())
        if "error" in reply:
            err = reply["error"]
            msg = f"LIBERO worker {op} failed: {err['type']}: {err['message']}"
            raise WorkerError(f"{msg}\n{err['traceback']}")
        return reply["result"]

    def _died(self) -> str:
        tail = "\n".join(list(self._stderr_tail)[-15:])
        p = self._proc
        return f"LIBERO worker (pid {p.pid}, {self.python}) exited with code {p.poll()}:\n{tail}"

    # --- the LiberoEnv interface ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self._call("reset", seed=seed)
        return obs, info

    def step(self, action):
        import numpy as np

        obs, reward, terminated, truncated, info = self._call("step", action=np.asarray(action, np.float32))
        return obs, reward, terminated, truncated, info

    def calibration(self):
        return {k: (v[0], v[1]) for k, v in self._call("calibration").items()}

    def privileged(self, obstacles: bool = False) -> dict:
        return self._call("privileged", obstacles=bool(obstacles))

    def close(self) -> None:
        p = getattr(self, "_proc", None)
        if p is None or p.poll() is not None:
            return
        try:
            _write(p.stdin, {"op": "close"})
            p.stdin.close()
            p.wait(timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            p.kill()
            p.wait()

    def __del__(self):  # pragma: no cover - best effort; close() is the contract
        p = getattr(self, "_proc", None)
        if p is not None and p.poll() is None:
            p.kill()


def resolve_tasks_anywhere(selector: str, python: str | None = None) -> tuple[LiberoTask, ...]:
    """`suites.resolve_tasks` here when LIBERO imports in this interpreter, else in a worker process."""
    from ervla.envs.libero.suites import libero_available, resolve_tasks

    py = python or default_python()
    if os.path.abspath(py) == os.path.abspath(sys.executable) or libero_available():
        return resolve_tasks(selector)
    pipe = subprocess.PIPE
    cmd = [py, "-m", "ervla.envs.libero.worker"]
    p = subprocess.Popen(cmd, stdin=pipe, stdout=pipe, stderr=pipe, preexec_fn=preexec_die_with_parent)
    try:
        _write(p.stdin, {"op": "tasks", "selector": selector})
        reply = _read(p.stdout)
        _write(p.stdin, {"op": "close"})
        p.stdin.close()
        err = p.stderr.read().decode("utf-8", "replace")
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    if reply is None:
        raise WorkerError(f"LIBERO worker ({py}) could not list tasks:\n{err[-2000:]}")
    if "error" in reply:
        e = reply["error"]
        raise (ValueError if e["type"] == "ValueError" else WorkerError)(e["message"])
    return tuple(LiberoTask.from_dict(d) for d in reply["result"])


def serve(stdin, stdout) -> int:
    """The worker's loop: one LiberoEnv, one request at a time, until "close" or EOF."""
    import traceback

    from ervla.envs.libero.env import LiberoEnv

    env = None
    while True:
        req = _read(stdin)
        if req is None or req.get("op") == "close":
            break
        op = req.get("op")
        try:
            if op == "tasks":  # resolve a selector where LIBERO is installed (the parent may lack it)
                from ervla.envs.libero.suites import resolve_tasks

                result = [t.to_dict() for t in resolve_tasks(req["selector"])]
            elif op == "make":
                env = LiberoEnv(LiberoTask.from_dict(req["task"]), LiberoEnvConfig.from_dict(req["config"]))
                result = {
                    "instruction": env.instruction,
                    "bddl_instruction": env.bddl_instruction,
                    "goal": [list(g) for g in env.goal],
                    "max_steps": env.max_steps,
                }
            elif env is None:
                raise RuntimeError(f"request {op!r} before 'make'")
            elif op == "reset":
                result = list(env.reset(seed=req.get("seed")))
            elif op == "step":
                result = list(env.step(req["action"]))
            elif op == "calibration":
                result = {k: [K, T] for k, (K, T) in env.calibration().items()}
            elif op == "privileged":
                result = env.privileged(obstacles=bool(req.get("obstacles", False)))
            else:
                raise ValueError(f"unknown worker request {op!r}")
            _write(stdout, {"result": result})
        except Exception as e:
            err = {"type": type(e).__name__, "message": str(e), "traceback": traceback.format_exc()}
            _write(stdout, {"error": err})
    if env is not None:
        env.close()
    return 0


def main() -> int:
    # The protocol owns the original stdout; anything the libraries print goes to stderr instead.
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    rc = serve(sys.stdin.buffer, proto_out)
    proto_out.flush()
    os._exit(rc)  # skip robosuite's EGL finalizers, which raise at interpreter exit on some drivers


if __name__ == "__main__":
    main()
