"""Evaluation seeds are drawn once per work folder and recorded (`ervla.eval.seeds`), never one fixed range a
recipe could be tuned on; a folder evaluated before the record keeps the former range so its caches hit."""

from __future__ import annotations

import json

import pytest

from ervla.eval.seeds import EVAL_SEED_RANGE, LEGACY_EVAL_SEED, folder_eval_seed, has_cached_evaluations
from ervla.experiments.stages import eval_seed_of


def test_a_folder_draws_its_range_once_and_every_later_call_reads_it(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sa = folder_eval_seed(a)
    assert EVAL_SEED_RANGE[0] <= sa < EVAL_SEED_RANGE[1]
    want = {"seed": sa, "drawn_from": list(EVAL_SEED_RANGE), "task_seeds": "distinct"}
    assert json.loads((a / "eval_seed.json").read_text()) == want
    assert folder_eval_seed(a) == sa == folder_eval_seed(a, legacy_if_evaluated=True)  # the record wins
    assert folder_eval_seed(b) != sa  # another folder, another range (a 1-in-10^9 collision)


def test_a_given_seed_is_used_as_is_and_not_recorded(tmp_path):
    assert folder_eval_seed(tmp_path, given=7) == 7 and not (tmp_path / "eval_seed.json").exists()
    with pytest.raises(ValueError, match="non-negative"):
        folder_eval_seed(tmp_path, given=-1)


def test_a_folder_with_earlier_evaluations_keeps_the_former_range(tmp_path):
    study = tmp_path / "study"
    assert not has_cached_evaluations(study)
    (study / "row-s0" / "train" / "eval").mkdir(parents=True)
    (study / "row-s0" / "train" / "eval" / "no-cot-0123.json").write_text("{}")
    assert has_cached_evaluations(study)
    assert folder_eval_seed(study, None, legacy_if_evaluated=True) == LEGACY_EVAL_SEED
    assert json.loads((study / "eval_seed.json").read_text())["seed"] == LEGACY_EVAL_SEED
    fresh = tmp_path / "fresh"
    assert folder_eval_seed(fresh, None, legacy_if_evaluated=True) >= EVAL_SEED_RANGE[0]  # nothing cached
    other = tmp_path / "other"
    (other / "r" / "eval").mkdir(parents=True)
    (other / "r" / "eval" / "x.json").write_text("{}")
    assert folder_eval_seed(other) >= EVAL_SEED_RANGE[0]  # without the switch: drawn whatever is cached


def test_a_broken_record_is_refused_by_name(tmp_path):
    (tmp_path / "eval_seed.json").write_text('{"seed": "soon"}')
    with pytest.raises(ValueError, match=r"eval_seed\.json.*delete it"):
        folder_eval_seed(tmp_path)
    (tmp_path / "eval_seed.json").write_text("not json")
    with pytest.raises(ValueError, match="not an eval-seed record"):
        folder_eval_seed(tmp_path)


def test_study_settings_without_a_folder_seed_use_the_former_range():
    from types import SimpleNamespace

    assert eval_seed_of(SimpleNamespace(eval_seed=None)) == LEGACY_EVAL_SEED
    assert eval_seed_of(SimpleNamespace(eval_seed=123_456_789)) == 123_456_789


def test_a_recorded_folder_is_not_searched_again(tmp_path, monkeypatch):
    """The record is read first: the tree walk for cached evaluations runs only while a folder has none."""
    import ervla.eval.seeds as seeds

    first = folder_eval_seed(tmp_path, legacy_if_evaluated=True)

    def walk(folder):
        raise AssertionError("searched a folder that has a record")

    monkeypatch.setattr(seeds, "has_cached_evaluations", walk)
    assert folder_eval_seed(tmp_path, legacy_if_evaluated=True) == first


def _target_poses(cfg):
    """(task id, episode seed) -> the target's (x, y, yaw) for every episode `cfg` runs (layouts only)."""
    from ervla.envs.tabletop.layout import sample_episode

    out = {}
    for _, spec, seed in cfg.jobs():
        obj = sample_episode(spec, seed).layout.objects[0]  # the basic tier's only object: the target
        out[(spec.task_id, seed)] = (round(obj.xy[0], 6), round(obj.xy[1], 6), round(obj.yaw, 6))
    return out


def test_shared_seeds_give_every_task_the_same_layout_and_distinct_ones_do_not():
    """Why the field exists: under "shared" an episode seed places the target at one spot and heading in every
    task of a tier (5 tasks x 3 seeds = 3 layouts); "distinct" gives every episode its own."""
    from ervla.eval.config import EvalConfig

    shared = _target_poses(
        EvalConfig(tasks="drawer/basic", episodes=3, seed=499_988_811, task_seeds="shared")
    )
    assert len(shared) == 15 and len(set(shared.values())) == 3
    distinct = _target_poses(EvalConfig(tasks="drawer/basic", episodes=3, seed=499_988_811))
    assert len(distinct) == 15 and len(set(distinct.values())) == 15
    # the seeds: consecutive blocks per task, none reused, the first task's block the same as under "shared"
    seeds = [s for (_, s) in distinct]
    assert seeds == list(range(499_988_811, 499_988_811 + 15))
    assert [s for (t, s) in shared if t == "drawer/basic/blue_car"] == seeds[:3]


def test_the_seeds_of_a_task_do_not_depend_on_the_perturbation_setting():
    """Settings stay paired: each task runs the same seeds with and without a perturbation."""
    from ervla.eval.config import EvalConfig

    jobs = EvalConfig(tasks="clearing/basic", episodes=2, seed=10, perturbations="none;camera=1").jobs()
    by_setting: dict[str, list] = {}
    for setting, spec, seed in jobs:
        by_setting.setdefault(setting, []).append((spec.task_id, seed))
    assert len(by_setting) == 2 and len({tuple(v) for v in by_setting.values()}) == 1
    with pytest.raises(ValueError, match="task_seeds='some' unknown; choose from distinct, shared"):
        EvalConfig(task_seeds="some")


def test_a_folder_records_how_its_tasks_share_seeds_and_an_older_record_stays_shared(tmp_path):
    from ervla.eval.seeds import folder_task_seeds

    new = tmp_path / "new"
    assert folder_task_seeds(new) == "distinct"  # no record yet: a new folder
    folder_eval_seed(new)
    assert folder_task_seeds(new) == "distinct"
    old = tmp_path / "old"
    old.mkdir()
    (old / "eval_seed.json").write_text(
        '{"seed": 5, "drawn_from": [1000000, 1000000000]}'
    )  # before the field
    assert folder_task_seeds(old) == "shared" and folder_eval_seed(old) == 5
    study = tmp_path / "study"  # a legacy study folder keeps its caches' protocol
    (study / "r" / "eval").mkdir(parents=True)
    (study / "r" / "eval" / "x.json").write_text("{}")
    folder_eval_seed(study, legacy_if_evaluated=True)
    assert folder_task_seeds(study) == "shared"
    (old / "eval_seed.json").write_text('{"seed": 5, "task_seeds": "mixed"}')
    with pytest.raises(ValueError, match="task_seeds 'mixed' is not one of"):
        folder_task_seeds(old)


def test_study_evaluations_key_task_seeds_only_off_the_former_protocol():
    """A study's settings without the field evaluate "shared" under the cache key they always had (the
    fields a key held before task_seeds existed); a "distinct" one is another evaluation."""
    from types import SimpleNamespace

    from ervla.experiments import stages

    base = dict(tasks="clearing/basic", layout_spread=1.0, execute_steps=4, perturbations="", num_envs=1,
                noise_scale=0.0, eval_seed=7)  # fmt: skip
    keys = [stages.evaluation_key(SimpleNamespace(**base, **extra), "no_cot", 2, None)
            for extra in ({}, {"task_seeds": "shared"}, {"task_seeds": "distinct"})]  # fmt: skip
    former = {"mode": "no_cot", "episodes": 2, "seed": 7, "tasks": "clearing/basic", "layout_spread": 1.0,
              "max_steps": None, "execute_steps": 4, "perturbations": "", "num_envs": 1,
              "noise_scale": 0.0}  # fmt: skip
    assert keys[0] == keys[1] == former
    assert keys[2] == {**former, "task_seeds": "distinct"}
    cfg = stages.study_eval_config(SimpleNamespace(**base), 2, None)
    assert cfg.task_seeds == "shared"
