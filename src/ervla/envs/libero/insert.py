"""A scripted insertion for LIBERO's `In` goals whose region is a cavity with a ceiling and an opening at
its side (libero_10/9: the mug into the microwave), for an object whose handle points out of the opening.

A top-down hand cannot follow an object into such a cavity: above a 10.3 cm mug in a 14.4 cm cavity, the
hand (7 cm tall from 2.7 cm above the grip site, the wrist above it) meets the ceiling's front edge, so a
grasp of the cup's wall leaves its centre outside the opening, where, released, it tips back off the lip.
Held by the outer bar of a handle that points out of the opening, the cup hangs 8.6 cm ahead of the hand:
the hand stays in front of the ceiling's edge while the cup's body origin is inside the region. The expert
pinches the handle's outermost box top-down (closing axis across the way in), lifts the object just above
the cavity's floor, carries it in front of the opening, slides it in until the hand's front is `margin`
short of the ceiling's edge, lets go and backs out. Same interface as `ervla.envs.libero.expert.LiberoExpert`:
`act(priv) -> (7,)`, `phase`, `done`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.libero.panda import HAND_HALF_ACROSS, PhaseExpert, servo

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InsertConfig:
    """Geometry and gains of the insertion."""

    grasp_depth: float = 0.009  # grip site this far below the handle's top (pads: 1.2 cm under, 0.4 over it)
    approach: float = 0.08  # grip site this far above the grasp before descending (m)
    lift: float = 0.012  # carried object's bottom this far above the cavity's floor (m)
    outside: float = 0.03  # object's near edge this far in front of the opening before sliding in (m)
    margin: float = 0.008  # the hand's front stays this far in front of the ceiling's edge (m)
    gain: float = 1.2  # proportional gain (action units per 0.05 m of error)
    max_speed: float = 0.6  # |action| cap for translation (of 1)
    slide_speed: float = 0.3  # |action| cap while sliding in (of 1)
    tol: float = 0.008  # position tolerance that ends a move (m)
    close_steps: int = 14  # steps with the gripper closing
    open_steps: int = 10  # steps with the gripper opening
    phase_timeout: int = 70  # steps after which a move phase moves on


def cavity(priv: dict, region: str, floor: float) -> dict | None:
    """The cavity round an `In` region of an articulated object, from its parent's collision boxes
    (priv["obstacles"]): {"ceiling": z of the lowest box above the region's centre, "u_in" (2,): the way in
    (unit, horizontal), "front": the opening's coordinate along u_in, "middle": the ceiling's middle across
    u_in}, or None when no box covers the region from above (an open drawer) or every side is walled."""
    reg = priv["regions"][region]
    parent = reg.get("parent")
    obs = priv.get("obstacles") or {"corners": np.zeros((0, 8, 3)), "owner": []}
    C = np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)
    C = C[np.array([o == parent for o in obs["owner"]], bool)] if len(C) else C
    if not len(C):
        return None
    lo, hi = C.min(1), C.max(1)
    p = np.asarray(reg["pos"], np.float64)
    over = np.all((lo[:, :2] <= p[:2]) & (p[:2] <= hi[:, :2]), axis=1) & (lo[:, 2] > p[2])
    if not over.any():
        return None
    i = int(np.argmin(np.where(over, lo[:, 2], np.inf)))
    ceiling, mid = float(lo[i, 2]), (floor + float(lo[i, 2])) / 2
    for ax in (0, 1):  # the side of the ceiling with no wall under it at mid height is the opening
        for sign in (-1.0, 1.0):
            edge = float(lo[i, ax] if sign < 0 else hi[i, ax])
            q = np.r_[p[:2], mid]
            q[ax] = edge + sign * 0.005
            if not np.all((lo - 0.005 <= q) & (q <= hi + 0.005), axis=1).any():
                u = np.zeros(2)
                u[ax] = -sign  # into the cavity
                side = np.array([-u[1], u[0]])
                middle = float((lo[i, :2] + hi[i, :2]) / 2 @ side)  # the ceiling's middle across the way in
                return {"ceiling": ceiling, "u_in": u, "front": edge * -sign, "middle": middle}
    return None


def outward_handle(priv: dict, obj: str, u_in: np.ndarray) -> np.ndarray | None:
    """The object's handle box (8, 3) that points out of the opening (against `u_in`), or None: its own
    boxes ending 1-3 cm below its top (a mug's rim pieces end at its top), the outermost one, if it lies
    beyond every rim piece."""
    obs = priv.get("obstacles") or {"corners": np.zeros((0, 8, 3)), "owner": []}
    own = np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)
    own = own[np.array([o == obj for o in obs["owner"]], bool)] if len(own) else own
    if not len(own):
        return None
    top = float(priv["objects"][obj]["hi"][2])
    tops = own[..., 2].max(-1)
    out = -(own.mean(1)[:, :2] @ np.asarray(u_in, np.float64))  # how far out of the opening
    rim, handle = tops > top - 0.01, (tops <= top - 0.01) & (tops > top - 0.03)
    if not handle.any() or not rim.any():
        return None
    k = int(np.argmax(np.where(handle, out, -np.inf)))
    return own[k] if out[k] > out[rim].max() + 0.01 else None


class InsertExpert(PhaseExpert):
    """One episode's insertion of `obj` into the cavity region `region` by its handle (see the module
    docstring)."""

    def __init__(self, priv: dict, obj: str, floor: float, cav: dict, handle, config=InsertConfig()):
        self.cfg, self.obj, self.floor, self.cav = config, obj, floor, cav
        self.u = np.asarray(cav["u_in"], np.float64)
        side = np.array([-self.u[1], self.u[0]])  # the closing axis: across the way in
        self.g = np.r_[handle.mean(0)[:2], float(handle[:, 2].max()) - config.grasp_depth]
        fx = np.asarray(priv["finger_axis"])[:2]
        turn = np.arctan2(side[1], side[0]) - np.arctan2(fx[1], fx[0])
        turn = (turn + np.pi / 2) % np.pi - np.pi / 2
        self.R_goal = Rotation.from_euler("z", turn).as_matrix() @ np.asarray(priv["ee_rot"])
        self._drop = None  # grip site above the object's bottom, fixed at the grasp (m)
        self._stage = None  # grip site xy in front of the opening, fixed at the end of the lift (2,)
        self._start()

    def _move(self, priv, goal, grip, speed=None):
        a, e, _ = servo(priv, goal, self.R_goal, self.cfg.gain, speed or self.cfg.max_speed, grip)
        return a, e

    def act(self, priv: dict) -> np.ndarray:
        c = self._step()
        box = priv["objects"][self.obj]
        pos = np.asarray(priv["ee_pos"])
        lo = np.asarray(box["lo"], np.float64)
        hi = np.asarray(box["hi"], np.float64)
        lead = float((hi[:2] - lo[:2]) @ np.abs(self.u))  # the object's depth along the way in
        z_carry = self.floor + c.lift + (self._drop or 0.0)
        deepest = self.cav["front"] - c.margin - HAND_HALF_ACROSS  # the grip site, the hand's front clear
        if self.phase == "approach":
            a, e = self._move(priv, np.r_[self.g[:2], self.g[2] + c.approach], -1.0)
            if e < 2 * c.tol or self.t > c.phase_timeout:
                self._next("descend")
        elif self.phase == "descend":
            a, e = self._move(priv, self.g, -1.0)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("close")
        elif self.phase == "close":
            a, _ = self._move(priv, pos, 1.0)
            a[:6] = 0.0
            if self.t >= c.close_steps:
                self._drop = float(pos[2] - lo[2])
                self._next("lift")
        elif self.phase == "lift":  # to the carrying height: the object's bottom just over the floor
            a, e = self._move(priv, np.r_[pos[:2], max(z_carry, pos[2])], 1.0)
            a[:2] = 0.0
            if e < 2 * c.tol or self.t > c.phase_timeout:
                far = max(float(lo[:2] @ self.u), float(hi[:2] @ self.u))  # the object's far edge along u
                side = np.array([-self.u[1], self.u[0]])
                across = self.cav["middle"] - float((lo[:2] + hi[:2]) / 2 @ side)  # centred in the opening
                self._stage = pos[:2] + ((self.cav["front"] - c.outside) - far) * self.u + across * side
                self._next("stage")
        elif self.phase == "stage":  # the object's far edge `outside` in front of the opening
            a, e = self._move(priv, np.r_[self._stage, z_carry], 1.0)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("slide")
        elif self.phase == "slide":  # in along u_in at the carrying height
            g = self._stage + (deepest - float(self._stage @ self.u)) * self.u
            a, e = self._move(priv, np.r_[g, z_carry], 1.0, speed=c.slide_speed)
            if e < c.tol or self.t > c.phase_timeout:
                log.debug("%s: in to %.3f along the way in (depth %.3f)", self.obj, pos[:2] @ self.u, lead)
                self._next("release")
        elif self.phase == "release":
            a = self._release(c.open_steps, "back")
        elif self.phase == "back":  # straight out along -u_in, then up
            a, e = self._move(priv, np.r_[pos[:2] - 0.05 * self.u, pos[2]], -1.0)
            if self.t > 12:
                self._next("leave")
        else:
            a, e = self._move(priv, np.r_[pos[:2], self.cav["ceiling"] + 0.1], -1.0)
            a[:2] = 0.0
            if e < 2 * c.tol or self.t > c.phase_timeout:
                self.done = True
        return np.clip(a, -1.0, 1.0).astype(np.float32)
