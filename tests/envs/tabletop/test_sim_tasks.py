"""The task suite mirrors the paper's table and every task resolves to well-defined targets."""

from __future__ import annotations

import pytest

import ervla.envs.tabletop as sim
from ervla.envs.tabletop.catalog import CATALOG
from ervla.envs.tabletop.layout import sample_episode
from ervla.envs.tabletop.perturb import Perturbations
from ervla.envs.tabletop.tasks import TASKS, resolve_tasks, tier_tasks


def test_five_instructions_per_family_and_tier():
    assert len(TASKS) == 40
    for family in sim.FAMILIES:
        for tier in sim.TIERS:
            tasks = tier_tasks(family, tier)
            assert len(tasks) == 5, (family, tier)
            assert len({t.instruction for t in tasks}) >= 4  # distinct wording (two may share text)
            assert all(t.task_id.startswith(f"{family}/{tier}/") for t in tasks)


def test_paper_instructions_are_in_the_suite():
    instructions = {t.instruction for t in TASKS.values()}
    for text in (
        "Put the blue toy car into the drawer.",
        "Put the empty can into the basket.",
        "Put away the object that is not a fruit.",
        "Put the toy into the lower drawer.",
        "Put the toy into the drawer above the lower one.",
        "Remove the item that should be thrown away.",
        "This table is too messy.",
        "Put all toy cars into the upper drawer while leaving the fruits on the table.",
        "Clear all waste items from the table and place them into the basket.",
        "Put the non-toy items into the upper drawer, and put the toys into the second drawer.",
    ):
        assert text in instructions


def test_catalog_has_the_object_classes():
    cats = {k.category for k in CATALOG.values()}
    assert cats == {"toy_car", "fruit", "can", "bottle"}
    assert len({k.color for k in CATALOG.values() if k.category == "toy_car"}) >= 4
    assert len({k.name for k in CATALOG.values()}) == len(CATALOG)  # names are unique


@pytest.mark.parametrize("task_id", sorted(TASKS))
def test_every_task_resolves_on_several_seeds(task_id):
    spec = TASKS[task_id]
    for seed in range(4):
        setup = sample_episode(spec, seed)
        names = [o.name for o in setup.layout.objects]
        assert len(set(names)) == len(names)
        targets = setup.task.targets
        assert targets and all(t.obj in names for t in targets)
        if spec.tier != "long_horizon":  # singular instructions name exactly one object
            assert len(targets) == 1, (task_id, seed, names)
        else:
            assert len(targets) >= 2 or len(set(t.receptacle for t in targets)) >= 2
        if spec.tier == "basic":  # clean scenes
            assert len(names) == 1
        if spec.tier in ("distractors", "semantic"):
            assert len(names) >= 2


def test_left_selection_picks_the_leftmost_can():
    spec = TASKS["clearing/semantic/left_can"]
    for seed in range(10):
        setup = sample_episode(spec, seed)
        cans = [o for o in setup.layout.objects if o.kind.startswith("can/")]
        (target,) = setup.task.targets
        best = max(cans, key=lambda o: o.xy[1])
        assert target.obj == best.name
        assert all(best.xy[1] - o.xy[1] >= 0.08 for o in cans if o is not best)  # unambiguous


def test_extra_distractors_never_change_the_targets():
    for task_id in (
        "drawer/semantic/not_fruit",
        "clearing/semantic/thrown_away",
        "drawer/long_horizon/cars_upper_keep_fruit",
    ):
        spec = TASKS[task_id]
        for seed in range(6):
            base = sample_episode(spec, seed)
            pert = sample_episode(spec, seed, Perturbations(layout=1.0))
            assert len(pert.layout.objects) > len(base.layout.objects)
            assert pert.task.targets == base.task.targets
            assert pert.task.keep == base.task.keep


def test_task_names_resolve_and_errors_name_the_options():
    assert len(resolve_tasks("drawer/basic")) == 5
    assert len(resolve_tasks("clearing")) == 20
    assert len(resolve_tasks("all")) == 40
    with pytest.raises(KeyError, match="families"):
        resolve_tasks("kitchen/basic")
