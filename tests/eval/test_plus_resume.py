"""A LIBERO-Plus evaluation survives a kill: the driver records each episode the client reports as it ends
(the in-process LIBERO evaluation's record files, `ervla.eval.libero.protocol.EpisodeRecords`), and the
same call rerun tells the client which episodes are recorded, so it runs only the others and the report
equals an uninterrupted run's; a record folder of another config or policy is refused by name.

The real driver, policy server and client script run (plus_client.py as a subprocess, in this venv);
only LIBERO-Plus itself is faked: a `liberoplus` package on PYTHONPATH with a task map, bddl files, init
files and an env whose episode succeeds once the summed first action reaches the init state's threshold.
The live benchmark runs in tests/libero/test_libero_plus.py (needs .libero/plus-venv)."""

from __future__ import annotations

import io
import json
import pickle
import sys
import zipfile
from dataclasses import replace

import numpy as np
import pytest

from ervla.eval.libero import plus

SUITE = "libero_object"
TASKS = {  # name -> family (the base task, whose init file it reads, is the name before "_view_" etc.)
    "pick_soup_view_0_0_100_2_4_initstate_0": "camera",
    "pick_milk_view_0_0_100_1_1_initstate_0": "camera",
    "pick_soup_language_2_view_0_0_100_0_0_initstate_0": "language",
    "pick_milk_add_3": "layout",
}
THRESHOLDS = {"pick_soup": [1.0, 9.0, 2.0], "pick_milk": [9.0, 1.5, 9.0], "pick_milk_add_3": [2.5]}

ENV_PY = '''
import os
from pathlib import Path

import numpy as np

_STARTS = 0


class OffScreenRenderEnv:
    """success once the summed first action dim reaches the init state's threshold (state[0])"""

    def __init__(self, bddl_file_name, camera_heights, camera_widths):
        self.name, self.size = Path(bddl_file_name).stem, camera_heights
        self.language_instruction = self.name.split("_view_")[0].replace("_", " ")

    def _obs(self):
        img = np.zeros((self.size, self.size, 3), np.uint8)
        return {"robot0_gripper_qpos": np.array([0.04, -0.04]), "robot0_eef_quat": np.array([1.0, 0, 0, 0]),
                "robot0_eef_pos": np.array([self.total, 0.0, 0.0]), "agentview_image": img,
                "robot0_eye_in_hand_image": img}

    def reset(self):
        self.total = 0.0
        return self._obs()

    def set_init_state(self, state):
        global _STARTS
        _STARTS += 1
        if _STARTS == int(os.environ.get("FAKE_PLUS_KILL_AT_START", "0")):
            os.kill(os.getpid(), 9)  # SIGKILL, as a killed evaluation
        with open(os.environ["FAKE_PLUS_LOG"], "a") as f:
            f.write(f"{self.name} {float(state[0])}\\n")
        if self.name == os.environ.get("FAKE_PLUS_FAIL_TASK") and _STARTS > 1:
            raise RuntimeError("the env broke in its second episode")
        self.need, self.total = float(state[0]), 0.0
        return self._obs()

    def step(self, action):
        self.total += float(action[0])
        return self._obs(), 0.0, False, {}

    def check_success(self):
        return self.total >= self.need

    def close(self):
        pass
'''


