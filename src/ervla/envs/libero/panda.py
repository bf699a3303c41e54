"""The Panda arm as LIBERO drives it (robosuite 1.4, OSC_POSE): controller scales and the hand's
geometry around the grip site, the servo step and the phase machine (`PhaseExpert`), shared by the
scripted experts (`expert`, `articulated`, `push`)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max per unit action: metres, radians
OPEN_WIDTH = 0.08  # the Panda's open finger gap (m)
# The Panda hand's collision box around the grip site, measured in LIBERO's scenes (robosuite 1.4 panda):
HAND_HALF_ALONG = 0.105  # half length along the finger (closing) axis (m)
HAND_HALF_ACROSS = 0.035  # half width across it (m)
HAND_BOTTOM = 0.027  # the hand's lowest point above the grip site (m)
FINGER_REACH = 0.013  # the fingertips' lowest point below the grip site (m)
FINGER_HALF_ACROSS = 0.012  # half width of a finger across the closing axis (m)


def servo(
    priv: dict, goal, R_goal, gain: float, speed: float, grip: float
) -> tuple[np.ndarray, float, float]:
    """One OSC_POSE action that moves the grip site toward `goal` (3,) and the hand toward `R_goal` (3, 3):
    a proportional step (`gain` action units per POS_SCALE / ROT_SCALE of error), translation capped at
    `speed` and rotation at 1, gripper `grip` (+1 closed, -1 open); with the position and rotation errors
    left (m, rad), which the experts' phases test against their tolerances."""
    pos, R = np.asarray(priv["ee_pos"]), np.asarray(priv["ee_rot"])
    err = goal - pos
    rv = Rotation.from_matrix(R_goal @ R.T).as_rotvec()
    a = np.zeros(7)
    a[:3] = np.clip(err / POS_SCALE * gain, -speed, speed)
    a[3:6] = np.clip(rv / ROT_SCALE * gain, -1.0, 1.0)
    a[6] = grip
    return a, float(np.linalg.norm(err)), float(np.linalg.norm(rv))


class PhaseExpert:
    """The state machine every scripted LIBERO expert runs (`expert`, `articulated`, `push`): its `phase`,
    the steps `t` spent in it, `done`; subclasses hold a `cfg` and call `_step()` first in `act`."""

    phase: str = "approach"
    t: int = 0
    done: bool = False

    def _start(self, phase: str = "approach") -> None:
        self.phase, self.t, self.done = phase, 0, False

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def _step(self):
        """One more step in the current phase; -> the expert's config."""
        self.t += 1
        return self.cfg

    def _release(self, steps: int, then: str) -> np.ndarray:
        """The hand held still with its gripper opening; after `steps` steps of this phase, on to `then`."""
        a = np.zeros(7)
        a[6] = -1.0
        if self.t >= steps:
            self._next(then)
        return a
