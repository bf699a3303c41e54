"""A killed evaluation continues from its finished episodes: each episode's record is written at once
(atomically) to a record folder, and the same evaluation rerun runs only what is missing."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ervla.eval import EvalConfig, ExpertPolicy, evaluate

CFG = EvalConfig(
    tasks="clearing/basic/red_can", episodes=3, seed=40, render=False, progress=False, max_steps=30
)


class Killed(RuntimeError):
    pass


def test_an_evaluation_killed_halfway_and_rerun_gives_the_uninterrupted_report(tmp_path):
    whole = evaluate(ExpertPolicy, CFG)
    built = []

    def dies_in_the_second_episode(env):
        built.append(env)
        if len(built) == 2:
            raise Killed("the process was killed here")
        return ExpertPolicy(env)

    folder = tmp_path / "episodes"
    with pytest.raises(Killed):
        evaluate(dies_in_the_second_episode, CFG, record_dir=folder)
    assert len(list(folder.glob("episode-*.json"))) == 1  # the finished episode survived
    ran = []

    def counting(env):
        ran.append(env)
        return ExpertPolicy(env)

    resumed = evaluate(counting, CFG, record_dir=folder)
    assert len(ran) == 2  # only the two missing episodes ran
    assert [r.to_dict() for r in resumed.records] == [r.to_dict() for r in whole.records]
    assert resumed.summary() == whole.summary()
    again = evaluate(counting, CFG, record_dir=folder)  # everything recorded: nothing runs
    assert len(ran) == 2 and [r.to_dict() for r in again.records] == [r.to_dict() for r in whole.records]


def test_records_of_another_evaluation_are_refused_by_name(tmp_path):
    folder = tmp_path / "episodes"
    evaluate(ExpertPolicy, replace(CFG, episodes=1), record_dir=folder)
    with pytest.raises(ValueError, match="records another evaluation"):
        evaluate(ExpertPolicy, replace(CFG, episodes=1, seed=41), record_dir=folder)


def test_episodes_spread_over_a_local_ray_merge_into_the_one_process_report(tmp_path):
    """Two Ray workers, each with its own policy, share the episodes; the merged report equals the
    one-process run's, and a rerun over the same record folder runs nothing."""
    from ervla.eval.distributed import evaluate_distributed

    cfg = replace(CFG, episodes=4)
    whole = evaluate(ExpertPolicy, cfg)
    folder = tmp_path / "episodes"
    merged = evaluate_distributed(ExpertPolicy, cfg, folder, workers=2, executor="ray")
    assert [r.to_dict() for r in merged.records] == [r.to_dict() for r in whole.records]
    assert len(list(folder.glob("episode-*.json"))) == 4
    stamp = {f.name: f.stat().st_mtime_ns for f in folder.iterdir()}
    again = evaluate_distributed(ExpertPolicy, cfg, folder, workers=2, executor="ray")
    assert {f.name: f.stat().st_mtime_ns for f in folder.iterdir()} == stamp  # nothing ran again
    assert again.summary() == whole.summary()
