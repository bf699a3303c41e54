"""Scripted pick-and-place experts for LIBERO from privileged object poses (libero_object, libero_spatial).

The goal predicate `(In|On obj target)` names what to move and where. The expert reads the simulator's
object boxes (`LiberoEnv.privileged()`) and plans a grasp once per episode (`plan_grasp`): objects that fit
the open gripper are grasped across their narrow horizontal axis, at the point along their long axis whose
hand and fingers clear the neighbouring collision geoms most; objects wider than the open gripper (bowls)
are grasped across their wall, on the side nearest the gripper that is clear. Then: transit above the
grasp -> descend -> close -> lift (an empty or slipping grasp opens, rises and plans again) -> carry the
*object's* body origin over the target (LIBERO's `On` wants body origins within 3 cm, `In` tests the body
origin against the region) -> lower -> open -> retreat. Actions are OSC_POSE deltas (0.05 m, 0.5 rad per
unit) from a clipped proportional law.

It is a policy factory like `ervla.eval.references.ExpertPolicy`: `LiberoExpertPolicy(env)` with `reset()` and
`infer(obs) -> {"actions": (1, 7)}` (one-action chunks keep it closed loop).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.libero.panda import (
    FINGER_HALF_ACROSS,
    FINGER_REACH,
    HAND_BOTTOM,
    HAND_HALF_ACROSS,
    HAND_HALF_ALONG,
    OPEN_WIDTH,
    PhaseExpert,
    servo,
)
from ervla.envs.libero.suites import UnsupportedTask

log = logging.getLogger(__name__)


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
    place_tol: float = 0.006  # object origin within this of the target's xy before lowering (m)
    close_steps: int = 14  # steps with the gripper closing before lifting
    open_steps: int = 10  # steps with the gripper opening before retreating
    phase_timeout: int = 90  # steps after which a move phase gives up waiting and moves on
    grasp_candidates: int = 9  # grasp points tried along a narrow object's long axis (rim: x 3 angles)
    clear_enough: float = 0.012  # a grasp whose hand and fingers clear every neighbour by this is good (m)
    empty_closure: float = 0.93  # gripper closure above this after closing: nothing between the fingers
    retries: int = 2  # re-plans after an empty or slipped grasp
    min_lift: float = 0.06  # the carried object's bottom rises at least this far above where it lay (m)
    knob_depth: float = 0.005  # a lid's knob: grip site this far below its top (pads over its upper 1.6 cm)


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


def rect_gaps(corners: np.ndarray, centre: np.ndarray, v: np.ndarray, half_v: float, half_w: float):
    """Separation (G,) in the xy plane between a rectangle (centre, axis v, half sizes) and boxes (G, 8, 3).

    Separating-axis test on the rectangle's axes and each box's projected edge normals: > 0 is a gap (a
    lower bound of the distance), < 0 an overlap depth.
    """
    if len(corners) == 0:
        return np.zeros(0)
    P = np.asarray(corners, np.float64)[..., :2]  # (G, 8, 2)
    v = np.asarray(v, np.float64) / np.linalg.norm(v)
    w = np.array([-v[1], v[0]])
    edges = np.stack([P[:, 4] - P[:, 0], P[:, 2] - P[:, 0], P[:, 1] - P[:, 0]], 1)  # box x, y, z edges
    normals = np.stack([-edges[..., 1], edges[..., 0]], -1)
    n = np.linalg.norm(normals, axis=-1, keepdims=True)
    normals = np.where(n > 1e-6, normals / np.maximum(n, 1e-12), v)  # a vertical edge projects to a point
    axes = np.concatenate([np.broadcast_to(np.stack([v, w]), (len(P), 2, 2)), normals], 1)  # (G, 5, 2)
    proj = np.einsum("gkd,gad->gak", P, axes)  # (G, 5, 8)
    c = axes @ np.asarray(centre, np.float64)  # (G, 5)
    r = half_v * np.abs(axes @ v) + half_w * np.abs(axes @ w)
    gap = np.maximum(proj.min(-1) - (c + r), (c - r) - proj.max(-1))
    return gap.max(-1)


@dataclass(frozen=True)
class Grasp:
    """A planned grasp in the object's body frame (it follows the object if that is nudged)."""

    point: np.ndarray  # grasp point (3,) in the object's body frame (xy used)
    axis: np.ndarray  # finger closing axis (3,) in the object's body frame (horizontal)
    clearance: float  # least gap between hand/fingers and any neighbour at the grasp (m)
    rim: bool  # grasped across a wall (object wider than the open gripper)
    knob: bool = False  # pinched by a knob on its top (a lidded pot wider than the open gripper)

    def world(self, box: dict) -> tuple[np.ndarray, np.ndarray, float]:
        """(grasp xy (2,), closing axis xy (2,), grasp z) for the object's current pose."""
        R, p = np.asarray(box["rot"]), np.asarray(box["pos"])
        a = (R @ self.axis)[:2]
        g = p + R @ self.point
        return g[:2], a / max(np.linalg.norm(a), 1e-9), float(g[2])


