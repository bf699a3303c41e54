"""The tabletop protocol record (`ervla.eval.protocol`): one standard, defined once; every `ervla eval`
report on the embedded suite records the protocol that produced it and prints "standard" or the list of
deviations, and says where the snapping / clipping in force came from."""

from __future__ import annotations

from dataclasses import replace

from ervla.cli import main
from ervla.eval import load_report
from ervla.eval.config import EvalConfig
from ervla.eval.protocol import STANDARD, TabletopProtocol, merged_deviations, protocol_line, protocol_record

CAN = "clearing/basic/empty_can"
QUICK = ["--episodes", "1", "--max-steps", "6", "--image-size", "24", "24", "--no-progress"]
PAPER = {"head": "flow", "mode": "no_cot", "noise_scale": 1.0, "euler_steps": 10, "snap_binary": False,
         "clip_actions": False, "model_type": "ervla"}  # fmt: skip


def test_the_standard_has_no_deviations_and_each_departure_is_named():
    assert STANDARD.deviations() == []
    cfg = EvalConfig(tasks="all", episodes=10, seed=0, layout_spread=1.0)
    rec = protocol_record(cfg, PAPER, None)
    assert rec["standard"] and rec["deviations"] == [] and rec["task_count"] == 40
    assert rec["tiers"] == ["basic", "distractors", "semantic", "long_horizon"]
    assert rec["seeds"] == "0-399 (10 per task)" and rec["task_seeds"] == "distinct"
    shared = protocol_record(replace(cfg, task_seeds="shared"), PAPER, None)
    assert shared["seeds"] == "0-9" and shared["deviations"] == [
        "shared episode seeds across tasks (standard distinct: a range per task)"
    ]
    assert rec["post_processing"] == "the paper's: neither snapping nor clipping"
    assert protocol_line(rec).startswith("protocol: standard (tabletop: 40 tasks, 10 episodes per task")
    dev = TabletopProtocol(
        tasks="clearing/basic", episodes=3, seed=100_000, perturbations="robot_init=0.03", layout_spread=0.0,
        execute_steps=4, head="choice", mode="cot", noise_scale=0.0, noise_draw="episode", euler_steps=5,
        snap_binary=True, clip_actions=True,
    ).deviations()  # fmt: skip
    assert dev == [
        "tasks clearing/basic (5 of the 40 tasks; standard: all)",
        "3 episodes per task (standard 10)",
        "episode seeds from 100000 (standard from 0)",
        "perturbations robot_init=0.03 (standard: none)",
        "layout spread 0 (standard 1, randomized)",
        "4 actions executed per query (standard: the whole chunk)",
        "choice head (standard: the DiT flow head)",
        "mode cot (standard no_cot)",
        "noise scale 0 (standard 1)",
        "flow noise drawn once per episode (standard: a fresh draw per chunk)",
        "5 Euler steps (standard 10)",
        "gripper snapping on (standard off: the paper and openpi do neither)",
        "action clipping on (standard off: the paper and openpi do neither)",
    ]
    # the same tasks named another way are the same task set
    assert TabletopProtocol(tasks="drawer,clearing").deviations() == []


def test_snapping_and_clipping_say_where_they_came_from():
    cfg = EvalConfig(tasks=CAN)
    on = {**PAPER, "snap_binary": True, "clip_actions": True}
    saved_on = {"checkpoint": "c", "fingerprint": "f", "saved": {"snap_binary": True, "clip_actions": True}}
    assert protocol_record(cfg, on, saved_on)["post_processing"].startswith(
        "the checkpoint recipe's own: snapping and clipping"
    )
    flagged = protocol_record(cfg, PAPER, saved_on)["post_processing"]
    assert flagged.startswith(
        "set by flag: neither snapping nor clipping (the checkpoint saved snap_binary=True"
    )
    assert (
        merged_deviations([protocol_record(cfg, on, saved_on), protocol_record(cfg, PAPER, None)])
        == (protocol_record(cfg, on, None)["deviations"])
    )


