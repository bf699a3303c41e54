"""Each perturbation axis is off by default, is seeded, and changes what it should and nothing else."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

import ervla.envs.tabletop as sim
from ervla.envs.tabletop.layout import sample_episode
from ervla.envs.tabletop.perturb import AXES, Perturbations, paraphrase, stream
from ervla.envs.tabletop.scene import Appearance, SceneLayout
from ervla.envs.tabletop.tasks import TASKS

SPEC = TASKS["clearing/distractors/can_among_fruit_bottles"]
LIGHT = {"light_dir", "light_diffuse", "ambient", "headlight"}
TABLE = {"table_rgb", "table_rgb2", "table_texture", "table_texrepeat", "floor_rgb"}
# What each axis may change in the sampled episode: layout fields, appearance fields, instruction.
CHANGES = {
    "camera": ({"cameras"}, set(), False),
    "robot_init": ({"ee_pos", "ee_euler", "gripper"}, set(), False),
    "language": (set(), set(), True),
    "lighting": ({"appearance"}, LIGHT, False),
    "table": ({"appearance"}, TABLE, False),
    "noise": (set(), set(), False),
    "layout": ({"objects", "cabinet_xy", "basket_xy"}, set(), False),
}


def _diff(a, b, cls) -> set[str]:
    return {f.name for f in fields(cls) if getattr(a, f.name) != getattr(b, f.name)}


def test_all_axes_off_by_default():
    p = Perturbations()
    assert set(AXES) == {f.name for f in fields(p)} == set(CHANGES)
    assert p.active == {}
    base = sample_episode(SPEC, 3)
    assert base == sample_episode(SPEC, 3, Perturbations(**dict.fromkeys(AXES, 0.0)))
    assert base.layout.appearance == Appearance()
    assert base.layout.cameras == SceneLayout(objects=()).cameras
    assert base.task.instruction == SPEC.instruction


@pytest.mark.parametrize("axis", AXES)
def test_each_axis_changes_only_its_part(axis):
    layout_fields, appearance_fields, instruction = CHANGES[axis]
    for seed in range(3):
        base = sample_episode(SPEC, seed)
        pert = sample_episode(SPEC, seed, Perturbations(**{axis: 1.0}))
        assert _diff(base.layout, pert.layout, SceneLayout) == layout_fields, (axis, seed)
        assert _diff(base.layout.appearance, pert.layout.appearance, Appearance) == appearance_fields
        assert (base.task.instruction != pert.task.instruction) == instruction
        assert base.task.targets == pert.task.targets  # the task itself never changes
        assert pert == sample_episode(SPEC, seed, Perturbations(**{axis: 1.0}))  # seeded


def test_strength_scales_the_change():
    base = sample_episode(SPEC, 0).layout
    small = sample_episode(SPEC, 0, Perturbations(robot_init=0.1)).layout
    big = sample_episode(SPEC, 0, Perturbations(robot_init=1.0)).layout
    d_small = np.linalg.norm(np.subtract(small.ee_pos, base.ee_pos))
    d_big = np.linalg.norm(np.subtract(big.ee_pos, base.ee_pos))
    assert 0 < d_small < d_big


def test_axes_combine_independently():
    both = sample_episode(SPEC, 5, Perturbations(camera=1.0, lighting=1.0))
    cam = sample_episode(SPEC, 5, Perturbations(camera=1.0))
    light = sample_episode(SPEC, 5, Perturbations(lighting=1.0))
    assert both.layout.cameras == cam.layout.cameras
    assert both.layout.appearance == light.layout.appearance


def test_noise_changes_observations_not_the_simulation():
    a = np.array([0.02, 0.0, -0.01, 0.0, 0.0, 0.05, 1.0], dtype=np.float32)
    runs = []
    for p in (Perturbations(), Perturbations(noise=1.0)):
        env = sim.make("clearing/basic/red_can", perturbations=p, image_size=(32, 32), cameras=("front",))
        obs, _ = env.reset(seed=1)
        for _ in range(3):
            obs, *_ = env.step(a)
        runs.append((obs, env.world.ee_pose()[0], env.world.object_pos("red can")))
        env.close()
    (o0, ee0, ob0), (o1, ee1, ob1) = runs
    np.testing.assert_array_equal(ee0, ee1)
    np.testing.assert_array_equal(ob0, ob1)
    assert not np.array_equal(o0["images"]["front"], o1["images"]["front"])
    assert not np.array_equal(o0["ee_pos"], o1["ee_pos"])
    assert np.abs(o0["ee_pos"] - o1["ee_pos"]).max() < 0.03


def test_paraphrases_keep_meaning_words_and_are_seeded():
    for spec in TASKS.values():
        p = paraphrase(spec.instruction, 1.0, stream(0, "perturb/language"))
        assert p != spec.instruction
        assert p == paraphrase(spec.instruction, 1.0, stream(0, "perturb/language"))
    text = paraphrase("Put the blue toy car into the upper drawer.", 1.0, stream(2, "x"))
    assert "blue" in text and ("top" in text or "upper" in text)
    assert (
        paraphrase("Put the bottle into the basket.", 0.0, stream(0, "x"))
        == "Put the bottle into the basket."
    )


def test_parse_and_validation_name_the_problem():
    assert Perturbations.parse("camera=0.5, lighting=1") == Perturbations(camera=0.5, lighting=1.0)
    assert Perturbations.parse("all=0.2") == Perturbations(**dict.fromkeys(AXES, 0.2))
    assert Perturbations.parse("") == Perturbations()
    with pytest.raises(ValueError, match="unknown perturbation axis 'fog'"):
        Perturbations.parse("fog=1")
    with pytest.raises(ValueError, match="strength in"):
        Perturbations(camera=2.0)
