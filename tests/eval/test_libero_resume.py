"""In-process LIBERO evaluation survives a kill: each finished episode is recorded at once in the run's
folder (the tabletop's record files), the same evaluation rerun runs only the missing episodes and gives
the uninterrupted report, and a record folder written under another config or policy is refused by name.
LIBERO itself is faked (a few-step env whose outcome depends on the policy's actions); the real one runs
in tests/libero."""

from __future__ import annotations

import functools
import json
from dataclasses import replace

import numpy as np
import pytest
import tests.eval.conftest as fakes

import ervla.eval.libero.protocol as lp
from ervla.envs.libero.suites import LiberoTask

TASKS = (
    LiberoTask("libero_object", 0, "pick_soup", "pick up the soup", "a.bddl", "a.npz"),
    LiberoTask("libero_object", 1, "pick_milk", "pick up the milk", "b.bddl", "b.npz"),
)
CFG = lp.LiberoEvalConfig(
    tasks="libero_object/0-1", episodes=3, image_size=16, execute_steps=2, progress=False
)


# the fake LIBERO env (tests/eval/conftest.py) with this module's thresholds, by init state:
# 0: easy, 1: a coin flip, 2: out of reach
Killed = fakes.Killed
FakeLiberoEnv = functools.partial(fakes.FakeLiberoEnv, need=(1.0, 2.4, 4.0))


class NoisyPolicy:
    """Actions drawn from a generator the episode seed restarts (as `ErvlaPolicy` draws its flow noise)."""

    def __init__(self, seed=0):
        self.seed, self.rng = seed, np.random.default_rng(seed)

    def reset(self, episode_seed=None):
        if episode_seed is not None:
            self.rng = np.random.default_rng([self.seed, episode_seed])

    def infer(self, obs):
        return {"actions": self.rng.uniform(0.0, 0.6, (4, 7)).astype(np.float32)}


@pytest.fixture(autouse=True)
def _fake_tasks(monkeypatch):
    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", lambda self: TASKS)


def _records(result):
    return [r.to_dict() for r in result.records]


class FakeCheckpoint(NoisyPolicy):
    """A loaded checkpoint policy's face: its PolicyConfig, folder and fingerprint (what the key and the
    protocol record read), acting as `NoisyPolicy`."""

    def __init__(self, fingerprint="a" * 64, source=None, **cfg):
        from ervla.policy import PolicyConfig

        super().__init__(0)
        self.cfg = PolicyConfig(**{"num_steps": 10, "snap_binary": False, "clip_actions": False, **cfg})
        self.fingerprint, self.source, self.embodiment = fingerprint, source, "libero"


def test_a_libero_evaluation_killed_halfway_and_rerun_gives_the_uninterrupted_report(tmp_path):
    whole = lp.evaluate_libero(NoisyPolicy(), CFG, env_factory=FakeLiberoEnv)
    assert 0 < sum(r.success for r in whole.records) < 6  # the outcome depends on the policy's noise
    folder = tmp_path / "episodes"
    dies = functools.partial(FakeLiberoEnv, die_at_reset=5, resets=[])  # killed in task 1's 2nd episode
    with pytest.raises(Killed):
        lp.evaluate_libero(NoisyPolicy(), CFG, env_factory=dies, record_dir=folder)
    assert len(list(folder.glob("episode-*.json"))) == 4  # the finished episodes survived the kill
    resets: list = []
    again = functools.partial(FakeLiberoEnv, resets=resets)
    resumed = lp.evaluate_libero(NoisyPolicy(), CFG, env_factory=again, record_dir=folder)
    assert resets == [("libero_object/1", 1), ("libero_object/1", 2)]  # only the missing two ran
    assert _records(resumed) == _records(whole) and resumed.summary() == whole.summary()
    rerun = lp.evaluate_libero(NoisyPolicy(), CFG, env_factory=again, record_dir=folder)
    assert _records(rerun) == _records(whole) and len(resets) == 2  # all recorded: no env was made


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"image_size": 32}, "image_size 16 there, 32 here"),
        ({"execute_steps": 5}, "execute_steps 2 there, 5 here"),
        ({"first_init": 1}, "first_init 0 there, 1 here"),
        ({"fingerprint": "b" * 64}, 'policy.fingerprint "' + "a" * 64 + '" there, "' + "b" * 64 + '" here'),
        ({"snap_binary": True}, "policy.config.snap_binary false there, true here"),
    ],
)
def test_a_record_folder_of_another_config_or_checkpoint_is_refused_by_name(tmp_path, change, named):
    folder = tmp_path / "episodes"
    one = replace(CFG, episodes=1)
    lp.evaluate_libero(FakeCheckpoint(), one, env_factory=FakeLiberoEnv, record_dir=folder)
    cfg_change = {k: v for k, v in change.items() if hasattr(one, k)}
    policy = FakeCheckpoint(**{k: v for k, v in change.items() if k not in cfg_change})
    with pytest.raises(ValueError, match="records another evaluation") as err:
        lp.evaluate_libero(policy, replace(one, **cfg_change), env_factory=FakeLiberoEnv, record_dir=folder)
    msg = str(err.value)
    assert named in msg and str(folder) in msg and "another --out" in msg and "--overwrite" in msg


