"""`generate` writes a LeRobot v3 dataset that reads back, identically for any worker count."""

from __future__ import annotations

from pathlib import Path

import pytest

from ervla.data.episode import find_problems
from ervla.data.lerobot import LeRobotSource
from ervla.envs.tabletop.generate import GenerateArgs, generate


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_generate_is_deterministic_across_worker_counts(tmp_path):
    args = GenerateArgs(family="clearing", tier="basic", episodes=2, seed=4, image_size=(32, 32))
    one = generate(GenerateArgs(**{**args.__dict__, "out": tmp_path / "w1", "workers": 1}))
    two = generate(GenerateArgs(**{**args.__dict__, "out": tmp_path / "w2", "workers": 2}))
    assert _files(one) == _files(two)
    src = LeRobotSource(one)
    ep = src.episode(1)
    assert find_problems(ep, require_calibration=True) == []
    assert ep.metadata["task_id"] == "clearing/basic/bottle"  # episode i runs task i mod 5
    assert ep.metadata["success"] and ep.boxes and "gripper" in ep.boxes["front"]


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="camera"):
        generate(GenerateArgs(out=tmp_path / "x", perturbations="camera=0.5"))
    with pytest.raises(ValueError, match="tier 'hard'"):
        generate(GenerateArgs(out=tmp_path / "x", tier="hard"))
    with pytest.raises(ValueError, match="episodes"):
        generate(GenerateArgs(out=tmp_path / "x", episodes=0))
