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
