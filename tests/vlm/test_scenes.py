"""Knowledge questions: every answer checked against the simulator's own state, splits kept apart."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.envs.tabletop.catalog import CATALOG
from ervla.vlm.scenes import (
    HELDOUT_KINDS,
    PROPERTIES,
    QUESTION_TYPES,
    SceneConfig,
    build_world,
    observe,
    sample_kinds,
    scene_questions,
    select_questions,
)

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _project(world, view: str, xyz: np.ndarray, H: int, W: int) -> np.ndarray:
    """World point -> 0-1000 grid (x by width, y by height) through the camera's calibration."""
    K, T = world.camera_intrinsics(view, H, W), world.camera_pose(view)
    p = np.linalg.inv(T) @ np.append(xyz, 1.0)
    uv = (K @ p[:3])[:2] / p[2]
    return uv / np.array([W, H]) * 1000.0


@pytest.mark.parametrize(("split", "index"), [("train", 0), ("train", 3), ("scenes", 1), ("compositions", 2)])
def test_every_answer_matches_the_simulator_state(split, index):
    from ervla.envs.tabletop.goals import where

    cfg = SceneConfig(p_in_basket=0.5, p_closed=0.5)
    world = build_world(split, index, seed=11, cfg=cfg)
    scene = observe(world, split, index, cfg)
    qas = scene_questions(scene, np.random.default_rng(index))
    assert qas, "a scene must support questions"
    by_name = {o.name: o for o in scene.objects}
    on_table = [n for n in world.objects if where(world, n) == "table"]
    H, W = cfg.image_size
    for x in qas:
        assert x.type in QUESTION_TYPES
        q, a = x.question, x.answer
        if x.type == "inside" and q.startswith("Where is the "):
            assert a == where(world, q[len("Where is the ") : -1])
        elif x.type == "inside":
            name, recept = q[len("Is the ") : -1].split(" in the ")
            assert a == ("yes" if where(world, name) == recept else "no")
        elif x.type == "gripper":
            assert a == ("closed" if world.gripper_closure() > 0.5 else "open")
        elif x.type == "count" and q == "How many objects are on the table?":
            assert a == str(len(on_table))
        elif x.type == "count":
            plural = q[len("How many ") : -len(" are on the table?")]
            cat = {"toy cars": "toy_car", "fruits": "fruit", "cans": "can", "bottles": "bottle"}[plural]
            assert a == str(sum(world.objects[n].category == cat for n in on_table))
        elif x.type == "spatial" and " to the left of the " in q:
            first, second = q[len("Is the ") : -1].split(" to the left of the ")
            ya, yb = world.object_pos(first)[1], world.object_pos(second)[1]
            assert abs(ya - yb) >= 0.04 and a == ("yes" if ya > yb else "no")
        elif x.type == "spatial" and "furthest to the left" in q:
            assert a == max(on_table, key=lambda n: world.object_pos(n)[1])
        elif x.type == "category":
            assert a == world.objects[q[len("What kind of object is the ") : -1]].category.replace("_", " ")
        elif x.type == "box":
            name, view = (
                q[len("Where is the ") :].split(" in the ")[0],
                q.split(" in the ")[1].split(" view")[0],
            )
            box = np.array([int(v) for v in a.strip("[]").split(",")], float)
            assert (box[:2] <= box[2:]).all() and box.min() >= 0 and box.max() <= 1000
            # the object's centre (half its height up) projects inside its box, within a few pixels
            k = world.objects[name]
            centre = world.object_pos(name) + np.array([0.0, 0.0, k.height / 2])
            u, v = _project(world, view, centre, H, W)
            pad = 1000.0 / min(H, W) * 3
            assert box[0] - pad <= u <= box[2] + pad and box[1] - pad <= v <= box[3] + pad, (name, view, box)
        elif x.type in ("identity", "colour") and " at [" in q:
            obj = [o for o in scene.objects if any(f"at [{', '.join(map(str, b))}] in the {v} view" in q
                                                   for v, b in o.boxes.items())]  # fmt: skip
            assert len(obj) >= 1
            assert a in {o.name for o in obj} if x.type == "identity" else a in {o.kind.color for o in obj}
        elif x.type == "attribute":
            hits = [
                (n, prop) for n in by_name for prop, (tpl, _) in PROPERTIES.items() if q == tpl.format(o=n)
            ]
            assert len(hits) == 1, q
            name, prop = hits[0]
            assert a == ("yes" if prop in world.objects[name].tags else "no")
        elif x.type == "reference":
            assert a in by_name
        if x.options:
            assert x.options >= 1
    if scene.focus:  # compositions: every question concerns a held-out object
        assert all(set(x.about) & set(scene.focus) for x in qas)


def test_reference_answers_follow_the_catalog_tags():
    """'Which object on the table can you eat?' names the one edible object, for every scene that asks."""
    seen = 0
    for index in range(12):
        scene = observe(build_world("train", index, seed=3), "train", index)
        for x in scene_questions(scene, np.random.default_rng(index)):
            if x.type == "reference" and x.question == "Which object on the table can you eat?":
                edible = [o.name for o in scene.objects if "edible" in o.kind.tags]
                assert edible == [x.answer]
                seen += 1
            if x.type == "attribute" and x.question.startswith("Can you eat the "):
                kind = next(o.kind for o in scene.objects if o.name == x.question[16:-1])
                assert x.answer == ("yes" if kind.category == "fruit" else "no")
    assert seen >= 1


def test_splits_keep_heldout_kinds_apart():
    cfg = SceneConfig()
    for i in range(300):
        for split in ("train", "scenes"):
            kinds = sample_kinds(split, i, 7, cfg)
            assert not {k.key for k in kinds} & set(HELDOUT_KINDS)
            assert len({k.key for k in kinds}) == len(kinds)
        comp = sample_kinds("compositions", i, 7, cfg)
        assert comp[0].key in HELDOUT_KINDS
    # every held-out pair's colour and category are seen in training on other kinds
    for key in HELDOUT_KINDS:
        k = CATALOG[key]
        others = [o for o in CATALOG.values() if o.key not in HELDOUT_KINDS]
        assert any(o.color == k.color for o in others) and any(o.category == k.category for o in others)


def test_split_scenes_differ_and_are_reproducible():
    a = sample_kinds("train", 5, 1, SceneConfig())
    assert [k.key for k in a] == [k.key for k in sample_kinds("train", 5, 1, SceneConfig())]
    trains = {tuple(k.key for k in sample_kinds("train", i, 1, SceneConfig())) for i in range(40)}
    assert len(trains) > 20


def test_select_questions_balances_types_and_caps_boxes():
    scene = observe(build_world("train", 2, seed=5), "train", 2)
    qas = scene_questions(scene, np.random.default_rng(0))
    sel = select_questions(qas, np.random.default_rng(0), k=8, max_boxes=1)
    assert len(sel) == min(8, len(qas)) and sum(x.type == "box" for x in sel) <= 1
    types = {x.type for x in qas}
    assert len({x.type for x in sel}) == min(len(types), 8)  # round-robin: one of each type first
