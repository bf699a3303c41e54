"""benchmarks/grasp_attempts.py measures what it names: the scripted expert, which grasps a car across its
width at its centre, is recorded at ~0 mm and ~0 degrees; the yaw error respects the jaws' half turn."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from ervla.envs.tabletop.env import make
from ervla.eval.references import ExpertPolicy

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "grasp_attempts.py"
_spec = importlib.util.spec_from_file_location("grasp_attempts", _PATH)
grasp_attempts = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(grasp_attempts)


def test_the_yaw_error_is_folded_by_the_half_turn():
    f = grasp_attempts.folded_yaw_error
    assert f(0.3, 0.3) == pytest.approx(0.0) and f(0.3 + np.pi, 0.3) == pytest.approx(0.0, abs=1e-12)
    assert f(0.0, np.pi / 2) == pytest.approx(np.pi / 2) and f(0.1, -0.1) == pytest.approx(0.2)
    assert f(np.pi - 0.1, 0.0) == pytest.approx(0.1)  # nearer the other jaw orientation


def test_the_expert_grasps_the_car_where_and_as_it_lies():
    env = make("drawer/basic/red_car", render_images=False, layout_spread=1.0)
    rec = grasp_attempts.episode(
        env, grasp_attempts.ExpertAfterReset(ExpertPolicy, env), seed=5, execute=10**6
    )
    env.close()
    assert rec["success"]
    s = grasp_attempts.summary([rec])
    # one close at the drawer handle (far from the car), one on the car: centred, turned to its heading
    assert s["closes_elsewhere"] == 1 and s["attempts"] == 1 and s["held"] == 1
    assert s["median"]["xy_mm"] < 5 and s["median"]["yaw_deg"] < 5
