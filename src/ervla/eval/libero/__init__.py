"""LIBERO and LIBERO-PRO behind `ervla eval`: suites, the standard protocol, env workers, scripted experts
and demonstrations written as calibrated LeRobot datasets.

    from ervla.eval.libero import LiberoEvalConfig, evaluate_libero, LiberoExpertPolicy
    result = evaluate_libero(LiberoExpertPolicy, LiberoEvalConfig(tasks="libero_object/0", episodes=2))

The simulator itself needs the `libero` extra (mujoco<4), which lives in its own environment
(`scripts/setup_libero.sh` -> .libero/venv); this package imports it only inside env worker processes, so
the evaluator, the policy and the report run in the project's main environment. Modules: protocol
(evaluate_libero, the records of a resumable run), standards (the published protocols), cli, plus
(`ervla eval --benchmark libero-plus`: the policy server driven by plus_client in LIBERO-Plus's own
environment). The env, its workers, scene geometry, scripted experts and demo recording are
`ervla.envs.libero`; the names below re-export the ones an evaluation needs.
"""

from __future__ import annotations

from ervla.envs.libero.env import LiberoEnvConfig
from ervla.envs.libero.expert import LiberoExpertConfig, LiberoExpertPolicy
from ervla.envs.libero.suites import STEP_CAPS, LiberoTask, is_libero_selector, resolve_tasks
from ervla.eval.libero.protocol import LiberoEvalConfig, evaluate_libero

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
