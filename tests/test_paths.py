"""`ervla.paths.remove_leftovers`: replacing an output folder in place never deletes outside it."""

from __future__ import annotations

import os

from ervla.paths import files_of, remove_leftovers


def test_only_the_old_runs_files_go_and_nothing_outside(tmp_path):
    out = tmp_path / "out"
    (out / "videos" / "t").mkdir(parents=True)
    (out / "videos" / "t" / "seed0.mp4").write_bytes(b"old video")
    (out / "report.json").write_text("old")
    (out / "sub").mkdir()
    (out / "sub" / "b.txt").write_text("old")
    before = files_of(out)
    (out / "report.json").write_text("new report")  # rewritten by the new run: kept
    (out / "fresh.png").write_bytes(b"new")  # created by the new run: kept
    # the old subfolder moved outside and replaced by a link to it: same files, same inodes, now outside
    os.rename(out / "sub", tmp_path / "moved")
    os.symlink(tmp_path / "moved", out / "sub")
    removed = remove_leftovers(out, before)
    assert sorted(removed) == ["videos/t/seed0.mp4"]
    assert not (out / "videos").exists()  # emptied by the removal
    assert (out / "report.json").read_text() == "new report" and (out / "fresh.png").exists()
    assert (tmp_path / "moved" / "b.txt").read_text() == "old"  # never followed out
