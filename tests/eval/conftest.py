"""Shared by tests/eval: a tiny random ERVLA policy (choice head on) whose stats match the simulator's state
and action widths, and the fake LIBERO env (`FakeLiberoEnv`) of the LIBERO resume and workers tests."""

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


class Killed(RuntimeError):
    """Raised by a `FakeLiberoEnv` at its `die_at_reset`-th reset: the evaluation process dies there."""


class FakeLiberoEnv:
    """A LIBERO env stand-in with the cameras and 7-D state of the real one (tests/libero runs the real one):
    success once the summed first action dim passes the threshold `need[init state % len(need)]`, else the
    step cap (8) ends the episode; the frames change with the sum and the step. `die_at_reset`: the n-th
    reset over every env sharing `resets` raises `Killed`. A test module binds its own `need` table
    (functools.partial) and passes the result as `evaluate_libero`'s env factory (task, env config)."""

    max_steps = 8

    def __init__(self, task, config, need: tuple[float, ...], die_at_reset=None, resets=None):
        self.task, self.config, self.needs = task, config, tuple(need)
        self.die_at_reset, self.resets = die_at_reset, resets if resets is not None else []

    def _obs(self):
        size = self.config.image_size
        img = np.full((size, size, 3), int(100 + 50 * np.tanh(self.total)), np.uint8)
        img[: self.t % size] = 30  # the frames change as the episode goes on
        return {"images": {c: img for c in self.config.cameras},
                "state": np.full(7, self.total, np.float32)}  # fmt: skip

    def _info(self):
        return {"progress": float(np.clip(self.total - self.need + 0.5, 0.0, 1.0)),
                "success": self.total > self.need, "instruction": self.task.language,
                "init_state": self.init}  # fmt: skip

    def reset(self, seed=None):
        self.resets.append((self.task.task_id, seed))
        if self.die_at_reset is not None and len(self.resets) == self.die_at_reset:
            raise Killed("the evaluation was killed here")
        self.init, self.total, self.t = seed, 0.0, 0
        self.need = self.needs[seed % len(self.needs)]
        return self._obs(), self._info()

    def step(self, action):
        self.t += 1
        self.total += float(action[0])
        info = self._info()
        return self._obs(), 0.0, info["success"], self.t >= self.max_steps, info

    def close(self):
        pass


@pytest.fixture
def guarded_weights(monkeypatch, ray):
    """ERVLA.from_pretrained (where a checkpoint's weights are read) raises in the driver and counts the
    workers' loads. `ray` is the requesting module's in-process Ray stand-in (its `state["driver"]` says
    whether the driver or a worker runs)."""
    from ervla.model.ervla.model import ERVLA

    real = ERVLA.from_pretrained.__func__
    loads = []

    def from_pretrained(cls, path, torch_dtype=None):
        if ray["driver"]:
            raise AssertionError(f"the --workers driver loaded the weights of {path}")
        loads.append(path)
        return real(cls, path, torch_dtype)

    monkeypatch.setattr(ERVLA, "from_pretrained", classmethod(from_pretrained))
    return loads
