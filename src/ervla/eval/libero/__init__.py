"""LIBERO and LIBERO-PRO behind `ervla eval`: suites, the standard protocol, env workers, scripted experts
and demonstrations written as calibrated LeRobot datasets.

    from ervla.eval.libero import LiberoEvalConfig, evaluate_libero, LiberoExpertPolicy
    result = evaluate_libero(LiberoExpertPolicy, LiberoEvalConfig(tasks="libero_object/0", episodes=2))

The simulator itself needs the `libero` extra (mujoco<4), which lives in its own environment
(`scripts/setup_libero.sh` -> .libero/venv); this package imports it only inside env worker processes, so
the evaluator, the policy and the report run in the project's main environment. Modules:
suites (selectors, step caps), env (the in-process adapter), worker (subprocess envs), protocol
(evaluate_libero), expert (scripted pick-and-place, goal sequencing), articulated (knob turning), record
(demos -> LeRobot), scene (privileged geometry and joints), plus (`ervla eval --benchmark libero-plus`:
the policy server driven by plus_client in LIBERO-Plus's own environment).
"""

from __future__ import annotations

from ervla.eval.libero.env import LiberoEnvConfig
from ervla.eval.libero.expert import LiberoExpertConfig, LiberoExpertPolicy
from ervla.eval.libero.protocol import LiberoEvalConfig, evaluate_libero
from ervla.eval.libero.suites import STEP_CAPS, LiberoTask, is_libero_selector, resolve_tasks

__all__ = [
    "STEP_CAPS",
    "LiberoEnvConfig",
    "LiberoEvalConfig",
    "LiberoExpertConfig",
    "LiberoExpertPolicy",
    "LiberoTask",
    "evaluate_libero",
    "is_libero_selector",
    "resolve_tasks",
]
