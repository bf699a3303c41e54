"""Per-episode static calibration (DROID ships one extrinsic pose per episode): one pose column repeated on
every row reads as a static camera whose pose differs between episodes, never as a moving camera."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ervla.annotate.config import AnnotateConfig
from ervla.annotate.pipeline import annotate_episode
from ervla.data.lerobot import LeRobotEpisodeError, LeRobotSource, write_lerobot_dataset
from ervla.data.spec import EmbodimentSpec
from ervla.data.synthetic import make_episode

DATA = "data/chunk-000/file-000.parquet"
COL = "observation.extrinsics.front"


def with_pose_column(root, poses_by_row):
    t = pq.read_table(root / DATA)
    t = t.append_column(COL, pa.array([p.ravel().tolist() for p in poses_by_row], pa.list_(pa.float32(), 16)))
    pq.write_table(t, root / DATA)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][COL] = {"dtype": "float32", "shape": [16], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    d = json.loads((root / "meta/ervla.json").read_text())["spec"]
    front = d["cameras"]["front"]
    front.pop("T_world_cam")
    front |= {"T_world_cam_column": COL, "extrinsics_per": "episode"}
    return EmbodimentSpec.from_dict(d)


def test_per_episode_extrinsics_read_as_static_poses(tmp_path):
    eps = [make_episode(seed=i, length=15, image_size=(32, 48), episode_id=str(i)) for i in range(2)]
    root = write_lerobot_dataset(eps, tmp_path / "ds", progress=False)
    t = pq.read_table(root / DATA)
    true = {i: np.asarray(e.cameras["front"].T_world_cam, np.float32) for i, e in enumerate(eps)}
    shifted = {0: true[0], 1: true[1].copy()}
    shifted[1][0, 3] += 0.05  # episode 1's camera stood 5 cm further along x
    spec = with_pose_column(root, [shifted[e] for e in t["episode_index"].to_pylist()])
    src = LeRobotSource(root, spec=spec)
    for i in range(2):
        cam = src.episode(i).cameras["front"]
        assert cam.T_world_cam.shape == (4, 4) and not cam.per_step_extrinsics
        np.testing.assert_allclose(cam.T_world_cam, shifted[i], atol=1e-6)
    res = annotate_episode(src.episode(0), 0, AnnotateConfig())
    assert res.gripper_labels["front"] > 0  # a static view: it gets projection labels


def test_a_pose_that_varies_within_an_episode_is_named(tmp_path):
    eps = [make_episode(seed=0, length=15, image_size=(32, 48), episode_id="0")]
    root = write_lerobot_dataset(eps, tmp_path / "ds", progress=False)
    poses = [np.asarray(eps[0].cameras["front"].T_world_cam, np.float32).copy() for _ in range(15)]
    poses[7][2, 3] += 0.1
    spec = with_pose_column(root, poses)
    with pytest.raises(LeRobotEpisodeError, match=r"varies by 0.1 within the episode.*extrinsics_per: step"):
        LeRobotSource(root, spec=spec).episode(0)
