"""Shared, module-scoped rollouts for the simulator tests (each costs seconds; reuse them)."""

from __future__ import annotations

import pytest

import ervla.envs.tabletop as sim
from ervla.envs.tabletop.record import RecordConfig

# Non-square images exercise the intrinsics convention (MuJoCo's fovy is vertical).
IMAGE_SIZE = (96, 128)


@pytest.fixture(scope="session")
def drawer_episode():
    """A recorded expert demonstration with masks: open a drawer, pick, place (about 200 steps)."""
    env = sim.make("drawer/basic/blue_car", image_size=IMAGE_SIZE)
    ep, info = sim.rollout_expert(env, 0, config=RecordConfig(masks=True))
    env.close()
    return ep, info
