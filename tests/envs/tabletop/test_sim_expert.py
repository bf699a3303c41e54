"""The scripted expert solves every tier (a few seeds here; 50 per tier in benchmarks/sim_experts.py), and
its demonstrations have the motion structure the annotation pipeline segments on."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

import ervla.envs.tabletop as sim


@pytest.mark.parametrize("family", sim.FAMILIES)
@pytest.mark.parametrize("tier", sim.TIERS)
def test_expert_succeeds_on_every_tier(family, tier):
    env = sim.make(f"{family}/{tier}", render_images=False)
    tasks = sim.tier_tasks(family, tier)
    for i, seed in enumerate((101, 202)):  # two seeds, two different instructions of the tier
        task = tasks[(seed + i) % len(tasks)]
        _, info = sim.rollout_expert(env, seed, task=task.task_id, record=False)
        assert info["success"], (task.task_id, seed, info["subtasks"])
        assert info["progress"] == 1.0
        assert info["steps"] < env.max_steps


def test_demonstrations_pause_at_grasp_and_release(drawer_episode):
    ep, _ = drawer_episode
    pos = ep.arms["main"].ee_pos.astype(np.float64)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) * ep.fps  # (T-1,) m/s
    cmd = ep.actions[:, 6]
    switches = np.flatnonzero(np.diff(cmd) != 0) + 1  # steps where the jaw command flips
    assert len(switches) >= 4  # handle: close/open; object: close/open
    moving = np.percentile(speed, 90)
    for t in switches:  # the gripper is (nearly) still while the jaws change
        assert speed[t : t + 2].max() < 0.25 * moving, (t, speed[t : t + 2], moving)
    g = ep.arms["main"].gripper
    assert g.min() < 0.05 and g.max() > 0.5  # measured closure shows real transitions
    closing = np.flatnonzero(np.diff(g) > 0.05)
    assert len(closing) >= 2  # closing takes several steps, like a real gripper


def test_subtask_segments_cover_the_episode(drawer_episode):
    ep, _ = drawer_episode
    segs = ep.metadata["segments"]
    assert segs[0][0] == 0 and segs[-1][1] == ep.length
    assert all(a[1] == b[0] for a, b in pairwise(segs))
    labels = [s[2] for s in segs]
    assert labels[0].startswith("open the") and "pick up the blue toy car" in labels
    assert any(lab.startswith("put the blue toy car into the") for lab in labels)


def test_expert_motion_differs_between_seeds():
    env = sim.make("clearing/basic/red_can", render_images=False, terminate_on_success=False)
    paths = []
    for seed in (1, 2):
        env.reset(seed=seed)
        ex = sim.ScriptedExpert(env.world, env.setup.task, seed)
        acts = []
        while not ex.done:
            a = ex.act()
            acts.append(a)
            env.step(a)
        paths.append(np.asarray(acts))
    assert len(paths[0]) != len(paths[1]) or not np.allclose(paths[0], paths[1])
