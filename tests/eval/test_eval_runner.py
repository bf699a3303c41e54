"""The closed-loop runner against policies whose outcome is known: the scripted expert and a do-nothing."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.eval import EvalConfig, ExpertPolicy, evaluate
from ervla.eval.config import parse_max_steps, parse_perturbation_settings

TASKS = "drawer/basic/blue_car,clearing/basic/empty_can"


class ZeroPolicy:
    """Zero motion, gripper command 0, in chunks of 5."""

    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1

    def infer(self, obs):
        assert set(obs) == {"images", "instruction", "state"}
        assert obs["instruction"] and np.asarray(obs["state"]).ndim == 1
        return {"actions": np.zeros((5, 7), np.float32)}


@pytest.fixture(scope="module")
def expert_result():
    return evaluate(ExpertPolicy, EvalConfig(tasks=TASKS, episodes=1, seed=3, render=False, progress=False))


def test_expert_succeeds(expert_result):
    recs = expert_result.records
    assert [r.task_id for r in recs] == TASKS.split(",")
    assert all(r.success and r.progress == 1.0 for r in recs)
    assert [r.family for r in recs] == ["drawer", "clearing"] and {r.tier for r in recs} == {"basic"}
    # a seed range per task: task k's episode 0 is seed 3 + k
    assert [r.seed for r in recs] == [3, 4] and all(r.perturbations == "none" and r.steps > 0 for r in recs)
    s = expert_result.summary()["overall"]
    assert s["success_rate"] == 1.0 and s["progress_score"] == 1.0


def test_zero_policy_fails_with_same_seeds(expert_result):
    pol = ZeroPolicy()
    cfg = EvalConfig(tasks=TASKS, episodes=1, seed=3, render=False, progress=False, stall_steps=0)
    res = evaluate(pol, cfg)
    assert [(r.task_id, r.seed) for r in res.records] == [(r.task_id, r.seed) for r in expert_result.records]
    assert all(not r.success and r.progress == 0.0 for r in res.records)
    assert [r.steps for r in res.records] == [400, 240]  # the env's budget, not the policy, ends them
    assert [r.queries for r in res.records] == [80, 48]  # chunks of 5 executed whole
    assert [(r.stop, r.budget) for r in res.records] == [("budget", 400), ("budget", 240)]
    assert pol.resets == 2
    s = res.summary()["overall"]
    assert s["success_rate"] == 0.0 and s["progress_score"] == 0.0


def test_execute_steps_and_tier_budget():
    pol = ZeroPolicy()
    cfg = EvalConfig(tasks="clearing/basic/empty_can", render=False, progress=False,
                     max_steps={"basic": 7}, execute_steps=2)  # fmt: skip
    (r,) = evaluate(pol, cfg).records
    assert r.steps == 7 and r.queries == 4


def test_same_seed_identical_records():
    cfg = EvalConfig(tasks="clearing/basic/empty_can", episodes=2, seed=11, render=False, progress=False,
                     perturbations="none;robot_init=1,layout=1")  # fmt: skip
    a, b = evaluate(ExpertPolicy, cfg).records, evaluate(ExpertPolicy, cfg).records
    assert a == b
    assert [(r.seed, r.perturbations) for r in a] == [
        (11, "none"), (12, "none"), (11, "robot_init=1,layout=1"), (12, "robot_init=1,layout=1")
    ]  # fmt: skip
    assert a[0].steps != a[2].steps  # the perturbation changed the episode


def test_rendered_images_and_video(tmp_path):
    seen = []

    class Spy(ExpertPolicy):
        def infer(self, obs):
            seen.append({k: v.shape for k, v in obs["images"].items()})
            return super().infer(obs)

    cfg = EvalConfig(tasks="clearing/basic/empty_can", image_size=(48, 64), cameras=("front", "wrist"),
                     save_videos=True, video_dir=tmp_path, progress=False)  # fmt: skip
    (r,) = evaluate(Spy, cfg).records
    assert r.success
    assert seen[0] == {"front": (48, 64, 3), "wrist": (48, 64, 3)}
    assert r.video is not None and r.video.endswith(".mp4")
    from pathlib import Path

    assert Path(r.video).stat().st_size > 1000


def test_config_validation_and_parsing():
    assert parse_perturbation_settings("") == ("",)
    assert parse_perturbation_settings("none; camera=0.5") == ("", "camera=0.5")
    assert parse_max_steps("") is None and parse_max_steps("40") == 40
    assert parse_max_steps("basic=3,long_horizon=9") == {"basic": 3, "long_horizon": 9}
    with pytest.raises(ValueError, match="tiers"):
        EvalConfig(max_steps={"hard": 3})
    with pytest.raises(ValueError, match="axis"):
        EvalConfig(perturbations="wind=1")
    with pytest.raises(ValueError, match="video_dir"):
        EvalConfig(save_videos=True)
    with pytest.raises(KeyError):
        EvalConfig(tasks="nope").task_specs()
    assert len(EvalConfig(tasks="drawer/basic,drawer/basic/blue_car").task_specs()) == 5


def test_bad_actions_are_refused():
    class Bad(ZeroPolicy):
        def infer(self, obs):
            return {"actions": np.zeros((2, 3), np.float32)}

    with pytest.raises(ValueError, match="shape"):
        evaluate(Bad(), EvalConfig(tasks="clearing/basic/empty_can", render=False, progress=False))


def test_cli_expert(tmp_path, capsys):
    from ervla.eval.cli import EvalArgs, run_eval
    from ervla.eval.report import load_report

    args = EvalArgs(expert=True, tasks="clearing/basic/bottle", episodes=1, image_size=(32, 32),
                    out=tmp_path, progress=False)  # fmt: skip
    assert run_eval(args) == 0
    rep = load_report(tmp_path)
    assert rep["summary"]["overall"]["success_rate"] == 1.0
    assert (tmp_path / "sr_ps_by_tier.png").is_file()
    assert "overall" in capsys.readouterr().out
    with pytest.raises(ValueError, match="exactly one"):
        run_eval(EvalArgs(out=tmp_path))


def test_the_runners_action_width_is_the_tabletop_worlds():
    """runner.ACTION_DIM is a copy (the runner does not import mujoco's world); it must not drift."""
    from ervla.envs.tabletop.world import ACTION_DIM
    from ervla.eval import runner

    assert runner.ACTION_DIM == ACTION_DIM