def _grasp_z(box: dict, cfg: LiberoExpertConfig) -> float:
    return max(float(box["lo"][2]) + 0.012, float(box["hi"][2]) - cfg.grasp_depth)


def plan_grasp(priv: dict, obj: str, cfg: LiberoExpertConfig = LiberoExpertConfig()) -> Grasp:
    """The grasp of `obj` whose hand and fingers clear the other collision geoms most (see the module doc)."""
    box = priv["objects"][obj]
    c = np.asarray(box["center"])
    u, narrow, wide = footprint(box)
    zg = _grasp_z(box, cfg)
    obs = priv.get("obstacles") or {"corners": np.zeros((0, 8, 3)), "owner": []}
    corners = np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)
    others = np.array([o != obj for o in obs["owner"]], bool) if len(corners) else np.zeros(0, bool)
    tops = corners[..., 2].max(-1) if len(corners) else np.zeros(0)
    hand_obs = corners[others & (tops > zg + HAND_BOTTOM - 0.005)]
    finger_obs = corners[others & (tops > zg - FINGER_REACH + 0.004)]
    ee = np.asarray(priv["ee_pos"])[:2]
    cands = []  # (grasp xy, closing axis xy, preference: larger is better, grasp z)
    if narrow <= OPEN_WIDTH - 0.01:
        w = np.array([-u[1], u[0]])
        smax = max(0.0, wide / 2 - 0.015)
        for s in np.linspace(-smax, smax, cfg.grasp_candidates):
            cands.append((c[:2] + s * w, u, -abs(s), zg))
        rim = False
    else:  # too wide to span: across the wall, on the side facing the gripper first
        R, h = np.asarray(box["rot"]), np.asarray(box["half"])
        to_ee = ee - c[:2]
        to_ee = to_ee / max(np.linalg.norm(to_ee), 1e-9)
        lean = R[:2, 2]  # the object's up axis in xy: a tilted bowl's wall leans over the inner finger there
        mine = corners[~others] if len(corners) else corners
        rim_geoms = mine[mine[..., 2].max(-1) > float(box["hi"][2]) - 0.03] if len(mine) else mine
        knob = top_knob(mine, c[:2], wide)
        if knob is not None:  # a lidded pot: pinch the lid's knob, above the centre of mass
            k_xy, k_top = knob
            for th in np.linspace(0.0, np.pi, cfg.grasp_candidates, endpoint=False):
                r = np.array([np.cos(th), np.sin(th)])
                cands.append((k_xy, r, float(abs(r @ to_ee)), k_top - cfg.knob_depth))
        elif len(rim_geoms) >= 4:  # the wall's own pieces: grasp one where it is, at its own height
            for piece in rim_geoms:
                g = piece[:, :2].mean(0)
                r = g - c[:2]
                if np.linalg.norm(r) < 0.02:
                    continue
                r = r / np.linalg.norm(r)
                z = max(float(piece[:, 2].max()) - cfg.grasp_depth + 0.01, float(box["lo"][2]) + 0.012)
                cands.append((g, r, float(r @ to_ee) + 3.0 * float(r @ lean), z))
        else:
            signs = np.array([[a, b, z] for a in (-1, 1) for b in (-1, 1) for z in (-1, 1)], np.float64)
            P = (c + (signs * h) @ R.T)[:, :2]
            for th in np.linspace(-np.pi, np.pi, 3 * cfg.grasp_candidates, endpoint=False):
                r = np.array([np.cos(th), np.sin(th)])
                ext = float(((P - c[:2]) @ r).max())
                pref = float(r @ to_ee) + 3.0 * float(r @ lean)
                cands.append((c[:2] + r * (ext - cfg.rim_inset), r, pref, zg))
        rim = True
    best = None
    for g, v, pref, z in cands:
        gaps = np.concatenate(
            [
                rect_gaps(hand_obs, g, v, HAND_HALF_ALONG, HAND_HALF_ACROSS),
                rect_gaps(finger_obs, g, v, OPEN_WIDTH / 2 + 0.012, FINGER_HALF_ACROSS),
            ]
        )
        clear = float(gaps.min()) if len(gaps) else np.inf
        key = (min(clear, cfg.clear_enough), pref)
        if best is None or key > best[0]:
            best = (key, g, v, clear, z)
    _, g, v, clear, z = best
    R, p = np.asarray(box["rot"]), np.asarray(box["pos"])
    point = R.T @ (np.r_[g, z] - p)
    axis = R.T @ np.r_[v, 0.0]
    return Grasp(point, axis, clear, rim, knob=rim and knob is not None)


