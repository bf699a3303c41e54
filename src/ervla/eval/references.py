"""The reference policies of every tabletop report: the scripted expert (privileged simulator state: the
ceiling) and uniform random actions (the floor), run on the same tasks, seeds and budget as the policy."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from ervla.eval.config import EvalConfig, EvalResult, PolicyFactory
from ervla.eval.runner import evaluate

log = logging.getLogger(__name__)


class ExpertPolicy:
    """The scripted expert behind the policy interface (it reads privileged simulator state from `env`).

    Returns one-action chunks, so the expert stays closed loop whatever `execute_steps` is. `ExpertPolicy`
    itself is a valid policy factory: `evaluate(ExpertPolicy, cfg)`. It needs no images (`views = ()`).
    """

    views: tuple[str, ...] = ()  # cameras it consumes: none, it reads simulator state

    def __init__(self, env, config=None):
        self.env, self.config = env, config
        self._expert = None
        self._setup = None

    def reset(self) -> None:
        self._expert, self._setup = None, None
        if self.env.setup is not None:
            self._build()

    def _build(self) -> None:
        from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert

        e = self.env
        self._expert = ScriptedExpert(e.world, e.setup.task, e.setup.seed, self.config or ExpertConfig())
        self._setup = e.setup

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        if self._expert is None or self._setup is not self.env.setup:  # a new episode without reset()
            self._build()
        return {"actions": self._expert.act()[None].astype(np.float32)}


class RandomPolicy:
    """Uniform random actions within the env's action limits, seeded by the episode seed (a floor: what
    SR/PS look like without any skill). A factory like `ExpertPolicy`: `evaluate(RandomPolicy, cfg)`."""

    views: tuple[str, ...] = ()  # cameras it consumes: none

    def __init__(self, env, chunk: int = 1):
        self.env, self.chunk = env, chunk
        self._rng = np.random.default_rng(0)

    def reset(self) -> None:
        from ervla.envs.tabletop.perturb import stream

        seed = self.env.setup.seed if self.env.setup is not None else 0
        self._rng = stream(seed, "eval/random-policy")

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        lo, hi = self.env.action_space.low, self.env.action_space.high
        return {"actions": self._rng.uniform(lo, hi, (self.chunk, len(lo))).astype(np.float32)}


REFERENCE_POLICIES: dict[str, PolicyFactory] = {"expert": ExpertPolicy, "random": RandomPolicy}


def evaluate_references(
    cfg: EvalConfig, names: Sequence[str] = ("expert", "random")
) -> dict[str, EvalResult]:
    """The reference policies on the same tasks, seeds, settings, step budget and stop rule as `cfg`
    (without rendering: neither reads images; undelayed, with the broker: they answer one action)."""
    bad = [n for n in names if n not in REFERENCE_POLICIES]
    if bad:
        raise ValueError(f"--references {','.join(bad)} unknown; choose from {','.join(REFERENCE_POLICIES)}")
    ref_cfg = replace(cfg, render=False, save_videos=False, video_dir=None, cameras=None, progress=False,
                      executor="broker", latency_ms=0.0)  # fmt: skip
    out = {}
    for n in names:
        out[n] = evaluate(REFERENCE_POLICIES[n], ref_cfg)
        log.info("reference %s: SR %.2f", n, out[n].summary()["overall"]["success_rate"])
    return out
