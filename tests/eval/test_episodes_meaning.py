"""--episodes is a total in `ervla sim generate` (the dataset's size, as LeRobot's record counts it) and per
task and perturbation setting in `ervla eval` (as LIBERO's protocol and openpi count it): both help texts
say which, and both commands log the total that will run before they start (issue 29 item 8)."""

from __future__ import annotations

import logging

import pytest

from ervla.cli import main

QUICK = ["--episodes", "1", "--max-steps", "6", "--image-size", "24", "24", "--no-progress"]


def test_eval_logs_the_total_its_per_task_episodes_make(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    tasks = "clearing/basic/empty_can,clearing/basic/red_can"
    argv = ["eval", "--expert", "--tasks", tasks, *QUICK, "--perturbations", "none;lighting=1",
            "--references", "", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 0
    assert "4 episodes in all: --episodes 1 per task and perturbation setting x 2 tasks x 2 settings" in (
        caplog.messages
    )


def test_generate_logs_that_its_episodes_are_the_total(tmp_path, caplog, monkeypatch):
    import ervla.data.lerobot
    from ervla.envs.tabletop.generate import GenerateArgs, generate

    caplog.set_level(logging.INFO)
    monkeypatch.setattr(ervla.data.lerobot, "write_lerobot_dataset", lambda episodes, out, **kw: out)
    generate(GenerateArgs(tasks="drawer/basic", episodes=7, out=tmp_path / "ds"))  # nothing simulated
    assert any(
        m.startswith(
            "generating 7 demonstrations in total (--episodes is the dataset's size, not a count per task: "
            "its 5 tasks take turns, 2 or 1 each) of drawer/basic"
        )
        for m in caplog.messages
    ), caplog.messages


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["eval"], "episodes PER TASK and perturbation setting, as LIBERO's protocol and openpi count "
                   "them (not a total as in `ervla sim generate`)"),
        (["sim", "generate"], "demonstrations in total: the dataset's size"),
    ],
)  # fmt: skip
def test_help_says_what_episodes_counts(argv, needle, capsys):
    with pytest.raises(SystemExit):
        main([*argv, "--help"])
    assert needle in " ".join(capsys.readouterr().out.split())
