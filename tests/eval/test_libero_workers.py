"""`ervla eval --tasks libero_* --workers N` (LIBERO over Ray): each worker loads the policy and runs a
contiguous run of the (task, episode) jobs, recording every finished episode in <out>/episodes/; the
driver loads no weights and merges the records into the report a --workers 1 run writes; a run killed
after k episodes and rerun (with any worker count) gives the uninterrupted report.

LIBERO is faked (a few-step env whose outcome depends on the policy's actions; the real one, in its
venv, is tests/libero's) and Ray is replaced by in-process workers that take each shard's job through a
pickle round trip, as Ray ships it (checked by hand with a real local Ray: docs/libero.md)."""

from __future__ import annotations

import functools
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import tests.eval.conftest as fakes

import ervla.eval.libero.protocol as lp
from ervla.envs.libero.suites import LiberoTask, UnsupportedTask

TASKS = (
    LiberoTask("libero_object", 0, "pick_soup", "pick up the soup", "a.bddl", "a.npz"),
    LiberoTask("libero_object", 1, "pick_milk", "pick up the milk", "b.bddl", "b.npz"),
)
REPORT_KEYS = ("records", "summary", "protocol", "policy", "config", "unsupported")


# the fake LIBERO env (tests/eval/conftest.py) with this module's thresholds, by init state:
# 0: at once, 1: a coin flip, 2: out of reach
Killed = fakes.Killed
FakeLiberoEnv = functools.partial(fakes.FakeLiberoEnv, need=(-1.0, 0.0, 5.0))


class FakeExpert:
    """The scripted expert's place (a factory env -> policy, built per task): noise drawn from a generator
    the episode seed restarts; a task named in `UNSUPPORTED` is refused as the real expert refuses a goal."""

    UNSUPPORTED: tuple[str, ...] = ()

    def __init__(self, env):
        if env.task.task_id in self.UNSUPPORTED:
            raise UnsupportedTask(f"no expert for {env.task.name}")
        self.rng = np.random.default_rng(0)

    def reset(self, episode_seed=None):
        self.rng = np.random.default_rng([7, episode_seed])

    def infer(self, obs):
        return {"actions": self.rng.uniform(-0.3, 0.6, (4, 7)).astype(np.float32)}


class UnsupportedSecond(FakeExpert):
    UNSUPPORTED = ("libero_object/1",)


@pytest.fixture(scope="module")
def libero_policy_dir(tiny_backbone_dir: Path, tmp_path_factory) -> Path:
    """A saved tiny ERVLA policy shaped for LIBERO: the agentview camera, 7-D state and actions."""
    import torch

    from ervla.data.stats import DatasetStats, RunningStats
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.model.vlm.tiny import tiny_backbone_cfg
    from ervla.policy import ErvlaPolicy, PolicyConfig

    bcfg = tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = ERVLA(tiny(backbone=bcfg), VLMBackbone.from_pretrained(bcfg).eval())
        with torch.no_grad():  # lift AdaLN-zero so the chunk depends on the observation and the noise
            for p in model.dit.parameters():
                p.add_(0.05 * torch.randn_like(p))
    rng = np.random.default_rng(0)
    feats = {}
    for key, scale in (("action", 0.3), ("observation.state", 0.5)):
        rs = RunningStats(key, 7)
        rs.update(rng.normal(0.1, scale, (200, 7)))
        feats[key] = rs.result()
    pcfg = ProcessorConfig(views=("agentview",), max_image_pixels=16 * 16)
    processor = ErvlaProcessor.from_pretrained(tiny_backbone_dir, pcfg, bcfg.action_horizon)
    cfg = PolicyConfig(seed=3, snap_binary=False, clip_actions=False)
    policy = ErvlaPolicy(model, processor, DatasetStats.build(feats), cfg=cfg)
    out = tmp_path_factory.mktemp("libero_policy") / "policy"
    policy.save(out)
    return out


