"""One writer per output folder (`ervla.locks`): a second writer fails naming the first while it holds the
lock, in another process or this one; the lock goes with its holder (released, exited or killed)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys

import pytest

from ervla.locks import FolderBusyError, hold_output_lock, lock_path, output_lock

HOLDER = """
import sys
from ervla.locks import hold_output_lock
lock = hold_output_lock(sys.argv[1], "ervla train", flag="--output-dir")
print("locked", flush=True)
sys.stdin.readline()  # hold until the test says so (or kills us)
"""


@pytest.fixture
def holder(tmp_path):
    """Start a process holding the lock of tmp_path/run; yields (process, folder)."""
    folder = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "locked"
    yield proc, folder
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def test_a_second_writer_fails_naming_the_first_until_it_finishes(holder):
    proc, folder = holder
    with pytest.raises(FolderBusyError) as e:
        hold_output_lock(folder, "ervla train", flag="--output-dir")
    msg = str(e.value)
    assert msg.startswith(f"{folder} is being written by another process (pid {proc.pid}, started ")
    assert msg.endswith("ervla train); wait for it or choose another --output-dir")
    with pytest.raises(FolderBusyError):  # a third writer too
        hold_output_lock(folder)
    proc.stdin.close()  # the first writer finishes
    assert proc.wait() == 0
    with output_lock(folder) as lock:
        assert lock.held


def test_a_killed_writer_leaves_no_stale_lock(holder):
    proc, folder = holder
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert lock_path(folder).exists()  # the file stays behind, but only a held flock counts
    with output_lock(folder) as lock:
        assert lock.held


def test_two_locks_in_one_process_conflict_and_release_frees_it(tmp_path):
    folder = tmp_path / "out"
    first = hold_output_lock(folder, "ervla eval")
    with pytest.raises(FolderBusyError, match=rf"pid {os.getpid()}, .*ervla eval\); wait for it"):
        hold_output_lock(folder / ".." / "out")  # another spelling of the same folder
    first.release()
    assert not lock_path(folder).exists()
    with output_lock(folder), pytest.raises(FolderBusyError):
        hold_output_lock(folder)
    hold_output_lock(folder).release()  # released by the with block, also on an error:
    with pytest.raises(RuntimeError), output_lock(folder):
        raise RuntimeError("boom")
    hold_output_lock(folder).release()


def test_the_lock_survives_the_folder_being_replaced(tmp_path):
    """--overwrite removes the folder whole: the lock beside it still keeps a second writer out."""
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "old.txt").write_text("x")
    with output_lock(folder):
        shutil.rmtree(folder)
        with pytest.raises(FolderBusyError):
            hold_output_lock(folder)
