"""Annotations tied to the episodes they were made from (issue 28 item 2): a resumed `ervla annotate` over a
changed dataset re-annotates exactly the changed episodes, `ervla corpus build` refuses annotations made
from other content (an edited dataset, an annotation folder copied onto another dataset), and annotations
of an older ervla (no fingerprints) are joined with a warning."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ervla.annotate.runner import annotate_dataset
from ervla.annotate.schema import annotation_fingerprints, load_episode
from ervla.cli import main
from ervla.data.fingerprint import episode_fingerprint
from ervla.data.lerobot import LeRobotSource, write_lerobot_dataset
from ervla.data.synthetic import make_episode

DATA = "data/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def annotated(synthetic_dataset, tmp_path_factory) -> Path:
    """The synthetic dataset with its default annotation folder (<dataset>/annotations/ecot)."""
    root = tmp_path_factory.mktemp("prov") / "ds"
    shutil.copytree(synthetic_dataset, root)
    annotate_dataset(root, workers=1, progress=False)
    return root


def fresh(annotated: Path, tmp_path: Path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(annotated, root, symlinks=True)
    return root


def edit_actions(root: Path, episode_index: int, keep_mtime: bool = True) -> None:
    """Change one episode's actions in the shared v3 data file, keeping the file's mtime (rsync -a, cp -p)."""
    path = root / DATA
    st = os.stat(path)
    t = pq.read_table(path)
    col = t["action"]
    rows = np.asarray(col.to_pylist(), np.float32)
    rows[np.asarray(t["episode_index"].to_pylist()) == episode_index] += 0.01
    arr = pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1), pa.float32()), rows.shape[1])
    if not pa.types.is_fixed_size_list(col.type):
        arr = pa.array(rows.tolist(), col.type)
    pq.write_table(t.set_column(t.column_names.index("action"), "action", arr), path)
    if keep_mtime:
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_finished_episodes_record_the_fingerprint_of_their_source(annotated):
    src = LeRobotSource(annotated)
    out = annotated / "annotations" / "ecot"
    manifest = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    for p in range(len(src)):
        fp = episode_fingerprint(src.episode(p))
        assert load_episode(out, p)["source_fingerprint"] == fp
        assert [e["source_fingerprint"] for e in manifest if e["episode_index"] == p] == [fp]
    assert annotation_fingerprints(out) == {
        src.episode(p).episode_id: episode_fingerprint(src.episode(p)) for p in range(len(src))
    }


def test_resume_over_a_changed_dataset_reannotates_exactly_the_changed_episodes(annotated, tmp_path):
    root = fresh(annotated, tmp_path)
    out = root / "annotations" / "ecot"
    before = {p: (out / f"episodes/episode_{p:06d}.json").read_bytes() for p in range(4)}
    edit_actions(root, 2)
    s = annotate_dataset(root, workers=1, progress=False)
    assert (s.annotated, s.resumed) == (1, 3)  # the old code resumed all 4 and kept episode 2's old CoT
    after = {p: (out / f"episodes/episode_{p:06d}.json").read_bytes() for p in range(4)}
    assert [p for p in range(4) if after[p] != before[p]] == [2]
    assert load_episode(out, 2)["source_fingerprint"] == episode_fingerprint(LeRobotSource(root).episode(2))
    # and the corpus then builds: the rewritten frames.parquet holds the new fingerprint
    assert main(["corpus", "build", str(root), "--out", str(tmp_path / "c")]) == 0
    source = json.loads((tmp_path / "c" / "corpus.json").read_text())["source"]
    # what train --resume checks, and who wrote the plans (flagged at train start)
    assert sorted(source) == ["annotations_fingerprint", "dataset_fingerprint", "plan_sources"]


def test_corpus_build_refuses_annotations_of_a_changed_dataset(annotated, tmp_path, capsys):
    root = fresh(annotated, tmp_path)
    edit_actions(root, 1)
    edit_actions(root, 3)
    assert main(["corpus", "build", str(root), "--out", str(tmp_path / "c")]) != 0
    err = capsys.readouterr().err
    assert "2 of 4 episode(s)" in err and "episode_id 1, 3" in err and "ervla annotate" in err
    assert "Traceback" not in err and not (tmp_path / "c").exists()


def test_an_annotation_folder_copied_onto_another_dataset_is_refused(annotated, tmp_path, capsys):
    """Same episode ids (0..3), same lengths, other demonstrations: the join by (id, frame) would attach
    every CoT to the wrong frames."""
    other = tmp_path / "other"
    eps = [make_episode(seed=10 + i, length=30, image_size=(48, 64), episode_id=str(i)) for i in range(4)]
    write_lerobot_dataset(eps, other, progress=False)
    shutil.copytree(annotated / "annotations", other / "annotations")
    assert main(["corpus", "build", str(other), "--out", str(tmp_path / "c")]) != 0
    assert "4 of 4 episode(s)" in capsys.readouterr().err


def test_a_video_edit_keeping_size_and_mtime_changes_the_fingerprint(annotated, tmp_path):
    root = fresh(annotated, tmp_path)
    video = next((root / "videos").rglob("*.mp4"))
    fp = episode_fingerprint(LeRobotSource(root).episode(0))
    st = os.stat(video)
    import av

    with av.open(str(video)) as c:  # where episode 0's first packet lies in the file
        pos = next(p.pos for p in c.demux(c.streams.video[0]) if p.size > 20)
    data = bytearray(video.read_bytes())
    data[pos + 10] ^= 0xFF  # one byte of its compressed data
    video.write_bytes(bytes(data))
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert os.stat(video).st_size == st.st_size
    assert episode_fingerprint(LeRobotSource(root).episode(0)) != fp


def test_annotations_without_fingerprints_warn_and_proceed(annotated, tmp_path, caplog):
    """What an older ervla wrote: no source_fingerprint anywhere. Resume keeps them, corpus build joins them,
    both say that the join cannot be checked."""
    root = fresh(annotated, tmp_path)
    out = root / "annotations" / "ecot"
    idx = pq.read_table(out / "frames.parquet").drop_columns(["source_fingerprint"])
    pq.write_table(idx, out / "frames.parquet")
    lines = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    for e in lines:
        e.pop("source_fingerprint")
    (out / "manifest.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    edit_actions(root, 0)
    with caplog.at_level(logging.WARNING):
        s = annotate_dataset(root, workers=1, progress=False, write_frames_index=False)
        assert (s.annotated, s.resumed) == (0, 4)
        assert "record no source fingerprint" in caplog.text
        assert main(["corpus", "build", str(root), "--out", str(tmp_path / "c")]) == 0
        assert "carry no source fingerprint" in caplog.text