def top_knob(own: np.ndarray, centre_xy: np.ndarray, wide: float) -> tuple[np.ndarray, float] | None:
    """(xy (2,), top z) of a knob on an object's top: its highest collision box (own (G, 8, 3)), narrow
    (under 3 cm both ways), near the footprint's centre and standing 1.2 cm above every other box; else
    None. The moka pot (8.1 cm across its corners, spout and handle where a body grasp's fingers would go,
    a handle grasp swings round the fingers) has one; a bowl's rim pieces all end at one height."""
    if len(own) < 2:
        return None
    tops = own[..., 2].max(-1)
    i = int(np.argmax(tops))
    lo, hi = own[i].min(0), own[i].max(0)
    rest = float(np.delete(tops, i).max())
    xy = (lo[:2] + hi[:2]) / 2
    narrow = bool(np.all(hi[:2] - lo[:2] < 0.03))
    central = float(np.linalg.norm(xy - centre_xy)) < wide / 4
    return (xy, float(tops[i])) if narrow and central and tops[i] - rest > 0.012 else None


def inner_floor(priv: dict, region: str) -> float | bool:
    """The floor z under an `In` region that lies inside an articulated object (a drawer, a microwave's
    cavity), else False. Its parent's top is the wrong height there: released above the cabinet, a bowl
    dropped 22 cm into the drawer and landed tilted, jamming the drawer as it closed.

    The floor is the highest top, among the collision boxes of the moving body and of the parent that
    cover the region's centre in xy, that lies below the region's centre."""
    reg = priv["regions"].get(region) or {}
    parent = reg.get("parent")
    arts = priv.get("articulations", {})
    if parent not in priv["objects"] or not (arts.get(region) or arts.get(parent)):
        return False
    centre = np.asarray(reg["pos"], np.float64)
    if centre[2] > float(priv["objects"][parent]["hi"][2]) - 0.03:  # on top of it, not inside
        return False
    boxes = [np.asarray(a["corners"], np.float64).reshape(-1, 8, 3) for a in arts.get(region) or []]
    obs = priv.get("obstacles") or {"corners": np.zeros((0, 8, 3)), "owner": []}
    own = [o == parent for o in obs["owner"]]
    if any(own):
        boxes.append(np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)[np.array(own, bool)])
    C = np.concatenate(boxes) if boxes else np.zeros((0, 8, 3))
    lo, hi = C.min(1), C.max(1)  # (G, 3) axis-aligned bounds of each box
    cover = (
        (lo[:, 0] <= centre[0]) & (centre[0] <= hi[:, 0]) & (lo[:, 1] <= centre[1]) & (centre[1] <= hi[:, 1])
    )
    below = cover & (hi[:, 2] < centre[2])
    return float(hi[below, 2].max()) if below.any() else False


