"""A policy trained with the grasp goal (`model.loss_weights.goal`) says where it expects its next grasp:
"grasp_state" is the raw state the goal head's normalized change leads to; a model without the head adds
nothing, and a non-finite prediction is never sent."""

from __future__ import annotations

import numpy as np
import torch
from tests.policy.conftest import obs
from tests.policy.test_policy import STATE_DIM, by_hand_inputs, make_stats
from tests.policy.test_policy import policy as policy  # the plain policy fixture (a re-export)

from ervla.data.normalize import Normalizer
from ervla.model.config import LossWeights, tiny
from ervla.model.ervla.model import ERVLA
from ervla.policy import ErvlaPolicy, PolicyConfig


def goal_policy(tiny_backbone, tiny_backbone_cfg, tiny_processor) -> ErvlaPolicy:
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=tiny_backbone_cfg, loss_weights=LossWeights(goal=1.0)), tiny_backbone)
    with torch.no_grad():  # a head that predicts something other than zero
        for p in model.goal_head.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return ErvlaPolicy(model, tiny_processor, make_stats(), norm_mode="gaussian", cfg=PolicyConfig(seed=3))


def test_the_grasp_state_is_the_state_plus_the_predicted_change(
    tiny_backbone, tiny_backbone_cfg, tiny_processor
):
    policy = goal_policy(tiny_backbone, tiny_backbone_cfg, tiny_processor)
    out = policy.infer(obs())
    norm, batch, state, dims = by_hand_inputs(policy)
    goal = policy.model.predict(batch, state, dim_mask=dims)["goal"][0, :STATE_DIM].numpy()
    now = norm.normalize("observation.state", np.asarray(obs()["state"], np.float64))
    want = norm.unnormalize("observation.state", now + goal)
    assert out["grasp_state"].shape == (STATE_DIM,) and out["grasp_state"].dtype == np.float32
    np.testing.assert_allclose(out["grasp_state"], want, rtol=1e-5, atol=1e-5)
    assert np.abs(out["grasp_state"] - np.asarray(obs()["state"])).max() > 1e-3  # it does predict a change
    batch_out = policy.infer_batch([obs(), obs()], [policy.episode_state(0), policy.episode_state(1)])
    assert all("grasp_state" in r for r in batch_out)


def test_no_head_no_grasp_state_and_non_finite_is_never_sent(
    policy, tiny_backbone, tiny_backbone_cfg, tiny_processor
):
    assert "grasp_state" not in policy.infer(obs())
    goal = goal_policy(tiny_backbone, tiny_backbone_cfg, tiny_processor)
    with torch.no_grad():
        goal.model.goal_head.net[-1].bias.fill_(float("nan"))
    out = goal.infer(obs())
    assert "grasp_state" not in out and np.isfinite(out["actions"]).all()


def test_grasp_state_inverts_the_normalization(policy):
    norm = Normalizer(make_stats(), "gaussian")
    state = np.asarray(obs()["state"], np.float64)
    change = np.zeros(60)
    change[:STATE_DIM] = 0.5
    got = policy.grasp_state(change, state)
    back = norm.normalize("observation.state", got.astype(np.float64))
    np.testing.assert_allclose(back, norm.normalize("observation.state", state) + 0.5, rtol=1e-5, atol=1e-5)
