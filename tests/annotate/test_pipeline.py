"""Dataset runs: output layout, join keys, resume after an injected failure and after a SIGKILL, the
process pool, config changes refused, and episodes filtered by quality family 1."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import ervla.annotate.pipeline as pipeline
from ervla.annotate.config import AnnotateConfig, AxisWords, MovementConfig
from ervla.annotate.pipeline import Task, annotate_episode, run_task
from ervla.annotate.runner import annotate_dataset
from ervla.annotate.schema import load_annotations, validate_document
from ervla.data.episode import EpisodeError, Problem
from ervla.data.synthetic import make_episode


def _outputs(out: Path) -> dict[str, bytes]:
    """Everything a run leaves that must not depend on how it was run (no timings, no manifest)."""
    files = sorted((out / "episodes").glob("*.json"))
    return {p.name: p.read_bytes() for p in files} | {"config.json": (out / "config.json").read_bytes()}


@pytest.fixture(scope="module")
def reference(synthetic_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ecot"
    s = annotate_dataset(synthetic_dataset, out=out, workers=1, progress=False)
    return out, s


def test_layout_join_keys_and_report(reference, synthetic_dataset):
    out, s = reference
    assert s.complete and s.annotated == 4 and s.frames == 120 and s.planner_calls == 0
    for name in (
        "run.json",
        "config.json",
        "manifest.jsonl",
        "frames.parquet",
        "report.json",
        "frame.schema.json",
    ):
        assert (out / name).exists(), name
    ann = load_annotations(out)
    assert sorted(ann) == [(e, f) for e in range(4) for f in range(30)]  # joinable by (episode, frame)
    by_id = load_annotations(out, by="id")  # ervla.data.corpus looks up (episode_id, frame)
    assert by_id[("2", 5)] == ann[(2, 5)]
    shutil.copytree(out, out.parent / "noindex")
    (out.parent / "noindex" / "frames.parquet").unlink()
    assert load_annotations(out.parent / "noindex") == ann  # the episode files alone give the same join
    for p in (out / "episodes").glob("*.json"):
        validate_document(json.loads(p.read_text()))
    report = json.loads((out / "report.json").read_text())
    assert set(report["quality"]) == {"episodes", "gripper", "boxes", "fields"}
    assert report["episodes_annotated"] == 4 and report["planner_calls_per_episode"] == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["annotate"] == AnnotateConfig().to_dict() and cfg["axis_words"]["+y"] == "left"
    default = synthetic_dataset / "annotations" / "ecot"
    assert not default.exists()  # --out was given: nothing written into the dataset


def test_injected_failure_then_resume_equals_an_uninterrupted_run(
    reference, synthetic_dataset, tmp_path, monkeypatch
):
    out = tmp_path / "ecot"
    real = pipeline.annotate_episode
    seen = []

    def flaky(ep, idx, *a, **k):
        seen.append(idx)
        if len(seen) == 3:
            raise RuntimeError("injected crash")
        return real(ep, idx, *a, **k)

    monkeypatch.setattr(pipeline, "annotate_episode", flaky)
    s = annotate_dataset(synthetic_dataset, out=out, workers=1, progress=False)  # one failure: run goes on
    assert s.failed == {2: "RuntimeError: injected crash"} and not s.complete and not s.ok
    assert s.annotated == 3
    assert len((out / "manifest.jsonl").read_text().splitlines()) == 4
    assert not (out / "frames.parquet").exists()  # incomplete runs publish no index
    report = json.loads((out / "report.json").read_text())
    assert report["episodes_failed"] == {"2": "RuntimeError: injected crash"} and report["ok"] is False
    monkeypatch.setattr(pipeline, "annotate_episode", real)
    with open(out / "manifest.jsonl", "a") as f:  # a torn line, as a kill during the append leaves
        f.write('{"episode_index": 3, "sta')
    s = annotate_dataset(synthetic_dataset, out=out, workers=1, progress=False)
    assert s.resumed == 3 and s.annotated == 1 and s.complete and s.ok and not s.failed
    assert _outputs(out) == _outputs(reference[0])
    assert load_annotations(out) == load_annotations(reference[0])


def test_sigkill_midway_then_resume_equals_an_uninterrupted_run(reference, synthetic_dataset, tmp_path):
    out = tmp_path / "ecot"
    script = textwrap.dedent(
        """
        import sys, time
        from ervla.annotate import plan_vlm
        from ervla.annotate.runner import annotate_dataset
        slow = plan_vlm.RulePlanner.plan
        plan_vlm.RulePlanner.plan = lambda self, req: (time.sleep(0.5), slow(self, req))[1]
        annotate_dataset(sys.argv[1], out=sys.argv[2], workers=1, progress=False)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(synthetic_dataset), str(out)])
    manifest = out / "manifest.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if manifest.exists() and len(manifest.read_text().splitlines()) >= 2:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(manifest.read_text().splitlines())
    assert 2 <= done_before < 4, "the run must be killed midway"
    s = annotate_dataset(synthetic_dataset, out=out, workers=1, progress=False)
    assert s.complete and s.resumed == done_before and s.annotated == 4 - done_before
    assert _outputs(out) == _outputs(reference[0])
    entries = [json.loads(x) for x in manifest.read_text().splitlines()]
    assert sorted(e["episode_index"] for e in entries) == [0, 1, 2, 3]  # nothing duplicated
    assert list((out / "episodes").glob(".*")) == []  # no temporary files left behind


