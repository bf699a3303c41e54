"""Shared fixtures of the annotator tests: synthetic episodes and datasets, and simulator rollouts."""

from __future__ import annotations

import pytest

from ervla.data.lerobot import write_lerobot_dataset
from ervla.data.synthetic import make_episode

SIM_IMAGE_SIZE = (96, 128)  # non-square, as in the simulator's own calibration tests


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    """A LeRobot v3 folder of 4 short synthetic pick-and-place episodes (calibrated, with GT boxes)."""
    root = tmp_path_factory.mktemp("annotate") / "ds"
    eps = [make_episode(seed=i, length=30, image_size=(48, 64), episode_id=str(i)) for i in range(4)]
    return write_lerobot_dataset(eps, root, progress=False)


@pytest.fixture(scope="session")
def sim_episodes():
    """Two scripted-expert demonstrations with segmentation masks: a drawer task and a basket task."""
    # first: it selects the headless GL backend before mujoco loads
    sim = pytest.importorskip("ervla.envs.tabletop")
    from ervla.envs.tabletop.record import RecordConfig

    out = []
    for task, seed in (("drawer/basic", 0), ("clearing/basic", 1)):
        env = sim.make(task, image_size=SIM_IMAGE_SIZE, terminate_on_success=False)
        ep, info = sim.rollout_expert(env, seed, config=RecordConfig(masks=True))
        env.close()
        assert info["success"], (task, seed)
        out.append(ep)
    return out