def inner_slot(priv: dict, region: str, obj: str, floor: float, steps: int = 15) -> tuple[np.ndarray, float]:
    """Where in an `In` region inside an articulated container to lower `obj` straight down: the point of
    the region (xy (2,)) whose object footprint (its box, as it is turned now) clears most the container's
    boxes standing above `floor` (walls, the handles of the drawers above it), and that clearance (m; < 0:
    it cannot go down anywhere without touching them). libero_10/3's bowl, 10.8 cm across, clears the
    bottom drawer's front wall and the middle drawer's handle only with the drawer pulled out to its end."""
    reg = priv["regions"][region]
    parent = reg.get("parent")
    box = priv["objects"][obj]
    u, narrow, wide = footprint(box)
    obs = priv.get("obstacles") or {"corners": np.zeros((0, 8, 3)), "owner": []}
    C = np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)
    C = C[np.array([o == parent for o in obs["owner"]], bool)] if len(C) else C
    C = C[C[..., 2].max(-1) > floor + 0.003] if len(C) else C
    centre = np.asarray(reg["pos"], np.float64)[:2]
    half = float(np.sort(np.abs(np.asarray(reg["size"], np.float64)))[-2])
    best = None
    for dx in np.linspace(-half, half, steps):
        for dy in np.linspace(-half, half, steps):
            p = centre + np.array([dx, dy])
            gap = rect_gaps(C, p, u, narrow / 2, wide / 2)
            g = float(gap.min()) if len(gap) else np.inf
            key = (min(g, 0.01), -float(np.hypot(dx, dy)))  # the most clearance up to 1 cm, then central
            if best is None or key > best[0]:
                best = (key, p, g)
    return np.asarray(best[1]), float(best[2])


