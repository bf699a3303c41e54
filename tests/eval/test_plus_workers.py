"""`ervla eval --benchmark libero-plus --workers N`: the driver reads the client's task plan (no server, no
episode), splits the missing (task, episode) jobs into contiguous runs, and each worker loads the policy,
serves it on its own port and runs its own client over its run, recording each episode in the shared
record folder; the driver merges them as a resumed run's, so the report does not depend on N, a killed
run continues with any N, and the driver loads no weights.

LIBERO-Plus is faked as in test_plus_resume.py (the real driver, servers and client script run); Ray is
replaced by in-process workers that take each shard's job through a pickle round trip, as Ray ships it
(the same runs over a real local Ray: checked by hand, docs/libero.md)."""

from __future__ import annotations

import json
import pickle
import sys

import numpy as np
import pytest
import tests.eval.test_libero_workers as libero_workers
import tests.eval.test_plus_resume as plus_resume

from ervla.eval import distributed as dist
from ervla.eval.libero import plus

CFG, SUITE, _run, _starts = plus_resume.CFG, plus_resume.SUITE, plus_resume._run, plus_resume._starts
fake_plus = plus_resume.fake_plus  # the fake LIBERO-Plus package and its episode log
libero_policy_dir = libero_workers.libero_policy_dir  # a tiny checkpoint shaped for LIBERO


class SeededPolicy:
    """Served to the clients: a chunk whose first dim is drawn from a generator the episode's seed (its
    init state, sent with each reset) restarts, so an episode's outcome depends on which seed it got."""

    views: tuple[str, ...] = ()
    observation = None

    def __init__(self):
        self.rng = np.random.default_rng(0)

    def reset(self, episode_seed=None):
        self.rng = np.random.default_rng([5, episode_seed])

    def infer(self, obs):
        a = np.zeros((3, 7), np.float32)
        a[:, 0] = self.rng.uniform(0.0, 1.0, 3)
        return {"actions": a}


@pytest.fixture
def ray(monkeypatch):
    """Ray replaced by in-process workers: each shard's job is pickled and unpickled (what Ray sends) and
    run with `state["driver"]` False; the shards (job indices), the jobs each worker's client ran (from its
    report, by the plan) and the executor calls are kept in `state`."""
    import ervla.annotate.executors as executors

    state = {"driver": True, "calls": [], "shards": [], "ran": [], "closed": 0}

    class InProcessWorkers:
        def map_unordered(self, fn, jobs):
            for job in jobs:
                job = pickle.loads(pickle.dumps(job))
                state["shards"].append(list(job[3]))
                state["driver"] = False
                try:
                    n, report = fn(job)
                finally:
                    state["driver"] = True
                where = {t["task"]: i for i, t in enumerate(job[5])}
                eps = job[1].episodes
                state["ran"].append(sorted(where[r["task"]] * eps + r["episode"] for r in report["episodes"]))
                yield n, report

        def close(self):
            state["closed"] += 1

    def make_executor(kind, workers, address=None):
        state["calls"].append((kind, workers, address))
        return InProcessWorkers()

    monkeypatch.setattr(executors, "make_executor", make_executor)
    return state


def _over_workers(cfg, out, workers):
    """evaluate_libero_plus_distributed + the report `ervla eval` writes -> (report.json, plus_report.json)
    without their wall times."""
    result, report = dist.evaluate_libero_plus_distributed(
        SeededPolicy, cfg, out, out / "episodes", workers, "ray", None
    )
    plus.write_plus_report(result, report, cfg, SeededPolicy(), out, "SR / PS: test")
    rep = json.loads((out / "report.json").read_text())
    rep.pop("wall_s", None)
    return rep, json.loads((out / "plus_report.json").read_text())


