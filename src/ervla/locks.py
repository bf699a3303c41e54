"""One writer per output folder: an exclusive `flock` held for as long as a command writes the folder.

    with output_lock("runs/x", "ervla train", flag="--output-dir"):
        ...                                  # a second writer of runs/x fails at once, naming this one

The lock is a file beside the folder, `<parent>/.<name>.ervla-lock` (of the resolved path, so `runs/x`,
`./runs/x` and a link to it share one), not inside it: the writers replace their folder whole (`--overwrite`
removes it, `atomic_directory` renames a new one over it), and a lock file inside would go with the old
folder while its writer still held it, letting a third writer in. It records the holder's pid, start time
and command for the error message; only the flock counts, never the file: the kernel releases the flock when
the process exits or is killed, so a writer that died leaves no stale lock. A second acquisition in the same
process conflicts too (flock locks belong to an open file description). On a file system without flock
(some network mounts) the folder is written unlocked, with a warning.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path

logger = logging.getLogger(__name__)

LOCK_SUFFIX = ".ervla-lock"
_RETRIES = 20  # acquisitions that raced with a releasing holder's unlink before giving up


class FolderBusyError(ValueError):
    """Another live process is writing the output folder (it holds the folder's lock)."""


def lock_path(folder: str | os.PathLike) -> Path:
    """Where the lock of `folder` lives: a hidden sibling of its resolved path."""
    p = Path(folder).expanduser().resolve()
    return p.with_name(f".{p.name}{LOCK_SUFFIX}")


class OutputLock:
    """A held output-folder lock (see the module docstring); `release()` or leave the `with` block."""

    def __init__(self, folder: Path, path: Path, fd: int | None):
        self.folder = folder  # the output folder it guards
        self.path = path  # the lock file
        self._fd = fd  # None: unlocked (flock unsupported here) or released

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Drop the lock (idempotent). The file is removed while still locked, so a waiting writer that
        opened it meanwhile sees a removed file and retries on a fresh one instead of sharing it."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                os.unlink(self.path)
        os.close(fd)

    def __enter__(self) -> OutputLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a lock object dropped without release() still frees its descriptor
        with contextlib.suppress(Exception):
            self.release()


def _holder(path: Path) -> str:
    """'pid N, started T' from the lock file (what its holder wrote), or a placeholder while it writes."""
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "pid unknown, just started"
    started = info.get("started")
    when = (
        time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started))
        if isinstance(started, int | float)
        else "?"
    )
    what = f", {info['command']}" if info.get("command") else ""
    return f"pid {info['pid']}, started {when}{what}"


def hold_output_lock(folder: str | os.PathLike, command: str = "", flag: str = "--out") -> OutputLock:
    """Take the lock of output folder `folder` for this process, or raise `FolderBusyError`:
    "<folder> is being written by another process (pid N, started T); wait for it or choose another <flag>".
    command: what holds it (shown to the next writer); flag: the option that chooses the folder."""
    folder = Path(folder)
    path = lock_path(folder)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(_RETRIES):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderBusyError(
                f"{folder} is being written by another process ({_holder(path)}); wait for it or choose "
                f"another {flag}"
            ) from None
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                logger.warning("%s: file locks are not supported here (%s); writing it unlocked", folder, e)
                return OutputLock(folder, path, None)
            raise
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the previous holder removed the file between our open and flock: take a fresh one
            os.close(fd)
            continue
        record = {"pid": os.getpid(), "started": time.time(), "command": command, "folder": str(folder)}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        return OutputLock(folder, path, fd)
    raise FolderBusyError(f"{folder}: its lock {path} keeps changing hands; retry, or choose another {flag}")


@contextlib.contextmanager
def output_lock(folder: str | os.PathLike, command: str = "", flag: str = "--out") -> Iterator[OutputLock]:
    """`hold_output_lock` for the duration of a `with` block (released on any exit, also on an error)."""
    lock = hold_output_lock(folder, command, flag)
    try:
        yield lock
    finally:
        lock.release()
