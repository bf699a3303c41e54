"""Calibration mistakes are named at the boundary, never turned into silent wrong labels."""

from __future__ import annotations

import json
import logging
from dataclasses import replace

import numpy as np
import pytest

from ervla.annotate.config import AnnotateConfig
from ervla.annotate.pipeline import annotate_episode
from ervla.annotate.runner import annotate_dataset
from ervla.data.episode import find_problems, intrinsics_problems
from ervla.data.lerobot import write_lerobot_dataset
from ervla.data.synthetic import make_episode
from ervla.geometry import opengl_to_opencv


def _with_cams(ep, **changes):
    cams = {k: replace(c, **changes) if not c.is_wrist else c for k, c in ep.cameras.items()}
    return replace(ep, cameras=cams)


def test_intrinsics_for_an_image_twice_the_size_are_a_named_problem():
    ep = make_episode(seed=0, length=20, image_size=(48, 64))
    K2 = np.asarray(ep.cameras["front"].K) * np.array([[2, 1, 2], [1, 2, 2], [1, 1, 1]])
    bad = replace(ep, cameras={**ep.cameras, "front": replace(ep.cameras["front"], K=K2)})
    probs = [p for p in find_problems(bad) if p.field == "cameras.front.K"]
    assert len(probs) == 1 and "made for a 128x96 image" in str(probs[0]) and "x2" in str(probs[0])
    assert not find_problems(ep)  # the right K passes
    # a focal length of 0.5 px over 64 px is a ~180 degree view: also named
    tiny_f = np.array([[0.5, 0, 32], [0, 0.5, 24], [0, 0, 1]])
    assert any("field of view" in f for f, _ in intrinsics_problems(tiny_f, 64, 48))


def test_an_opengl_pose_declared_as_opencv_is_detected_by_where_the_gripper_projects():
    ep = make_episode(seed=0, length=20, image_size=(48, 64))
    gl = {k: replace(c, T_world_cam=opengl_to_opencv(np.asarray(c.T_world_cam))) if not c.is_wrist else c
          for k, c in ep.cameras.items()}  # fmt: skip
    bad = replace(ep, cameras=gl)
    probs = {p.field: str(p) for p in find_problems(bad)}
    assert "cameras.front.T_world_cam" in probs and "cameras.side.T_world_cam" in probs
    assert "behind the camera on 100% of the steps" in probs["cameras.front.T_world_cam"]
    assert "extrinsics_convention: opengl" in probs["cameras.front.T_world_cam"]


def test_no_calibration_warns_loudly_reports_the_view_and_can_be_required(tmp_path, caplog):
    eps = [_with_cams(make_episode(seed=i, length=20, image_size=(32, 48), episode_id=str(i)), K=None,
                      T_world_cam=None) for i in range(2)]  # fmt: skip
    root = write_lerobot_dataset(eps, tmp_path / "ds", progress=False)
    with caplog.at_level(logging.WARNING):
        s = annotate_dataset(root, out=tmp_path / "a", workers=1, progress=False)
    assert "have no calibration" in caplog.text and "got NO gripper labels" in caplog.text
    assert set(s.views_without_gripper_labels) == {"front", "side"}
    assert "no calibration" in s.views_without_gripper_labels["front"]
    report = json.loads((tmp_path / "a/report.json").read_text())
    assert set(report["views_without_gripper_labels"]) == {"front", "side"}
    doc = json.loads((tmp_path / "a/episodes/episode_000000.json").read_text())
    assert all("gripper_pose" not in r["ecot"]["Acting"] for r in doc["frames"])
    with pytest.raises(ValueError, match=r"static camera\(s\) \['front', 'side'\].*--require-calibration"):
        annotate_dataset(root, out=tmp_path / "b", workers=1, progress=False, require_calibration=True)
    from ervla.cli import main

    argv = ["annotate", str(root), "--out", str(tmp_path / "c"), "--workers", "1", "--require-calibration"]
    assert main([*argv, "--no-progress"]) == 2


def test_calibrated_views_report_their_label_counts():
    ep = make_episode(seed=1, length=20, image_size=(48, 64))
    res = annotate_episode(ep, 0, AnnotateConfig())
    assert set(res.gripper_labels) == {"front", "side"} and min(res.gripper_labels.values()) > 0
    assert res.gripper_missing == {}
