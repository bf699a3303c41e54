"""Scripted experts: solve any suite task from privileged simulator state with natural, randomized motion.

A plan is a list of primitives (open drawer, pick, place in drawer, drop in basket, close drawer, retreat)
derived from the task's targets. Each primitive is a generator of motion segments that it builds from
the state *when the segment starts* (closed loop: it re-reads object and handle poses), and reports
success so the plan can retry a missed grasp. Segments are min-jerk in time: velocity is zero at
every waypoint, which gives the demonstrations the stop-and-go structure of teleoperated data (pauses at
grasp and release, gripper transitions while still). Per episode the expert draws its own speed, hover
heights, arc heights and sideways bulges, pause lengths and grasp yaw from its "expert" random stream,
and adds a small temporally-correlated tremor, so no two demonstrations move alike.

Output per step: a 7-D EE-delta action (see `ervla.envs.tabletop.world`) plus the current subtask label, which
the recorder stores as ground-truth segments.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ervla.envs.tabletop.goals import TaskInstance, where
from ervla.envs.tabletop.perturb import stream
from ervla.envs.tabletop.scene import DRAWERS

log = logging.getLogger(__name__)
R_TOP = Rotation.from_euler("xyz", (np.pi, 0.0, 0.0))  # top-down: jaws pointing at the table
YAW_RANGE = np.pi / 2 + 0.6  # top-down jaw yaws stay within +-this (a real wrist has limited travel)
# Jaws pointing along +x (toward the cabinet), fingers closing along y around a vertical handle bar.
R_HANDLE = Rotation.from_matrix(np.stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], axis=-1))


@dataclass(frozen=True)
class ExpertConfig:
    """Ranges the expert draws its motion style from (per episode or per segment)."""

    speed: tuple[float, float] = (0.22, 0.32)  # transit speed (m/s), per episode
    slow_speed: tuple[float, float] = (0.05, 0.08)  # final approach / descent speed (m/s), per episode
    hover: tuple[float, float] = (0.05, 0.09)  # pre-grasp / pre-release height above the goal (m)
    lift: tuple[float, float] = (0.08, 0.13)  # vertical lift after a grasp (m)
    arc: tuple[float, float] = (0.02, 0.06)  # extra arc height of transits above the clearance (m)
    bulge: float = 0.03  # max sideways bulge of transits (m)
    grasp_pause: tuple[int, int] = (3, 6)  # steps holding still while the jaws close
    release_pause: tuple[int, int] = (2, 5)  # steps holding still while the jaws open
    tremor: float = 0.0006  # std of the per-step AR(1) position tremor (m)
    rot_speed: float = 1.2  # mean rotation speed limit (rad/s)
    max_retries: int = 2  # re-attempts per object or drawer after a failed grasp/pull/place
    close_last_drawer: bool = False  # also close the drawer used last (others are closed when switching)


class _Failed(Exception):
    """A primitive's check failed; the plan decides whether to retry."""


