"""Scripted experts for LIBERO's articulation goals from privileged joint state: `(Turnon knob)` so far.

A knob (LIBERO's flat stove button) is a hinge about a vertical axis with a lever sticking out of it; it is
on once its angle passes 0.5 rad. The expert pushes the lever round with the closed gripper: it finds the
lever as the moving body's collision box farthest from the hinge axis, goes above a point behind the lever
(on the side opposite to the positive turning direction), lowers the fingertips to the lever's height, then
drives the fingertips at full speed along the tangent of their circle round the hinge axis (a target a fixed
angle ahead stalled near 0.45 rad: too little OSC force), pulled back onto the circle, until the joint angle
passes `target` (the turn-on threshold plus a margin), and rises; a stalled push re-approaches. Same
interface as `ervla.envs.libero.expert.LiberoExpert`: `act(priv) -> (7,)`, `phase`, `done`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.libero.panda import FINGER_REACH, POS_SCALE, PhaseExpert, servo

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
    lever_tall: float = 0.012  # after a stall: push the box reaching farthest of those this near the top (m)
    end_inset: float = 0.008  # ... this far inside its far end (m)


def lever(art: dict, k: int | None = None, tall: float = 0.0) -> tuple[np.ndarray, float, float, int]:
    """(lever point (3,) world, its distance from the axis, its top z, geom index) of a hinge's moving body:
    the collision box farthest from the axis (`tall` > 0: of those within `tall` of the highest top, the
    one reaching farthest), or box `k`."""
    C = np.asarray(art["corners"], np.float64).reshape(-1, 8, 3)
    if len(C) == 0:
        raise ValueError(f"joint {art['joint']!r} moves no collision geom; nothing to push")
    a, o = np.asarray(art["axis"], np.float64), np.asarray(art["anchor"], np.float64)
    centres = C.mean(1)
    rel = centres - o
    radial = rel - np.outer(rel @ a, a)
    r = np.linalg.norm(radial, axis=1)
    if k is None:
        # among the boxes standing within `tall` of the highest (the lever bar, not the low base disc that
        # LIBERO's flat stove button also has: a push on the disc's 1.3 cm edge stalled at 0.47 rad), the one
        # whose far end lies farthest from the axis
        tops = C[..., 2].max(-1)
        rc = C - o
        reach = np.linalg.norm(rc - (rc @ a)[..., None] * a, axis=-1).max(-1)  # (G,) farthest corner
        reach = np.where(tops >= tops.max() - tall, reach, -np.inf)
        i = int(np.argmax(reach)) if np.isfinite(reach).any() and tall > 0 else int(np.argmax(r))
    else:
        i = int(k)
    return centres[i], float(r[i]), float(C[i][:, 2].max()), i


def opens_up(art: dict) -> bool:
    """Whether opening the joint increases its qpos (LIBERO's SlideCabinet, fridge) or decreases it
    (wooden / white cabinets, microwave), from the object's open and close ranges."""
    o, c = art.get("open_range") or [], art.get("close_range") or []
    if not o or not c:
        raise ValueError(f"joint {art['joint']!r} has no open/close ranges; LIBERO's Open/Close need them")
    return float(np.mean(o)) > float(np.mean(c))


def is_open(art: dict, margin: float = 0.0) -> bool:
    """LIBERO's Open test on one joint (`margin` past the threshold, in the joint's units)."""
    q = float(art["qpos"])
    if opens_up(art):
        return q > min(art["open_range"]) + margin
    return q < max(art["open_range"]) - margin


def is_closed(art: dict, margin: float = 0.0) -> bool:
    """LIBERO's Close test on one joint (`margin` past the threshold)."""
    q = float(art["qpos"])
    if opens_up(art):
        return q < max(art["close_range"]) - margin
    return q > min(art["close_range"]) + margin


class TurnOnExpert(PhaseExpert):
    """One episode of turning a knob on (see the module docstring); reads priv["articulations"].

    `target` overrides the config's angle: a hinged door pushed shut (the microwave) is the same push,
    to its close threshold."""

    def __init__(
        self, priv: dict, name: str, config: TurnOnConfig = TurnOnConfig(), target: float | None = None
    ):
        if target is not None:
            config = dataclasses.replace(config, target=target)
        self.cfg, self.name = config, name
        arts = priv.get("articulations", {}).get(name)
        if not arts or arts[0]["type"] != "hinge":
            raise ValueError(f"the knob expert needs a hinge joint on {name!r}; the scene gives {arts}")
        self.R_goal = np.asarray(priv["ee_rot"])
        self._aim(arts[0], 0.0)
        self.retries_left = config.retries
        self._start()

    def _aim(self, art: dict, tall: float) -> None:
        """Pick the box to push (`lever`) and the pusher's circle round the axis, from the joint's state."""
        c = self.cfg
        p, r, _, self.k = lever(art, tall=tall)  # the box pushed, followed as it turns
        o, ax = np.asarray(art["anchor"]), np.asarray(art["axis"])
        rad = p - o - ((p - o) @ ax) * ax
        if tall > 0:  # push near the far end of the bar, not at its centre
            rc = np.asarray(art["corners"], np.float64).reshape(-1, 8, 3)[self.k] - o
            r = max(float(np.linalg.norm(rc - np.outer(rc @ ax, ax), axis=1).max()) - c.end_inset, r)
        self._q0 = float(art["qpos"])  # the pusher's circle: angles relative to the lever at q0
        self._arm = c.radius * r * rad / max(np.linalg.norm(rad), 1e-9)
        self._behind = c.behind / max(c.radius * r, 1e-3)  # start angle behind the lever (rad)

    def _pusher(self, art: dict, angle: float) -> np.ndarray:
        """Where the fingertips go: on the circle round the axis, `angle` past the lever's angle at q0."""
        o, ax = np.asarray(art["anchor"]), np.asarray(art["axis"])
        return o + Rotation.from_rotvec(ax * angle).as_matrix() @ self._arm

    def _move(self, priv, goal, speed):
        a, e, _ = servo(priv, goal, self.R_goal, self.cfg.gain, speed, 1.0)  # closed: a compact pusher
        return a, e

    def act(self, priv: dict) -> np.ndarray:
        c = self._step()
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
                    if c.lever_tall > 0:  # again on the tallest part (a stove button's bar, not its disc)
                        self._aim(art, c.lever_tall)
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


@dataclass(frozen=True)
class DrawerConfig:
    """Geometry and gains of opening (pull by the handle) and closing (push the front) a drawer."""

    standoff: float = 0.08  # grip site this far in front of the handle before going in (m)
    above: float = 0.1  # approach and leave this far above the handle (m)
    pinch: float = 0.004  # grip site this far behind the handle's centre when pinching it (m)
    margin: float = 0.01  # drive the joint this far past LIBERO's threshold (m)
    gain: float = 1.2  # proportional gain (action units per 0.05 m of error)
    max_speed: float = 0.6  # |action| cap for translation (of 1)
    tol: float = 0.006  # position tolerance that ends a move (m)
    rot_tol: float = 0.08  # orientation error that ends a turn (rad)
    close_steps: int = 15  # steps with the gripper closing on the handle
    open_steps: int = 8  # steps with the gripper opening after the pull
    phase_timeout: int = 70  # steps after which a move phase moves on
    pull_timeout: int = 120  # steps of pulling or pushing at most
    push_tilt: float = 0.4  # close: the hand tilted this far from upright, fingertips towards the push (rad)


class DrawerExpert(PhaseExpert):
    """Open or close a drawer (a slide joint); `mode` is "open" or "close".

    Open: the hand turns horizontal, fingers pointing into the drawer's front and closing vertically (the
    Panda's fingers are too short to reach round a drawer handle from above: the hand would hit the
    drawer above), pinches the handle bar from the front, pulls along the slide axis until the joint is
    `margin` past LIBERO's Open threshold, lets go, backs off and turns top-down again. Close: the closed
    gripper, top-down with its closing axis across the slide axis (the hand then overhangs the fingers by
    2.3 cm towards the cabinet, less than the handle sticks out; along it, 9 cm, it met the cabinet with
    the drawer 4.5 cm out), goes down in front of the drawer and pushes the handle along the axis until
    the joint passes the Close threshold. (Horizontal, fingers first, the arm could not reach down in
    front of a bottom drawer.) Same interface as `TurnOnExpert`."""

    def __init__(self, priv: dict, name: str, mode: str, config: DrawerConfig = DrawerConfig()):
        arts = priv.get("articulations", {}).get(name)
        if not arts or arts[0]["type"] != "slide":
            raise ValueError(f"the drawer expert needs a slide joint on {name!r}; the scene gives {arts}")
        if mode not in ("open", "close"):
            raise ValueError(f"DrawerExpert mode={mode!r}; use 'open' or 'close'")
        self.cfg, self.name, self.mode = config, name, mode
        art = arts[0]
        sign = 1.0 if opens_up(art) else -1.0
        self.d = sign * np.asarray(art["axis"], np.float64)  # world direction the front moves to open
        self.R0 = np.asarray(priv["ee_rot"])  # top-down, as the episode starts
        self.p0 = np.asarray(priv["ee_pos"], np.float64)  # where the hand goes back to when done
        app_cur, fa_cur = self.R0[:, 2], np.asarray(priv["finger_axis"])
        if mode == "open":  # horizontal: fingers along -d (into the front), closing axis vertical
            rot, _ = Rotation.align_vectors(np.stack([-self.d, [0.0, 0.0, 1.0]]), np.stack([app_cur, fa_cur]))
        else:  # top-down, closing axis across d: the hand overhangs the fingers by 2.3 cm along d, not 9
            side = np.cross(self.d, [0.0, 0.0, 1.0])
            turn = (np.arctan2(side[1], side[0]) - np.arctan2(fa_cur[1], fa_cur[0]) + np.pi / 2) % np.pi
            rot = Rotation.from_euler("z", turn - np.pi / 2)
            # fingers tilted towards the push: the wrist and forearm lean back from the cabinet (upright,
            # link 5 met the cabinet's top with the bottom drawer 4.5 cm open) and the hand's front overhangs
            # the fingertips by 0.4 cm instead of 2.3
            k = np.cross([0.0, 0.0, -1.0], -self.d)
            k = k / max(np.linalg.norm(k), 1e-9)
            rot = Rotation.from_rotvec(config.push_tilt * k) * rot
        self.R_goal = rot.as_matrix() @ self.R0
        self._start()

    def _handle(self, art: dict) -> tuple[np.ndarray, float]:
        """(centre (3,) of the moving body's geom farthest along the opening direction, its front)."""
        C = np.asarray(art["corners"], np.float64).reshape(-1, 8, 3)
        centres = C.mean(1)
        i = int(np.argmax(centres @ self.d))
        return centres[i], float((C[i] @ self.d).max())

    def _move(self, priv, goal, speed=None, grip=-1.0):
        return servo(priv, goal, self.R_goal, self.cfg.gain, speed or self.cfg.max_speed, grip)

    def act(self, priv: dict) -> np.ndarray:
        c = self._step()
        art = priv["articulations"][self.name][0]
        h, front = self._handle(art)
        pos = np.asarray(priv["ee_pos"])
        out = h + self.d * (front - h @ self.d + c.standoff)  # in front of the handle, at its height
        if self.mode == "close":
            return self._act_close(priv, art, h, out)
        if self.phase == "approach":  # above the standoff point, turning horizontal on the way
            a, e, r = self._move(priv, np.r_[out[:2], h[2] + c.above])
            if (e < 2 * c.tol and r < c.rot_tol) or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            a, e, r = self._move(priv, out)
            if (e < c.tol and r < c.rot_tol) or self.t > c.phase_timeout:
                self._next("insert")
        elif self.phase == "insert":  # straight in along -d until the fingers straddle the bar
            a, e, _ = self._move(priv, h - self.d * c.pinch, speed=0.3)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("pinch")
        elif self.phase == "pinch":
            a, _, _ = self._move(priv, h - self.d * c.pinch, grip=1.0)
            a[:3] = 0.0
            if self.t >= c.close_steps:
                self._next("pull")
        elif self.phase == "pull":
            a, _, _ = self._move(priv, pos + self.d * 0.05, grip=1.0)
            if is_open(art, c.margin) or self.t > c.pull_timeout:
                self._next("release")
        elif self.phase == "release":
            a = self._release(c.open_steps, "back")
        elif self.phase == "back":  # out of the handle along d, then up and top-down again
            a, e, _ = self._move(priv, np.r_[(pos + self.d * 0.05)[:2], pos[2]])
            if self.t > 12:
                self.R_goal = self.R0
                self._next("leave")
        else:
            a = self._leave(priv, h)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def _leave(self, priv, h) -> np.ndarray:
        """Up, then back to where this expert started, top-down to within 0.02 rad: the next expert plans
        its grasp from the hand's pose (from beside an open drawer it chose the side against it)."""
        c = self.cfg
        pos = np.asarray(priv["ee_pos"])
        z = max(h[2] + c.above, self.p0[2])
        if pos[2] < z - 2 * c.tol and self.t <= c.phase_timeout:
            a, _, _ = self._move(priv, np.r_[pos[:2], z], grip=-1.0)
            a[:2] = 0.0
            return a
        a, e, r = self._move(priv, np.r_[self.p0[:2], z], grip=-1.0)
        if (e < 2 * c.tol and r < 0.02) or self.t > 2 * c.phase_timeout:
            self.done = True
        return a

    def _act_close(self, priv, art, h, out) -> np.ndarray:
        c = self.cfg
        pos = np.asarray(priv["ee_pos"])
        z = h[2] + FINGER_REACH  # fingertips at the handle's centre height
        if self.phase == "approach":  # above the standoff point, turning on the way
            a, e, r = self._move(priv, np.r_[out[:2], max(h[2] + c.above, pos[2])], grip=1.0)
            if (e < 2 * c.tol and r < c.rot_tol) or self.t > c.phase_timeout:
                self._next("lower")
        elif self.phase == "lower":
            a, e, r = self._move(priv, np.r_[out[:2], z], grip=1.0)
            if e < c.tol or self.t > c.phase_timeout:
                self._next("push")
        elif self.phase == "push":  # the closed fingers push the handle along -d
            a, _, _ = self._move(priv, np.r_[(pos - self.d * 0.05)[:2], z], grip=1.0)
            if is_closed(art, 0.0) or self.t > c.pull_timeout:
                self._next("back")
        elif self.phase == "back":
            a, e, _ = self._move(priv, np.r_[(pos + self.d * 0.05)[:2], pos[2]], grip=1.0)
            if self.t > 8:
                self.R_goal = self.R0
                self._next("leave")
        else:
            a = self._leave(priv, h)
        return np.clip(a, -1.0, 1.0).astype(np.float32)