def test_the_plan_over_two_or_three_workers_gives_the_one_process_records_and_report(
    fake_plus, tmp_path, ray
):
    """4 tasks x 2 episodes: --workers 2 runs jobs 0-3 and 4-7 (each task in one worker, its own client),
    --workers 3 splits the third task over two workers; both give the one-process report.json and
    plus_report.json, episode for episode (an episode's seed is its place in the plan, not its worker)."""
    one, one_client = _run(SeededPolicy(), CFG, tmp_path / "one", tmp_path / "one" / "episodes")
    ran_one = sorted(_starts(fake_plus))
    assert len(ran_one) == 8
    layout = [r for r in one["records"] if r["perturbations"] == "layout"]
    assert len(layout) == 2 and layout[0]["steps"] != layout[1]["steps"]  # one init state, two seeds
    assert 0 < sum(r["success"] for r in one["records"]) < 8

    two, two_client = _over_workers(CFG, tmp_path / "two", 2)
    assert ray["shards"] == [[0, 1, 2, 3], [4, 5, 6, 7]] and ray["calls"] == [("ray", 2, None)]
    assert ray["ran"] == ray["shards"]  # each worker's client ran its own share, nothing else
    assert sorted(_starts(fake_plus)) == ran_one  # every episode once, over the two clients
    assert two == one and two_client == one_client

    three, three_client = _over_workers(CFG, tmp_path / "three", 3)
    assert ray["shards"][2:] == [[0, 1], [2, 3, 4], [5, 6, 7]]  # jobs 4 and 5 (task 2) in two workers
    assert ray["ran"] == ray["shards"]
    assert sorted(_starts(fake_plus)) == ran_one
    assert three == one and three_client == one_client
    assert ray["closed"] == 2


def test_a_partial_record_folder_runs_only_its_missing_episodes_over_the_workers(
    fake_plus, tmp_path, monkeypatch, ray
):
    """A --workers 2 run whose first worker's client is killed (SIGKILL as its third episode starts)
    leaves 2 records; the rerun with --workers 3 splits only the 6 missing episodes and writes the
    uninterrupted one-process report. Records a one-process run left (two removed) continue over workers
    too, and a folder with every episode recorded runs none."""
    one, one_client = _run(SeededPolicy(), CFG, tmp_path / "one", tmp_path / "one" / "episodes")
    _starts(fake_plus)
    out = tmp_path / "run"
    monkeypatch.setenv("FAKE_PLUS_KILL_AT_START", "3")  # each client process counts its own starts
    with pytest.raises(RuntimeError, match="exited with code -9 and wrote no report"):
        _over_workers(CFG, out, 2)
    assert ray["closed"] == 1 and not (out / "report.json").exists()
    assert sorted(p.name for p in (out / "episodes").glob("episode-*.json")) == [
        "episode-000000.json", "episode-000001.json"
    ]  # fmt: skip
    monkeypatch.delenv("FAKE_PLUS_KILL_AT_START")
    _starts(fake_plus)
    again, again_client = _over_workers(CFG, out, 3)
    assert ray["shards"][-3:] == [[2, 3], [4, 5], [6, 7]]  # the six missing, split three ways
    assert ray["ran"] == ray["shards"][-3:]  # (the killed run's worker reported nothing)
    assert len(_starts(fake_plus)) == 6
    assert again == one and again_client == one_client

    for i in (1, 6):  # the one-process run killed before these two episodes and its report
        (tmp_path / "one" / "episodes" / f"episode-{i:06d}.json").unlink()
    resumed, resumed_client = _over_workers(CFG, tmp_path / "one", 2)
    assert ray["shards"][-2:] == [[1], [6]] == ray["ran"][-2:] and len(_starts(fake_plus)) == 2
    assert resumed == one and resumed_client == one_client

    rerun, _ = _over_workers(CFG, tmp_path / "one", 2)  # all recorded: one worker's client skips them all
    assert ray["shards"][-1] == [] == ray["ran"][-1] and _starts(fake_plus) == [] and rerun == one