@pytest.fixture
def env(monkeypatch):
    """The fake LIBERO: the task list, and every `evaluate_libero` (the driver's --workers 1 call and each
    worker's) over the env factory in env["make"]."""
    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", lambda self: TASKS)
    holder = {"make": FakeLiberoEnv}
    real = lp.evaluate_libero

    def with_fake_env(policy, cfg, **kw):
        return real(policy, cfg, env_factory=holder["make"], **kw)

    monkeypatch.setattr(lp, "evaluate_libero", with_fake_env)
    return holder


@pytest.fixture
def ray(monkeypatch):
    """Ray replaced by in-process workers: each shard's job is pickled and unpickled (what Ray sends), its
    function runs with `state["driver"]` False; what the driver asked for is kept in `state`."""
    import ervla.annotate.executors as executors

    state = {"driver": True, "calls": [], "shards": [], "closed": 0}

    class InProcessWorkers:
        def map_unordered(self, fn, jobs):
            for job in jobs:
                job = pickle.loads(pickle.dumps(job))
                state["shards"].append(list(job[3]))
                state["driver"] = False
                try:
                    yield fn(job)
                finally:
                    state["driver"] = True

        def close(self):
            state["closed"] += 1

    def make_executor(kind, workers, address=None):
        state["calls"].append((kind, workers, address))
        return InProcessWorkers()

    monkeypatch.setattr(executors, "make_executor", make_executor)
    return state


def _argv(out, *extra):
    return ["eval", "--tasks", "libero_object/0-1", "--episodes", "3", "--image-size", "16", "16",
            "--execute-steps", "2", "--cameras", "agentview", "--no-progress", "--out", str(out),
            *extra]  # fmt: skip


def _report(out) -> dict:
    rep = json.loads((Path(out) / "report.json").read_text())
    return {k: rep.get(k) for k in REPORT_KEYS}


def test_libero_over_workers_loads_no_weights_in_the_driver_and_reports_as_one_process(
    libero_policy_dir, tmp_path, monkeypatch, env, ray, guarded_weights
):
    """--checkpoint C --workers 2: the driver (whose from_pretrained raises) hands each worker a policy
    source and the records' key; each worker loads the weights once and runs 3 contiguous jobs (one task,
    one env); the report equals a --workers 1 run's. A --workers 1 run with episodes missing (killed) then
    continues under --workers 2: the keys of the two ways agree."""
    from ervla.cli import main

    def task_list(cfg):  # the driver's list travels with the shards: no worker lists the tasks again
        assert ray["driver"], "a worker listed the tasks (a LIBERO venv process each)"
        return TASKS

    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", task_list)
    ckpt = ["--checkpoint", str(libero_policy_dir)]
    assert main(_argv(tmp_path / "ray", *ckpt, "--workers", "2", "--ray-address", "auto")) == 0
    assert len(guarded_weights) == 2 and ray["calls"] == [("ray", 2, "auto")] and ray["closed"] == 1
    assert ray["shards"] == [[0, 1, 2], [3, 4, 5]]
    monkeypatch.setattr(lp.LiberoEvalConfig, "task_list", lambda self: TASKS)
    ray["driver"] = False  # a --workers 1 run loads the policy itself
    assert main(_argv(tmp_path / "one", *ckpt)) == 0
    ray["driver"] = True
    guarded_weights.clear()
    one = _report(tmp_path / "one")
    assert _report(tmp_path / "ray") == one
    assert 0 < sum(r["success"] for r in one["records"]) < 6 and len(one["records"]) == 6
    assert len(one["protocol"]["fingerprint"]) == 64 and one["policy"]["head"] == "flow"
    for i in (1, 4):  # the --workers 1 run killed before these two episodes and its report
        (tmp_path / "one" / "episodes" / f"episode-{i:06d}.json").unlink()
    (tmp_path / "one" / "report.json").unlink()
    assert main(_argv(tmp_path / "one", *ckpt, "--workers", "2")) == 0
    assert ray["shards"][2:] == [[1], [4]] and len(guarded_weights) == 2
    assert _report(tmp_path / "one") == one


