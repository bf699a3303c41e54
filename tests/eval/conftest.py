"""A tiny random ERVLA policy (choice head on) whose stats match the simulator's state and action widths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


def _sim_widths() -> tuple[int, int]:
    import ervla.envs.tabletop as sim

    env = sim.make("clearing/basic/empty_can", render_images=False)
    return env.observation_space["state"].shape[0], env.action_space.shape[0]


@pytest.fixture(scope="session")
def tiny_policy_dir(tiny_backbone_dir: Path, tmp_path_factory) -> Path:
    """A saved ErvlaPolicy folder: tiny Qwen3-VL backbone, T = 4, the front camera only, 32 x 32 images."""
    import torch

    from ervla.data.stats import DatasetStats, RunningStats
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.model.vlm.tiny import tiny_backbone_cfg
    from ervla.policy import ErvlaPolicy, PolicyConfig

    state_dim, action_dim = _sim_widths()
    bcfg = tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = ERVLA(tiny(backbone=bcfg), VLMBackbone.from_pretrained(bcfg).eval())
        with torch.no_grad():  # lift AdaLN-zero so the chunk depends on the observation
            for p in model.dit.parameters():
                p.add_(0.05 * torch.randn_like(p))
    assert model.choice_head is not None
    rng = np.random.default_rng(0)
    feats = {}
    for key, d, scale in (("action", action_dim, 0.01), ("observation.state", state_dim, 0.1)):
        rs = RunningStats(key, d)
        rs.update(rng.normal(0.0, scale, (200, d)))
        feats[key] = rs.result()
    pcfg = ProcessorConfig(views=("front",), max_image_pixels=32 * 32)
    processor = ErvlaProcessor.from_pretrained(tiny_backbone_dir, pcfg, bcfg.action_horizon)
    policy = ErvlaPolicy(model, processor, DatasetStats.build(feats), cfg=PolicyConfig(seed=3))
    out = tmp_path_factory.mktemp("tiny_policy") / "policy"
    policy.save(out)
    return out


@pytest.fixture(scope="session")
def tiny_policy(tiny_policy_dir: Path):
    from ervla.policy import ErvlaPolicy

    return ErvlaPolicy.load(tiny_policy_dir)
