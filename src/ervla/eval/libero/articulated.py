"""Scripted experts for LIBERO's articulation goals from privileged joint state: `(Turnon knob)` so far.

A knob (LIBERO's flat stove button) is a hinge about a vertical axis with a lever sticking out of it; it is
on once its angle passes 0.5 rad. The expert pushes the lever round with the closed gripper: it finds the
lever as the moving body's collision box farthest from the hinge axis, goes above a point behind the lever
(on the side opposite to the positive turning direction), lowers the fingertips to the lever's height, then
drives the fingertips at full speed along the tangent of their circle round the hinge axis (a target a fixed
angle ahead stalled near 0.45 rad: too little OSC force), pulled back onto the circle, until the joint angle
passes `target` (the turn-on threshold plus a margin), and rises; a stalled push re-approaches. Same
interface as `ervla.eval.libero.expert.LiberoExpert`: `act(priv) -> (7,)`, `phase`, `done`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.eval.libero.panda import FINGER_REACH, POS_SCALE, ROT_SCALE

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TurnOnConfig:
    """Geometry and gains of the knob push."""

    target: float = 0.7  # joint angle to reach (rad); LIBERO's stove is on from 0.5
    behind: float = 0.03  # start this far behind the lever along the circle (m)
    radius: float = 1.0  # the fingertips' circle: this fraction of the lever's distance from the axis
    lead: float = 0.7  # during the push, aim this far ahead of the knob's angle round the axis (rad)
    above: float = 0.06  # approach height above the lever's top (m)
    depth: float = 0.012  # fingertips this far below the lever's top while pushing (m)
    gain: float = 1.2  # proportional gain (action units per 0.05 m of error)
    max_speed: float = 0.6  # |action| cap for translation (of 1)
    push_speed: float = 1.0  # |action| cap while pushing (OSC force grows with the commanded offset)
    tol: float = 0.006  # position tolerance that ends a move (m)
    phase_timeout: int = 80  # steps after which a move phase moves on
    lower_steps: int = 25  # steps of lowering at most (the fingertips may rest on the knob's base)
    push_timeout: int = 120  # steps of pushing before giving up (and retrying from behind)
    stall_steps: int = 15  # steps without 0.01 rad of progress that count as a stalled push
    retries: int = 4  # re-approaches when the push stalls


def lever(art: dict, k: int | None = None) -> tuple[np.ndarray, float, float, int]:
    """(lever point (3,) world, its distance from the axis, its top z, geom index) of a hinge's moving body:
    the collision box farthest from the axis, or box `k`."""
    C = np.asarray(art["corners"], np.float64).reshape(-1, 8, 3)
    if len(C) == 0:
        raise ValueError(f"joint {art['joint']!r} moves no collision geom; nothing to push")
    a, o = np.asarray(art["axis"], np.float64), np.asarray(art["anchor"], np.float64)
    centres = C.mean(1)
    rel = centres - o
    radial = rel - np.outer(rel @ a, a)
    r = np.linalg.norm(radial, axis=1)
    i = int(np.argmax(r)) if k is None else int(k)
    return centres[i], float(r[i]), float(C[i][:, 2].max()), i


class TurnOnExpert:
    """One episode of turning a knob on (see the module docstring); reads priv["articulations"]."""

    def __init__(self, priv: dict, name: str, config: TurnOnConfig = TurnOnConfig()):
        self.cfg, self.name = config, name
        arts = priv.get("articulations", {}).get(name)
        if not arts or arts[0]["type"] != "hinge":
            raise ValueError(f"the knob expert needs a hinge joint on {name!r}; the scene gives {arts}")
        self.R_goal = np.asarray(priv["ee_rot"])
        p, r, _, self.k = lever(arts[0])  # the box pushed, followed as it turns
        o, ax = np.asarray(arts[0]["anchor"]), np.asarray(arts[0]["axis"])
        rad = p - o - ((p - o) @ ax) * ax
        self._q0 = float(arts[0]["qpos"])  # the pusher's circle: angles relative to the lever at q0
        self._arm = config.radius * r * rad / max(np.linalg.norm(rad), 1e-9)
        self._behind = config.behind / max(config.radius * r, 1e-3)  # start angle behind the lever (rad)
        self.retries_left = config.retries
        self.phase, self.t, self.done = "approach", 0, False

    def _pusher(self, art: dict, angle: float) -> np.ndarray:
        """Where the fingertips go: on the circle round the axis, `angle` past the lever's angle at q0."""
        o, ax = np.asarray(art["anchor"]), np.asarray(art["axis"])
        return o + Rotation.from_rotvec(ax * angle).as_matrix() @ self._arm

    def _move(self, priv, goal, speed):
        c = self.cfg
        pos, R = np.asarray(priv["ee_pos"]), np.asarray(priv["ee_rot"])
        err = goal - pos
        a = np.zeros(7)
        a[:3] = np.clip(err / POS_SCALE * c.gain, -speed, speed)
        a[3:6] = np.clip(Rotation.from_matrix(self.R_goal @ R.T).as_rotvec() / ROT_SCALE * c.gain, -1, 1)
        a[6] = 1.0  # closed: a compact pusher
        return a, float(np.linalg.norm(err))

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def act(self, priv: dict) -> np.ndarray:
        c = self.cfg
        self.t += 1
        art = priv["articulations"][self.name][0]
        top = lever(art, self.k)[2]
        pos = np.asarray(priv["ee_pos"])
        z_push = top - c.depth + FINGER_REACH  # grip site height whose fingertips sit `depth` below the top
        q = float(art["qpos"])
        start = self._pusher(art, q - self._q0 - self._behind)  # behind the lever where it is now
        if self.phase == "approach":  # above the start point, then down beside the lever
            a, e = self._move(priv, np.r_[start[:2], top + c.above], c.max_speed)
            if e < 2 * c.tol or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            a, e = self._move(priv, np.r_[start[:2], z_push], c.max_speed)
            if e < c.tol or self.t > c.lower_steps:  # resting on the knob's base also ends it
                self._next("push")
        elif self.phase == "push":  # the fingertips circle the axis, `lead` ahead of the knob's angle
            # full-speed along the circle's tangent at the fingertips (the most force OSC gives without
            # cutting the chord), with a proportional pull back onto the circle and to the push height
            o, ax = np.asarray(art["anchor"]), np.asarray(art["axis"])
            rel = pos - o
            rel[2] = 0.0
            rho = max(float(np.linalg.norm(rel)), 1e-6)
            tangent = np.cross(ax, rel / rho)
            target = self._pusher(art, q - self._q0 + c.lead)
            a, _ = self._move(priv, np.r_[target[:2], z_push], c.push_speed)
            radial = (np.linalg.norm(self._arm[:2]) - rho) * rel / rho
            a[:2] = c.push_speed * tangent[:2] + np.clip(radial[:2] / POS_SCALE * c.gain, -0.5, 0.5)
            if self.t == 1 or q > self._best + 0.01:
                self._best, self._gain_t = q, self.t
            if q >= c.target:
                self._next("retreat")
            elif self.t - self._gain_t > c.stall_steps or self.t > c.push_timeout:
                if self.retries_left > 0:
                    self.retries_left -= 1
                    log.debug("%s: the push stalled at %.2f rad; approaching again", self.name, art["qpos"])
                    self._next("rise")
                else:
                    self._next("retreat")
        elif self.phase == "rise":  # up and back to the start of a new push
            a, e = self._move(priv, np.r_[pos[:2], top + c.above], c.max_speed)
            a[:2] = 0.0
            if e < 2 * c.tol or self.t > c.phase_timeout // 2:
                self._next("approach")
        else:  # retreat
            a, _ = self._move(priv, np.r_[pos[:2], top + 0.12], c.max_speed)
            a[:2] = 0.0
            if self.t > 15:
                self.done = True
        return np.clip(a, -1.0, 1.0).astype(np.float32)
