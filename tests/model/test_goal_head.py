"""The grasp-goal head (`model.loss_weights.goal`, not in the paper): off it does not exist; on it adds its
masked MSE to the loss, only the masked entries count, its gradient shapes the readout (and, through it,
the VLM) but not the DiT, it needs the targets, and it persists."""

from __future__ import annotations

import copy

import pytest
import torch
from tests.model.test_readout import GRID
from tests.model.test_readout import build as build_readout

from ervla.model.config import LossWeights, tiny
from ervla.model.ervla.model import ERVLA, GOAL_KEY, LOSS_KEYS
from ervla.model.ervla.readout import ReadoutConfig

T, D = 4, 60


@pytest.fixture
def batch(two_view_batch):
    return two_view_batch


def build(backbone, backbone_cfg, goal: float, readout: ReadoutConfig = GRID) -> ERVLA:
    return build_readout(backbone, backbone_cfg, readout, loss_weights=LossWeights(goal=goal))


def data(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(n, D, dtype=torch.bool)
    mask[:, :9] = True
    mask[-1] = False  # the last sample is past its episode's last grasp
    return {
        "state": torch.randn(n, D, generator=g),
        "actions": torch.randn(n, T, D, generator=g),
        "noise": torch.randn(n, T, D, generator=g),
        "t": torch.rand(n, generator=g),
        "goal": torch.randn(n, D, generator=g) * mask,
        "goal_mask": mask,
    }


def run(model: ERVLA, batch, d, **kw) -> dict[str, torch.Tensor]:
    return model(batch, d["state"], d["actions"], noise=d["noise"], t=d["t"], **kw)


def test_off_there_is_no_head_and_the_loss_is_the_papers(tiny_backbone, tiny_backbone_cfg, batch):
    plain = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=0.0)
    assert plain.goal_head is None and not any(k.startswith("goal_head") for k in plain.state_dict())
    d = data(3)
    out = run(plain, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])  # targets given: ignored
    assert tuple(out) == LOSS_KEYS


def test_on_it_adds_its_weighted_masked_mse(tiny_backbone, tiny_backbone_cfg, batch):
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=0.5).eval()
    d = data(3)
    with torch.no_grad():
        out = run(on, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])
        assert tuple(out) == (*LOSS_KEYS, GOAL_KEY) and float(out[GOAL_KEY]) > 0
        rest = sum(w * out[k] for k, w in (("vlm", 1), ("flow", 1), ("choice", 1), ("score", 1)))
        torch.testing.assert_close(out["loss"], rest + 0.5 * out[GOAL_KEY])
        # what the mask leaves out does not count: other values there give the same loss
        noisy = d["goal"] + 9.0 * (~d["goal_mask"])
        again = run(on, batch, d, goal=noisy, goal_mask=d["goal_mask"])
        torch.testing.assert_close(again[GOAL_KEY], out[GOAL_KEY], rtol=0, atol=0)
        moved = d["goal"] + 1.0 * d["goal_mask"]
        assert float(run(on, batch, d, goal=moved, goal_mask=d["goal_mask"])[GOAL_KEY]) != float(
            out[GOAL_KEY]
        )
        # a batch where no sample has a goal: zero
        none = torch.zeros_like(d["goal_mask"])
        assert float(run(on, batch, d, goal=d["goal"], goal_mask=none)[GOAL_KEY]) == 0.0


def test_its_gradient_reaches_the_readout_and_the_vlm_not_the_dit(tiny_backbone, tiny_backbone_cfg, batch):
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=1.0)
    d = data(3)
    out = run(on, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])
    out[GOAL_KEY].backward()
    grads = {n: p.grad for n, p in on.named_parameters() if p.requires_grad}

    def hit(prefix: str) -> bool:
        return any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if n.startswith(prefix))

    assert hit("goal_head.") and hit("readout.") and hit("backbone.")
    assert not hit("dit.") and not hit("choice_head.")


def test_without_a_readout_it_reads_the_score_state(tiny_backbone, tiny_backbone_cfg, batch):
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=1.0, readout=ReadoutConfig())
    assert on.goal_head.net[1].in_features == on.backbone.hidden_size
    d = data(3)
    run(on, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])[GOAL_KEY].backward()
    assert on.goal_head.net[1].weight.grad.abs().sum() > 0


def test_on_without_targets_names_the_data_switch(tiny_backbone, tiny_backbone_cfg, batch):
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=1.0)
    with pytest.raises(ValueError, match=r"data\.sample\.goal\.gripper_dim"):
        run(on, batch, data(3))


def test_the_head_persists(tiny_backbone, tiny_backbone_cfg, batch, tmp_path):
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=1.0).eval()
    with torch.no_grad():
        for p in on.goal_head.parameters():
            p.add_(0.1)
    on.save_pretrained(tmp_path / "m")
    back = ERVLA.from_pretrained(tmp_path / "m").eval()
    d = data(3)
    with torch.no_grad():
        a = run(on, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])[GOAL_KEY]
        b = run(back, batch, d, goal=d["goal"], goal_mask=d["goal_mask"])[GOAL_KEY]
    torch.testing.assert_close(b, a)


def test_the_ar_baseline_refuses_a_goal_weight():
    with pytest.raises(ValueError, match=r"loss_weights\.goal=1\.0 with model_type='ar_fast'"):
        tiny(model_type="ar_fast", loss_weights=LossWeights(goal=1.0))


def test_predict_returns_the_goal_only_with_a_head(tiny_backbone, tiny_backbone_cfg, batch):
    d = data(3)
    on = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=1.0).eval()
    off = build(copy.deepcopy(tiny_backbone), tiny_backbone_cfg, goal=0.0).eval()
    got = on.predict(batch, d["state"], noise=d["noise"])
    assert got["goal"].shape == (3, D) and "goal" not in off.predict(batch, d["state"], noise=d["noise"])
    with torch.no_grad():  # the same features as the training loss reads
        seen = on.image_readout(on.backbone(batch, d["state"], compute_lm_loss=False), batch)
        torch.testing.assert_close(got["goal"], on.goal_head(seen))
