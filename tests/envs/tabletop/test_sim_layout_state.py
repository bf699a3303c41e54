"""Layout spread (fixed -> randomized placement) and the continuous rot6d state of the simulator."""

from __future__ import annotations

import numpy as np
import pytest

import ervla.envs.tabletop as sim
from ervla.envs.tabletop.layout import OBJECT_REGION, sample_episode
from ervla.envs.tabletop.tasks import TASKS
from ervla.geometry import matrix_to_rotation


def _poses(task: str, seed: int, spread: float):
    setup = sample_episode(TASKS[task], seed, spread=spread)
    return [(o.xy, o.yaw) for o in setup.layout.objects]


def test_spread_zero_is_one_fixed_layout():
    a = [_poses("clearing/basic/red_can", s, 0.0) for s in range(6)]
    assert all(p == a[0] for p in a)  # every seed: the same position and yaw
    (xy, yaw) = a[0][0]
    centre = tuple((lo + hi) / 2 for lo, hi in OBJECT_REGION)
    assert np.allclose(xy, centre) and yaw == 0.0
    # several objects cannot share a spot: still one fixed, collision-free layout per task
    task = next(t for t in TASKS if t.startswith("clearing/long_horizon/"))
    first, second = _poses(task, 0, 0.0), _poses(task, 1, 0.0)
    assert len(first) > 1 and len({p[0] for p in first}) == len(first)  # distinct spots
    if len(first) == len(second):  # same object count -> the same spots
        assert [p[0] for p in first] == [p[0] for p in second]


def test_spread_scales_the_randomization():
    def extent(spread):
        xy = np.array([_poses("clearing/basic/red_can", s, spread)[0][0] for s in range(40)])
        yaw = np.array([_poses("clearing/basic/red_can", s, spread)[0][1] for s in range(40)])
        return np.ptp(xy, axis=0), np.abs(yaw).max()

    (e_half, y_half), (e_full, y_full) = extent(0.5), extent(1.0)
    width = np.array([hi - lo for lo, hi in OBJECT_REGION])
    assert np.all(e_half <= 0.5 * width + 1e-9) and y_half <= np.pi / 2 + 1e-9
    assert np.all(e_full > 0.6 * width) and y_full > np.pi / 2  # the full range is really used
    with pytest.raises(ValueError, match="layout spread"):
        sample_episode(TASKS["clearing/basic/red_can"], 0, spread=1.5)


# (seed, xy, yaw) of clearing/basic/red_can printed by `sample_episode` at commit 5d38e58, before the
# spread option existed; regenerate with `git show 5d38e58:src/ervla/sim/layout.py` if the suite changes
GOLDEN = (
    (3, (0.4070351155590929, -0.1213433846247986), -2.2424037465720352),
    (7, (0.37505795258426006, -0.03762772038514772), 1.2312741054228766),
)


def test_full_spread_keeps_the_suite_layouts():
    """spread=1 (the default) draws exactly the layouts the suite drew before the option existed."""
    for seed, xy, yaw in GOLDEN:
        obj = sample_episode(TASKS["clearing/basic/red_can"], seed).layout.objects[0]
        assert (obj.xy, obj.yaw) == (xy, yaw)


def test_state_is_continuous_rot6d():
    """A top-down gripper sits at |axis-angle| = pi, where one axis-angle dim flips sign between +pi and
    -pi; the rot6d state does not jump while the gripper turns."""
    from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert

    env = sim.make("clearing/basic/red_can", render_images=False)
    obs, _ = env.reset(seed=2)
    assert obs["state"].shape == (10,) and env.observation_space["state"].shape == (10,)
    expert = ScriptedExpert(env.world, env.setup.task, env.setup.seed, ExpertConfig())
    states, rotvecs = [obs["state"]], [matrix_to_rotation(obs["ee_rot"], "axis_angle")]
    for _ in range(60):
        obs, *_ = env.step(expert.act())
        states.append(obs["state"])
        rotvecs.append(matrix_to_rotation(obs["ee_rot"], "axis_angle"))
    s, r = np.array(states), np.array(rotvecs)
    np.testing.assert_allclose(s[-1, 3:9], matrix_to_rotation(obs["ee_rot"], "rot6d"), atol=1e-6)
    assert np.abs(np.diff(s[:, 3:9], axis=0)).max() < 0.2  # continuous
    # ... while the axis-angle of the same poses sits at the pi boundary (where it flips)
    assert np.allclose(np.linalg.norm(r, axis=1), np.pi, atol=0.3)
    env.close()


def test_expert_seed_fixes_the_demonstration_style():
    """expert_seed: every episode of a fixed layout replays one motion style; without it styles differ."""
    from ervla.envs.tabletop.record import rollout_expert

    env = sim.make("clearing/basic/red_can", render_images=False, layout_spread=0.0)

    def ee_path(seed, expert_seed):
        rollout_expert(env, seed, record=False, expert_seed=expert_seed)
        return env.world.ee_pose()[0].copy(), env.steps

    same = [ee_path(s, expert_seed=3) for s in (10, 11)]
    own = [ee_path(s, expert_seed=None) for s in (10, 11)]
    assert same[0][1] == same[1][1] and np.allclose(same[0][0], same[1][0])
    assert own[0][1] != own[1][1] or not np.allclose(own[0][0], own[1][0])
    env.close()


def test_action_noise_perturbs_execution_but_records_the_expert(monkeypatch):
    """DART: executed TCP motion = expert action + correlated noise (std ~ action_noise); the expert's own
    action is what a demonstration stores, and it still succeeds; one style, two seeds -> two paths."""
    from ervla.envs.tabletop import record as rec_mod
    from ervla.envs.tabletop.expert import ScriptedExpert

    env = sim.make("clearing/basic/red_can", render_images=False, layout_spread=0.0)
    labels, executed = [], []
    act, step = ScriptedExpert.act, env.step
    monkeypatch.setattr(ScriptedExpert, "act", lambda self: labels.append(act(self)) or labels[-1])
    monkeypatch.setattr(env, "step", lambda a: executed.append(np.array(a)) or step(a))

    def run(seed, noise):
        labels.clear(), executed.clear()
        _, info = rec_mod.rollout_expert(env, seed, record=False, expert_seed=3, action_noise=noise)
        n = len(executed)
        return np.stack(labels[:n]), np.stack(executed), info

    lab, exe, info = run(10, 0.004)
    assert info["success"]
    diff = exe[:, :3] - lab[:, :3]
    assert 0.002 < diff.std() < 0.006  # the AR(1) offset's stationary std, 4 mm
    assert np.corrcoef(diff[1:, 0], diff[:-1, 0])[0, 1] > 0.5  # temporally correlated (rho 0.8)
    assert np.array_equal(exe[:, 3:], lab[:, 3:])  # rotation and gripper untouched
    lab0, exe0, _ = run(10, 0.0)
    assert np.array_equal(exe0, lab0)  # off: what is executed is what is recorded
    other, _, _ = run(11, 0.004)
    n = min(len(lab), len(other))
    assert not np.allclose(lab[:n, :3], other[:n, :3])  # one style, two seeds: different corrections
    with pytest.raises(ValueError, match="action_noise"):
        rec_mod.rollout_expert(env, 0, record=False, action_noise=-1.0)
    env.close()
