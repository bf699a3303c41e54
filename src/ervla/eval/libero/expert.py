"""Scripted pick-and-place experts for LIBERO from privileged object poses (libero_object, libero_spatial).

The goal predicate `(In|On obj target)` names what to move and where. The expert reads the simulator's
object boxes (`LiberoEnv.privileged()`), turns the gripper about the world z axis so the fingers close
across the object's narrow horizontal axis (objects wider than the open gripper are grasped at the rim,
bowls for instance), then: approach above -> descend -> close -> lift -> carry above the target -> lower ->
open -> retreat. Actions are OSC_POSE deltas (0.05 m, 0.5 rad per unit) from a clipped proportional law.

It is a policy factory like `ervla.eval.runner.ExpertPolicy`: `LiberoExpertPolicy(env)` with `reset()` and
`infer(obs) -> {"actions": (1, 7)}` (one-action chunks keep it closed loop).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

POS_SCALE, ROT_SCALE = 0.05, 0.5  # OSC_POSE output_max per unit action: metres, radians
OPEN_WIDTH = 0.08  # the Panda's open finger gap (m)


@dataclass(frozen=True)
class LiberoExpertConfig:
    """Geometry and gains of the scripted pick-and-place."""

    approach: float = 0.08  # fingertips this far above the object's top before descending (m)
    grasp_depth: float = 0.035  # fingertips this far below the object's top at the grasp (m)
    rim_inset: float = 0.012  # wide objects: grasp this far inside their outer edge, across the rim (m)
    clearance: float = 0.06  # carried object's bottom this far above the target's top (m)
    release_gap: float = 0.025  # object bottom above the target's top when releasing (m)
    gain: float = 1.2  # proportional gain (action units per 0.05 m of error)
    max_speed: float = 0.8  # |action| cap for translation (of 1)
    tol: float = 0.008  # position tolerance that ends a move (m)
    close_steps: int = 14  # steps with the gripper closing before lifting
    open_steps: int = 10  # steps with the gripper opening before retreating
    phase_timeout: int = 90  # steps after which a move phase gives up waiting and moves on


def footprint(box: dict, steps: int = 60) -> tuple[np.ndarray, float, float]:
    """Footprint of an object box: (narrow unit direction xy (2,), its width, the perpendicular width)."""
    c, R, h = np.asarray(box["center"]), np.asarray(box["rot"]), np.asarray(box["half"])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    pts = (c + (signs * h) @ R.T)[:, :2]
    best = (np.array([1.0, 0.0]), np.inf)
    for th in np.linspace(0, np.pi, steps, endpoint=False):
        u = np.array([np.cos(th), np.sin(th)])
        p = pts @ u
        w = float(p.max() - p.min())
        if w < best[1]:
            best = (u, w)
    u = best[0]
    p = pts @ np.array([-u[1], u[0]])
    return u, best[1], float(p.max() - p.min())


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _wrap_half(a: float) -> float:
    """Angle modulo pi into [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


class LiberoExpert:
    """One episode's scripted pick-and-place; `act(priv)` -> (7,) action, `done` when finished."""

    def __init__(self, priv: dict, config: LiberoExpertConfig = LiberoExpertConfig()):
        self.cfg = config
        goal = [g for g in priv["goal"] if len(g) == 3 and g[0].lower() in ("in", "on")]
        if not goal:
            raise ValueError(
                f"the LIBERO expert handles (In|On obj target) goals; this task's goal is {priv['goal']}"
            )
        _, self.obj, self.target = goal[0]
        if self.obj not in priv["objects"]:
            raise ValueError(f"goal object {self.obj!r} has no body in the scene")
        self.phase, self.t, self.done = "approach", 0, False
        box = priv["objects"][self.obj]
        u, narrow, _ = footprint(box)
        self.offset = np.zeros(3)
        if narrow > OPEN_WIDTH - 0.01:  # too wide to span: grasp the wall nearest the robot base
            side = u if u[0] < 0 else -u  # the rim towards -x (the robot stands at -x)
            self.offset[:2] = side * (narrow / 2 - config.rim_inset)
        fx = np.asarray(priv["finger_axis"])[:2]
        turn = _wrap_half(_yaw(u) - _yaw(fx))
        self.R_goal = Rotation.from_euler("z", turn).as_matrix() @ np.asarray(priv["ee_rot"])
        self.grip_drop = None  # eef z minus the object's bottom z, measured after the grasp

    # --- geometry from the current privileged state ---------------------------------------------
    def _obj(self, priv):
        b = priv["objects"][self.obj]
        return np.asarray(b["center"]), float(b["lo"][2]), float(b["hi"][2])

    def _target(self, priv) -> tuple[np.ndarray, float]:
        """Target xy (2,) and its top z."""
        if self.target in priv["objects"]:
            b = priv["objects"][self.target]
            return np.asarray(b["center"])[:2], float(b["hi"][2])
        reg = priv["regions"].get(self.target)
        if reg is None:
            raise ValueError(f"goal target {self.target!r} is neither an object nor a region of the scene")
        parent = reg.get("parent")
        top = float(priv["objects"][parent]["hi"][2]) if parent in priv["objects"] else float(reg["pos"][2])
        return np.asarray(reg["pos"])[:2], top

    # --- control ------------------------------------------------------------------------------------
    def _move(self, priv, goal: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        c = self.cfg
        pos, R = np.asarray(priv["ee_pos"]), np.asarray(priv["ee_rot"])
        err = goal - pos
        a = np.zeros(7)
        a[:3] = np.clip(err / POS_SCALE * c.gain, -c.max_speed, c.max_speed)
        rv = Rotation.from_matrix(self.R_goal @ R.T).as_rotvec()
        a[3:6] = np.clip(rv / ROT_SCALE * c.gain, -1.0, 1.0)
        a[6] = grip
        return a, float(np.linalg.norm(err))

    def _next(self, phase: str) -> None:
        self.phase, self.t = phase, 0

    def act(self, priv: dict) -> np.ndarray:
        c = self.cfg
        self.t += 1
        centre, lo, hi = self._obj(priv)
        grasp_xy = centre[:2] + self.offset[:2]
        grasp_z = max(lo + 0.012, hi - c.grasp_depth)
        txy, ttop = self._target(priv)
        pos = np.asarray(priv["ee_pos"])
        carry_z = ttop + c.clearance + (self.grip_drop if self.grip_drop is not None else (pos[2] - lo))
        if self.phase == "approach":
            a, e = self._move(priv, np.r_[grasp_xy, hi + c.approach], -1.0)
            rot_err = np.linalg.norm(
                Rotation.from_matrix(self.R_goal @ np.asarray(priv["ee_rot"]).T).as_rotvec()
            )
            if (e < 2 * c.tol and rot_err < 0.06) or self.t > c.phase_timeout:
                self._next("descend")
        elif self.phase == "descend":
            a, e = self._move(priv, np.r_[grasp_xy, grasp_z], -1.0)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("close")
        elif self.phase == "close":
            a, _ = self._move(priv, np.r_[grasp_xy, grasp_z], 1.0)
            a[:6] = 0.0
            if self.t >= c.close_steps:
                self.grip_drop = pos[2] - lo  # eef above the object's bottom, fixed while it is carried
                self._next("lift")
        elif self.phase == "lift":
            a, e = self._move(priv, np.r_[pos[:2], carry_z], 1.0)
            a[:2] = 0.0
            if abs(carry_z - pos[2]) < 2 * c.tol or self.t > c.phase_timeout:
                self._next("carry")
        elif self.phase == "carry":
            a, e = self._move(priv, np.r_[txy, carry_z], 1.0)
            if np.linalg.norm(txy - pos[:2]) < c.tol or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            z = ttop + c.release_gap + (self.grip_drop or 0.0)
            a, e = self._move(priv, np.r_[txy, z], 1.0)
            if e < c.tol or self.t > c.phase_timeout // 2:
                self._next("release")
        elif self.phase == "release":
            a = np.zeros(7)
            a[6] = -1.0
            if self.t >= c.open_steps:
                self._next("retreat")
        else:  # retreat
            a, e = self._move(priv, np.r_[pos[:2], ttop + 0.15], -1.0)
            a[:2] = 0.0
            if self.t > 15:
                self.done = True
        return np.clip(a, -1.0, 1.0).astype(np.float32)


class LiberoExpertPolicy:
    """The scripted expert behind the policy interface; reads `env.privileged()` every step."""

    views: tuple[str, ...] = ()  # cameras it consumes: none

    def __init__(self, env, config: LiberoExpertConfig | None = None):
        self.env, self.config = env, config or LiberoExpertConfig()
        self._expert: LiberoExpert | None = None

    def reset(self) -> None:
        self._expert = None

    @property
    def phase(self) -> str:
        return self._expert.phase if self._expert is not None else "approach"

    def infer(self, obs) -> dict:
        priv = self.env.privileged()
        if self._expert is None:
            self._expert = LiberoExpert(priv, self.config)
        if self._expert.done:
            a = np.zeros(7, dtype=np.float32)
            a[6] = -1.0
        else:
            a = self._expert.act(priv)
        return {"actions": a[None]}
