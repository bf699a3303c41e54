"""Embedded MuJoCo tabletop benchmark: scene, task suite (2 families x 4 tiers), perturbations, scripted
experts, a recorder to `Episode`s, LeRobot v3 generation, and a gymnasium API.

    env = ervla.envs.tabletop.make("drawer/semantic", perturbations="camera=0.5", seed=0)
    obs, info = env.reset()
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Rendering is headless: unless `MUJOCO_GL` is already set, importing this package selects "egl" on Linux
(set `MUJOCO_GL=osmesa` for pure-software rendering). It must happen before `mujoco` is first imported.
"""

from __future__ import annotations

import importlib
import os
import platform

# Read by mujoco at import (and inherited by generate's worker processes); harmless if already imported.
if platform.system() == "Linux" and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

# Exports resolve on first use, so that `from ervla.envs.tabletop.generate import GenerateArgs` (the CLI's
# argument type) stays cheap: mujoco, scipy and the renderer load only when an environment is made.
_EXPORTS = {
    "EnvConfig": "ervla.envs.tabletop.env",
    "TabletopEnv": "ervla.envs.tabletop.env",
    "make": "ervla.envs.tabletop.env",
    "ExpertConfig": "ervla.envs.tabletop.expert",
    "ScriptedExpert": "ervla.envs.tabletop.expert",
    "GenerateArgs": "ervla.envs.tabletop.generate",
    "generate": "ervla.envs.tabletop.generate",
    "AXES": "ervla.envs.tabletop.perturb",
    "Perturbations": "ervla.envs.tabletop.perturb",
    "RecordConfig": "ervla.envs.tabletop.record",
    "record_episode": "ervla.envs.tabletop.record",
    "rollout_expert": "ervla.envs.tabletop.record",
    "FAMILIES": "ervla.envs.tabletop.tasks",
    "TASKS": "ervla.envs.tabletop.tasks",
    "TIERS": "ervla.envs.tabletop.tasks",
    "TaskSpec": "ervla.envs.tabletop.tasks",
    "resolve_tasks": "ervla.envs.tabletop.tasks",
    "tier_tasks": "ervla.envs.tabletop.tasks",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'ervla.envs.tabletop' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


try:  # `gymnasium.make("ervla/Tabletop-v0", task=...)` as well as `ervla.envs.tabletop.make(...)`
    import gymnasium as _gym

    if "ervla/Tabletop-v0" not in _gym.registry:
        _gym.register("ervla/Tabletop-v0", entry_point="ervla.envs.tabletop.env:TabletopEnv")
except ImportError:  # pragma: no cover - gymnasium is part of the `sim` extra
    pass
