"""The grasp goal end to end in training: both switches or neither, the loader carries the targets, the
loop logs the goal loss, validates, and trains the goal head (`ervla.data.goal`,
`ervla.model.ervla.goal_head`)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from ervla.data.goal import GoalConfig
from ervla.train.config import CheckpointConfig, ValConfig
from ervla.train.trainer import Trainer

GOAL = GoalConfig(gripper_dim=6, state_dims=(0, 1, 2))


def with_goal(cfg, data_goal: GoalConfig | None, weight: float):
    data = (
        cfg.data if data_goal is None else replace(cfg.data, sample=replace(cfg.data.sample, goal=data_goal))
    )
    model = replace(cfg.model, loss_weights=replace(cfg.model.loss_weights, goal=weight))
    return replace(cfg, data=data, model=model)


def test_one_switch_alone_is_refused_by_name(train_config):
    """Where the data pipeline is derived (overrides are applied one at a time, so not at construction)."""
    base = train_config(steps=1)
    with pytest.raises(
        ValueError, match=r"data\.sample\.goal\.gripper_dim=None but model\.loss_weights\.goal=1"
    ):
        with_goal(base, None, 1.0).sample_config()
    with pytest.raises(ValueError, match=r"needs both"):
        with_goal(base, GOAL, 0.0).sample_config()
    with pytest.raises(ValueError, match=r"needs both"):
        Trainer(with_goal(base, GOAL, 0.0))


def test_training_logs_the_goal_loss_and_trains_its_head(train_config):
    seen = []

    def keep(step, m, batch):
        seen.append(batch)
        return batch

    base = train_config(steps=3, val=ValConfig(every=2, batches=1), checkpoint=CheckpointConfig(every=100))
    cfg = with_goal(base, GOAL, 1.0)
    trainer = Trainer(cfg, batch_hook=keep)
    validated = []
    validate = trainer.validate
    trainer.validate = lambda: validated.append(validate()) or validated[-1]
    before = {n: p.detach().clone() for n, p in trainer.unwrapped.goal_head.named_parameters()}
    history = trainer.fit()
    assert all("goal" in r and r["goal"] > 0 and torch.isfinite(torch.tensor(r["goal"])) for r in history)
    assert len(validated) == 1 and validated[0]  # validation ran (at step 2), on batches with the goal
    after = dict(trainer.unwrapped.goal_head.named_parameters())
    assert any(not torch.equal(before[n], after[n].detach()) for n in before)
    b = seen[0]
    assert b["goal"].shape == b["state"].shape and b["goal_mask"].dtype == torch.bool
    assert b["goal_mask"][:, :3].any() and not b["goal_mask"][:, 3:].any()