def test_process_pool_gives_the_same_output(reference, synthetic_dataset, tmp_path):
    out = tmp_path / "ecot"
    s = annotate_dataset(synthetic_dataset, out=out, workers=2, progress=False)
    assert s.annotated == 4
    assert _outputs(out) == _outputs(reference[0])


def test_another_config_in_the_same_folder_is_refused(reference, synthetic_dataset, tmp_path):
    out = tmp_path / "ecot"
    annotate_dataset(synthetic_dataset, out=out, workers=1, episodes=[0], progress=False)
    other = replace(AnnotateConfig(), movement=MovementConfig(horizon=5))
    with pytest.raises(FileExistsError, match="--overwrite"):
        annotate_dataset(synthetic_dataset, other, out=out, workers=1, progress=False)
    s = annotate_dataset(synthetic_dataset, other, out=out, workers=1, overwrite=True, progress=False)
    assert s.annotated == 4 and s.resumed == 0


def test_family_one_filters_broken_episodes():
    ep = make_episode(seed=0, length=20)
    broken = replace(ep, frames={**ep.frames, "front": ep.frames["front"][:15]})  # missing images
    res = annotate_episode(broken, 0, AnnotateConfig())
    assert res.status == "filtered" and res.counts == {"missing_images": 1} and res.document is None
    short = make_episode(seed=0, length=1)
    assert annotate_episode(short, 0, AnnotateConfig()).counts == {"too_short": 1}
    ok = annotate_episode(ep, 0, AnnotateConfig())
    assert ok.status == "done" and ok.counts["gripper_outside"] == 0


def test_unreadable_episodes_come_back_invalid(monkeypatch):
    class Broken:
        def episode(self, i):
            raise EpisodeError([Problem("3", "frames.front", "has 10 frames", "re-export")])

    monkeypatch.setattr(pipeline, "source_for", lambda *a: Broken())
    res = run_task(Task("x", None, 3, 3, AnnotateConfig(), AxisWords(), None))
    assert res.status == "invalid" and res.counts == {"invalid_episode": 1} and "re-export" in res.reasons[0]


def test_bimanual_layout_keys_action_fields_by_arm():
    ep = make_episode(seed=0, length=30)
    main = ep.arms["main"]
    shifted = replace(main, name="right", ee_pos=main.ee_pos + np.float32([0, -0.1, 0]))
    arms = {"left": replace(main, name="left"), "right": shifted}
    from ervla.data.episode import ee_action_spec

    bi = replace(
        ep,
        arms=arms,
        actions=np.concatenate([ep.actions, ep.actions], axis=1),
        action_spec=ee_action_spec(("left", "right")),
        cameras={k: replace(c, arm="left") if c.is_wrist else c for k, c in ep.cameras.items()},
    )
    doc = json.loads(annotate_episode(bi, 0, AnnotateConfig()).document)
    validate_document(doc)
    acting = doc["frames"][0]["ecot"]["Acting"]
    assert set(acting["movement_description"]) == {"left", "right"}
    assert set(acting["gripper_pose"]["front"]) == {"left", "right"}
    assert set(acting["waypoint_px"]["front"]) == {"left", "right"}
    assert acting["gripper_pose"]["front"]["left"] != acting["gripper_pose"]["front"]["right"]
    names = [p["subtask"] for p in doc["frames"][0]["ecot"]["Planning"]["plan"]]
    assert any(n.endswith("with the left arm") for n in names)
