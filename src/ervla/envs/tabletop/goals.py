"""Success predicates and progress scores, computed from simulator state only.

An object is "in" a drawer when its base centre lies inside the drawer's inner walls (in the drawer's own
frame, so open or closed both count), "in" the basket when its base centre is inside the basket's walls
below the rim, and "on the table" when it rests on the table top outside every receptacle. An episode
succeeds when every target is in its receptacle, none is still held by the gripper or moving, and every
keep-on-table object is still on the table.

Progress is partial credit per subtask: for each target "pick up <obj>" (latched once it was held and
lifted 2 cm) and "put <obj> into <receptacle>" (its current state), plus "open <drawer>" once per drawer
goal (latched once it was pulled out 8 cm). Success scores 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ervla.envs.tabletop.catalog import object_kind
from ervla.envs.tabletop.scene import DRAWERS, TABLE_CENTRE_X, PlacedObject
from ervla.envs.tabletop.tasks import TaskSpec

SETTLED_SPEED = 0.08  # m/s: a target still falling or rolling faster than this does not count yet
OPENED = 0.08  # m: a drawer pulled out this far counts as opened
LIFTED = 0.02  # m: an object held this far above its start height counts as picked up (lifted)


@dataclass(frozen=True)
class Target:
    """One object that must end in a receptacle."""

    obj: str  # object name in the scene
    receptacle: str  # "basket", "upper drawer", "lower drawer", or "drawer" (either)


@dataclass(frozen=True)
class TaskInstance:
    """A task resolved against one sampled scene."""

    spec: TaskSpec  # the suite entry
    instruction: str  # what the robot is told (the spec's, or a paraphrase under perturbation)
    targets: tuple[Target, ...]  # objects and where they must end
    keep: tuple[str, ...]  # objects that must stay on the table

    @property
    def drawer_goals(self) -> tuple[str, ...]:
        """Distinct drawer receptacles the task needs, in goal order."""
        return tuple(dict.fromkeys(t.receptacle for t in self.targets if t.receptacle != "basket"))

    def subtasks(self) -> list[str]:
        """Names of the progress subtasks, in a natural execution order."""
        out = [f"open the {'drawer' if d == 'drawer' else d}" for d in self.drawer_goals]
        for t in self.targets:
            out += [f"pick up the {t.obj}", f"put the {t.obj} into the {t.receptacle}"]
        return out


def resolve_instance(spec: TaskSpec, objects: Sequence[PlacedObject], instruction: str) -> TaskInstance:
    """Targets of `spec` among the placed objects (spawn order), honouring left/right selections."""
    kinds = [(o, object_kind(o.kind)) for o in objects]
    targets: list[Target] = []
    for g in spec.goals:
        cands = [o for o, k in kinds if g.objects.matches(k)]
        if g.select == "leftmost":
            cands = [max(cands, key=lambda o: o.xy[1])] if cands else []
        elif g.select == "rightmost":
            cands = [min(cands, key=lambda o: o.xy[1])] if cands else []
        if not cands:
            raise ValueError(
                f"task {spec.task_id!r}: goal {g} matches no object in the scene; check its spawns"
            )
        targets += [Target(o.name, g.receptacle) for o in cands if o.name not in {t.obj for t in targets}]
    keep = tuple(o.name for o, k in kinds if spec.keep_on_table is not None and spec.keep_on_table.matches(k))
    return TaskInstance(spec, instruction, tuple(targets), keep)


def where(world, name: str) -> str:
    """Where object `name` is: "lower drawer", "upper drawer", "basket", "table" or "elsewhere"."""
    p = world.object_pos(name)
    sc = world.scene
    inner_x, inner_y = sc.drawer_inner
    for d in DRAWERS:
        x0, rot = world.drawer_pose(d)
        lx, ly, lz = rot.T @ (p - x0)
        if 0.0 <= lx <= inner_x and abs(ly) <= inner_y and -0.01 <= lz <= 0.10:
            return d
    bx, by = world.layout.basket_xy
    hx, hy, h = sc.basket_inner
    if abs(p[0] - bx) <= hx and abs(p[1] - by) <= hy and p[2] <= h + 0.02:
        return "basket"
    tx, ty = sc.table_half
    if -0.01 <= p[2] <= 0.06 and abs(p[0] - TABLE_CENTRE_X) <= tx and abs(p[1]) <= ty:
        return "table"
    return "elsewhere"


def _placed(loc: str, receptacle: str) -> bool:
    return loc == receptacle or (receptacle == "drawer" and loc in DRAWERS)


class GoalTracker:
    """Evaluates a `TaskInstance` on a `World` step by step, latching achieved pick/open subtasks."""

    def __init__(self, task: TaskInstance, world):
        self.task = task
        # every scene object's start height, targets and distractors alike: "lifted" below names whichever
        # object a policy went for, the one its instruction (or CoT) meant or another
        self.start_z = {name: float(world.object_pos(name)[2]) for name in world.objects}
        self.picked = {t.obj: False for t in task.targets}
        self.opened = {d: False for d in task.drawer_goals}

    def update(self, world) -> dict:
        """{"success": bool, "progress": float in [0, 1], "subtasks": {name: bool}, "lifted": (name, ...)}
        for the current state; "lifted" names the objects held now at least LIFTED m above their start
        height, any object of the scene (spawn order)."""
        lifted = tuple(
            name for name, z0 in self.start_z.items()
            if world.object_pos(name)[2] > z0 + LIFTED and world.is_held(name)
        )  # fmt: skip
        for t in self.task.targets:
            if not self.picked[t.obj] and t.obj in lifted:
                self.picked[t.obj] = True
        for d in self.opened:
            drawers = DRAWERS if d == "drawer" else (d,)
            self.opened[d] |= any(world.drawer_opening(x) >= OPENED for x in drawers)
        done: dict[str, bool] = {}
        for d, ok in self.opened.items():
            done[f"open the {d}"] = ok
        all_placed = True
        for t in self.task.targets:
            loc = where(world, t.obj)
            placed = _placed(loc, t.receptacle) and not world.is_held(t.obj)
            placed = placed and world.object_speed(t.obj) < SETTLED_SPEED
            self.picked[t.obj] |= placed
            done[f"pick up the {t.obj}"] = self.picked[t.obj]
            done[f"put the {t.obj} into the {t.receptacle}"] = placed
            all_placed &= placed
        kept = all(where(world, k) == "table" for k in self.task.keep)
        success = bool(all_placed and kept)
        progress = 1.0 if success else float(np.mean(list(done.values())))
        return {"success": success, "progress": progress, "subtasks": done, "lifted": lifted}
