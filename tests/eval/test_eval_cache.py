"""The one evaluation cache of the studies and the learning benchmark (`ervla.eval.cache`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ervla.eval.cache import cache_key, cache_path, cached


def test_the_key_is_the_hash_the_callers_wrote_their_caches_under():
    """Golden: the studies hashed json.dumps(setting, sort_keys=True) and benchmarks/learning.py
    json.dumps([ckpt, head, setting], sort_keys=True, default=str); a changed canonical form would orphan
    every cached evaluation on disk. Regenerate with hashlib.sha256(that JSON).hexdigest()[:16]."""
    setting = {"mode": "no_cot", "episodes": 10, "seed": 100000, "tasks": "clearing/basic", "max_steps": None}
    assert cache_key(setting) == "972f972178b80d0d"
    assert cache_key(dict(reversed(list(setting.items())))) == cache_key(setting)  # key order is not meaning
    assert cache_key([Path("/r/ckpt"), {"head": "choice"}, setting]) == cache_key(
        ["/r/ckpt", {"head": "choice"}, setting]
    )
    assert cache_key({**setting, "episodes": 11}) != cache_key(setting)


def test_the_path_names_the_evaluation_and_lives_beside_the_run(tmp_path):
    p = cache_path(tmp_path, "Flow, noise 0", {"a": 1})
    assert p.parent == tmp_path / "eval" and p.name == f"flow-noise-0-{cache_key({'a': 1})}.json"


def test_a_result_is_computed_once_and_a_failed_one_leaves_nothing(tmp_path):
    path = cache_path(tmp_path, "choice head", {"seed": 1})
    calls = []

    def run() -> dict:
        calls.append(1)
        return {"result": {"success_rate": 0.5}}

    assert cached(path, run) == cached(path, run) == {"result": {"success_rate": 0.5}}
    assert len(calls) == 1 and json.loads(path.read_text()) == {"result": {"success_rate": 0.5}}

    other = cache_path(tmp_path, "choice head", {"seed": 2})

    def killed() -> dict:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cached(other, killed)
    assert not other.exists() and list((tmp_path / "eval").iterdir()) == [path]  # no partial file either


def test_a_cache_that_is_not_an_object_is_refused_by_name(tmp_path):
    path = cache_path(tmp_path, "choice head", {})
    path.parent.mkdir(parents=True)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match=r"holds a JSON list, not an object; delete it"):
        cached(path, dict)


def test_the_learning_benchmark_runs_the_references_once_per_setting(tmp_path, monkeypatch):
    """benchmarks/learning.py's expert and random references depend on the setting only: each `--axes`
    axis used to rerun both (minutes each) on every invocation; now they are cached beside the run."""
    import importlib.util
    import sys

    import ervla.eval.references as references_module
    from ervla.eval.config import EpisodeRecord

    spec = importlib.util.spec_from_file_location("learning_bench", Path("benchmarks/learning.py").resolve())
    learning = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "learning_bench", learning)  # its dataclasses resolve it by name
    spec.loader.exec_module(learning)

    class Result:
        def __init__(self):
            self.records = [
                EpisodeRecord("clearing/basic/red_can", "clearing", "basic", 1, True, 1.0, 9, "none")
            ]
            self.wall_s = 0.1

    calls = []

    def references(cfg):
        calls.append(cfg.perturbations)
        return {"expert": Result(), "random": Result()}

    monkeypatch.setattr(references_module, "evaluate_references", references)
    ckpt = tmp_path / "train" / "checkpoints" / "step-1"
    ckpt.mkdir(parents=True)
    target = learning.TARGETS["fixed"]

    def run(pert: str) -> dict:
        return learning.closed_loop(ckpt, target, 1, 4, pert, 1, (0.0,), 5, only=("no head",))

    first = run("")
    assert run("") == first and calls == [""]  # cached: the second call evaluates nothing
    assert set(first) == {"expert", "random"} and first["expert"]["success_rate"] == 1.0
    run("lighting=0.5")
    assert calls == ["", "lighting=0.5"]  # another setting is another evaluation