def _init_file(path, states):
    """A torch.save-like zip of one float ndarray (what LIBERO-Plus's init files are)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps(np.asarray(states, np.float64), protocol=2))
    path.write_bytes(buf.getvalue())


@pytest.fixture
def fake_plus(tmp_path, monkeypatch):
    """The fake `liberoplus` package on the client's PYTHONPATH, and the env's episode log."""
    root = tmp_path / "fake"
    pkg = root / "liberoplus" / "liberoplus"
    for d in ("benchmark", "envs/problems", "envs/arenas", "envs/objects", f"bddl_files/{SUITE}"):
        (pkg / d).mkdir(parents=True)
    (root / "liberoplus" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text(
        f"from pathlib import Path\n_P = {{'bddl_files': Path({str(pkg / 'bddl_files')!r}), "
        f"'init_states': Path({str(root / 'init')!r}), 'benchmark_root': Path({str(pkg)!r}), "
        f"'assets': Path({str(root / 'assets')!r})}}\n\ndef get_libero_path(key):\n    return str(_P[key])\n"
    )
    (pkg / "envs" / "__init__.py").write_text(ENV_PY)
    (pkg / "envs" / "problems" / "fake.py").write_text("class Fake_Problem(object):\n    pass\n")
    (pkg / "envs" / "arenas" / "style.py").write_text("FLOOR_STYLE = {}\nWALL_STYLE = {}\n")
    (pkg / "benchmark" / "libero_suite_task_map.py").write_text(
        f"libero_task_map = {{{SUITE!r}: {list(TASKS)!r}}}\n"
    )
    for name in TASKS:
        (pkg / "bddl_files" / SUITE / f"{name}.bddl").write_text("(define (problem Fake_Problem))\n")
    _init_file(root / "init" / SUITE / "pick_soup.pruned_init", [[t, 0.0] for t in THRESHOLDS["pick_soup"]])
    _init_file(root / "init" / SUITE / "pick_milk.pruned_init", [[t, 0.0] for t in THRESHOLDS["pick_milk"]])
    _init_file(root / "init" / "libero_newobj" / SUITE / "pick_milk_add_3.pruned_init", [[2.5, 0.0]])
    (root / "assets").mkdir()
    log = tmp_path / "episodes.log"
    monkeypatch.setenv("PYTHONPATH", str(root))
    monkeypatch.setenv("FAKE_PLUS_LOG", str(log))
    return log


class StepPolicy:
    """Served to the client: a chunk of 3 actions whose first dim is `push` (no images needed)."""

    views: tuple[str, ...] = ()
    observation = None

    def __init__(self, push: float = 0.5):
        self.push = push

    def reset(self):
        pass

    def infer(self, obs):
        a = np.zeros((3, 7), np.float32)
        a[:, 0] = self.push
        return {"actions": a}


class OtherPolicy(StepPolicy):
    pass


CFG = plus.LiberoPlusEvalConfig(suite=SUITE, families=(("camera", 2), ("language", 1), ("layout", 1)),
                                episodes=2, image_size=16, execute_steps=2, max_steps=8,
                                python=sys.executable)  # fmt: skip


def _run(policy, cfg, out, records):
    """evaluate_libero_plus + the report `ervla eval` writes -> (report.json, plus_report.json) without
    their wall times."""
    result, report = plus.evaluate_libero_plus(policy, cfg, out, record_dir=records)
    plus.write_plus_report(result, report, cfg, policy, out, "SR / PS: test")
    rep = json.loads((out / "report.json").read_text())
    rep.pop("wall_s", None)
    return rep, json.loads((out / "plus_report.json").read_text())


def _starts(log):
    lines = log.read_text().splitlines() if log.exists() else []
    log.unlink(missing_ok=True)
    return lines


def test_a_libero_plus_run_killed_halfway_and_rerun_gives_the_uninterrupted_report(
    fake_plus, tmp_path, monkeypatch
):
    whole, whole_client = _run(StepPolicy(), CFG, tmp_path / "whole", tmp_path / "whole" / "episodes")
    assert len(_starts(fake_plus)) == 8  # 4 tasks x 2 episodes
    ok = [r["success"] for r in whole["records"]]
    assert 0 < sum(ok) < 8  # outcomes differ by init state: the comparison below can fail

    out = tmp_path / "run"
    monkeypatch.setenv("FAKE_PLUS_KILL_AT_START", "4")  # SIGKILL as task 2's second episode starts
    with pytest.raises(RuntimeError, match="exited with code -9 and wrote no report"):
        plus.evaluate_libero_plus(StepPolicy(), CFG, out, record_dir=out / "episodes")
    assert len(list((out / "episodes").glob("episode-*.json"))) == 3  # the three finished episodes
    assert len(_starts(fake_plus)) == 3

    monkeypatch.delenv("FAKE_PLUS_KILL_AT_START")
    again, again_client = _run(StepPolicy(), CFG, out, out / "episodes")
    ran = _starts(fake_plus)
    assert ran == [  # only the five missing episodes ran; the first task built no env at all
        "pick_milk_view_0_0_100_1_1_initstate_0 1.5",
        "pick_soup_language_2_view_0_0_100_0_0_initstate_0 1.0",
        "pick_soup_language_2_view_0_0_100_0_0_initstate_0 9.0",
        "pick_milk_add_3 2.5",
        "pick_milk_add_3 2.5",
    ]
    assert again["records"] == whole["records"] and again["summary"] == whole["summary"]
    assert again["libero_plus"] == whole["libero_plus"] and again["protocol"] == whole["protocol"]
    assert again == whole
    assert again_client == whole_client  # the client's report too, over every episode

    rerun, _ = _run(StepPolicy(), CFG, out, out / "episodes")  # everything recorded: nothing runs
    assert rerun == again and _starts(fake_plus) == []


@pytest.mark.parametrize(
    ("cfg_change", "policy", "named"),
    [
        ({"first_init": 1}, StepPolicy(), "first_init 0 there, 1 here"),
        ({"image_size": 32}, StepPolicy(), "image_size 16 there, 32 here"),
        ({}, OtherPolicy(), "policy.policy"),
    ],
)
def test_a_libero_plus_record_folder_of_another_config_or_policy_is_refused_by_name(
    fake_plus, tmp_path, cfg_change, policy, named
):
    one = replace(CFG, families=(("camera", 1),))
    folder = tmp_path / "run" / "episodes"
    plus.evaluate_libero_plus(StepPolicy(), one, tmp_path / "run", record_dir=folder)
    before = sorted(p.read_text() for p in folder.glob("episode-*.json"))
    _starts(fake_plus)
    with pytest.raises(ValueError, match="records another evaluation") as err:
        plus.evaluate_libero_plus(policy, replace(one, **cfg_change), tmp_path / "run", record_dir=folder)
    msg = str(err.value)
    assert named in msg and str(folder) in msg and "another --out" in msg and "--overwrite" in msg
    assert _starts(fake_plus) == []  # refused before any episode ran
    assert sorted(p.read_text() for p in folder.glob("episode-*.json")) == before  # nothing mixed in


def test_a_task_that_breaks_midway_keeps_none_of_its_episodes_and_is_retried(
    fake_plus, tmp_path, monkeypatch
):
    """As before records existed: a task whose env raises reports the error and none of its episodes
    (its first episode's record is dropped), so a rerun asks the env again instead of keeping half."""
    monkeypatch.setenv("FAKE_PLUS_FAIL_TASK", "pick_soup_view_0_0_100_2_4_initstate_0")
    one = replace(CFG, families=(("camera", 2),))
    folder = tmp_path / "run" / "episodes"
    result, report = plus.evaluate_libero_plus(StepPolicy(), one, tmp_path / "run", record_dir=folder)
    assert [e["task"] for e in report["errors"]] == ["pick_soup_view_0_0_100_2_4_initstate_0"]
    assert {r.task_id for r in result.records} == {f"{SUITE}/pick_milk_view_0_0_100_1_1_initstate_0"}
    assert report["by_family"]["camera"]["episodes"] == 2 and len(list(folder.glob("*.json"))) == 2
    _starts(fake_plus)
    monkeypatch.delenv("FAKE_PLUS_FAIL_TASK")  # the env works again: the broken task runs whole
    result, report = plus.evaluate_libero_plus(StepPolicy(), one, tmp_path / "run", record_dir=folder)
    soup = "pick_soup_view_0_0_100_2_4_initstate_0"
    assert _starts(fake_plus) == [f"{soup} 1.0", f"{soup} 9.0"] and not report["errors"]
    assert len(result.records) == 4 and report["by_family"]["camera"]["episodes"] == 4
