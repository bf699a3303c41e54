"""`ervla sim vqa`: object boxes of rendered scenes, checked against the camera geometry, as a VQA corpus."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from ervla.data.vqa import VqaCorpus
from ervla.envs.tabletop.vqa import SceneVqaArgs, build_scene_vqa, grid_box

BOX = re.compile(r"\[(\d+), (\d+), (\d+), (\d+)\]")


def _project(K: np.ndarray, T_wc: np.ndarray, p: np.ndarray) -> np.ndarray:
    """World point -> pixel (u, v) through an OpenCV camera-to-world pose."""
    pc = np.linalg.inv(T_wc) @ np.append(p, 1.0)
    uvw = K @ pc[:3]
    return uvw[:2] / uvw[2]


def test_grid_box_scales_x_by_width_and_clips():
    assert grid_box(np.array([32.0, 16.0, 64.0, 48.0]), 64, 128) == [250, 250, 500, 750]
    assert grid_box(np.array([-3.0, 0.0, 200.0, 64.0]), 64, 128) == [0, 0, 1000, 1000]


def test_scene_boxes_contain_the_projected_object_centre_and_layouts_vary(tmp_path):
    from ervla.envs.tabletop.env import EnvConfig, TabletopEnv

    args = SceneVqaArgs(tasks="clearing/basic/red_can", scenes=3, seed=200_000, out=tmp_path / "vqa")
    counts = build_scene_vqa(args)
    assert counts["scenes"] == 3 and counts["records"] + counts["empty"] == 3 and counts["records"] >= 2

    recs = json.loads((tmp_path / "vqa" / "vqa.json").read_text())
    env = TabletopEnv(args.tasks, config=EnvConfig(cameras=args.views))
    fronts = []
    for rec in recs:
        env.reset(seed=args.seed + int(rec["id"]))
        w = env.world
        (name,) = list(w.objects)
        kind = w.objects[name]
        centre = w.object_pos(name) + w.object_rot(name) @ [0.0, 0.0, kind.height / 2]
        cal = env.calibration()
        turns = rec["conversations"]
        for q, a in zip(turns[::2], turns[1::2], strict=True):
            view = re.search(r"in the (\w+) view", q["value"]).group(1)
            assert "red can" in q["value"]
            x1, y1, x2, y2 = (int(v) for v in BOX.fullmatch(a["value"]).groups())
            assert 0 <= x1 < x2 <= 1000 and 0 <= y1 < y2 <= 1000
            u, v = _project(*cal[view], centre) / 128 * 1000  # 128 x 128 frames
            if view == "front":  # the wrist view often sees the can cut by a finger: visible part only
                assert x1 - 10 <= u <= x2 + 10 and y1 - 10 <= v <= y2 + 10, ((u, v), (x1, y1, x2, y2))
                fronts.append((x1, y1))
    env.close()
    assert len(set(fronts)) == len(fronts) >= 2  # a new placement per scene

    # the folder is a VQA corpus the trainer mixes in: images of every view + one sample per question
    c = VqaCorpus(tmp_path / "vqa")
    assert len(c) == counts["samples"]
    s = c.vqa_sample(0)
    assert set(s["images"]) == {"front", "wrist"} and s["images"]["front"].shape == (128, 128, 3)
    assert s["question"].startswith("Where is the red can") and BOX.fullmatch(s["answer"])

    with pytest.raises(FileExistsError, match="overwrite"):
        build_scene_vqa(args)  # an existing corpus is never clobbered without --overwrite
