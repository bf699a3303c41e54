"""A LIBERO task the scripted expert cannot do (a TurnOff goal here) is reported as unsupported
and the run goes on (it aborted the whole evaluation); nothing ran at all is an error. LIBERO itself is not
needed: a fake env in place of the worker process, fake tasks in place of the suite's."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ervla.cli import main
from ervla.envs.libero.suites import LiberoTask

# task index -> goal predicates: 0 has no expert behaviour (TurnOff), 1 and 2 are run by a stand-in policy
GOALS = {0: [["turnoff", "flat_stove"]], 1: [["on", "bowl", "plate"]], 2: [["on", "cup", "plate"]]}


def _tasks(selector: str, python=None) -> tuple[LiberoTask, ...]:
    lo, _, hi = selector.split("/")[1].partition("-")  # "libero_goal/0-2" or "libero_goal/1"
    picked = range(int(lo), int(hi or lo) + 1)
    return tuple(LiberoTask("libero_goal", i, f"task{i}", f"do task {i}", f"/x/{i}.bddl", f"/x/{i}.npz")
                 for i in picked)  # fmt: skip


class FakeEnv:
    """LiberoWorkerEnv's surface: an episode succeeds at its second step."""

    max_steps = 5

    def __init__(self, task, cfg, python=None):
        self.task, self.t = task, 0

    def _info(self, done: bool) -> dict:
        return {"progress": float(done), "success": done, "instruction": self.task.language}

    def reset(self, seed=0):
        self.t = 0
        return {"images": {}, "state": np.zeros(8, np.float32)}, self._info(False)

    def step(self, action):
        self.t += 1
        return (
            {"images": {}, "state": np.zeros(8, np.float32)},
            0.0,
            self.t >= 2,
            False,
            self._info(self.t >= 2),
        )

    def privileged(self, obstacles: bool = False) -> dict:
        return {"goal": GOALS[self.task.index], "subtasks": {}, "objects": {}, "regions": {}}

    def close(self) -> None:
        pass


class StandIn:
    """Any policy that can attempt the task (the real expert needs LIBERO's object boxes)."""

    views = ()

    def reset(self) -> None:
        pass

    def infer(self, obs) -> dict:
        return {"actions": np.zeros((1, 7), np.float32)}


@pytest.fixture
def fake_libero(monkeypatch):
    import ervla.envs.libero.expert
    import ervla.envs.libero.worker

    real = ervla.envs.libero.expert.LiberoExpertPolicy
    monkeypatch.setattr(ervla.envs.libero.worker, "LiberoWorkerEnv", FakeEnv)
    monkeypatch.setattr(ervla.envs.libero.worker, "resolve_tasks_anywhere", _tasks)
    # the real expert where it has no behaviour (so its own refusal is what is tested), a stand-in elsewhere
    monkeypatch.setattr(ervla.envs.libero.expert, "LiberoExpertPolicy",
                        lambda env: real(env) if env.task.index == 0 else StandIn())  # fmt: skip


def test_an_unsupported_task_is_reported_and_the_others_run(fake_libero, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["eval", "--expert", "--tasks", "libero_goal/0-2", "--episodes", "2", "--no-progress"]
    assert main([*argv, "--out", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert sorted({r["task_id"] for r in rep["records"]}) == ["libero_goal/1", "libero_goal/2"]
    assert len(rep["records"]) == 4 and rep["summary"]["overall"]["success_rate"] == 1.0
    assert list(rep["unsupported"]) == ["libero_goal/0"]
    assert "handle (In|On obj target)" in rep["unsupported"]["libero_goal/0"]
    printed = capsys.readouterr().out
    assert (
        "1 of 3 tasks unsupported, not in SR / PS:\n  libero_goal/0: unsupported: the LIBERO expert"
        in printed
    )


def test_nothing_ran_is_an_error_naming_why(fake_libero, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "--expert", "--tasks", "libero_goal/0", "--episodes", "1", "--no-progress",
                 "--out", str(out)]) == 2  # fmt: skip
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error: ")]
    assert len(err) == 1 and err[0].startswith(
        "error: none of the 1 task(s) ran; libero_goal/0: unsupported: the LIBERO experts handle"
    )
    assert not (out / "report.json").exists()


def test_the_expert_names_an_unsupported_goal_as_such():
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.envs.libero.suites import UnsupportedTask

    env = FakeEnv(_tasks("libero_goal/0")[0], None)
    with pytest.raises(UnsupportedTask, match=r"this task's goal is \[\['turnoff', 'flat_stove'\]\]"):
        LiberoExpertPolicy(env).infer({})


def _benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "libero.py"
    spec = importlib.util.spec_from_file_location("libero_benchmark", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_benchmark_lists_unsupported_tasks_and_fails_only_when_nothing_ran(fake_libero, capsys):
    bench = _benchmark()
    flags = ["--suites", "libero_goal", "--inits", "2", "--speed-steps", "0"]
    assert bench.main([*flags, "--tasks", "0-1"]) == 0
    out = capsys.readouterr().out
    assert "unsupported: the LIBERO experts handle" in out
    assert "libero_goal total: 2/2 = 100% (1 of 2 tasks unsupported, not counted)" in out
    assert bench.main([*flags, "--tasks", "0"]) == 1
    assert "nothing ran" in capsys.readouterr().err
