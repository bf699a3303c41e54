"""Where an episode got to: the subtasks it reached at any step (`EpisodeRecord.subtasks`) and the phase
rates of a report (open / pick / put), against policies whose progress is known: the scripted expert cut
off after a number of queries."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.eval import EvalConfig, ExpertPolicy, evaluate
from ervla.eval.metrics import phase_of, phase_rates
from ervla.eval.report import aggregate

DRAWER = "drawer/basic/blue_car"


def cut_expert(queries: int):
    """The scripted expert for its first `queries` queries, then no motion: it stops mid-task."""

    def factory(env):
        inner = ExpertPolicy(env)

        class Cut:
            n = 0

            def reset(self):
                inner.reset()

            def infer(self, obs):
                self.n += 1
                return inner.infer(obs) if self.n <= queries else {"actions": np.zeros((5, 7), np.float32)}

        return Cut()

    return factory


def run(policy, tasks: str = DRAWER):
    cfg = EvalConfig(tasks=tasks, episodes=1, seed=3, render=False, progress=False, execute_steps=5)
    return evaluate(policy, cfg)


def test_the_expert_reaches_every_subtask_in_order():
    res = run(ExpertPolicy, f"{DRAWER},clearing/basic/empty_can")
    drawer, clearing = res.records
    assert list(drawer.subtasks) == ["open the drawer", "pick up the blue toy car",
                                     "put the blue toy car into the drawer"]  # fmt: skip
    assert all(drawer.subtasks.values()) and all(clearing.subtasks.values())
    for rec in (drawer, clearing):  # its own target (the object of its pick subtask), lifted once
        assert rec.lifted == [s.removeprefix("pick up the ") for s in rec.subtasks if phase_of(s) == "pick"]
    assert [phase_of(s) for s in clearing.subtasks] == ["pick", "put"]  # a basket task opens nothing
    by = aggregate(res.records)["by_family"]
    assert by["drawer"]["phases_reached"] == {"open": 1.0, "pick": 1.0, "put": 1.0}
    assert by["clearing"]["phases_reached"] == {"pick": 1.0, "put": 1.0}


@pytest.mark.parametrize(("queries", "reached"), [(60, ()), (100, ("open",)), (180, ("open", "pick"))])
def test_a_stopped_episode_records_how_far_it_got(queries, reached):
    """The expert opens the drawer by its 100th query and holds the car by its 180th (seed 3)."""
    rec = run(cut_expert(queries)).records[0]
    assert not rec.success and rec.stop == "stalled"
    assert {phase_of(s) for s, done in rec.subtasks.items() if done} == set(reached)
    rates = aggregate([rec])["overall"]["phases_reached"]
    assert rates == {p: float(p in reached) for p in ("open", "pick", "put")}
    assert rec.max_progress == pytest.approx(len(reached) / 3)
    assert rec.lifted == (["blue toy car"] if "pick" in reached else [])  # nothing lifted before the pick


def test_phase_rates_average_episodes_and_skip_what_they_lack():
    two_targets = {"pick up the a": True, "put the a into the basket": True, "pick up the b": False,
                   "put the b into the basket": False}  # fmt: skip
    drawer = {"open the drawer": True, "pick up the c": False, "put the c into the drawer": False}
    assert phase_rates([two_targets, drawer]) == {"open": 1.0, "pick": 0.25, "put": 0.25}
    assert phase_rates([]) == {}
    assert "phases_reached" not in aggregate([{"success": False, "progress": 0.0, "tier": "basic",
                                               "family": "drawer", "perturbations": "none",
                                               "task_id": DRAWER}])["overall"]  # fmt: skip
    with pytest.raises(ValueError, match="starts with none of"):
        phase_of("wipe the table")
