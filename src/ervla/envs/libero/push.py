"""A scripted push for LIBERO objects the Panda cannot grasp: flat and wider than its open fingers (the
plate of libero_goal's "push the plate to the front of the stove").

The closed gripper goes down into the plate, its fingertips pressed onto the plate's floor below its
rim (behind the plate there is often no room: libero_goal's cabinet stands 5 cm behind it), and moves
slowly towards the target: the fingers drag the floor and meet the rim on the target side. A
proportional pull keeps the fingertips on the line from the plate's centre to the target; a pusher that
drifted off it or passed the plate's edge (it slipped over the rim) rises and starts again. The hand's
long side (its closing axis) runs across the line, so it reaches no more than 4 cm past the plate's
centre towards the cabinet. The push ends with the object's body origin within `tol` of the target's
centre (LIBERO's `On` for a region tests the origin against the region's box and contact with its
support). Same interface as `ervla.envs.libero.expert.LiberoExpert`: `act(priv) -> (7,)`, `phase`, `done`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.libero.panda import FINGER_REACH, OPEN_WIDTH, POS_SCALE, PhaseExpert, servo

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PushConfig:
    """Geometry and gains of the push."""

    behind: float = 0.02  # start the fingertips this far from the centre, away from the target (m)
    tip_height: float = -0.008  # fingertips this far above the plate's floor (< 0: pressed onto it) (m)
    above: float = 0.08  # approach and leave this far above the object's top (m)
    tol: float = 0.012  # the object's origin this close to the target's centre ends the push (m)
    move_tol: float = 0.008  # position tolerance that ends a move (m)
    speed: float = 0.3  # |action| along the push direction (of 1): faster slips over the rim
    gain: float = 1.2  # proportional gain (action units per 0.05 m of error)
    max_speed: float = 0.8  # |action| cap for moves (of 1)
    off_line: float = 0.03  # a pusher this far off the line through the object's centre starts again (m)
    phase_timeout: int = 70  # steps after which a move phase moves on
    retries: int = 3  # new starts from behind


def pushable(box: dict, target_is_region: bool) -> bool:
    """An object for the push: flat (under 3 cm tall), wider than the open gripper both ways, going to a
    region (a place on its support, not on top of another object)."""
    lo, hi = np.asarray(box["lo"]), np.asarray(box["hi"])
    size = hi - lo
    return bool(target_is_region and size[2] < 0.03 and min(size[0], size[1]) > OPEN_WIDTH - 0.01)


class PushExpert(PhaseExpert):
    """One episode's push of `obj` to the xy point `target` (see the module docstring)."""

    def __init__(self, priv: dict, obj: str, target_xy, config: PushConfig = PushConfig()):
        if obj not in priv["objects"]:
            raise ValueError(f"push object {obj!r} has no body in the scene")
        self.cfg, self.obj = config, obj
        self.target = np.asarray(target_xy, np.float64)[:2]
        b = priv["objects"][obj]
        d = self.target - np.asarray(b["pos"])[:2]
        side = np.array([-d[1], d[0]])  # the closing axis (the hand's 21 cm side) across the push line
        fx = np.asarray(priv["finger_axis"])[:2]
        turn = np.arctan2(side[1], side[0]) - np.arctan2(fx[1], fx[0])
        turn = (turn + np.pi / 2) % np.pi - np.pi / 2  # a parallel gripper is symmetric under a half turn
        self.R_goal = Rotation.from_euler("z", turn).as_matrix() @ np.asarray(priv["ee_rot"])
        # the plate's floor: the top of its lowest collision piece (the rim pieces stand higher)
        obs = priv.get("obstacles") or {"corners": [], "owner": []}
        own = [np.asarray(c) for c, o in zip(obs["corners"], obs["owner"], strict=True) if o == obj]
        self.floor = min(float(c[:, 2].max()) for c in own) if own else float(b["lo"][2])
        self.retries_left = config.retries
        self._start()

    def _geometry(self, priv) -> tuple[np.ndarray, np.ndarray, float, float, float]:
        """(object origin xy, push direction u, object radius in xy, pushing z of the grip site, top z)."""
        b = priv["objects"][self.obj]
        lo, hi = np.asarray(b["lo"]), np.asarray(b["hi"])
        p = np.asarray(b["pos"])[:2]
        d = self.target - p
        u = d / max(np.linalg.norm(d), 1e-9)
        radius = float(np.max(np.abs((np.array([[lo[0], lo[1]], [hi[0], hi[1]]]) - p) @ u)))
        floor = self.floor
        return p, u, radius, floor + self.cfg.tip_height + FINGER_REACH, float(hi[2])

    def _move(self, priv, goal, cap=None):
        c = self.cfg
        a, e, _ = servo(priv, goal, self.R_goal, c.gain, cap or c.max_speed, 1.0)  # closed: a compact pusher
        return a, e

    def act(self, priv: dict) -> np.ndarray:
        c = self._step()
        pos = np.asarray(priv["ee_pos"])
        p, u, radius, z_push, top = self._geometry(priv)
        start = p - u * c.behind
        if self.phase == "approach":
            a, e = self._move(priv, np.r_[start, max(top + c.above, pos[2] if self.t == 1 else 0.0)])
            if np.linalg.norm(start - pos[:2]) < 2 * c.move_tol or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            a, e = self._move(priv, np.r_[start, z_push])
            if e < c.move_tol or self.t > c.phase_timeout:
                self._next("push")
        elif self.phase == "push":
            rel = pos[:2] - p
            lateral = rel - (rel @ u) * u  # the pusher's offset from the line through the object's centre
            a, _ = self._move(priv, np.r_[pos[:2], z_push])
            a[:2] = c.speed * u - np.clip(lateral / POS_SCALE * c.gain, -0.4, 0.4)
            ahead = float(rel @ u) > radius  # past the plate's edge: it was left behind
            stuck = np.linalg.norm(lateral) > c.off_line or ahead or self.t > 4 * c.phase_timeout
            if np.linalg.norm(self.target - p) < c.tol:
                self._next("leave")
            elif stuck and self.retries_left:
                self.retries_left -= 1
                log.debug("%s: the pusher left the line; starting again from behind", self.obj)
                self._next("rise")
        elif self.phase == "rise":
            a, e = self._move(priv, np.r_[pos[:2], top + c.above])
            a[:2] = 0.0
            if e < 2 * c.move_tol or self.t > c.phase_timeout // 2:
                self._next("approach")
        else:  # leave
            a, e = self._move(priv, np.r_[pos[:2], top + c.above])
            a[:2] = 0.0
            if e < 2 * c.move_tol or self.t > c.phase_timeout // 2:
                self.done = True
        return np.clip(a, -1.0, 1.0).astype(np.float32)
