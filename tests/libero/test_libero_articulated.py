"""The knob expert's geometry without the simulator: it finds the lever, starts behind it and pushes it round
the hinge in the turning-on (+angle) direction, following the knob as it turns; goals pick the expert."""

from __future__ import annotations

import numpy as np
import pytest


def _box(center, half) -> np.ndarray:
    s = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], np.float64)
    return np.asarray(center, np.float64) + s * np.asarray(half, np.float64)


def _priv(qpos: float, ee) -> dict:
    """A knob at the origin turning about +z: a hub and a lever 4 cm out along the angle `qpos`."""
    c, s = np.cos(qpos), np.sin(qpos)
    lever = _box([0.04 * c, 0.04 * s, 0.92], [0.006, 0.006, 0.01])
    hub = _box([0.0, 0.0, 0.91], [0.015, 0.015, 0.01])
    art = {"joint": "k", "type": "hinge", "qpos": qpos, "axis": np.array([0.0, 0.0, 1.0]),
           "anchor": np.array([0.0, 0.0, 0.9]), "corners": np.stack([hub, lever])}  # fmt: skip
    return {"ee_pos": np.asarray(ee, np.float64), "ee_rot": np.diag([1.0, -1.0, -1.0]),
            "goal": [["turnon", "stove"]], "articulations": {"stove": [art]}, "objects": {}}  # fmt: skip


def test_lever_is_the_box_farthest_from_the_axis():
    from ervla.envs.libero.articulated import lever

    p, r, top, k = lever(_priv(0.0, [0, 0, 1.2])["articulations"]["stove"][0])
    assert k == 1 and r == pytest.approx(0.04) and top == pytest.approx(0.93)
    np.testing.assert_allclose(p, [0.04, 0.0, 0.92])


def _button() -> dict:
    """LIBERO's flat stove button at q = 0: a low base disc of 1.3 cm pieces 4.5 cm out, and the lever bar
    on it, 5 cm tall, reaching from 2.3 cm on one side of the axis to 4.7 cm on the other."""
    half = [0.004, 0.012, 0.0065]
    disc = [_box([0.045 * np.cos(a), 0.045 * np.sin(a), 0.9115], half) for a in (0.0, 2.0, 4.0)]
    disc[0] = disc[0] + np.array([0.001, 0.0, 0.0])  # the farthest box by its centre
    bar = _box([-0.012, 0.0, 0.9305], [0.035, 0.012, 0.0245])
    return {"joint": "button", "type": "hinge", "qpos": 0.0, "axis": np.array([0.0, 0.0, 1.0]),
            "anchor": np.array([0.0, 0.0, 0.905]), "corners": np.stack([*disc, bar])}  # fmt: skip


def test_after_a_stall_the_push_goes_to_the_tall_bar_not_the_low_disc():
    from ervla.envs.libero.articulated import TurnOnConfig, TurnOnExpert, lever

    art = _button()
    assert lever(art)[1] == pytest.approx(0.046)  # by centre: a disc piece (its 1.3 cm edge stalled at 0.47)
    _, _, top, k = lever(art, tall=0.012)
    assert k == 3 and top == pytest.approx(0.955)
    priv = {"ee_pos": np.array([0, 0, 1.2]), "ee_rot": np.eye(3), "articulations": {"s": [art]}}
    ex = TurnOnExpert(priv, "s")
    assert ex.k == 0  # the first push: the old choice
    ex._aim(art, TurnOnConfig().lever_tall)
    assert ex.k == 3
    # pushed on the bar's far end (4.7 cm out, -x), 8 mm inside it
    np.testing.assert_allclose(ex._arm[:2] / np.linalg.norm(ex._arm[:2]), [-1.0, 0.0], atol=1e-9)
    far = np.hypot(0.047, 0.012)
    assert np.linalg.norm(ex._arm) == pytest.approx(far - TurnOnConfig().end_inset)


def test_knob_expert_starts_behind_the_lever_and_pushes_it_round():
    from ervla.envs.libero.articulated import TurnOnExpert
    from ervla.envs.libero.expert import make_expert

    ex = make_expert(_priv(0.0, [0.0, 0.0, 1.2]))
    assert isinstance(ex, TurnOnExpert) and ex.phase == "approach"
    a = ex.act(_priv(0.0, [0.0, 0.0, 1.2]))
    assert a[0] > 0 and a[1] < 0 and a[6] == 1.0  # towards +x (the lever) and -y (behind it), closed
    start = ex._pusher(_priv(0.0, [0, 0, 1])["articulations"]["stove"][0], -ex._behind)
    assert start[1] < 0 and np.hypot(*start[:2]) == pytest.approx(0.04)
    ex.phase, ex.t = "push", 0
    for q in (0.0, 0.3):  # pushing: +y at the start, then round the circle (-x grows) as the knob turns
        here = 0.04 * np.array([np.cos(q - 0.2), np.sin(q - 0.2), 0]) + [0, 0, 0.93]
        a = ex.act(_priv(q, here))
        tangent = np.array([-np.sin(q), np.cos(q)])
        assert float(a[:2] @ tangent) > 0.2, (q, a)
    ex.act(_priv(0.75, here))  # past the target angle: done pushing
    assert ex.phase == "retreat"


def test_pick_and_place_goals_keep_the_pick_and_place_expert():
    from ervla.envs.libero.expert import make_expert

    with pytest.raises(ValueError, match=r"handle \(In\|On obj target\), \(Turnon knob\)"):
        make_expert({"goal": [["turnoff", "stove"]], "objects": {}})
    with pytest.raises(ValueError, match="no LIBERO expert can open 'drawer'"):  # a drawer with no joint
        make_expert({"goal": [["open", "drawer"]], "objects": {}})


class _GoalEnv:
    """privileged() of a knob scene whose goal has several predicates; `on` marks which already hold."""

    def __init__(self, goal, on=()):
        self.goal, self.on, self.calls = goal, set(on), 0

    def privileged(self, obstacles: bool = False) -> dict:
        self.calls += obstacles
        done = {" ".join(g): " ".join(g) in self.on for g in self.goal}
        priv = _priv(0.0, [0.0, 0.0, 1.2])
        priv["articulations"]["stove2"] = priv["articulations"]["stove"]
        return priv | {"goal": self.goal, "subtasks": done}


def test_several_goals_run_in_order_skipping_those_without_an_expert_or_already_done():
    from ervla.envs.libero.articulated import TurnOnExpert
    from ervla.envs.libero.expert import LiberoExpertPolicy

    goal = [["turnoff", "drawer"], ["turnon", "stove"], ["turnon", "stove2"]]
    env = _GoalEnv(goal, on={"turnon stove"})
    pol = LiberoExpertPolicy(env)
    pol.infer({})
    assert isinstance(pol._expert, TurnOnExpert) and pol._expert.name == "stove2"  # the first still to do
    assert pol._queue == [] and env.calls == 1
    pol._expert.done = True  # finished: nothing left, it holds with the gripper open
    a = pol.infer({})["actions"][0]
    assert env.calls == 1 and np.all(a[:6] == 0) and a[6] == -1.0
    with pytest.raises(ValueError, match="handle"):  # no predicate has an expert: named, not ignored
        LiberoExpertPolicy(_GoalEnv([["turnoff", "drawer"]])).infer({})
