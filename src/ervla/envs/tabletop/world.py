"""A compiled scene at run time: privileged state queries and the end-effector action interface.

Actions (`ControlConfig`, fixed control rate, robot base frame = world frame):
  a = [dx, dy, dz, droll, dpitch, dyaw, g]   (7,) float
  - dx, dy, dz: TCP translation in metres per control step, each clipped to +-max_delta_pos.
  - droll, dpitch, dyaw: extrinsic xyz Euler angles (radians per step, each clipped to +-max_delta_rot)
    of a rotation applied in the base frame: R_target = R_delta @ R_current.
  - g: gripper command in [-1, 1]; -1 = open, +1 = closed; the jaws servo to closure (g + 1) / 2.
  Deltas are relative to the *measured* EE pose at the start of the step (robosuite-OSC style), so
  a_t is what moved the state from s_t to s_{t+1}; the target is clipped to the workspace box. Within a
  step the mocap target moves linearly (orientation by normalised lerp) over `interp_chunks` chunks, so
  the gripper moves smoothly instead of jumping at the start of each step.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from ervla.envs.tabletop.catalog import ObjectKind, object_kind
from ervla.envs.tabletop.scene import CAMERAS, DRAWERS, SceneConfig, SceneLayout, build_mjcf
from ervla.geometry import intrinsics_from_fovy, opengl_to_opencv, pose_matrix

Vec3 = tuple[float, float, float]
ACTION_DIM = 7


@dataclass(frozen=True)
class ControlConfig:
    """End-effector delta control: rate, per-step limits and workspace."""

    control_hz: float = 10.0  # control (and recording) rate; 50 physics substeps of 2 ms per step
    max_delta_pos: float = 0.05  # |dx|, |dy|, |dz| limit per step (m): 0.5 m/s per axis at 10 Hz
    max_delta_rot: float = 0.15  # |droll|, |dpitch|, |dyaw| limit per step (rad): 1.5 rad/s at 10 Hz
    workspace_low: Vec3 = (0.05, -0.55, 0.012)  # lower corner of the TCP target box (m)
    workspace_high: Vec3 = (0.90, 0.55, 0.60)  # upper corner of the TCP target box (m)
    interp_chunks: int = 10  # mocap interpolation points per control step (smooth motion)

    @property
    def action_low(self) -> np.ndarray:
        """(7,) lower action bounds."""
        p, r = self.max_delta_pos, self.max_delta_rot
        return np.array([-p, -p, -p, -r, -r, -r, -1.0], dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        """(7,) upper action bounds."""
        p, r = self.max_delta_pos, self.max_delta_rot
        return np.array([p, p, p, r, r, r, 1.0], dtype=np.float32)


def _quat_wxyz(rot: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(rot).as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


class World:
    """MuJoCo model + data for one layout, with named access to everything the tasks and expert need."""

    def __init__(
        self, layout: SceneLayout, scene: SceneConfig | None = None, control: ControlConfig | None = None
    ):
        scene, control = scene or SceneConfig(), control or ControlConfig()
        self.layout, self.scene, self.control = layout, scene, control
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(layout, scene))
        self.data = mujoco.MjData(self.model)
        m = self.model
        steps = 1.0 / (control.control_hz * scene.timestep)
        if (
            abs(steps - round(steps)) > 1e-6
            or control.interp_chunks < 1
            or round(steps) % control.interp_chunks
        ):
            raise ValueError(
                f"control_hz {control.control_hz} with timestep {scene.timestep} gives {steps:.3f} "
                "substeps; choose values whose substep count is an integer multiple of "
                f"interp_chunks {control.interp_chunks}"
            )
        self.substeps = round(steps)
        self.gripper_body = m.body("gripper").id
        self.mocap = m.body_mocapid[m.body("ee_target").id]
        self.finger_qadr = [m.jnt_qposadr[m.joint(f"finger_{s}").id] for s in "lr"]
        self.finger_bodies = [m.body(f"finger_{s}").id for s in "lr"]
        self.finger_act = [m.actuator(f"finger_{s}").id for s in "lr"]
        self.objects: dict[str, ObjectKind] = {o.name: object_kind(o.kind) for o in layout.objects}
        self.object_body = {o.name: m.body(f"obj{i}").id for i, o in enumerate(layout.objects)}
        self.object_qadr = {
            o.name: m.jnt_qposadr[m.joint(f"obj{i}_free").id] for i, o in enumerate(layout.objects)
        }
        self.drawer_body = {n: m.body(f"drawer{i}").id for i, n in enumerate(DRAWERS)}
        self.drawer_qadr = {n: m.jnt_qposadr[m.joint(f"drawer{i}_slide").id] for i, n in enumerate(DRAWERS)}
        self.handle_site = {n: m.site(f"drawer{i}_handle").id for i, n in enumerate(DRAWERS)}
        self.basket_body = m.body("basket").id
        self.camera_id = {c: m.camera(c).id for c in CAMERAS}
        self._body_objects = {b: n for n, b in self.object_body.items()}
        self._build_entities()
        self.reset_state()

    # --- set-up -------------------------------------------------------------------------------------
    def _build_entities(self) -> None:
        """Segmentation entities: 0 = background, then table, cabinet, drawers, basket, gripper, objects."""
        m = self.model
        names = ["table", "cabinet", *DRAWERS, "basket", "gripper", *self.objects]
        self.entity_names = names
        body_entity = np.zeros(m.nbody, dtype=np.int32)
        cab = m.body("cabinet").id
        for b in range(m.nbody):
            root_chain = []
            x = b
            while x > 0:
                root_chain.append(x)
                x = m.body_parentid[x]
            if cab in root_chain:
                body_entity[b] = names.index("cabinet") + 1
            for d in DRAWERS:
                if self.drawer_body[d] in root_chain:
                    body_entity[b] = names.index(d) + 1
            if b == self.basket_body:
                body_entity[b] = names.index("basket") + 1
            if self.gripper_body in root_chain:
                body_entity[b] = names.index("gripper") + 1
            if b in self._body_objects:
                body_entity[b] = names.index(self._body_objects[b]) + 1
        geom_entity = body_entity[m.geom_bodyid].copy()
        geom_entity[m.geom("table").id] = names.index("table") + 1
        geom_entity[m.geom("floor").id] = 0
        # lut[geom_id + 1] -> entity id (segmentation renders -1 for background)
        self.geom_entity_lut = np.concatenate([[0], geom_entity]).astype(np.int16)
        self.mask_labels = {i + 1: n for i, n in enumerate(names)}

    def reset_state(self) -> None:
        """Put the robot at the layout's start pose, settle the objects for 0.2 s with the gripper held."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q_open = self.scene.finger_travel * (1.0 - float(np.clip(self.layout.gripper, 0.0, 1.0)))
        for adr, act in zip(self.finger_qadr, self.finger_act, strict=True):
            d.qpos[adr] = q_open
            d.ctrl[act] = q_open
            d.act[m.actuator_actadr[act]] = q_open
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=100)
        self._target_pos = self.ee_pose()[0].copy()
        self._target_quat = _quat_wxyz(self.ee_pose()[1])

    # --- state ---------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and orientation (3, 3) in the base frame."""
        b = self.gripper_body
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def gripper_closure(self) -> float:
        """Measured jaw closure in [0, 1] (0 open, 1 closed) from the finger joints."""
        q = np.mean([self.data.qpos[a] for a in self.finger_qadr])
        return float(np.clip(1.0 - q / self.scene.finger_travel, 0.0, 1.0))

    def object_pos(self, name: str) -> np.ndarray:
        """Position (3,) of an object's body origin (its base centre when upright)."""
        return self.data.xpos[self.object_body[name]].copy()

    def object_rot(self, name: str) -> np.ndarray:
        return self.data.xmat[self.object_body[name]].reshape(3, 3).copy()

    def object_speed(self, name: str) -> float:
        adr = self.model.jnt_dofadr[self.model.body_jntadr[self.object_body[name]]]
        return float(np.linalg.norm(self.data.qvel[adr : adr + 3]))

    def drawer_opening(self, name: str) -> float:
        """How far drawer `name` is pulled out (m); 0 = closed."""
        return float(self.data.qpos[self.drawer_qadr[name]])

    def drawer_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        b = self.drawer_body[name]
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def handle_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.handle_site[name]].copy()

    def finger_contacts(self, name: str) -> tuple[bool, bool]:
        """Whether the left and right finger touch object `name`."""
        m, d = self.model, self.data
        ob = self.object_body[name]
        hit = [False, False]
        for i in range(d.ncon):
            c = d.contact[i]
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            for k, fb in enumerate(self.finger_bodies):
                if (b1 == fb and b2 == ob) or (b2 == fb and b1 == ob):
                    hit[k] = True
        return hit[0], hit[1]

    def is_held(self, name: str) -> bool:
        """Both fingers touch the object while the jaws are at least partly closed."""
        return all(self.finger_contacts(name)) and self.gripper_closure() > 0.05

    # --- cameras ------------------------------------------------------------------------------------
    def camera_intrinsics(self, name: str, height: int, width: int) -> np.ndarray:
        """K (3, 3) of camera `name` for images of height x width pixels."""
        return intrinsics_from_fovy(float(self.model.cam_fovy[self.camera_id[name]]), width, height)

    def camera_pose(self, name: str) -> np.ndarray:
        """OpenCV camera-to-world pose (4, 4) of camera `name` now (the wrist camera moves)."""
        c = self.camera_id[name]
        T_gl = pose_matrix(self.data.cam_xpos[c], self.data.cam_xmat[c].reshape(3, 3))
        return opengl_to_opencv(T_gl)

    # --- control ------------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> None:
        """Apply one 7-D EE-delta action (see the module docstring) and advance one control step."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.isfinite(a).all():
            raise ValueError(
                f"action must be 7 finite numbers [dx, dy, dz, droll, dpitch, dyaw, gripper], got {action!r}"
            )
        c = self.control
        a = np.clip(a, c.action_low, c.action_high)
        pos, rot = self.ee_pose()
        new_pos = np.clip(pos + a[:3], c.workspace_low, c.workspace_high)
        new_quat = _quat_wxyz(Rotation.from_euler("xyz", a[3:6]).as_matrix() @ rot)
        if np.dot(new_quat, self._target_quat) < 0:
            new_quat = -new_quat
        q_cmd = self.scene.finger_travel * (1.0 - (float(a[6]) + 1.0) / 2.0)
        d = self.data
        for act in self.finger_act:
            d.ctrl[act] = q_cmd
        p0, q0 = self._target_pos, self._target_quat
        n = c.interp_chunks
        for k in range(1, n + 1):
            s = k / n
            d.mocap_pos[self.mocap] = (1 - s) * p0 + s * new_pos
            q = (1 - s) * q0 + s * new_quat
            d.mocap_quat[self.mocap] = q / np.linalg.norm(q)
            mujoco.mj_step(self.model, d, nstep=self.substeps // n)
        self._target_pos, self._target_quat = new_pos, new_quat
