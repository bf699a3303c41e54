"""The recorder turns rollouts into valid, calibrated Episodes, and the same seed gives the same episode."""

from __future__ import annotations

import json

import numpy as np

import ervla.envs.tabletop as sim
from ervla.data.episode import find_problems
from ervla.envs.tabletop.record import RecordConfig
from ervla.envs.tabletop.render import boxes_from_mask


def test_recorded_episode_validates_with_calibration(drawer_episode):
    ep, _ = drawer_episode
    assert find_problems(ep, require_calibration=True) == []
    assert ep.fps == 10.0 and ep.length > 50
    assert set(ep.cameras) == {"front", "side", "wrist"}
    assert ep.action_spec.kind == "delta_ee" and ep.action_spec.frame == "base" and ep.action_spec.dim == 7
    assert ep.metadata["success"] and ep.metadata["task_id"] == "drawer/basic/blue_car"
    assert ep.instruction == "Put the blue toy car into the drawer."
    json.dumps(ep.metadata)
    # The last step is the final state with a hold action (no motion, same jaw command).
    np.testing.assert_array_equal(ep.actions[-1, :6], 0.0)
    assert ep.actions[-1, 6] == ep.actions[-2, 6]


def test_boxes_are_the_extent_of_the_masks(drawer_episode):
    ep, _ = drawer_episode
    ids = {v: k for k, v in ep.mask_labels.items()}
    for cam in ep.cameras:
        for obj, boxes in ep.boxes[cam].items():
            for t in (0, ep.length // 2, ep.length - 1):
                m = ep.masks[cam][t] == ids[obj]
                if not m.any():
                    assert np.isnan(boxes[t]).all()
                    continue
                ys, xs = np.nonzero(m)
                np.testing.assert_array_equal(boxes[t], [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    assert np.isfinite(ep.boxes["front"]["blue toy car"][0]).all()


def test_actions_explain_the_state_changes(drawer_episode):
    ep, _ = drawer_episode
    pos = ep.arms["main"].ee_pos.astype(np.float64)
    err = pos[1:] - (pos[:-1] + ep.actions[:-1, :3])
    assert np.abs(err).mean() < 0.002  # the weld tracks the commanded deltas closely
    assert np.abs(ep.actions[:, :3]).max() <= 0.05 + 1e-6 and np.abs(ep.actions[:, 3:6]).max() <= 0.15 + 1e-6
    assert set(np.unique(ep.actions[:, 6])) == {-1.0, 1.0}


def test_same_seed_same_episode_different_seed_differs():
    def record(seed):
        env = sim.make("clearing/basic", image_size=(48, 64))
        ep, _ = sim.rollout_expert(env, seed, config=RecordConfig(boxes=True))
        env.close()
        return ep

    a, b, c = record(7), record(7), record(8)
    assert a.length == b.length
    np.testing.assert_array_equal(a.actions, b.actions)
    for arm in ("ee_pos", "ee_rot", "gripper"):
        np.testing.assert_array_equal(getattr(a.arms["main"], arm), getattr(b.arms["main"], arm))
    for cam in a.cameras:
        np.testing.assert_array_equal(a.frames[cam], b.frames[cam])
        np.testing.assert_array_equal(a.cameras[cam].T_world_cam, b.cameras[cam].T_world_cam)
        for obj in a.boxes[cam]:
            np.testing.assert_array_equal(a.boxes[cam][obj], b.boxes[cam][obj])
    assert a.metadata == b.metadata
    assert a.length != c.length or not np.array_equal(a.actions, c.actions)


def test_policy_rollouts_record_too():
    env = sim.make("clearing/basic/red_can", image_size=(32, 32), cameras=("front", "wrist"), max_steps=5)
    ep = sim.record_episode(env, lambda obs: np.array([0, 0, -0.01, 0, 0, 0, -1], dtype=np.float32), seed=0)
    assert ep.length == 6  # 5 actions + the final state
    assert find_problems(ep, require_calibration=True) == []
    assert not ep.metadata["success"]


def test_boxes_from_mask_encloses_whole_pixels():
    mask = np.zeros((4, 6), dtype=np.int16)
    mask[1:3, 2:5] = 2
    out = boxes_from_mask(mask, 3)
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    np.testing.assert_array_equal(out[1], [2, 1, 5, 3])
