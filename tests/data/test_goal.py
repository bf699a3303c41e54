"""The grasp goal target (`ervla.data.goal`): the next close onset of the gripper command, the normalized
state change to it, masks after the last grasp, Euler wrap, and the sample and batch that carry it."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.data.goal import GoalConfig, close_onsets, goal_target, next_close

CFG = GoalConfig(gripper_dim=2, closed_above=0.0, state_dims=(0, 1))
SCALE = np.array([0.5, 2.0, 1.0])
normalize = lambda x: (np.asarray(x) - 1.0) / SCALE  # noqa: E731  an affine normalizer: the offset cancels


def episode() -> tuple[np.ndarray, np.ndarray]:
    """20 steps: the command closes at frames 5-9 (a pick) and 15-19 (a second pick), open elsewhere."""
    grip = -np.ones(20)
    grip[5:10] = 1.0
    grip[15:] = 1.0
    actions = np.zeros((20, 3))
    actions[:, 2] = grip
    states = np.stack([np.arange(20.0), 10.0 * np.arange(20.0), np.zeros(20)], axis=1)
    return actions, states


def test_close_onsets_are_where_the_command_turns_closed():
    actions, _ = episode()
    assert close_onsets(actions, CFG).tolist() == [5, 15]
    actions[0, 2] = 1.0  # closed from the first frame: that frame is an onset too
    assert close_onsets(actions, CFG).tolist() == [0, 5, 15]
    onsets = np.array([5, 15])
    assert [next_close(onsets, t) for t in (0, 5, 6, 15, 16)] == [5, 5, 15, 15, None]


def test_the_target_is_the_normalized_change_to_the_next_grasp():
    actions, states = episode()
    out = goal_target(actions, states, 2, normalize, CFG, width=6)
    # frame 2 -> onset 5: raw change (3, 30) over the scales (0.5, 2)
    np.testing.assert_allclose(out["goal"], [6.0, 15.0, 0, 0, 0, 0])
    assert out["goal_mask"].tolist() == [True, True, False, False, False, False]
    # carrying (frame 7, closed since 5): the goal is the next pick, at 15
    np.testing.assert_allclose(goal_target(actions, states, 7, normalize, CFG, 6)["goal"][:2], [16.0, 40.0])
    at = goal_target(actions, states, 5, normalize, CFG, 6)  # at the onset: nothing left to move
    assert at["goal_mask"][:2].all() and not at["goal"].any()


def test_after_the_last_grasp_there_is_no_goal():
    actions, states = episode()
    out = goal_target(actions, states, 16, normalize, CFG, width=6)
    assert not out["goal_mask"].any() and not out["goal"].any()


def test_every_state_dim_by_default_and_euler_dims_wrap():
    actions, states = episode()
    states[:, 2] = np.where(np.arange(20) < 5, 3.1, -3.1)  # a yaw across +-pi before the grasp
    everything = GoalConfig(gripper_dim=2)
    raw = goal_target(actions, states, 0, normalize, everything, width=4)
    assert raw["goal_mask"].tolist() == [True, True, True, False]
    assert raw["goal"][2] == pytest.approx(-6.2)  # unwrapped: the long way round
    wrapped = GoalConfig(gripper_dim=2, state_dims=(0, 1, 2), wrap_dims=(2,))
    out = goal_target(actions, states, 0, normalize, wrapped, width=4)
    assert out["goal"][2] == pytest.approx(2 * np.pi - 6.2)  # +0.083 rad: the short way


def test_bad_dims_are_refused_by_name():
    actions, states = episode()
    with pytest.raises(ValueError, match=r"gripper_dim=5 but the actions have 3 dims"):
        close_onsets(actions, GoalConfig(gripper_dim=5))
    with pytest.raises(ValueError, match=r"state_dims=\(0, 7\) but the states have 3 dims"):
        goal_target(actions, states, 0, normalize, GoalConfig(gripper_dim=2, state_dims=(0, 7)), 6)
    with pytest.raises(ValueError, match=r"wrap_dims has \[2\] outside"):
        GoalConfig(gripper_dim=2, state_dims=(0, 1), wrap_dims=(2,))
    with pytest.raises(ValueError, match=r"distinct"):
        GoalConfig(gripper_dim=2, state_dims=(1, 1))
    assert not GoalConfig().enabled and GoalConfig(gripper_dim=0).enabled


def test_a_sample_carries_the_goal_only_when_asked():
    """On the synthetic pick-and-place episode (gripper command in action dim 6), with the sample stats'
    normalizer: the sample's goal is the normalized state change to the next close onset."""
    from dataclasses import replace

    from ervla.data.normalize import Normalizer
    from ervla.data.samples import STATE_KEY, SampleConfig, build_sample, sample_stats
    from ervla.data.synthetic import make_episode

    ep = make_episode(seed=3, length=40, image_size=(16, 16))
    actions, states = np.asarray(ep.actions, np.float32), ep.state_vector("rot6d")
    cfg = SampleConfig(horizon=4, width=16)
    norm = Normalizer(sample_stats([(actions, states)], cfg))
    frame = {"images": {}, "instruction": "x", "frame": 2}
    plain = build_sample(frame, actions, states, norm, cfg, None, train=False)
    assert "goal" not in plain and "goal_mask" not in plain
    on = replace(cfg, goal=GoalConfig(gripper_dim=6, state_dims=(0, 1, 2)))
    s = build_sample(frame, actions, states, norm, on, None, train=False)
    t_close = next_close(close_onsets(actions, on.goal), 2)
    assert t_close is not None and t_close > 2  # the episode grasps after this frame
    want = norm.normalize(STATE_KEY, states[t_close]) - norm.normalize(STATE_KEY, states[2])
    np.testing.assert_allclose(s["goal"][:3], want[:3], rtol=1e-5, atol=1e-6)
    assert np.abs(want[:3]).max() > 0.1  # the arm still has a way to go
    assert s["goal_mask"].tolist() == [True] * 3 + [False] * 13 and s["goal"].shape == (16,)