def test_a_task_that_breaks_in_a_worker_is_reported_and_dropped_as_in_one_process(
    fake_plus, tmp_path, monkeypatch, ray
):
    """The first task's env raises in its second episode: its error comes back in the worker's client
    report, the merged report lists it once and keeps none of its episodes (the recorded one is dropped,
    so a rerun asks again), as the one-process run does."""
    monkeypatch.setenv("FAKE_PLUS_FAIL_TASK", "pick_soup_view_0_0_100_2_4_initstate_0")
    one, one_client = _run(SeededPolicy(), CFG, tmp_path / "one", tmp_path / "one" / "episodes")
    two, two_client = _over_workers(CFG, tmp_path / "two", 2)
    assert [e["task"] for e in two_client["errors"]] == ["pick_soup_view_0_0_100_2_4_initstate_0"]
    assert len(two["records"]) == 6 and not (tmp_path / "two" / "episodes" / "episode-000000.json").exists()
    assert two == one and two_client == one_client


def test_a_record_folder_of_another_config_is_refused_by_the_driver_before_any_worker(
    fake_plus, tmp_path, ray
):
    from dataclasses import replace

    _over_workers(replace(CFG, families=(("camera", 1),)), tmp_path / "run", 2)
    _starts(fake_plus)
    n = len(ray["calls"])
    with pytest.raises(ValueError, match="records another evaluation") as err:
        _over_workers(replace(CFG, families=(("camera", 1),), first_init=1), tmp_path / "run", 2)
    assert "first_init 0 there, 1 here" in str(err.value) and "--overwrite" in str(err.value)
    assert len(ray["calls"]) == n and _starts(fake_plus) == []  # no worker started, no episode ran


def _report(out):
    rep = json.loads((out / "report.json").read_text())
    rep.pop("wall_s", None)
    return rep, json.loads((out / "plus_report.json").read_text())


def test_the_workers_driver_loads_no_weights_and_a_checkpoint_reports_as_one_process(
    libero_policy_dir, fake_plus, tmp_path, monkeypatch, ray, guarded_weights
):
    """`ervla eval --benchmark libero-plus --checkpoint C --workers 2`: the driver (whose from_pretrained
    raises) reads the cameras, state layout, records' key and protocol record from the checkpoint's files;
    each worker loads the weights once; report.json and plus_report.json equal a --workers 1 run's, and a
    --workers 1 record folder continues under --workers 2 (the two ways key the records alike)."""
    from ervla.cli import main

    monkeypatch.setenv(plus.PLUS_PYTHON_ENV, sys.executable)
    argv = ["eval", "--benchmark", "libero-plus", "--checkpoint", str(libero_policy_dir), "--tasks", SUITE,
            "--perturbations", "camera=2,layout", "--episodes", "2", "--image-size", "16", "16",
            "--execute-steps", "2", "--max-steps", "8", "--no-progress"]  # fmt: skip
    assert main([*argv, "--workers", "2", "--ray-address", "auto", "--out", str(tmp_path / "ray")]) == 0
    assert len(guarded_weights) == 2 and ray["calls"] == [("ray", 2, "auto")]
    assert ray["shards"] == [[0, 1, 2], [3, 4, 5]] == ray["ran"]
    ray["driver"] = False  # a --workers 1 run loads the policy itself
    assert main([*argv, "--out", str(tmp_path / "one")]) == 0
    ray["driver"] = True
    one = _report(tmp_path / "one")
    assert _report(tmp_path / "ray") == one
    assert len(one[0]["records"]) == 6 and len(one[0]["protocol"]["fingerprint"]) == 64
    assert one[1]["server"]["policy"] == "ervla"
    (tmp_path / "one" / "episodes" / "episode-000004.json").unlink()
    (tmp_path / "one" / "report.json").unlink()
    guarded_weights.clear()
    assert main([*argv, "--workers", "2", "--out", str(tmp_path / "one")]) == 0
    assert ray["shards"][2:] == [[4]] == ray["ran"][2:] and len(guarded_weights) == 1
    assert _report(tmp_path / "one") == one
