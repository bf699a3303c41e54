"""Success and progress come from simulator state: move objects by hand and read the predicates."""

from __future__ import annotations

import mujoco
import numpy as np

from ervla.envs.tabletop.goals import GoalTracker, where
from ervla.envs.tabletop.layout import sample_episode
from ervla.envs.tabletop.tasks import TASKS
from ervla.envs.tabletop.world import World


def _teleport(world: World, name: str, xyz) -> None:
    adr = world.object_qadr[name]
    world.data.qpos[adr : adr + 3] = xyz
    world.data.qpos[adr + 3 : adr + 7] = (1.0, 0.0, 0.0, 0.0)
    world.data.qvel[:] = 0.0
    mujoco.mj_forward(world.model, world.data)


def _settle(world: World) -> None:
    for _ in range(10):
        world.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))


def _setup(task_id: str, seed: int = 0):
    setup = sample_episode(TASKS[task_id], seed)
    world = World(setup.layout)
    return setup, world, GoalTracker(setup.task, world)


def test_basket_placement_succeeds():
    _, w, tracker = _setup("clearing/basic/red_can")
    ev = tracker.update(w)
    assert not ev["success"] and ev["progress"] == 0.0
    bx, by = w.layout.basket_xy
    _teleport(w, "red can", (bx, by, 0.03))
    _settle(w)
    assert where(w, "red can") == "basket"
    ev = tracker.update(w)
    assert ev["success"] and ev["progress"] == 1.0


def test_drawer_placement_counts_open_or_closed_and_only_the_right_drawer():
    _, w, tracker = _setup("drawer/basic/apple_lower")
    for d, q in (("lower drawer", 0.18), ("upper drawer", 0.0)):
        w.data.qpos[w.drawer_qadr[d]] = q
    mujoco.mj_forward(w.model, w.data)
    x0, _ = w.drawer_pose("lower drawer")
    _teleport(w, "apple", x0 + np.array([0.08, 0.0, 0.015]))
    _settle(w)
    assert where(w, "apple") == "lower drawer"
    ev = tracker.update(w)
    assert ev["success"] and ev["subtasks"]["open the lower drawer"]
    w.data.qpos[w.drawer_qadr["lower drawer"]] = 0.0  # pushed shut with the apple inside: still in it
    mujoco.mj_forward(w.model, w.data)
    x1, _ = w.drawer_pose("lower drawer")
    adr = w.object_qadr["apple"]
    w.data.qpos[adr : adr + 3] += x1 - x0
    mujoco.mj_forward(w.model, w.data)
    assert where(w, "apple") == "lower drawer"
    # The wrong drawer does not count.
    _, w, tracker = _setup("drawer/basic/apple_lower")
    w.data.qpos[w.drawer_qadr["upper drawer"]] = 0.18
    mujoco.mj_forward(w.model, w.data)
    x0, _ = w.drawer_pose("upper drawer")
    _teleport(w, "apple", x0 + np.array([0.08, 0.0, 0.015]))
    _settle(w)
    assert where(w, "apple") == "upper drawer"
    assert not tracker.update(w)["success"]


def test_keep_on_table_violation_fails_the_task():
    setup, w, tracker = _setup("drawer/long_horizon/cars_upper_keep_fruit", seed=1)
    cars = [t.obj for t in setup.task.targets]
    w.data.qpos[w.drawer_qadr["upper drawer"]] = 0.18
    mujoco.mj_forward(w.model, w.data)
    x0, _ = w.drawer_pose("upper drawer")
    for i, car in enumerate(cars):
        _teleport(w, car, x0 + np.array([0.08, -0.06 + 0.12 * i, 0.015]))
    _settle(w)
    assert tracker.update(w)["success"]
    bx, by = w.layout.basket_xy
    _teleport(w, setup.task.keep[0], (bx, by, 0.03))
    _settle(w)
    ev = tracker.update(w)
    assert not ev["success"] and ev["progress"] == 1.0  # every subtask done, but a fruit left the table


def test_progress_is_partial_credit():
    setup, w, tracker = _setup("clearing/long_horizon/all_cans", seed=2)
    targets = [t.obj for t in setup.task.targets]
    assert len(targets) == 2
    bx, by = w.layout.basket_xy
    _teleport(w, targets[0], (bx - 0.03, by, 0.03))
    _settle(w)
    ev = tracker.update(w)
    assert not ev["success"] and ev["progress"] == 0.5  # pick + place of one of two cans


def test_lifted_names_whichever_object_is_picked_up_target_or_distractor():
    """`lifted` (what a policy went for) counts any object held above its start, not only the task's
    targets: the scripted expert sent for a distractor lifts it, the target's pick stays undone."""
    from dataclasses import replace

    from ervla.envs.tabletop.expert import ScriptedExpert
    from ervla.envs.tabletop.goals import Target

    setup, w, tracker = _setup("clearing/distractors/red_can_among_cans", seed=1)
    target = setup.task.targets[0].obj
    other = next(name for name in w.objects if name != target)
    assert tracker.update(w)["lifted"] == ()  # nothing held at the start
    wrong = replace(setup.task, targets=(Target(other, "basket"),))
    expert, seen = ScriptedExpert(w, wrong, setup.seed), set()
    for _ in range(400):
        w.step(expert.act())
        ev = tracker.update(w)
        seen.update(ev["lifted"])
        if ev["lifted"]:
            break
    assert ev["lifted"] == (other,) and seen == {other}
    assert not ev["subtasks"][f"pick up the {target}"]