def test_a_distributed_libero_run_killed_after_k_episodes_and_rerun_gives_the_uninterrupted_report(
    tmp_path, monkeypatch, env, ray
):
    """--expert --workers 2, killed in task 1's second episode (4 episodes recorded): the same command
    rerun runs only the 2 missing episodes and writes the report an uninterrupted --workers 1 run writes."""
    from ervla.cli import main
    from ervla.envs.libero import expert

    monkeypatch.setattr(expert, "LiberoExpertPolicy", FakeExpert)
    assert main(_argv(tmp_path / "whole", "--expert")) == 0
    whole = _report(tmp_path / "whole")
    assert 0 < sum(r["success"] for r in whole["records"]) < 6  # the outcome depends on the policy
    out = tmp_path / "run"
    env["make"] = functools.partial(FakeLiberoEnv, die_at_reset=5, resets=[])
    with pytest.raises(Killed):
        main(_argv(out, "--expert", "--workers", "2"))
    assert ray["closed"] == 1  # the workers end with the driver's failure
    assert len(list((out / "episodes").glob("episode-*.json"))) == 4 and not (out / "report.json").exists()
    resets: list = []
    env["make"] = functools.partial(FakeLiberoEnv, resets=resets)
    assert main(_argv(out, "--expert", "--workers", "2")) == 0
    assert sorted(resets) == [("libero_object/1", 1), ("libero_object/1", 2)]  # only the missing two ran
    assert _report(out) == whole


def test_an_unsupported_task_over_workers_is_reported_as_in_one_process(tmp_path, monkeypatch, env, ray):
    """A task the expert refuses (UnsupportedTask in a worker) is in the merged report's "unsupported",
    with no records, exactly as in a --workers 1 run; the other task's episodes are reported."""
    from ervla.cli import main
    from ervla.envs.libero import expert

    monkeypatch.setattr(expert, "LiberoExpertPolicy", UnsupportedSecond)
    assert main(_argv(tmp_path / "one", "--expert")) == 0
    assert main(_argv(tmp_path / "ray", "--expert", "--workers", "3")) == 0
    one = _report(tmp_path / "one")
    assert _report(tmp_path / "ray") == one and ray["shards"] == [[0, 1], [2, 3], [4, 5]]
    assert one["unsupported"] == {"libero_object/1": "no expert for pick_milk"}
    assert {r["task_id"] for r in one["records"]} == {"libero_object/0"}
    assert not list((tmp_path / "ray" / "episodes").glob("episode-00000[345].json"))  # a rerun asks again


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--benchmark", "libero-plus", "--ray-address", "auto"], "--ray-address auto runs --workers there"),
        (["--benchmark", "libero-plus", "--workers", "0"], "--workers 0: use an integer >= 1"),
        (["--ray-address", "auto"], "--ray-address auto runs --workers there"),
    ],
)
def test_workers_flags_that_cannot_apply_are_refused(tmp_path, env, ray, caplog, extra, named):
    from ervla.cli import main

    assert main(_argv(tmp_path / "x", "--expert", *extra)) == 2
    assert named in caplog.text and ray["calls"] == []


def test_a_checkpoint_that_deploys_its_choice_head_is_evaluated_on_libero_with_it(
    libero_policy_dir, tmp_path, env, ray
):
    """A learn-cpu checkpoint records `head: choice` (trained_for.json) and `ervla eval` fills --head from
    it: LIBERO used to refuse that head as a flag that "does not apply" (benchmarks/libero_post.py stopped
    there); it acts with it, and the report's protocol names it as a deviation."""
    import shutil

    from ervla.cli import main
    from ervla.integrity import write_manifest
    from ervla.train.trained_for import TRAINED_FOR_FILE, TRAINED_FOR_FORMAT

    ckpt = tmp_path / "policy"
    shutil.copytree(libero_policy_dir, ckpt)
    (ckpt / TRAINED_FOR_FILE).write_text(json.dumps({"format": TRAINED_FOR_FORMAT, "head": "choice"}))
    write_manifest(ckpt)
    assert main(_argv(tmp_path / "out", "--checkpoint", str(ckpt))) == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["policy"]["head"] == "choice" and len(rep["records"]) == 6
    assert any("choice head" in d for d in rep["protocol"]["deviations"])
