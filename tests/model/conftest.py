"""Shared fixtures for model tests: one tiny Qwen3-VL checkpoint per session, backbone, processor, samples."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

# a frame-level CoT annotation in the paper's LIBERO-10 format (appendix C), shortened trajectory
LIBERO_COT = {
    "Understanding": {"goal": "turn on the stove and put the moka pot on it"},
    "Grounding": {
        "visible_objects": {
            "cam0": {"moka_pot_1": [395, 527, 688, 789], "flat_stove_1": [94, 418, 395, 754]},
            "cam1": {"moka_pot_1": [219, 0, 699, 219]},
        }
    },
    "Planning": {
        "plan": [
            {"id": 1, "subtask": "approach stove knob"},
            {"id": 2, "subtask": "grasp stove knob"},
            {"id": 3, "subtask": "turn stove knob"},
        ],
        "subtask_name": "approach stove knob",
        "subtask_reasoning": "No actions have been completed yet as the gripper remains open.",
    },
    "Acting": {
        "movement_description": "move left 4 cm, keep gripper open",
        "gripper_pose": {"cam0": [508, 234]},
        "waypoint_px": {"cam0": [[504, 234], [500, 234], [-1, -1]]},
        "subtask_end": 61,
    },
}


@pytest.fixture(scope="session")
def tiny_backbone_cfg(tiny_backbone_dir: Path):
    """BackboneConfig of the tiny checkpoint: float32, T = 4 action queries, 60-wide state."""
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    return tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)


@pytest.fixture(scope="session")
def _tiny_backbone_template(tiny_backbone_cfg):
    from ervla.model.vlm.backbone import VLMBackbone

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return VLMBackbone.from_pretrained(tiny_backbone_cfg).eval()


@pytest.fixture
def tiny_backbone(_tiny_backbone_template):
    """A fresh (deep-copied, eval-mode) VLMBackbone per test, so tests may train or perturb it."""
    return copy.deepcopy(_tiny_backbone_template)


@pytest.fixture(scope="session")
def tiny_processor(tiny_backbone_dir: Path, tiny_backbone_cfg):
    """ErvlaProcessor of the tiny checkpoint with the default ProcessorConfig and the backbone's T."""
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig

    return ErvlaProcessor.from_pretrained(
        tiny_backbone_dir, ProcessorConfig(), tiny_backbone_cfg.action_horizon
    )


@pytest.fixture
def libero_cot() -> dict:
    """A copy of LIBERO_COT (the paper's LIBERO-10 frame JSON, shortened)."""
    return copy.deepcopy(LIBERO_COT)


@pytest.fixture
def make_sample():
    """make_sample(seed, instruction=..., cot=..., sizes={view: (H, W)}, **extra) -> processor sample."""

    def make(
        seed: int = 0, instruction: str = "put the moka pot on the stove", cot=LIBERO_COT, sizes=None, **kw
    ):
        rng = np.random.default_rng(seed)
        sizes = sizes or {"cam0": (64, 64), "cam1": (32, 64)}
        images = {v: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for v, hw in sizes.items()}
        return {"images": images, "instruction": instruction, "cot": copy.deepcopy(cot), **kw}

    return make


TWO_VIEWS = ("cam0", "cam1")  # the fixed camera order of the two-view batches (image readout, goal head)


@pytest.fixture(scope="session")
def two_view_processor(tiny_backbone_dir: Path):
    """ErvlaProcessor of the tiny checkpoint with a fixed view order (`TWO_VIEWS`), no CoT, T = 4."""
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig

    return ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(views=TWO_VIEWS, p_cot=0.0), 4)


@pytest.fixture
def two_view_batch(two_view_processor, make_sample):
    """Three samples, their two views of other shapes (64 x 64 and 64 x 96), processed for training."""
    import random

    samples = [make_sample(s, sizes={"cam0": (64, 64), "cam1": (64, 96)}) for s in range(3)]
    return two_view_processor(samples, train=True, rng=random.Random(0))
