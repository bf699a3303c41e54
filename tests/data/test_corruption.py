"""Corruption is found before training: each case a named error or a counted skip, and a non-zero exit.

Bit flips anywhere in a video, a single absurd action value, a truncated metadata file, and conversions
that fail half-way into a folder that already holds a corpus.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ervla.cli import main
from ervla.data.convert import ConversionReport, convert, remove_stale_temporaries
from ervla.data.corpus import Corpus, convert_dataset
from ervla.data.lerobot import write_lerobot_dataset
from ervla.data.outliers import OutlierError, find_outliers
from ervla.data.synthetic import make_episode

DATA = "data/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("corrupt") / "ds"
    eps = [make_episode(s, length=20, image_size=(32, 48), episode_id=str(s)) for s in range(3)]
    return write_lerobot_dataset(eps, root, progress=False)


@pytest.fixture
def ds(pristine, tmp_path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "ds"))


def flip_bytes(path: Path, lo: float = 0.45, hi: float = 0.55, n: int = 30) -> None:
    """Flip n bytes in [lo, hi) of the file (the default range lands in episode 1's packets only)."""
    b = bytearray(path.read_bytes())
    for i in np.random.default_rng(0).integers(int(len(b) * lo), int(len(b) * hi), n):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def set_action(root: Path, episode: int, row: int, col: int, value: float) -> None:
    t = pq.read_table(root / DATA)
    acts = t["action"].to_pylist()
    keys = zip(t["episode_index"].to_pylist(), t["frame_index"].to_pylist(), strict=True)
    idx = next(i for i, k in enumerate(keys) if k == (episode, row))
    acts[idx][col] = value
    i = t.schema.get_field_index("action")
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(acts, t.schema.field(i).type)), root / DATA)


def inspect_json(root: Path, capsys, *extra: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["inspect", str(root), "--json", *extra])
    return code, json.loads(capsys.readouterr().out)


def test_check_frames_all_finds_bit_flips(ds, capsys):
    video = ds / "videos/observation.images.side/chunk-000/file-000.mp4"
    flip_bytes(video)
    code, rep = inspect_json(ds, capsys, "--check-frames", "all")
    assert code == 1 and rep["exit_code"] == 1 and rep["invalid_episodes"] == 1
    assert [bool(e["problems"]) for e in rep["episodes"]] == [False, True, False]
    (problem,) = rep["episodes"][1]["problems"]
    assert "frames.side" in problem and str(video) in problem and "episode '1'" in problem


def test_one_absurd_action_is_an_outlier_with_row_and_column(ds, capsys):
    set_action(ds, episode=1, row=5, col=2, value=1e6)
    code, rep = inspect_json(ds, capsys, "--check-frames", "none")
    assert code == 1
    assert [(o["episode"], o["row"], o["column"], o["feature"]) for o in rep["outliers"]] == [
        ("1", 5, 2, "action")
    ]
    assert rep["outliers"][0]["value"] == 1e6
    problems = rep["episodes"][1]["problems"]
    assert len(problems) == 1 and "row 5" in problems[0] and "column 2" in problems[0]
    code, rep = inspect_json(ds, capsys, "--check-frames", "none", "--accept-outliers")
    assert code == 0 and rep["outliers_total"] == 1 and rep["outliers_accepted"]


def test_clean_data_has_no_outliers(ds, capsys):
    code, rep = inspect_json(ds, capsys)
    assert code == 0 and rep["outliers"] == [] and rep["exit_code"] == 0


def test_outliers_ignore_binary_and_constant_columns():
    rng = np.random.default_rng(0)
    grip = np.where(rng.random((200, 1)) < 0.3, -1.0, 1.0)  # a gripper command, closed 30% of the time
    const = np.zeros((200, 1))
    smooth = rng.normal(0, 0.01, (200, 1))
    found, total = find_outliers([("0", np.hstack([grip, const, smooth]))], "action")
    assert total == 0, found
    v = np.hstack([grip, const, smooth])
    v[7, 2] = 3.0  # 300 standard deviations
    found, total = find_outliers([("0", v)], "action")
    assert total == 1 and (found[0].row, found[0].column) == (7, 2)


