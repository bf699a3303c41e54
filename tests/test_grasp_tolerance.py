"""benchmarks/grasp_tolerance.py injects exactly the error it names, and nothing at size 0."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from ervla.envs.tabletop.env import make
from ervla.eval.references import ExpertPolicy

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "grasp_tolerance.py"
_spec = importlib.util.spec_from_file_location("grasp_tolerance", _PATH)
grasp_tolerance = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(grasp_tolerance)


def _actions(factory, seed: int, steps: int) -> np.ndarray:
    env = make("clearing/basic/red_can", render_images=False)
    env.reset(seed=seed)
    policy = factory(env)
    policy.reset()
    out = []
    for _ in range(steps):
        a = policy.infer({})["actions"][0]
        out.append(a)
        env.step(a)
    return np.stack(out)


def test_the_biased_world_moves_the_objects_and_nothing_else():
    env = make("clearing/basic/red_can", render_images=False)
    env.reset(seed=3)
    w = env.world
    offset = np.array([0.01, -0.02, 0.0])
    seen = grasp_tolerance._BiasedWorld(w, offset)
    (obj,) = list(w.objects)
    np.testing.assert_allclose(seen.object_pos(obj), w.object_pos(obj) + offset)
    np.testing.assert_allclose(seen.ee_pose()[0], w.ee_pose()[0])
    assert seen.objects is w.objects and seen.control is w.control  # everything else is the world's


def test_zero_error_is_the_plain_expert_and_a_bias_changes_the_reach():
    plain = _actions(ExpertPolicy, seed=5, steps=25)
    np.testing.assert_array_equal(_actions(grasp_tolerance.expert_factory(0.0, 0.0), 5, 25), plain)
    biased = _actions(grasp_tolerance.expert_factory(0.02, 0.0), 5, 25)
    assert np.abs(biased[:, :3] - plain[:, :3]).max() > 1e-3  # it reaches for a shifted object
    jittered = _actions(grasp_tolerance.expert_factory(0.0, 0.003), 5, 8)
    d = jittered[:, :3] - plain[:8, :3]
    # one offset per chunk of 4: the first chunk's 4 steps share it up to the expert's own correction
    assert np.abs(d[0]).max() > 1e-4
