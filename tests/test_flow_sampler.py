"""benchmarks/flow_sampler.py's split of a sample's error: exact, and ~1 for an honest sampler."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "flow_sampler.py"
_spec = importlib.util.spec_from_file_location("flow_sampler", _PATH)
flow_sampler = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(flow_sampler)


def test_the_split_is_exact_and_an_honest_sampler_is_calibrated():
    rng = np.random.default_rng(0)
    F, K, H = 400, 64, 4
    centre = rng.normal(0, 0.01, (F, 1, H, 3))  # the posterior's mean per frame (m)
    truth = centre[:, 0] + rng.normal(0, 0.003, (F, H, 3))  # the truth: one more draw of the posterior
    honest = centre + rng.normal(0, 0.003, (F, K, H, 3))
    r = flow_sampler.decompose(honest, truth)
    assert np.isclose(r["sample_sq_mm2"], r["bias_sq_mm2"] + r["spread_sq_mm2"], rtol=1e-9)
    assert 0.9 < r["calibration"] < 1.1
    # twice the spread the model's error warrants: overdispersed, and one sample is worse than the mean
    wide = centre + rng.normal(0, 0.006, (F, K, H, 3))
    w = flow_sampler.decompose(wide, truth)
    assert w["calibration"] > 3.0 and w["sample_mae_mm"] > 1.5 * w["mean_mae_mm"]
    # a deterministic head has no spread
    same = np.repeat(centre, 2, axis=1)
    assert flow_sampler.decompose(same, truth)["spread_sq_mm2"] == 0.0