def test_conversion_refuses_outliers_unless_accepted(ds, tmp_path):
    set_action(ds, episode=2, row=3, col=0, value=-5e5)
    out = tmp_path / "corpus"
    with pytest.raises(OutlierError, match=r"episode '2' at row 3") as e:
        convert_dataset(ds, str(out), "x")
    assert e.value.total == 1 and not out.exists()  # nothing half-written is left behind
    assert not list(tmp_path.glob(".corpus.*"))
    rep = convert(ds, str(out), "x", accept_outliers=True)
    assert rep.outliers_accepted and rep.outliers_total == 1 and rep.complete
    saved = json.loads((out / "conversion.json").read_text())
    assert saved["outliers"][0]["row"] == 3 and saved["converted"] == 3


def test_metadata_errors_name_the_file_and_json_is_always_json(ds, capsys, caplog):
    meta = next((ds / "meta/episodes").glob("*/*.parquet"))
    meta.write_bytes(meta.read_bytes()[: len(meta.read_bytes()) // 2])
    code, rep = inspect_json(ds, capsys)
    assert code == 2 and rep["exit_code"] == 2 and str(meta) in rep["error"] and "truncated" in rep["error"]
    capsys.readouterr()
    assert main(["inspect", str(ds)]) == 2
    assert str(meta) in caplog.text
    with pytest.raises(ValueError, match=str(meta)):
        convert_dataset(ds, str(ds.parent / "c"), "x")


def test_conversion_skips_and_counts_undecodable_episodes(ds, tmp_path):
    flip_bytes(ds / "videos/observation.images.side/chunk-000/file-000.mp4")
    rep = convert(ds, str(tmp_path / "c"), "x")
    assert isinstance(rep, ConversionReport) and not rep.complete
    assert rep.converted == 2 and list(rep.skipped) == ["1"] and "camera 'side'" in rep.skipped["1"]
    assert Corpus(tmp_path / "c").num_episodes == 2
    assert json.loads((tmp_path / "c/conversion.json").read_text())["complete"] is False
    with pytest.raises(ValueError, match=r"episode #\d+: .*skip_invalid"):
        convert(ds, str(tmp_path / "d"), "x", skip_invalid=False)


def test_nothing_convertible_is_an_error_with_the_reasons(ds, tmp_path):
    for v in ds.glob("videos/*/chunk-000/file-000.mp4"):
        v.write_bytes(b"not a video")
    with pytest.raises(ValueError, match=r"none of the 3 episode\(s\).*first reasons: #0"):
        convert(ds, str(tmp_path / "c"), "x")
    assert not (tmp_path / "c").exists()


def test_reconversion_never_mixes_old_and_new_rows(ds, pristine, tmp_path):
    out = tmp_path / "corpus"
    convert_dataset(pristine, str(out), "x")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # A re-conversion that fails late (an outlier found after the shards are written) keeps the old folder.
    set_action(ds, episode=0, row=0, col=1, value=1e6)
    with pytest.raises(OutlierError):
        convert_dataset(ds, str(out), "x")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # A successful one replaces it whole: two episodes now, and no file of the old folder survives.
    two = tmp_path / "two"
    write_lerobot_dataset(
        [make_episode(9, length=12, image_size=(32, 48), episode_id="n")], two, progress=False
    )
    convert_dataset(two, str(out), "y")
    c = Corpus(out)
    assert c.num_episodes == 1 and c.name == "y" and len(c) == 12
    assert not list(tmp_path.glob(".corpus.*"))


def test_stale_temporary_folders_of_dead_processes_are_removed(pristine, tmp_path):
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    pid = int(dead.stdout)
    stale = tmp_path / f".corpus.convert-{pid}-abc.tmp"
    (stale / "sub").mkdir(parents=True)
    mine = tmp_path / f".corpus.convert-{os.getpid()}-abc.tmp"  # a live process's: kept
    mine.mkdir()
    other = tmp_path / f".other.convert-{pid}-abc.tmp"  # another target's: kept
    other.mkdir()
    convert_dataset(pristine, str(tmp_path / "corpus"), "x")
    assert not stale.exists() and mine.exists() and other.exists()
    assert remove_stale_temporaries(tmp_path / "other") == [other]