class ScriptedExpert:
    """Closed-loop expert for one episode of a `TaskInstance` in a `World`."""

    def __init__(self, world, task: TaskInstance, seed: int, config: ExpertConfig = ExpertConfig()):
        self.w, self.task, self.cfg = world, task, config
        self.rng = stream(seed, "expert")
        r = self.rng
        self.speed = float(r.uniform(*config.speed))
        self.slow = float(r.uniform(*config.slow_speed))
        self.dt = 1.0 / world.control.control_hz
        self.limit_pos = 0.9 * world.control.max_delta_pos
        self.limit_rot = 0.85 * world.control.max_delta_rot
        pos, rot = world.ee_pose()
        self.cmd_pos, self.cmd_rot = pos, Rotation.from_matrix(rot)
        self.grip = 1.0 if world.gripper_closure() > 0.5 else -1.0
        self.queue: deque = deque()
        self.tremor = np.zeros(3)
        self.label = "idle"
        self.done = False
        self.failed = False
        self._plan = self._run()

    # --- public -------------------------------------------------------------------------------------
    def act(self) -> np.ndarray:
        """Next action (7,) float32 from the current state; holds still once done."""
        while not self.queue and not self.done:
            try:
                self.queue.extend(next(self._plan))
            except StopIteration:
                self.done = True
        if self.queue:
            pos, rot, self.grip, self.label = self.queue.popleft()
        else:
            pos, rot = self.cmd_pos, self.cmd_rot
        self.tremor = 0.7 * self.tremor + self.rng.normal(0.0, self.cfg.tremor, 3)
        mpos, mrot = self.w.ee_pose()
        dpos = np.clip(pos + self.tremor - mpos, -self.w.control.max_delta_pos, self.w.control.max_delta_pos)
        drot = (rot * Rotation.from_matrix(mrot).inv()).as_euler("xyz")
        drot = np.clip(drot, -self.w.control.max_delta_rot, self.w.control.max_delta_rot)
        return np.concatenate([dpos, drot, [self.grip]]).astype(np.float32)

    # --- motion segments ------------------------------------------------------------------------------
    def _n_steps(self, path: np.ndarray, rots: Rotation, speed: float) -> int:
        """Fewest steps for a min-jerk traversal of a densely sampled path within speed and step limits."""
        seg = np.diff(path, axis=0)
        length = float(np.linalg.norm(seg, axis=1).sum())
        angle = float((rots[1:] * rots[:-1].inv()).magnitude().sum())
        n = max(
            2, int(np.ceil(length / (speed * self.dt))), int(np.ceil(angle / (self.cfg.rot_speed * self.dt)))
        )
        while True:  # min-jerk peaks at 1.875x the mean velocity: check the discrete schedule itself
            s = _minjerk(np.arange(n + 1) / n)
            idx = s * (len(path) - 1)
            pts = _interp_path(path, idx)
            rr = _interp_rots(rots, idx)
            dp = np.abs(np.diff(pts, axis=0)).max(initial=0.0)
            dr = (rr[1:] * rr[:-1].inv()).magnitude().max(initial=0.0) if len(rr) > 1 else 0.0
            if dp <= self.limit_pos and dr <= self.limit_rot:
                return n
            n = int(np.ceil(n * 1.15)) + 1

    def _move(self, goal_pos, goal_rot: Rotation, speed: float, path: np.ndarray | None = None):
        """Segment to (goal_pos, goal_rot) along `path` (dense (N, 3) points; default a straight line)."""
        p0, p1 = self.cmd_pos, np.asarray(goal_pos, dtype=np.float64)
        if path is None:
            path = p0 + (p1 - p0) * np.linspace(0.0, 1.0, 41)[:, None]
        u = np.linspace(0.0, 1.0, len(path))
        rots = Slerp([0.0, 1.0], Rotation.concatenate([self.cmd_rot, goal_rot]))(u)
        n = self._n_steps(path, rots, speed)
        s = _minjerk(np.arange(1, n + 1) / n) * (len(path) - 1)
        pts, rr = _interp_path(path, s), _interp_rots(rots, s)
        self.cmd_pos, self.cmd_rot = p1.copy(), goal_rot
        return [(pts[i], rr[i], self.grip, self.label) for i in range(n)]

    def _hold(self, grip: float, steps: int):
        """Hold still for `steps` with the jaws commanded to `grip` (-1 open, +1 closed)."""
        self.grip = grip
        return [(self.cmd_pos.copy(), self.cmd_rot, grip, self.label)] * steps

    def _transit(self, goal_pos, goal_rot: Rotation, clearance: float, bulge: bool = True):
        """Lift to a cruise height >= `clearance`, traverse (with a sideways bulge), lower onto the goal.

        The corners of the lift/traverse/lower polyline are rounded, so the motion is one smooth sweep.
        """
        r = self.rng
        p0, p1 = self.cmd_pos, np.asarray(goal_pos, dtype=np.float64)
        zc = max(clearance, p0[2], p1[2]) + r.uniform(*self.cfg.arc)
        poly = np.array([p0, [p0[0], p0[1], zc], [p1[0], p1[1], zc], p1])
        path = _resample(poly, 0.004)
        flat = np.linalg.norm(p1[:2] - p0[:2])
        amount = r.uniform(-1, 1) * self.cfg.bulge  # always drawn: the random stream must not depend on flags
        if flat > 0.05 and bulge:  # sideways bulge on the traverse, zero at both ends of it
            side = np.cross([0.0, 0.0, 1.0], p1 - p0)
            side[2] = 0.0
            side /= np.linalg.norm(side)
            d = np.clip((np.linalg.norm(path[:, :2] - p0[:2], axis=1)) / flat, 0, 1)
            high = np.clip((path[:, 2] - min(p0[2], p1[2])) / max(zc - min(p0[2], p1[2]), 1e-6), 0, 1)
            path = path + np.outer(np.sin(np.pi * d) * high, side) * amount
        path = _smooth(path, int(r.integers(5, 10)))
        return self._move(p1, goal_rot, self.speed, path=path)

    def _pause(self, which: tuple[int, int]) -> int:
        return int(self.rng.integers(which[0], which[1] + 1))

    # --- primitives -----------------------------------------------------------------------------------
    def _grasp_rot(self, name: str) -> Rotation:
        kind = self.w.objects[name]
        cur_yaw = _top_yaw(self.cmd_rot)
        if kind.yaw_symmetric:
            yaw = float(np.clip(cur_yaw + self.rng.uniform(-0.35, 0.35), -1.2, 1.2))
        else:  # fingers across the car's width: jaw yaw = heading (mod pi), the one nearest the current yaw
            heading = float(np.arctan2(self.w.object_rot(name)[1, 0], self.w.object_rot(name)[0, 0]))
            yaw = _nearest_mod_pi(heading, cur_yaw)
        return Rotation.from_euler("z", yaw) * R_TOP

    def _pick(self, name: str) -> Iterator[list]:
        w, r, kind = self.w, self.rng, self.w.objects[name]
        self.label = f"pick up the {name}"
        if self.grip > 0:
            yield self._hold(-1.0, self._pause(self.cfg.release_pause))
        rot = self._grasp_rot(name)
        p = w.object_pos(name)
        hover = p + _v(0.0, 0.0, kind.grasp_z + r.uniform(*self.cfg.hover))
        yield self._transit(hover, rot, clearance=0.16)
        p = w.object_pos(name)  # it may have been nudged: re-read before the final descent
        rot = self._grasp_rot(name) if not kind.yaw_symmetric else rot
        grasp = p + _v(0.0, 0.0, max(kind.grasp_z + r.uniform(-0.004, 0.004), 0.022))
        yield self._move(grasp, rot, self.slow)
        yield self._hold(1.0, self._pause(self.cfg.grasp_pause))
        yield self._move(self.cmd_pos + _v(0, 0, r.uniform(*self.cfg.lift)), rot, self.slow * 1.5)
        if not w.is_held(name):
            raise _Failed(f"grasp of {name} missed")

    def _release_rot(self, name: str, align_x: bool) -> Rotation:
        """Jaw orientation at release; cars are turned to lie along x (drawer depth)."""
        kind = self.w.objects[name]
        if kind.yaw_symmetric or not align_x:
            return self.cmd_rot
        heading = float(np.arctan2(self.w.object_rot(name)[1, 0], self.w.object_rot(name)[0, 0]))
        jaw = _top_yaw(self.cmd_rot)
        want = _nearest_mod_pi(jaw - heading, jaw)  # car heading 0 (mod pi) after the turn
        return Rotation.from_euler("z", want) * R_TOP

    def _place_in_drawer(self, name: str, drawer: str, slot: int, n_slots: int) -> Iterator[list]:
        w, r = self.w, self.rng
        self.label = f"put the {name} into the {drawer}"
        x0, rot_d = w.drawer_pose(drawer)
        opening = w.drawer_opening(drawer)
        _, half_w = w.scene.drawer_inner
        spacing = min(0.085, 2 * (half_w - 0.045) / max(n_slots - 1, 1))
        y = (slot - (n_slots - 1) / 2) * spacing + r.uniform(-0.01, 0.01)
        # Stay clear of the cabinet front and of the handle of the drawer above (it overhangs the front).
        rad = w.objects[name].radius
        lo, hi = rad + 0.01, opening - (0.012 + w.scene.handle_standoff + 0.008 + 0.012) - rad
        lx = np.clip(0.5 * (lo + hi) + r.uniform(-0.006, 0.006), lo, max(lo, hi))
        local = np.array([lx, y, 0.012])
        spot = x0 + rot_d @ local
        hang = w.ee_pose()[0][2] - w.object_pos(name)[2]  # how far the object's base hangs below the TCP
        panel_top = x0[2] + w.scene.drawer_slot - 0.003  # the drawer front rises above its inner walls
        rot = self._release_rot(name, align_x=True)
        release = spot + _v(0.0, 0.0, hang + r.uniform(0.012, 0.022))
        above = release + _v(0, 0, r.uniform(0.03, 0.06))
        yield self._transit(above, rot, clearance=panel_top + hang + 0.03, bulge=False)
        yield self._move(release, rot, self.slow)
        yield self._hold(-1.0, self._pause(self.cfg.release_pause))
        yield self._move(self.cmd_pos + _v(0, 0, r.uniform(0.08, 0.12)), rot, self.slow * 1.5)
        if where(w, name) != drawer:
            raise _Failed(f"{name} did not land in the {drawer}")

    def _drop_in_basket(self, name: str) -> Iterator[list]:
        w, r = self.w, self.rng
        self.label = f"put the {name} into the basket"
        bx, by = w.layout.basket_xy
        rim = w.scene.basket_inner[2]
        hang = w.ee_pose()[0][2] - w.object_pos(name)[2]
        # Drop over the emptiest part of the basket, so that several items do not pile up above the rim.
        inside = [w.object_pos(o)[:2] for o in w.objects if o != name and where(w, o) == "basket"]
        cands = np.array([[0.0, 0.0], [0.04, 0.04], [0.04, -0.04], [-0.04, 0.04], [-0.04, -0.04]])
        cands = cands + np.array([bx, by]) + r.uniform(-0.012, 0.012, size=cands.shape)
        if inside:
            gap = np.min(np.linalg.norm(cands[:, None] - np.asarray(inside)[None], axis=-1), axis=1)
            best = cands[int(np.argmax(gap))]
        else:
            best = cands[int(r.integers(len(cands)))]
        spot = np.array([best[0], best[1], 0.0])
        release = spot + _v(0.0, 0.0, rim + hang + r.uniform(0.015, 0.035))
        yield self._transit(
            release + _v(0, 0, r.uniform(0.02, 0.05)), self.cmd_rot, clearance=rim + hang + 0.05
        )
        yield self._move(release, self.cmd_rot, self.slow)
        yield self._hold(-1.0, self._pause(self.cfg.release_pause))
        yield self._move(self.cmd_pos + _v(0, 0, r.uniform(0.06, 0.10)), self.cmd_rot, self.slow * 1.5)
        if where(w, name) != "basket":
            raise _Failed(f"{name} did not land in the basket")

    def _drawer(self, drawer: str, open_it: bool) -> Iterator[list]:
        w, r = self.w, self.rng
        self.label = f"{'open' if open_it else 'close'} the {drawer}"
        if self.grip > 0:
            yield self._hold(-1.0, self._pause(self.cfg.release_pause))
        rot = Rotation.from_euler("x", r.uniform(-0.08, 0.08)) * R_HANDLE
        h = w.handle_pos(drawer)
        pre = h + _v(-r.uniform(0.09, 0.12), 0.0, 0.0)
        panel_top = w.drawer_pose(drawer)[0][2] + w.scene.drawer_slot - 0.003
        yield self._transit(pre, rot, clearance=panel_top + 0.04)
        h = w.handle_pos(drawer)
        yield self._move(h + _v(r.uniform(-0.003, 0.004), 0.0, 0.0), rot, self.slow)
        yield self._hold(1.0, self._pause(self.cfg.grasp_pause))
        q = w.drawer_opening(drawer)
        dx = -(r.uniform(0.19, 0.205) - q) if open_it else q + 0.012
        yield self._move(self.cmd_pos + _v(dx, 0.0, 0.0), rot, self.slow * 1.6)
        yield self._hold(-1.0, self._pause(self.cfg.release_pause))
        yield self._move(self.cmd_pos + _v(-r.uniform(0.05, 0.08), 0.0, 0.0), rot, self.slow * 1.5)
        # Rise above the drawer front before anything else: the next move may cross in front of it.
        up = max(0.0, panel_top + r.uniform(0.04, 0.07) - self.cmd_pos[2])
        yield self._move(self.cmd_pos + _v(0.0, 0.0, up), rot, self.slow * 2.0)
        ok = w.drawer_opening(drawer) > 0.16 if open_it else w.drawer_opening(drawer) < 0.01
        if not ok:
            raise _Failed(f"could not {'open' if open_it else 'close'} the {drawer}")

    def _retreat(self) -> Iterator[list]:
        r = self.rng
        self.label = "retreat"
        home = np.array(
            [0.30 + r.uniform(-0.04, 0.04), r.uniform(-0.05, 0.05), 0.26 + r.uniform(-0.03, 0.03)]
        )
        rot = Rotation.from_euler("z", r.uniform(-0.2, 0.2)) * R_TOP
        yield self._transit(home, rot, clearance=0.2)
        yield self._hold(-1.0, self._pause((2, 4)))

    # --- plan -----------------------------------------------------------------------------------------
    def _groups(self) -> list[tuple[str, list[str]]]:
        """(receptacle, objects) groups in execution order; "drawer" goals pick one drawer per episode."""
        groups: dict[str, list[str]] = {}
        any_drawer = str(self.rng.choice(DRAWERS))
        for t in self.task.targets:
            rec = any_drawer if t.receptacle == "drawer" else t.receptacle
            groups.setdefault(rec, []).append(t.obj)
        order = list(groups.items())
        self.rng.shuffle(order)
        for _, objs in order:
            self.rng.shuffle(objs)
        return order

    def _attempt(self, gen_fn, *args, tries: int):
        """Run a primitive, re-running it after a failure up to `tries` times."""
        for k in range(tries + 1):
            try:
                yield from gen_fn(*args)
                return True
            except _Failed as e:
                log.debug("expert: %s (attempt %d)", e, k + 1)
        return False

    def _run(self) -> Iterator[list]:
        retries = self.cfg.max_retries
        groups = self._groups()
        for gi, (rec, objs) in enumerate(groups):
            if rec != "basket":
                ok = yield from self._attempt(self._drawer, rec, True, tries=retries)
                if not ok:
                    self.failed = True
                    break
            for i, name in enumerate(objs):
                for _ in range(retries + 1):
                    ok = yield from self._attempt(self._pick, name, tries=retries)
                    if not ok:
                        break
                    place = (
                        self._drop_in_basket(name)
                        if rec == "basket"
                        else self._place_in_drawer(name, rec, i, len(objs))
                    )
                    try:
                        yield from place
                        break
                    except _Failed as e:
                        log.debug("expert: %s", e)
                        ok = False
                if not ok:
                    self.failed = True
            # An open drawer blocks the one below it: close it before another drawer is used.
            drawer_next = any(g != "basket" for g, _ in groups[gi + 1 :])
            if rec != "basket" and (drawer_next or self.cfg.close_last_drawer):
                yield from self._attempt(self._drawer, rec, False, tries=retries)
        yield from self._retreat()


