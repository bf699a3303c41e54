"""`optim.vlm_lr_scale`: the VLM's weights move at that fraction of the heads' learning rate, and at 1 the
optimizer is the one every earlier checkpoint saved (two groups, so resume fits)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from ervla.train.build import is_vlm_parameter, param_groups
from ervla.train.config import CheckpointConfig, OptimConfig, ValConfig
from ervla.train.trainer import Trainer

LR = 1e-3


def test_vlm_parameters_are_found_through_wrappers():
    assert is_vlm_parameter("backbone.vlm.model.language_model.layers.0.mlp.up_proj.weight")
    assert is_vlm_parameter("module._orig_mod.backbone.vlm.lm_head.weight")  # DDP around torch.compile
    assert not is_vlm_parameter("dit.blocks.0.attn.q.weight") and not is_vlm_parameter("backbone_vlm.x")
    with pytest.raises(ValueError, match=r"optim\.vlm_lr_scale=0"):
        OptimConfig(vlm_lr_scale=0.0)


def _one_step(train_config, tmp_path, scale: float) -> tuple[Trainer, dict[str, float]]:
    """The largest |change| of each parameter in one AdamW step from the same start (no warmup, no weight
    decay, no clipping: Adam's first step moves every weight with a gradient by ~its group's LR)."""
    cfg = train_config(steps=1, val=ValConfig(every=0), checkpoint=CheckpointConfig(every=100, keep_last=1),
                       output_dir=str(tmp_path / f"scale-{scale:g}"))  # fmt: skip
    optim = OptimConfig(lr=LR, min_lr=LR, warmup_steps=0, weight_decay=0.0, grad_clip=1e9, vlm_lr_scale=scale)
    trainer = Trainer(replace(cfg, optim=optim))
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters() if p.requires_grad}
    trainer.fit()
    after = dict(trainer.model.named_parameters())
    return trainer, {n: float((after[n].detach() - w).abs().max()) for n, w in before.items()}


def test_the_vlm_moves_at_its_fraction_of_the_lr(train_config, tmp_path):
    slow, delta = _one_step(train_config, tmp_path, 0.01)
    assert [g["lr"] for g in slow.optimizer.param_groups] == pytest.approx([LR, LR, LR * 0.01, LR * 0.01])
    assert len(param_groups(slow.model, 0.1, LR, 1.0)) == 2  # at 1: what every checkpoint before it saved
    vlm = [n for n in delta if is_vlm_parameter(n)]
    heads = [n for n in delta if not is_vlm_parameter(n)]
    assert vlm and heads and any(n.startswith("dit.") for n in heads)
    assert max(delta[n] for n in vlm) == pytest.approx(LR * 0.01, rel=0.05)  # the VLM at 1% of the step
    assert max(delta[n] for n in heads) == pytest.approx(LR, rel=0.05)  # the heads at the full LR
