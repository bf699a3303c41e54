"""The gymnasium API: spaces, seeding, termination, errors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ervla.envs.tabletop as sim


def test_observations_match_the_spaces():
    env = sim.make("drawer/semantic", perturbations="lighting=0.5", seed=3, image_size=(32, 48))
    obs, info = env.reset()
    assert env.observation_space.contains(obs)
    assert set(obs["images"]) == {"front", "side", "wrist"} and obs["images"]["front"].shape == (32, 48, 3)
    assert info["task_id"].startswith("drawer/semantic/") and info["instruction"] == env.instruction
    assert not info["success"] and 0.0 <= info["progress"] < 1.0
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and reward == 0.0 and not terminated and not truncated
    np.testing.assert_allclose(obs["state"][:3], obs["ee_pos"])
    env.close()


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = sim.make("clearing/basic", image_size=(24, 24), cameras=("front",))
    check_env(env, skip_render_check=True)
    env.close()


def test_make_seed_fixes_the_episode_sequence():
    def seq():
        env = sim.make("clearing/distractors", seed=11, render_images=False)
        out = [env.reset()[1]["episode_seed"] for _ in range(3)]
        env.close()
        return out

    a, b = seq(), seq()
    assert a == b and a[0] == 11 and len(set(a)) == 3


def test_task_choice_by_seed_and_option():
    env = sim.make("drawer/basic", render_images=False)
    ids = [env.reset(seed=s)[1]["task_id"] for s in range(5)]
    assert len(set(ids)) == 5  # episode s runs task s mod 5
    _, info = env.reset(seed=0, options={"task": "drawer/basic/apple_lower"})
    assert info["task_id"] == "drawer/basic/apple_lower"


def test_terminates_on_success_and_truncates_at_the_budget():
    env = sim.make("clearing/basic/bottle", render_images=False)
    env.reset(seed=0)
    ex = sim.ScriptedExpert(env.world, env.setup.task, 0)
    for _ in range(env.max_steps):
        _, reward, terminated, _, info = env.step(ex.act())
        if terminated:
            break
    assert terminated and reward == 1.0 and info["success"] and info["progress"] == 1.0
    env = sim.make("clearing/basic/bottle", render_images=False, max_steps=3)
    env.reset(seed=0)
    truncs = [env.step(np.zeros(7, np.float32))[3] for _ in range(3)]
    assert truncs == [False, False, True]


def test_bad_inputs_name_the_fix():
    env = sim.make("clearing/basic", render_images=False)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(7))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7 finite numbers"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="unknown views"):
        sim.EnvConfig(cameras=("top",))
    with pytest.raises(KeyError, match="unknown task"):
        sim.make("drawer/impossible")


def test_registered_with_gymnasium():
    env = gym.make(
        "ervla/Tabletop-v0", task="clearing/basic/red_can", config=sim.EnvConfig(render_images=False)
    )
    _, info = env.reset(seed=0)
    assert info["task_id"] == "clearing/basic/red_can"
    env.close()
