"""`ervla train / annotate / corpus build / eval` each refuse an output folder another writer holds: one
`error:` line naming the folder and the holder, exit code 2, nothing written (issue 28: two trainers on one
folder interleaved metrics.jsonl and kept the second one's checkpoint)."""

from __future__ import annotations

import logging
import os
import re

import pytest

from ervla.cli import main
from ervla.locks import hold_output_lock, lock_path


def _errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (lambda ds, out: ["train", "--preset", "debug-cpu", "--output-dir", str(out)], "--output-dir"),
        (lambda ds, out: ["annotate", str(ds), "--out", str(out)], "--out"),
        (lambda ds, out: ["corpus", "build", str(ds), "--out", str(out), "--no-annotations"], "--out"),
        (lambda ds, out: ["eval", "--expert", "--tasks", "drawer/basic", "--out", str(out)], "--out"),
    ],
    ids=["train", "annotate", "corpus-build", "eval"],
)
def test_a_second_writer_of_an_output_folder_is_refused(tmp_path, caplog, argv, flag):
    ds, out = tmp_path / "dataset", tmp_path / "out"
    ds.mkdir()
    holder = hold_output_lock(out, "the first writer")  # another open file description: it conflicts
    try:
        assert main(argv(ds, out)) == 2
    finally:
        holder.release()
    (msg,) = _errors(caplog)
    want = (
        rf"{re.escape(str(out))} is being written by another process \(pid {os.getpid()}, started [^,]+, "
        rf"the first writer\); wait for it or choose another {flag}"
    )
    assert re.fullmatch(want, msg), msg
    assert not out.exists() and not lock_path(out).exists()