def _yaw(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def _wrap_half(a: float) -> float:
    """Angle modulo pi into [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


class LiberoExpert(PhaseExpert):
    """One episode's scripted pick-and-place; `act(priv)` -> (7,) action, `done` when finished.

    `priv` is `LiberoEnv.privileged()`; the first one should carry "obstacles" for the grasp plan.
    """

    def __init__(self, priv: dict, config: LiberoExpertConfig = LiberoExpertConfig(), offset=None):
        self.cfg = config
        # where in a target region this object's origin goes, from its centre (`region_slots`: several
        # objects sharing one region, the second lowered onto the first otherwise)
        self.offset = np.zeros(2) if offset is None else np.asarray(offset, np.float64)[:2]
        goal = [g for g in priv["goal"] if len(g) == 3 and g[0].lower() in ("in", "on")]
        if not goal:  # a task the expert cannot do: reported as unsupported, the run goes on
            raise UnsupportedTask(
                "the LIBERO experts handle (In|On obj target), (Turnon knob) and (Open|Close drawer) goals;"
                f" this task's goal is {priv['goal']}"
            )
        op, self.obj, self.target = goal[0]
        self.op = op.lower()
        self._inside: float | bool | None = None  # the floor of an articulated container (None: not read)
        if self.obj not in priv["objects"]:
            raise ValueError(f"goal object {self.obj!r} has no body in the scene")
        self.obstacles = priv.get("obstacles")
        self.retries_left = config.retries
        self._plan(priv)

    def _plan(self, priv: dict) -> None:
        self._start()
        self.grasp = plan_grasp({**priv, "obstacles": self.obstacles}, self.obj, self.cfg)
        _, v, _ = self.grasp.world(priv["objects"][self.obj])
        fx = np.asarray(priv["finger_axis"])[:2]
        turn = _wrap_half(_yaw(v) - _yaw(fx))
        self.R_goal = Rotation.from_euler("z", turn).as_matrix() @ np.asarray(priv["ee_rot"])
        self.grip_drop = None  # eef z minus the object's bottom z, measured after the grasp
        self.lo_at_grasp = None
        self._carry_lo = None  # carry height of the object's bottom, fixed at the grasp
        log.debug(
            "%s: grasp %s clearance %.3f m",
            self.obj,
            "knob" if self.grasp.knob else "rim" if self.grasp.rim else "body",
            self.grasp.clearance,
        )

    # --- geometry from the current privileged state ---------------------------------------------
    def _target(self, priv) -> tuple[np.ndarray, float]:
        """Where the object's body origin must go (xy (2,)) and the target's top z."""
        if self.target in priv["objects"]:
            b = priv["objects"][self.target]
            return np.asarray(b["pos"])[:2], float(b["hi"][2])  # LIBERO compares body origins
        reg = priv["regions"].get(self.target)
        if reg is None:
            raise ValueError(f"goal target {self.target!r} is neither an object nor a region of the scene")
        parent = reg.get("parent")
        top = float(priv["objects"][parent]["hi"][2]) if parent in priv["objects"] else float(reg["pos"][2])
        if self._inside is None:
            self._inside = inner_floor(priv, self.target) if self.op == "in" else False
            if self._inside is not False:
                full = {**priv, "obstacles": self.obstacles}
                self._slot, gap = inner_slot(full, self.target, self.obj, self._inside)
                log.debug("%s: into %s at %s, clearance %.3f m", self.obj, self.target, self._slot, gap)
        if self._inside is not False:  # a drawer / cavity: lower onto its floor, not onto the cabinet's top
            return self._slot + self.offset, self._inside
        return np.asarray(reg["pos"])[:2] + self.offset, top

    def _carry_bottom(self, box: dict, txy: np.ndarray, ttop: float) -> float:
        """Height for the carried object's bottom: above the target, off its support, above the path."""
        c = self.cfg
        if getattr(self, "_carry_lo", None) is not None:
            return self._carry_lo
        lo0 = float(box["lo"][2]) if self.lo_at_grasp is None else self.lo_at_grasp
        z = max(ttop + c.clearance, lo0 + c.min_lift)
        obs = self.obstacles
        if obs is not None and len(obs["corners"]):
            C = np.asarray(obs["corners"], np.float64).reshape(-1, 8, 3)
            C = C[np.array([o not in (self.obj, self.target) for o in obs["owner"]], bool)]
            _, _, wide = footprint(box)
            start = np.asarray(box["pos"])[:2]
            for f in np.linspace(0.0, 1.0, 12):
                p = start + f * (txy - start)
                hit = rect_gaps(C, p, np.array([1.0, 0.0]), wide / 2 + 0.02, wide / 2 + 0.02) < 0
                if hit.any():
                    z = max(z, float(C[hit][..., 2].max()) + 0.03)
        if self.lo_at_grasp is not None:
            self._carry_lo = z
        return z

    # --- control ------------------------------------------------------------------------------------
    def _move(self, priv, goal: np.ndarray, grip: float) -> tuple[np.ndarray, float]:
        a, e, _ = servo(priv, goal, self.R_goal, self.cfg.gain, self.cfg.max_speed, grip)
        return a, e

    def _retry(self, priv: dict, why: str) -> bool:
        if self.retries_left <= 0:
            return False
        self.retries_left -= 1
        log.debug("%s: %s, planning the grasp again (%d retries left)", self.obj, why, self.retries_left)
        self._next("reopen")
        return True

    def act(self, priv: dict) -> np.ndarray:
        c = self._step()
        box = priv["objects"][self.obj]
        body, lo, hi = np.asarray(box["pos"]), float(box["lo"][2]), float(box["hi"][2])
        gxy, _, grasp_z = self.grasp.world(box)
        grasp_z = max(grasp_z, lo + 0.012)
        txy, ttop = self._target(priv)
        pos = np.asarray(priv["ee_pos"])
        drop = self.grip_drop if self.grip_drop is not None else (pos[2] - lo)
        carry_z = self._carry_bottom(box, txy, ttop) + drop
        # the eef goal that brings the object's body origin over the target (the grasp offset, live)
        place_xy = pos[:2] + (txy - body[:2])
        if self.phase == "approach":  # over the grasp first, then down to the approach height
            far = np.linalg.norm(gxy - pos[:2]) > 0.03
            z = max(pos[2], hi + c.approach) if far else hi + c.approach
            a, e = self._move(priv, np.r_[gxy, z], -1.0)
            rot_err = np.linalg.norm(
                Rotation.from_matrix(self.R_goal @ np.asarray(priv["ee_rot"]).T).as_rotvec()
            )
            if (not far and e < 2 * c.tol and rot_err < 0.06) or self.t > c.phase_timeout:
                self._next("descend")
        elif self.phase == "descend":
            a, e = self._move(priv, np.r_[gxy, grasp_z], -1.0)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("close")
        elif self.phase == "close":
            a, _ = self._move(priv, np.r_[gxy, grasp_z], 1.0)
            a[:6] = 0.0
            if self.t >= c.close_steps:
                if priv["gripper"] > c.empty_closure and self._retry(priv, "closed on nothing"):
                    return self.act_reopen(priv)
                self.grip_drop = pos[2] - lo  # eef above the object's bottom, fixed while it is carried
                self.lo_at_grasp = lo
                self._next("lift")
        elif self.phase == "lift":
            a, e = self._move(priv, np.r_[pos[:2], carry_z], 1.0)
            a[:2] = 0.0
            if abs(carry_z - pos[2]) < 2 * c.tol or self.t > c.phase_timeout:
                want = max(carry_z - (self.lo_at_grasp + self.grip_drop), 0.02)
                lifted = lo - self.lo_at_grasp > 0.5 * want
                if not lifted and self._retry(priv, "the object stayed down"):
                    return self.act_reopen(priv)
                self._next("carry")
        elif self.phase == "carry":
            a, e = self._move(priv, np.r_[place_xy, carry_z], 1.0)
            if lo < self.lo_at_grasp + 0.01 and self.t > 5 and self._retry(priv, "the object fell"):
                return self.act_reopen(priv)
            if np.linalg.norm(txy - body[:2]) < c.place_tol or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            z = ttop + c.release_gap + drop
            a, e = self._move(priv, np.r_[place_xy, z], 1.0)
            if abs(z - pos[2]) < c.tol or self.t > c.phase_timeout // 2:
                self._next("release")
        elif self.phase == "release":
            a = self._release(c.open_steps, "retreat")
        elif self.phase == "reopen":
            return self.act_reopen(priv)
        else:  # retreat
            a, e = self._move(priv, np.r_[pos[:2], ttop + 0.15], -1.0)
            a[:2] = 0.0
            if self.t > 15:
                self.done = True
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def act_reopen(self, priv: dict) -> np.ndarray:
        """After a failed grasp: open while rising above the object, then plan from the new poses."""
        c = self.cfg
        if self.phase != "reopen":
            self._next("reopen")
        self.t += 1
        box = priv["objects"][self.obj]
        a, e = self._move(priv, np.r_[np.asarray(priv["ee_pos"])[:2], float(box["hi"][2]) + c.approach], -1.0)
        a[:2] = 0.0
        if self.t > c.open_steps and (e < 2 * c.tol or self.t > c.phase_timeout // 2):
            self._plan(priv)
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def region_slots(priv: dict, goals: list, gap: float = 0.02, margin: float = 0.01) -> dict[str, np.ndarray]:
    """Offsets (2,) from a region's centre for objects that several (In|On obj region) goals send to one
    region (libero_10's two moka pots on one burner): spread along the horizontal axis on which their
    footprints are narrowest, `gap` apart, each origin kept `margin` inside the region's box."""
    by_region: dict[str, list[str]] = {}
    for g in goals:
        ok = len(g) == 3 and str(g[0]).lower() in ("in", "on") and g[2] in priv.get("regions", {})
        if ok and g[1] in priv["objects"]:
            by_region.setdefault(g[2], []).append(g[1])
    out: dict[str, np.ndarray] = {}
    for reg, objs in by_region.items():
        if len(objs) < 2:
            continue
        # the site's half sizes may be in its own (rotated) frame: the second largest is a safe horizontal one
        half = float(np.sort(np.abs(np.asarray(priv["regions"][reg]["size"], np.float64)))[-2])
        sizes = np.array([np.asarray(priv["objects"][o]["hi"])[:2] - np.asarray(priv["objects"][o]["lo"])[:2]
                          for o in objs])  # fmt: skip
        ax = int(np.argmin(sizes.sum(0)))
        step = float(sizes[:, ax].max()) + gap
        reach = max(half - margin, 0.0)
        n = len(objs)
        spread = min(step * (n - 1) / 2, reach)
        for k, o in enumerate(objs):
            off = np.zeros(2)
            off[ax] = -spread + 2 * spread * k / (n - 1)
            out[o] = off
    return out


def make_expert(priv: dict, config: LiberoExpertConfig = LiberoExpertConfig(), offset=None):
    """The expert for the task's (first) goal: a knob to turn on (`articulated.TurnOnExpert`), a drawer to
    open or close (`articulated.DrawerExpert`), a hinged door to push shut (the knob's push, to the door's
    close threshold), a flat object too wide to grasp pushed to its region (`push.PushExpert`), else
    pick-and-place."""
    from ervla.envs.libero import articulated

    g = priv["goal"][0] if len(priv["goal"]) == 1 else None
    op = str(g[0]).lower() if g else ""
    if g and len(g) == 2 and op == "turnon":
        return articulated.TurnOnExpert(priv, g[1])
    if g and len(g) == 2 and op in ("open", "close"):
        arts = priv.get("articulations", {}).get(g[1]) or []
        if arts and arts[0]["type"] == "slide":
            return articulated.DrawerExpert(priv, g[1], op)
        if arts and arts[0]["type"] == "hinge" and op == "close" and not articulated.opens_up(arts[0]):
            return articulated.TurnOnExpert(priv, g[1], target=min(arts[0]["close_range"]) + 0.002)
        raise UnsupportedTask(f"no LIBERO expert can {op} {g[1]!r} (joints: {[a['type'] for a in arts]})")
    knobs = [g[1] for g in priv["goal"] if len(g) == 2 and g[0].lower() == "turnon"]
    if knobs:
        return articulated.TurnOnExpert(priv, knobs[0])
    if g and len(g) == 3 and op == "in" and g[1] in priv["objects"] and g[2] in priv.get("regions", {}):
        from ervla.envs.libero.insert import InsertExpert, cavity, outward_handle

        floor = inner_floor(priv, g[2])
        cav = cavity(priv, g[2], floor) if floor is not False else None
        handle = outward_handle(priv, g[1], cav["u_in"]) if cav is not None else None
        if handle is not None:  # into a microwave by a handle pointing out of it
            return InsertExpert(priv, g[1], floor, cav, handle)
    if g and len(g) == 3 and op == "on" and g[1] in priv["objects"] and g[2] in priv.get("regions", {}):
        from ervla.envs.libero.push import PushExpert, pushable

        if g[2] not in priv["objects"] and pushable(priv["objects"][g[1]], True):
            return PushExpert(priv, g[1], priv["regions"][g[2]]["pos"])
    return LiberoExpert(priv, config, offset=offset)


def has_expert(goal) -> bool:
    """A goal predicate some expert here handles: (In|On obj target), (Turnon knob), (Open|Close joint)."""
    op = str(goal[0]).lower()
    return (len(goal) == 3 and op in ("in", "on")) or (len(goal) == 2 and op in ("turnon", "open", "close"))


def _order(goals: list, priv: dict) -> list:
    """Goals in the order an expert can do them: opening first (and a closed drawer that an `In` goal
    needs opened before it), closing last (after what goes inside)."""
    from ervla.envs.libero.articulated import is_open

    rank = {"open": 0, "close": 2}
    out = sorted(goals, key=lambda g: rank.get(str(g[0]).lower(), 1))
    for g in list(out):
        arts = priv.get("articulations", {}).get(g[2]) if len(g) == 3 and str(g[0]).lower() == "in" else None
        closed = arts and arts[0]["type"] == "slide" and arts[0].get("open_range") and not is_open(arts[0])
        if closed and ["open", g[2]] not in out:
            out.insert(out.index(g), ["open", g[2]])
    return out


class LiberoExpertPolicy:
    """The scripted expert behind the policy interface; reads `env.privileged()` every step.

    A goal of several predicates (libero_10: "turn on the stove and put the moka pot on it") runs one expert
    per predicate (`_order`: opening first, closing last, a drawer opened before something goes in it),
    skipping those that already hold and those no expert handles; a task none of whose predicates has an
    expert raises `UnsupportedTask` naming its goal (the evaluation reports it unsupported and goes on)."""

    views: tuple[str, ...] = ()  # cameras it consumes: none

    def __init__(self, env, config: LiberoExpertConfig | None = None):
        self.env, self.config = env, config or LiberoExpertConfig()
        self._expert = None
        self._queue: list | None = None  # goals still to do (None: not read yet)
        self._slots: dict[str, np.ndarray] = {}  # objects sharing a target region: their offsets in it

    def reset(self) -> None:
        self._expert, self._queue = None, None

    @property
    def phase(self) -> str:
        return self._expert.phase if self._expert is not None else "approach"

    def _start_next(self) -> None:
        priv = self.env.privileged(obstacles=True)
        if self._queue is None:
            self._queue = _order([list(g) for g in priv["goal"] if has_expert(g)], priv)
            self._slots = region_slots(priv, self._queue)
            if not self._queue:
                make_expert(priv, self.config)  # raises, naming the goal no expert handles
        while self._queue:
            g = self._queue.pop(0)
            if priv["subtasks"].get(" ".join(g)):  # already holds
                continue
            self._expert = make_expert({**priv, "goal": [g]}, self.config, offset=self._slots.get(g[1]))
            return

    def infer(self, obs) -> dict:
        if self._queue is None or (self._expert is not None and self._expert.done and self._queue):
            self._start_next()
        if self._expert is None or self._expert.done:
            a = np.zeros(7, dtype=np.float32)
            a[6] = -1.0
        else:
            a = self._expert.act(self.env.privileged())
        return {"actions": a[None]}