def test_eval_reports_record_the_protocol_and_print_its_line(tiny_policy_dir, tmp_path, capsys):
    """report.json of a checkpoint run holds the protocol (settings, checkpoint fingerprint, where snapping
    came from, the deviations) and the printed report says whether it is the standard protocol."""
    base = ["eval", "--checkpoint", str(tiny_policy_dir), "--tasks", CAN, *QUICK, "--references", ""]
    assert (
        main([*base, "--out", str(tmp_path / "a"), "--snap-binary", "False", "--noise-draw", "episode"]) == 0
    )
    proto = load_report(tmp_path / "a")["protocol"]
    assert proto["noise_draw"] == "episode"
    assert "flow noise drawn once per episode (standard: a fresh draw per chunk)" in proto["deviations"]
    assert proto["benchmark"] == "tabletop" and proto["standard"] is False
    assert proto["checkpoint"] == str(tiny_policy_dir) and len(proto["fingerprint"]) == 64
    assert proto["head"] == "flow" and proto["mode"] == "no_cot" and proto["euler_steps"] == 10
    assert proto["snap_binary"] is False and proto["clip_actions"] is True  # the fixture saved both on
    assert proto["post_processing"].startswith("set by flag: clipping (the checkpoint saved snap_binary=True")
    assert "1 episodes per task (standard 10)" in proto["deviations"]
    assert "24 x 24 px cameras (standard 128 x 128)" in proto["deviations"]
    assert "action clipping on (standard off: the paper and openpi do neither)" in proto["deviations"]
    out = capsys.readouterr().out
    assert "protocol: NOT the embedded benchmark's standard: tasks clearing/basic/empty_can" in out


def test_expert_reports_record_the_protocol_without_policy_settings(tmp_path):
    assert main(["eval", "--expert", "--tasks", CAN, *QUICK, "--references", "", "--out", str(tmp_path)]) == 0
    proto = load_report(tmp_path)["protocol"]
    assert proto["head"] is None and proto["checkpoint"] is None
    assert proto["post_processing"] == "none (not a checkpoint policy)"
    assert not any("head" in d or "snapping" in d for d in proto["deviations"])


def test_protocol_record_reads_replaced_configs():
    cfg = replace(EvalConfig(tasks="all", episodes=10), execute_steps=None)
    assert protocol_record(cfg, None, None)["standard"]


def test_study_evaluations_act_with_the_checkpoints_saved_snapping_and_record_it(
    tiny_policy_dir, tmp_path, monkeypatch
):
    """A study evaluates a checkpoint with what it saved (a paper preset: neither snapping nor clipping);
    it built a whole PolicyConfig, whose defaults (both on) replaced the saved ones. Its protocol record,
    read from the files alone, equals what the loaded policy acts with."""
    from types import SimpleNamespace

    import ervla.eval.runner as runner
    from ervla.eval.config import EvalResult
    from ervla.eval.protocol import acting_settings
    from ervla.experiments import stages
    from ervla.policy import ErvlaPolicy, read_saved_config

    ckpt = tmp_path / "run" / "checkpoints" / "step-1"
    paper = replace(read_saved_config(tiny_policy_dir), snap_binary=False, clip_actions=False)
    ErvlaPolicy.load(tiny_policy_dir, cfg=paper).save(ckpt)
    seen = {}

    def fake_evaluate(policy, cfg):
        seen["policy"], seen["cfg"] = policy, cfg
        return EvalResult(cfg)

    monkeypatch.setattr(runner, "evaluate", fake_evaluate)
    args = SimpleNamespace(
        tasks=CAN, layout_spread=0.0, execute_steps=4, perturbations="", num_envs=1, noise_scale=0.0,
        eval_seed=None,
    )  # fmt: skip
    # cached_only (benchmarks/semantic.py --cached-only): nothing evaluated yet -> None, and nothing runs
    assert stages.evaluate_checkpoint(args, ckpt, "no_cot", 2, 6, cached_only=True) is None and not seen
    assert stages.evaluate_checkpoint(args, ckpt, "no_cot", 2, 6) == []
    seen_first = dict(seen)
    seen.clear()
    assert stages.evaluate_checkpoint(args, ckpt, "no_cot", 2, 6, cached_only=True) == [] and not seen
    seen.update(seen_first)
    # the cache records its wall time, which the study's cost line sums per run folder; an older cache
    # without one is counted, untimed
    wall, timed, n = stages.evaluation_wall_s(ckpt.parent.parent)
    assert (timed, n) == (1, 1) and wall >= 0.0
    (ckpt.parent.parent / "eval" / "old.json").write_text('{"records": []}')
    assert stages.evaluation_wall_s(ckpt.parent.parent)[1:] == (1, 2)
    cfg = seen["policy"].cfg
    assert cfg.snap_binary is False and cfg.clip_actions is False and cfg.noise_scale == 0.0
    proto = stages.checkpoint_protocol(args, ckpt, "no_cot", 2, 6)
    acting = acting_settings(seen["policy"])
    assert {k: proto[k] for k in acting if k != "model_type"} == {
        k: v for k, v in acting.items() if k != "model_type"
    }
    assert proto["post_processing"] == "the paper's: neither snapping nor clipping"
    assert proto["seeds"] == "100000-100001" and proto["fingerprint"] == seen["policy"].fingerprint
    assert "noise scale 0 (standard 1)" in proto["deviations"]
