"""benchmarks/handover.py hands the episode over where it says (after the expert's first subtask, the same
step budget), and benchmarks/target_pixels.py counts the target's own pixels at the start and the grasp."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ervla.envs.tabletop.env import make
from ervla.eval.references import ExpertPolicy

_ROOT = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, _ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


handover = _load("handover")
target_pixels = _load("target_pixels")
grasp_attempts = _load("grasp_attempts")


class Still:
    """A policy that holds the arm where it is (zero deltas, gripper open)."""

    def reset(self) -> None:
        pass

    def infer(self, obs) -> dict:
        a = np.zeros((4, 7), np.float32)
        a[:, -1] = -1.0
        return {"actions": a}


def test_the_expert_does_only_the_first_subtask_and_the_policy_the_rest():
    env = make("drawer/basic/red_car", render_images=False, layout_spread=1.0)
    expert = ExpertPolicy(env)
    still = handover.run(env, Still(), expert, seed=5, after=1, execute=4)
    assert still["handed_over"] and 0 < still["expert_steps"] < still["steps"]
    opened, *rest = still["subtasks"]
    assert still["subtasks"][opened] and opened.startswith("open")  # the expert opened the drawer
    assert not any(still["subtasks"][n] for n in rest) and not still["success"]  # nothing more happened
    start = handover.run(env, Still(), expert, seed=5, after=0, execute=4)
    assert start["expert_steps"] == 0 and not any(start["subtasks"].values())
    assert start["steps"] == still["steps"]  # one step budget either way
    # the expert handed to another expert (built at the handover, from the scene as it is) finishes the task
    done = handover.run(env, grasp_attempts.ExpertAfterReset(ExpertPolicy, env), expert, 5, 1, 10**6)
    with pytest.raises(ValueError, match="--after 3: drawer/basic/red_car has 3 subtasks"):
        handover.run(env, Still(), expert, seed=5, after=3, execute=4)  # nothing would be left to hand over
    env.close()
    assert (
        done["success"] and done["expert_steps"] == still["expert_steps"] and done["steps"] < still["steps"]
    )
    # where the jaws closed after the handover: the still policy never, the expert on the car
    assert still["closes"] == {"target": 0, "handle": 0, "elsewhere": 0} and done["closes"]["target"] >= 1


def test_the_target_is_seen_at_the_start_and_fills_the_wrist_view_at_the_grasp():
    rec = target_pixels.episode("drawer/basic/red_car", 5, 64, ("front", "wrist"))
    assert rec["target"] == "red toy car" and 0 < rec["start"]["front"] < 64 * 64 // 10
    assert "grasp" in rec and rec["grasp"]["wrist"] > 4 * rec["start"]["wrist"]  # the jaws are at the car


def test_tracking_tells_a_policy_that_follows_the_target_from_one_that_goes_to_one_place():
    targets = [[0.1 * i, -0.05 * i] for i in range(5)]
    follows = [[{"site": "handle", "tcp": [9, 9], "target": t}, {"site": "elsewhere", "tcp": t, "target": t}]
               for t in targets]  # fmt: skip
    fixed = [[{"site": "elsewhere", "tcp": [0.2, 0.3], "target": t}] for t in targets]
    f, c = handover.tracking(follows), handover.tracking(fixed)
    assert f["slope"] == pytest.approx([1.0, 1.0]) and f["median_miss_mm"] == pytest.approx(0.0, abs=1e-9)
    assert c["slope"] == pytest.approx([0.0, 0.0], abs=1e-9) and c["tcp_std_mm"] == pytest.approx([0.0, 0.0])
    assert handover.tracking(fixed[:2]) is None  # too few closes to say


class Oracle(Still):
    """Holds still, and reports the target's own pose as its predicted next grasp (a goal head's output)."""

    def __init__(self, env) -> None:
        self.env = env

    def infer(self, obs) -> dict:
        from ervla.envs.tabletop.env import STATE_ROTATION
        from ervla.geometry import matrix_to_rotation

        world, target = self.env.world, self.env.setup.task.targets[0].obj
        pos, rot = world.ee_pose()
        r = world.object_rot(target)
        turn = float(np.arctan2(r[1, 0], r[0, 0])) - grasp_attempts.jaw_yaw(rot)
        c, s = np.cos(turn), np.sin(turn)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        grasp = np.concatenate(
            [world.object_pos(target)[:2], pos[2:3], matrix_to_rotation(rz @ rot, STATE_ROTATION), [0.0]]
        )
        return {**super().infer(obs), "grasp_state": grasp.astype(np.float32)}


def test_a_goal_heads_predicted_grasp_is_scored_only_while_the_targets_pick_is_next():
    env = make("drawer/basic/red_car", render_images=False, layout_spread=1.0)
    expert = ExpertPolicy(env)
    handed = handover.run(env, Oracle(env), expert, seed=5, after=1, execute=4)
    start = handover.run(env, Oracle(env), expert, seed=5, after=0, execute=4)
    plain = handover.run(env, Still(), expert, seed=5, after=1, execute=4)
    env.close()
    goals = handed["goal_points"]
    assert (
        len(goals) > 10 and max(g["yaw_deg"] for g in goals) < 1.0 and max(g["miss_mm"] for g in goals) < 1.0
    )
    assert start["goal_points"] == []  # from the start the drawer stays shut: the next grasp is the handle's
    assert plain["goal_points"] == []  # no goal head, nothing scored
    names = ["open the top drawer", "pick up the red car", "put the red car in the top drawer"]
    reached = dict.fromkeys(names, False)
    assert not handover.next_grasp_is_target(names, reached)
    reached[names[0]] = True
    assert handover.next_grasp_is_target(names, reached)
    reached[names[1]] = True
    assert not handover.next_grasp_is_target(names, reached)
