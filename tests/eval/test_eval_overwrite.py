"""`ervla eval --overwrite` replaces the whole output folder (issue 28 item 2): the new run is written
first, then what the old run left is removed; nothing outside the folder is touched."""

from __future__ import annotations

import os

from ervla.cli import main

CAN = "clearing/basic/empty_can"
QUICK = [
    "--episodes",
    "1",
    "--max-steps",
    "4",
    "--image-size",
    "24",
    "24",
    "--no-progress",
    "--references",
    "",
]


def test_overwrite_leaves_only_the_new_run(tmp_path):
    out = tmp_path / "out"
    assert main(["eval", "--expert", "--tasks", CAN, *QUICK, "--save-videos", "--out", str(out)]) == 0
    old_videos = sorted(p.relative_to(out) for p in out.rglob("*.mp4"))
    assert old_videos
    outside = tmp_path / "keep"
    outside.mkdir()
    (outside / "precious.txt").write_text("not the eval's")
    os.symlink(outside, out / "link-out")  # a link the old folder holds: removed as a link, never followed
    (out / "notes.txt").write_text("left by the old run")
    report = (out / "report.json").read_bytes()
    assert (
        main(["eval", "--expert", "--tasks", CAN, *QUICK, "--seed", "7", "--out", str(out), "--overwrite"])
        == 0
    )
    assert not list(out.rglob("*.mp4"))  # the old code left the previous run's videos beside the new report
    assert not (out / "notes.txt").exists() and not (out / "link-out").exists()
    assert (out / "report.json").read_bytes() != report
    assert (outside / "precious.txt").read_text() == "not the eval's"
    assert not (out / "videos").exists()  # emptied folders of the old run go too