def _cli(monkeypatch, factory: dict, policy=None):
    """`ervla eval` over the fake LIBERO: the env factory read from `factory` at each call; `policy` stands
    in for the loaded --checkpoint (else --expert gets a fake factory)."""
    from ervla.envs.libero import expert
    from ervla.eval import args as eval_args

    class Expert(NoisyPolicy):  # the scripted expert's place: a factory env -> policy
        def __init__(self, env):
            super().__init__(0)

    monkeypatch.setattr(expert, "LiberoExpertPolicy", Expert)
    if policy is not None:
        monkeypatch.setattr(eval_args, "load_policy", lambda args: policy)
    real = lp.evaluate_libero

    def with_fake_env(p, c, **kw):  # the command's own arguments (record_dir), over the fake env
        return real(p, c, env_factory=factory["env"], **kw)

    monkeypatch.setattr(lp, "evaluate_libero", with_fake_env)


def _argv(out, size=16, *extra):
    return ["eval", "--tasks", "libero_object/0-1", "--episodes", "3", "--image-size", str(size), str(size),
            "--execute-steps", "2", "--out", str(out), *extra]  # fmt: skip


def test_the_libero_eval_command_rerun_after_a_kill_continues_and_refuses_another_config(
    tmp_path, monkeypatch, caplog
):
    """`ervla eval --tasks libero_* --out X` records each episode in X/episodes/ as it finishes; the same
    command rerun after a kill writes the uninterrupted report; the same --out with another --image-size
    is refused (exit 2, the folder named, nothing mixed); --overwrite starts afresh."""
    from ervla.cli import main

    factory = {"env": FakeLiberoEnv}
    _cli(monkeypatch, factory)
    assert main(_argv(tmp_path / "whole", 16, "--expert")) == 0
    whole = json.loads((tmp_path / "whole" / "report.json").read_text())
    out = tmp_path / "run"
    factory["env"] = functools.partial(FakeLiberoEnv, die_at_reset=5, resets=[])
    with pytest.raises(Killed):
        main(_argv(out, 16, "--expert"))
    assert len(list((out / "episodes").glob("episode-*.json"))) == 4 and not (out / "report.json").exists()
    factory["env"] = FakeLiberoEnv
    assert main(_argv(out, 16, "--expert")) == 0
    again = json.loads((out / "report.json").read_text())
    assert again["records"] == whole["records"] and again["summary"] == whole["summary"]
    (out / "report.json").unlink()  # killed before the report again, then rerun with another size
    assert main(_argv(out, 32, "--expert")) == 2
    assert f"{out / 'episodes'}" in caplog.text and "image_size 16 there, 32 here" in caplog.text
    assert main(_argv(out, 32, "--expert", "--overwrite")) == 0
    assert json.loads((out / "report.json").read_text())["config"]["image_size"] == 32


def _checkpoint_folder(tmp_path, snap: bool):
    """A checkpoint folder's files the protocol record reads (policy.json's saved snapping / clipping)."""
    folder = tmp_path / "ckpt"
    folder.mkdir()
    (folder / "policy.json").write_text(json.dumps({"policy": {"snap_binary": snap, "clip_actions": False}}))
    return folder


