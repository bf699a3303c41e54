"""Defects that kept policies from learning (issue 9), each pinned by a test that failed on the old code."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from ervla.data.images import AugmentConfig, augment_image
from ervla.model.vlm.processor import ErvlaProcessor
from ervla.train.config import debug_cpu, get_train_preset


def test_one_image_cap_from_training_to_inference(tiny_backbone_dir):
    """debug-cpu trained on 32 x 32 crops while the saved processor kept 90k pixels, so evaluation fed 48
    image tokens where training had 3. Now the processor resizes both (model.processor.max_image_pixels,
    the cap's one place: the data config has no copy to set)."""
    from ervla.data.images import draw_augment
    from ervla.overrides import OverrideError

    for name in ("debug-cpu", "learn-cpu"):
        assert not hasattr(get_train_preset(name).sample_config().augment, "max_pixels")
    moved = r"data\.sample\.augment\.max_pixels: the field moved; set model\.processor\.max_image_pixels"
    with pytest.raises(OverrideError, match=moved):
        get_train_preset("debug-cpu", ["data.sample.augment.max_pixels=1024"])
    cfg = debug_cpu()
    proc = ErvlaProcessor.from_pretrained(tiny_backbone_dir, cfg.model.processor_config(), action_horizon=4)
    frame = np.random.default_rng(0).integers(0, 256, (128, 160, 3), dtype=np.uint8)
    augment = {"front": draw_augment(cfg.sample_config().augment, np.random.default_rng(1))}
    sample = {"instruction": "pick", "cot": None, "images": {"front": frame}}
    train_grid = proc([{**sample, "augment": augment}], train=False)["image_grid_thw"]
    eval_grid = proc([sample], train=False)["image_grid_thw"]  # the raw frame, as a policy sends it
    assert torch.equal(train_grid, eval_grid) and int(eval_grid.prod()) // 4 <= cap_tokens(cfg)


def cap_tokens(cfg) -> int:
    return cfg.model.processor.max_image_pixels // (32 * 32)  # one token per 32 x 32 pixels (merge 2)


def test_patch_embedding_matmul_equals_conv3d():
    """Qwen-VL's Conv3d patch embedding runs as one matmul (CPU Conv3d backward dominated a step): same
    outputs and gradients; other input shapes still go through Conv3d."""
    from ervla.model.vlm.backbone import patch_convs_as_linear

    torch.manual_seed(0)
    conv = torch.nn.Conv3d(3, 8, kernel_size=(2, 4, 4), stride=(2, 4, 4))
    fast = torch.nn.Sequential(torch.nn.Conv3d(3, 8, kernel_size=(2, 4, 4), stride=(2, 4, 4)))
    fast[0].load_state_dict(conv.state_dict())
    assert patch_convs_as_linear(fast) == 1 and list(fast.state_dict()) == ["0.weight", "0.bias"]
    x = torch.randn(5, 3, 2, 4, 4, requires_grad=True)
    x2 = x.detach().clone().requires_grad_(True)
    y, y2 = conv(x), fast(x2)
    torch.testing.assert_close(y2, y, atol=1e-5, rtol=1e-5)
    y.square().sum().backward()
    y2.square().sum().backward()
    torch.testing.assert_close(x2.grad, x.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(fast[0].weight.grad, conv.weight.grad, atol=1e-4, rtol=1e-4)
    big = torch.randn(1, 3, 4, 8, 8)  # not one patch per row: the Conv3d path
    torch.testing.assert_close(fast(big), conv(big))


def test_validation_reports_the_deployed_no_cot_error(train_config):
    """Validation forced /cot with the ground-truth CoT even with model.cot=false; now "val/..." is the
    /no_cot pass a deployed policy runs and "val/cot/..." the teacher-forced one (only when CoT is learnt)."""
    from ervla.train.loader import MicroBatches
    from ervla.train.trainer import Trainer

    tr = Trainer(train_config(steps=1))
    no_cot = MicroBatches(tr.val_data, tr.processor, 0, 1, 2, train=False, force_cot=False)[0]
    cot = MicroBatches(tr.val_data, tr.processor, 0, 1, 2, train=False, force_cot=True)
    assert (no_cot["labels"] == -100).all()  # no CoT text in any /no_cot prompt
    assert any((cot[k]["labels"] != -100).any() for k in range(6))  # /cot where a CoT exists
    val = tr.validate()
    assert {"val/action_mae", "val/cot/action_mae", "val/cot_token_acc"} <= set(val)
    off = Trainer(train_config(steps=1, model=replace(tr.cfg.model, cot=False))).validate()
    assert "val/action_mae" in off and not any(k.startswith("val/cot") for k in off)


def test_augment_without_a_size_keeps_the_size():
    img = np.zeros((48, 64, 3), np.uint8)
    assert augment_image(img, AugmentConfig(enabled=False), None).shape == (48, 64, 3)
