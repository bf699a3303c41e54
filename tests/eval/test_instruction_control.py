"""The instruction-shuffled control (`EvalConfig.instructions="shuffled"`): each episode is told another
evaluated task's instruction, deterministically, and is judged on its own task; a policy that follows its
instruction then scores at chance (the rate at which the told task happens to name the same objects)."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.envs.tabletop.goals import resolve_instance
from ervla.envs.tabletop.tasks import resolve_tasks
from ervla.eval import EvalConfig, evaluate
from ervla.eval.runner import shuffled_instructions

TASKS = "clearing/distractors"


class InstructedExpert:
    """The scripted expert driven by the instruction it is TOLD (not the episode's task): it finds the task
    whose instruction that is, resolves its targets among the objects in this scene, and carries it out; a
    told task whose objects are not in the scene leaves it still. An oracle of instruction following."""

    views: tuple[str, ...] = ()

    def __init__(self, env):
        self.env = env
        self.by_text = {t.instruction: t for t in resolve_tasks("all")}
        self.told: str | None = None
        self.expert = None
        self.targets: list[tuple[int, tuple[str, ...]]] = []  # (episode seed, objects it went for)

    def reset(self) -> None:
        self.told, self.expert = None, None

    def infer(self, obs):
        from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert

        if obs["instruction"] != self.told:
            self.told = obs["instruction"]
            setup = self.env.setup
            try:
                task = resolve_instance(self.by_text[self.told], setup.layout.objects, self.told)
            except ValueError:  # the told task's objects are not in this scene
                task = None
            self.targets.append((setup.seed, () if task is None else tuple(t.obj for t in task.targets)))
            self.expert = (
                None if task is None else ScriptedExpert(self.env.world, task, setup.seed, ExpertConfig())
            )
        if self.expert is None:
            return {"actions": np.zeros((1, 7), np.float32)}
        return {"actions": self.expert.act()[None].astype(np.float32)}


def _run(instructions: str):
    policies: list[InstructedExpert] = []

    def factory(env):
        policies.append(InstructedExpert(env))
        return policies[-1]

    cfg = EvalConfig(
        tasks=TASKS, episodes=2, seed=500, render=False, progress=False, instructions=instructions
    )
    return evaluate(factory, cfg), policies


def test_shuffled_instructions_are_another_tasks_and_deterministic():
    jobs = EvalConfig(tasks=TASKS, episodes=4, seed=7).jobs()
    told = shuffled_instructions(jobs)
    assert set(told) == set(range(len(jobs)))
    by_id = {spec.task_id: spec for _, spec, _ in jobs}
    for i, (_, spec, _) in enumerate(jobs):
        task_id, text = told[i]
        assert task_id in by_id and text == by_id[task_id].instruction and text != spec.instruction
    assert shuffled_instructions(jobs) == told  # the same episode gets the same instruction every run
    assert len({t for t, _ in told.values()}) > 2  # drawn, not one fixed substitute
    with pytest.raises(ValueError, match="another evaluated task"):
        shuffled_instructions(EvalConfig(tasks="clearing/basic/red_can", episodes=2).jobs())
    with pytest.raises(ValueError, match="instructions="):
        EvalConfig(instructions="swapped")


def test_an_instruction_follower_falls_to_chance_under_the_shuffled_control():
    """Told its own instruction the oracle succeeds; told another task's, it goes for that task's objects
    and succeeds only where they are the episode's own targets (the control's chance level)."""
    own, _ = _run("own")
    shuffled, policies = _run("shuffled")
    assert own.summary()["overall"]["success_rate"] >= 0.9
    recs = shuffled.records
    assert all(r.told_task and r.told_task != r.task_id for r in recs)
    # chance: the episodes whose told instruction resolves to the episode's own target objects
    truth = {}
    for r in own.records:
        spec = next(t for t in resolve_tasks(r.task_id))
        truth[(r.task_id, r.seed)] = spec
    went_for = [p.targets[0] for p in policies]
    own_targets = []
    for r in recs:
        from ervla.envs.tabletop.layout import sample_episode
        from ervla.envs.tabletop.perturb import Perturbations

        setup = sample_episode(truth[(r.task_id, r.seed)], r.seed, Perturbations.parse(""))
        own_targets.append(tuple(t.obj for t in setup.task.targets))
    # a told task that names the own targets among others (e.g. "the can" among cans) also places them
    same = np.array([set(o) <= set(w[1]) for w, o in zip(went_for, own_targets, strict=True)])
    sr = np.array([r.success for r in recs])
    assert sr.mean() <= same.mean() + 1e-9 < 0.7  # at most chance, and chance is well below own
    assert not (sr & ~same).any()  # never succeeds by doing another task's objects