def test_the_libero_report_records_the_policy_and_lists_snapping_as_a_deviation(
    tmp_path, monkeypatch, capsys
):
    """report.json's protocol holds the policy's acting settings, the checkpoint's folder and fingerprint
    and LIBERO's own deviations plus the policy's; snapping on is listed, and the printed line says so."""
    from ervla.cli import main

    ckpt = _checkpoint_folder(tmp_path, snap=True)
    policy = FakeCheckpoint("c" * 64, source=ckpt, snap_binary=True, noise_scale=0.5)
    _cli(monkeypatch, {"env": FakeLiberoEnv}, policy)
    out = tmp_path / "run"
    assert main(_argv(out, 16, "--checkpoint", str(ckpt))) == 0
    proto = json.loads((out / "report.json").read_text())["protocol"]
    assert proto["benchmark"] == "libero" and proto["fingerprint"] == "c" * 64
    assert proto["checkpoint"] == str(ckpt) and proto["standard"] is False
    assert (proto["head"], proto["mode"], proto["noise_scale"], proto["euler_steps"]) == (
        "flow", "no_cot", 0.5, 10,
    )  # fmt: skip
    assert (proto["snap_binary"], proto["clip_actions"]) == (True, False)
    assert proto["post_processing"].startswith("the checkpoint recipe's own: snapping")
    snapping = "gripper snapping on (standard off: the paper and openpi do neither)"
    assert snapping in proto["deviations"] and "noise scale 0.5 (standard 1)" in proto["deviations"]
    assert "3 episodes per task (standard 50)" in proto["deviations"]
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("protocol: NOT libero's standard:") and snapping in line


def test_the_libero_plus_report_records_the_policy_and_its_deviations(tmp_path, monkeypatch, capsys):
    """--benchmark libero-plus: report.json's protocol holds the run's settings (suite, families, init
    states, image size, steps per query), the policy's acting settings and fingerprint, and every
    departure from the paper's run, snapping included; the last printed line lists them."""
    import ervla.eval.libero.plus as plus
    from ervla.cli import main
    from ervla.eval import args as eval_args
    from ervla.eval.config import EvalResult

    ckpt = _checkpoint_folder(tmp_path, snap=False)
    policy = FakeCheckpoint("d" * 64, source=ckpt, snap_binary=True)
    out_rec = {"success": True, "progress": 1.0, "max_progress": 1.0, "steps": 3, "queries": 1,
               "stop": "success"}  # fmt: skip

    def fake_plus(policy, cfg, work_dir, timeout_s=None, record_dir=None):
        rec = lp.make_record(TASKS[0], 0, out_rec)
        report = {"by_family": {"camera": {"episodes": 1, "successes": 1}}, "missing_families": [],
                  "errors": []}  # fmt: skip
        return EvalResult(cfg, [rec]), report

    monkeypatch.setattr(eval_args, "load_policy", lambda args: policy)
    monkeypatch.setattr(plus, "policy_layout", lambda policy: ((("agentview", "agentview"),), "ervla"))
    monkeypatch.setattr(plus, "evaluate_libero_plus", fake_plus)
    out = tmp_path / "plus"
    argv = ["eval", "--benchmark", "libero-plus", "--checkpoint", str(ckpt), "--tasks", "libero_object",
            "--perturbations", "camera", "--episodes", "1", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    proto = json.loads((out / "report.json").read_text())["protocol"]
    assert proto["benchmark"] == "libero-plus" and proto["families"] == {"camera": 1}
    assert proto["fingerprint"] == "d" * 64 and proto["snap_binary"] is True and proto["image_size"] == 256
    assert proto["post_processing"].startswith("set by flag: snapping")  # the checkpoint saved it off
    dev = proto["deviations"]
    assert any(
        d.startswith("families robot, noise, language, light, background, layout not run") for d in dev
    )
    assert "camera=1 task(s) per family (standard: every task of each family)" in dev
    assert proto["init_states"].startswith("LIBERO-Plus's own init files")  # the standard's, since 14b5055
    assert "gripper snapping on (standard off: the paper and openpi do neither)" in dev
    total = json.loads((out / "report.json").read_text())["libero_plus"]["total"]  # as Table 2 computes it
    assert total["success_rate"] == 1.0 and total["families"] == ["camera"] and not total["comparable"]
    assert total["line"].startswith("total over 1 of 7 families: not comparable")
    printed = capsys.readouterr().out.strip().splitlines()
    assert total["line"] in printed
    line = printed[-1]
    assert line.startswith("protocol: NOT libero-plus's standard: one suite, libero_object")
