"""`ervla eval --embodiment NAME`: a multi-embodiment checkpoint acts as the named embodiment (its stats and
layout), not only as its default; an unknown name and --expert with a name are one-line errors."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from ervla.cli import main

CAN = "clearing/basic/empty_can"
QUICK = ["--episodes", "1", "--max-steps", "4", "--image-size", "32", "32", "--no-progress"]
QUICK += ["--references", ""]


def _errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.fixture(scope="module")
def two_embodiments(tiny_policy_dir, tmp_path_factory):
    """The tiny simulator policy saved with a second, wider embodiment ("wide") as the default."""
    from ervla.data.embodiments import EmbodimentStats
    from ervla.data.stats import DatasetStats, RunningStats
    from ervla.policy import ErvlaPolicy

    sim = ErvlaPolicy.load(tiny_policy_dir)
    rng = np.random.default_rng(1)
    feats = {}
    for key in ("action", "observation.state"):
        d = sim.stats[key].width + 3  # not the simulator's widths: acting as "wide" cannot step it
        rs = RunningStats(key, d)
        rs.update(rng.normal(0.0, 0.1, (50, d)))
        feats[key] = rs.result()
    wide = DatasetStats.build(feats)
    both = EmbodimentStats({"wide": wide, "sim": sim.stats}, default="wide")
    policy = ErvlaPolicy(sim.model, sim.processor, wide, cfg=sim.cfg, embodiments=both, embodiment="wide")
    out = tmp_path_factory.mktemp("two_embodiments") / "policy"
    policy.save(out)
    assert json.loads((out / "embodiments.json").read_text())["default"] == "wide"
    return out


def test_named_embodiment_is_the_one_evaluated(two_embodiments, tmp_path, caplog):
    # the default ("wide") expects a wider state than the simulator gives: the run stops with that error
    assert main(["eval", "--checkpoint", str(two_embodiments), "--tasks", CAN, *QUICK,
                 "--out", str(tmp_path / "default")]) != 0  # fmt: skip
    assert any("state" in m for m in _errors(caplog))
    caplog.clear()
    argv = ["eval", "--checkpoint", str(two_embodiments), "--embodiment", "sim", "--tasks", CAN, *QUICK]
    assert main([*argv, "--out", str(tmp_path / "sim")]) == 0
    report = json.loads((tmp_path / "sim" / "report.json").read_text())
    (rec,) = report["records"]
    assert rec["task_id"] == CAN and rec["steps"] >= 1


def test_unknown_embodiment_and_expert_with_one_are_refused(two_embodiments, tmp_path, caplog):
    argv = ["eval", "--checkpoint", str(two_embodiments), "--embodiment", "tripod", "--tasks", CAN, *QUICK]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 2
    (msg,) = _errors(caplog)
    assert "tripod" in msg and "'wide', 'sim'" in msg
    caplog.clear()
    argv = ["eval", "--expert", "--embodiment", "sim", "--tasks", CAN]
    assert main([*argv, "--out", str(tmp_path / "b")]) == 2
    assert _errors(caplog) == ["--embodiment sim applies to a checkpoint; drop it with --expert"]
    assert not (tmp_path / "b").exists()
