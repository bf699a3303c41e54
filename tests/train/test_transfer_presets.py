"""The VLM-to-VLA transfer-study presets (paper appendix, training-protocol table)."""

from __future__ import annotations

import math

import pytest

from ervla.train.build import lr_lambda
from ervla.train.config import TRAIN_PRESETS, TrainConfig, get_train_preset


@pytest.mark.parametrize(
    ("name", "steps", "data_of"),
    [("transfer-libero", 10_000, "libero-post"), ("transfer-vlabench", 20_000, "vlabench-post")],
)
def test_transfer_presets_follow_the_protocol_table(name, steps, data_of):
    cfg = get_train_preset(name)
    assert cfg.steps == steps
    o = cfg.optim
    assert (o.lr, o.min_lr, o.betas, o.weight_decay, o.warmup_steps, o.grad_clip) == (
        1e-4,
        5e-7,
        (0.9, 0.95),
        0.1,
        2000,
        1.0,
    )
    assert cfg.model.model_type == "ar_fast" and cfg.model.horizon == 10
    assert cfg.model.processor.p_cot == 0.5 and cfg.model.processor.max_image_pixels == 90_000
    assert cfg.checkpoint.every == 2000 and cfg.mixed_precision == "bf16"
    assert cfg.data == TRAIN_PRESETS[data_of]().data  # same data preprocessing as the post-training preset
    lam = lr_lambda(cfg)
    assert math.isclose(lam(2000) * o.lr, 1e-4, rel_tol=1e-6)
    assert math.isclose(lam(steps) * o.lr, 5e-7, rel_tol=1e-3)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    no_cot = get_train_preset(name, ablation="no-cot")
    assert no_cot.model.processor_config().p_cot == 0.0


def test_libero_post_normalizes_the_four_suites_as_one_embodiment():
    """The paper normalizes LIBERO as one robot: the four suites form one normalization group (the trainer
    groups corpora by `embodiment or name`), so evaluation on any suite acts with the stats it trained on."""
    from ervla.train.config import get_train_preset

    corpora = get_train_preset("libero-post").data.corpora
    assert len(corpora) == 4
    assert {e.embodiment or e.name for e in corpora} == {"libero"}