def _v(x: float, y: float, z: float) -> np.ndarray:
    """A 3-vector offset (numpy, so `+` adds instead of concatenating)."""
    return np.array([x, y, z], dtype=np.float64)


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    """Points every ~`step` m along a polyline (always including its ends)."""
    pts = [poly[0]]
    for a, b in pairwise(poly):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.asarray(pts)


def _smooth(path: np.ndarray, k: int) -> np.ndarray:
    """Round the corners of a dense path by repeated moving averages, keeping both ends fixed."""
    if len(path) < 2 * k + 1:
        return path
    out = path.copy()
    for _ in range(3):
        pad = np.concatenate([np.repeat(out[:1], k, 0), out, np.repeat(out[-1:], k, 0)])
        c = np.cumsum(np.concatenate([np.zeros((1, 3)), pad]), axis=0)
        out = (c[2 * k + 1 :] - c[: -2 * k - 1]) / (2 * k + 1)
        out[0], out[-1] = path[0], path[-1]
    return out


def _minjerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _interp_path(path: np.ndarray, idx: np.ndarray) -> np.ndarray:
    i0 = np.clip(np.floor(idx).astype(int), 0, len(path) - 2)
    f = (idx - i0)[:, None]
    return (1 - f) * path[i0] + f * path[i0 + 1]


def _interp_rots(rots: Rotation, idx: np.ndarray) -> Rotation:
    return Slerp(np.arange(len(rots)), rots)(np.clip(idx, 0, len(rots) - 1))


def _top_yaw(rot: Rotation) -> float:
    """Yaw of the jaws from their finger axis (EE y), which is horizontal both top-down and at a handle."""
    y = rot.as_matrix()[:, 1]
    return float(np.arctan2(y[0], -y[1]))


def _nearest_mod_pi(angle: float, ref: float) -> float:
    """The jaws are symmetric under a half turn: angle + k*pi nearest to ref, kept within YAW_RANGE."""
    cands = angle + np.pi * np.arange(-3, 4)
    cands = cands[np.abs(cands) <= YAW_RANGE]
    return float(cands[np.argmin(np.abs(cands - ref))])
