"""The learning path end to end, closed loop: a tiny policy fitted to one fixed-layout demonstration must
drive the simulated arm along it. Anything that silently breaks learning -- an image cap that differs between
training and inference, normalization that does not invert, a state layout the simulator does not send, a
chunk executed in the wrong order -- shows up here as a policy that wanders off the demonstrated path.

Recipe (seconds on 2 cores): the first 40 steps of a scripted demonstration of clearing/basic/red_can
(approach and descent to the can, ~19 cm of travel) at 32 x 32 px, one camera; learn-cpu at that resolution,
300 steps at lr 3e-3; then the checkpoint drives the arm from the same start for 40 steps, re-planning every
4 actions. Measured with learn-cpu's two-layer choice head (the same figures on 1 and 2 threads): mean TCP
distance to the demonstration 6.3 mm (choice head) and 21.2 mm (flow head; the bound is 25); holding still
is 182 mm away on average.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

STEPS, HORIZON, PX = 300, 40, 32


@pytest.fixture(scope="module")
def fitted(tmp_path_factory, tiny_backbone_dir):
    import torch

    import ervla.envs.tabletop as sim
    from ervla.data.corpus import write_corpus
    from ervla.envs.tabletop.record import RecordConfig, rollout_expert
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.trainer import Trainer

    root = tmp_path_factory.mktemp("overfit")
    env = sim.make("clearing/basic/red_can", layout_spread=0.0, cameras=("front",), image_size=(PX, PX))
    ep, _ = rollout_expert(env, 0, expert_seed=7, config=RecordConfig(boxes=False, max_steps=HORIZON))
    write_corpus([ep], str(root / "corpus"), "overfit")
    cfg = get_train_preset(
        "learn-cpu",
        [f"model.backbone.model_id={tiny_backbone_dir}", f"output_dir={root / 'train'}", f"steps={STEPS}",
         f"checkpoint.every={STEPS}", "val.every=0", "log.progress=false", "log.tensorboard=false",
         f"model.processor.max_image_pixels={PX * PX}", 'model.processor.views=["front"]',
         "optim.lr=3e-3", "optim.min_lr=3e-4", "optim.warmup_steps=20"],
    )  # fmt: skip
    cfg = replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("overfit", str(root / "corpus"), 1.0),)))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        history = Trainer(cfg).fit()
    finally:
        torch.set_num_threads(threads)
    return env, ep, resolve_checkpoint("latest", root / "train"), history


def _track(env, policy, demo_pos: np.ndarray) -> np.ndarray:
    """Distances (m) of the closed-loop TCP to the demonstration, step by step."""
    obs, info = env.reset(seed=0)
    policy.reset(0)
    queue, dist = [], []
    for t in range(HORIZON):
        if not queue:
            out = policy.infer(
                {"images": obs["images"], "instruction": info["instruction"], "state": obs["state"]}
            )
            queue = list(out["actions"][:4])
        obs, _, _, _, info = env.step(queue.pop(0))
        dist.append(float(np.linalg.norm(obs["state"][:3] - demo_pos[t + 1])))
    return np.asarray(dist)


@pytest.mark.parametrize("head", ["choice", "flow"])
def test_tiny_policy_follows_its_demonstration_closed_loop(fitted, head):
    from ervla.policy import ErvlaPolicy, PolicyConfig

    env, ep, ckpt, history = fitted
    demo_pos = ep.arms["main"].ee_pos
    travel = float(np.linalg.norm(demo_pos[HORIZON] - demo_pos[0]))
    hold_still = np.linalg.norm(demo_pos[1 : HORIZON + 1] - demo_pos[0], axis=1).mean()
    assert travel > 0.15 and hold_still > 0.08  # the segment is a real motion, not a pose to hold
    assert history[-1]["choice"] < 0.5 * history[0]["choice"]  # it fitted
    dist = _track(env, ErvlaPolicy.load(ckpt, cfg=PolicyConfig(head=head)), demo_pos)
    assert dist.mean() < 0.025, f"closed loop {1000 * dist.mean():.1f} mm from the demonstration on average"
    assert dist.mean() < hold_still / 4
    assert dist[-1] < 0.035  # and it ends near the can, not somewhere else
