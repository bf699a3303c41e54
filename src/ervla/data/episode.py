"""The one in-memory episode format: every reader produces an `Episode`, every writer consumes one, and
the annotator and trainer see nothing else.

Conventions (converted once, at the reader):
- Time: T steps; step t has `timestamps[t]` seconds, frames, per-arm state and the action taken at t.
- Arms: named "main" (single-arm data) or "left"/"right" (bimanual). End-effector position in metres and
  orientation as rotation matrices, both in the world (= robot base) frame; `gripper` is the closure
  fraction in [0, 1], 0 = fully open, 1 = fully closed.
- Cameras: OpenCV pinhole model (x right, y down, z forward); `K` (3, 3) in pixels of the stored frames;
  `T_world_cam` camera-to-world (4, 4), or (T, 4, 4) per step for cameras that move (wrist cameras).
- Frames: (T, H, W, 3) uint8 RGB, either an array or a lazy `Frames` sequence (decoded on access).
- Ground-truth boxes (simulators only): xyxy pixels per camera and object, NaN where not visible.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from ervla.geometry import ROTATION_WIDTH, RotationFormat, is_rotation_matrix, matrix_to_rotation

ARM_NAMES = ("main", "left", "right")
ActionKind = Literal["delta_ee", "absolute_ee", "joint_position", "joint_velocity", "other"]
ACTION_KINDS = ("delta_ee", "absolute_ee", "joint_position", "joint_velocity", "other")
ActionPart = Literal["pos", "rot", "gripper", "joints", "other"]


@runtime_checkable
class Frames(Protocol):
    """A (T, H, W, 3) uint8 sequence: a numpy array, or a lazy decoder that reads frames on access."""

    shape: tuple[int, ...]
    dtype: Any

    def __len__(self) -> int: ...

    def __getitem__(self, index: Any) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class Camera:
    """One camera view and its calibration (OpenCV convention)."""

    name: str  # the view's key in the dataset, e.g. "front", "wrist"; frames are stored under it
    width: int  # image width W in pixels of the stored frames
    height: int  # image height H in pixels of the stored frames
    K: np.ndarray | None = None  # (3, 3) intrinsics in pixels; None = uncalibrated (no projection labels)
    T_world_cam: np.ndarray | None = None  # (4, 4) static or (T, 4, 4) per-step camera-to-world pose
    is_wrist: bool = False  # moves with an end-effector: no gripper projection labels from it (paper B.3)
    arm: str | None = None  # the arm a wrist camera rides on; None for static cameras

    @property
    def calibrated(self) -> bool:
        """True when both intrinsics and extrinsics are known, so points can be projected into it."""
        return self.K is not None and self.T_world_cam is not None

    @property
    def per_step_extrinsics(self) -> bool:
        """True when `T_world_cam` is a (T, 4, 4) track rather than one static pose."""
        return self.T_world_cam is not None and np.ndim(self.T_world_cam) == 3

    def extrinsics_at(self, t: int) -> np.ndarray:
        """Camera-to-world pose (4, 4) at step t."""
        if self.T_world_cam is None:
            raise ValueError(
                f"camera {self.name!r} has no extrinsics; add its T_world_cam to the embodiment spec "
                "or drop the camera from projection"
            )
        return self.T_world_cam[t] if self.per_step_extrinsics else self.T_world_cam


@dataclass(frozen=True, eq=False)
class Arm:
    """Per-step end-effector state of one arm, in the world (robot base) frame."""

    name: str  # "main" for single-arm data, "left"/"right" for bimanual data
    ee_pos: np.ndarray  # (T, 3) float32 end-effector position in metres
    ee_rot: np.ndarray  # (T, 3, 3) float32 end-effector orientation, rotation matrices
    gripper: np.ndarray  # (T,) float32 closure fraction: 0 = fully open, 1 = fully closed
    joint_pos: np.ndarray | None = None  # (T, J) float32 joint positions in radians, when recorded
    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # gripper reference point in the EE frame (m)


@dataclass(frozen=True)
class ActionField:
    """One contiguous block of the action vector."""

    arm: str  # which arm the block drives ("main", "left", "right")
    part: ActionPart  # what it drives: EE position, EE rotation, gripper, joints, or other
    width: int  # how many action dimensions the block spans


@dataclass(frozen=True)
class ActionSpec:
    """What the action vector means, so that deltas/absolutes and units never get mixed silently."""

    kind: ActionKind  # delta or absolute end-effector targets, or joint-space commands
    frame: Literal["base", "world", "ee"]  # frame the EE deltas/targets are expressed in
    fields: tuple[ActionField, ...]  # layout of the vector, in order
    rotation: RotationFormat | None = "euler_xyz"  # encoding of the "rot" blocks
    position_scale: float = 1.0  # metres per action unit of "pos" blocks (robosuite OSC: 0.05 m per unit)
    rotation_scale: float = 1.0  # radians per action unit of "rot" blocks (robosuite OSC: 0.5 rad per unit)
    gripper_close_positive: bool = True  # True when larger gripper commands close the gripper

    @property
    def dim(self) -> int:
        """Total action width A."""
        return sum(f.width for f in self.fields)

    def block(self, arm: str, part: ActionPart) -> slice:
        """Slice of the action vector that holds `part` of `arm`."""
        start = 0
        for f in self.fields:
            if f.arm == arm and f.part == part:
                return slice(start, start + f.width)
            start += f.width
        raise KeyError(f"action spec has no {part!r} block for arm {arm!r}; fields are {self.fields}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (stored next to datasets and inside checkpoints)."""
        return {
            "kind": self.kind,
            "frame": self.frame,
            "fields": [{"arm": f.arm, "part": f.part, "width": f.width} for f in self.fields],
            "rotation": self.rotation,
            "position_scale": self.position_scale,
            "rotation_scale": self.rotation_scale,
            "gripper_close_positive": self.gripper_close_positive,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActionSpec:
        """Inverse of `to_dict`; unknown or missing keys are errors that name the key."""
        known = {"kind", "frame", "fields", "rotation", "position_scale", "rotation_scale"}
        known |= {"gripper_close_positive"}
        extra = set(d) - known
        if extra:
            raise ValueError(
                f"action spec has unknown keys {sorted(extra)}; allowed keys are {sorted(known)}"
            )
        for key in ("kind", "frame", "fields"):
            if key not in d:
                raise ValueError(
                    f"action spec is missing {key!r}; add it (see ervla.data.episode.ActionSpec)"
                )
        for key, allowed in (("kind", ACTION_KINDS), ("frame", ("base", "world", "ee"))):
            if d[key] not in allowed:
                raise ValueError(f"action spec {key} is {d[key]!r}; use one of {list(allowed)}")
        fields = []
        for i, f in enumerate(d["fields"]):
            if not isinstance(f, Mapping) or not {"arm", "part", "width"} <= set(f):
                raise ValueError(f"action spec fields[{i}] is {f!r}; give a mapping with arm, part and width")
            if f["part"] not in ("pos", "rot", "gripper", "joints", "other"):
                raise ValueError(
                    f"action spec fields[{i}].part is {f['part']!r}; use pos, rot, gripper, joints or other"
                )
            fields.append(ActionField(str(f["arm"]), f["part"], int(f["width"])))
        fields = tuple(fields)
        rest = {k: d[k] for k in known - {"kind", "frame", "fields"} if k in d}
        return cls(kind=d["kind"], frame=d["frame"], fields=fields, **rest)


def ee_action_spec(arms: tuple[str, ...] = ("main",), rotation: RotationFormat = "euler_xyz", **kw: Any):
    """The usual 7-D-per-arm EE action layout: [pos(3), rot(k), gripper(1)] for each arm in order."""
    fields: list[ActionField] = []
    for arm in arms:
        fields += [
            ActionField(arm, "pos", 3),
            ActionField(arm, "rot", ROTATION_WIDTH[rotation]),
            ActionField(arm, "gripper", 1),
        ]
    kw.setdefault("kind", "delta_ee")
    kw.setdefault("frame", "base")
    return ActionSpec(fields=tuple(fields), rotation=rotation, **kw)


@dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration: instruction, T steps of multi-camera frames, per-arm state, and actions."""

    episode_id: str  # unique within its dataset (LeRobot: the episode index as a string)
    instruction: str  # the natural-language task
    fps: float  # control/recording rate in Hz; timestamps must agree with it
    timestamps: np.ndarray  # (T,) float64 seconds from the episode start
    arms: dict[str, Arm]  # arms by name, in action-layout order
    actions: np.ndarray  # (T, A) float32, meaning given by `action_spec`
    action_spec: ActionSpec  # the convention of `actions`
    cameras: dict[str, Camera] = field(default_factory=dict)  # views by name
    frames: dict[str, Frames] = field(default_factory=dict)  # (T, H, W, 3) uint8 per camera name
    boxes: dict[str, dict[str, np.ndarray]] | None = None  # camera -> object -> (T, 4) xyxy px, NaN unseen
    masks: dict[str, np.ndarray] | None = None  # camera -> (T, H, W) integer segmentation ids (simulators)
    mask_labels: dict[int, str] | None = None  # segmentation id -> object name for `masks`
    metadata: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable extras (robot_type, source)

    @property
    def length(self) -> int:
        """Number of steps T."""
        return len(self.timestamps)

    def state_vector(self, rotation: RotationFormat = "axis_angle") -> np.ndarray:
        """Proprioceptive state (T, S) float32: per arm in order [ee_pos(3), ee_rot(k), gripper(1)]."""
        parts = []
        for arm in self.arms.values():
            parts += [arm.ee_pos, matrix_to_rotation(arm.ee_rot, rotation), arm.gripper[:, None]]
        return np.concatenate(parts, axis=-1).astype(np.float32)

    def state_names(self, rotation: RotationFormat = "axis_angle") -> list[str]:
        """Names of the columns of `state_vector`, e.g. "main.pos.x"."""
        names: list[str] = []
        for a in self.arms:
            names += [f"{a}.pos.{c}" for c in "xyz"]
            names += [f"{a}.rot.{i}" for i in range(ROTATION_WIDTH[rotation])]
            names.append(f"{a}.gripper")
        return names


@dataclass(frozen=True)
class Problem:
    """One validation finding; `str()` names the episode, field, value and fix."""

    episode: str  # episode id
    field: str  # dotted path of the offending field, e.g. "arms.main.ee_rot"
    value: str  # short description of what was found
    fix: str  # what the user should change

    def __str__(self) -> str:
        return f"episode {self.episode!r}: {self.field} {self.value}; {self.fix}"


class EpisodeError(ValueError):
    """An episode failed validation; `.problems` lists every finding."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        head = "\n  ".join(str(p) for p in problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        super().__init__(f"{len(problems)} problem(s):\n  {head}{more}")


def _finite(x: np.ndarray) -> bool:
    return bool(np.isfinite(np.asarray(x, dtype=np.float64)).all())


def _first_bad(x: np.ndarray) -> str:
    bad = np.argwhere(~np.isfinite(np.asarray(x, dtype=np.float64)))
    return f"has NaN/Inf (first at index {tuple(int(i) for i in bad[0])})"


def intrinsics_problems(K: np.ndarray, width: int, height: int) -> list[tuple[str, str]]:
    """(finding, fix) pairs for intrinsics that do not fit a width x height image.

    The principal point of real and rendered cameras lies near the image centre; one outside the middle
    half of the image almost always means K belongs to another resolution (the frames were resized and K
    was not). The focal length must give a field of view between 5 and 170 degrees.
    """
    out = []
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not (0.25 * width <= cx <= 0.75 * width and 0.25 * height <= cy <= 0.75 * height):
        sx, sy = 2 * cx / width, 2 * cy / height
        out.append(
            (
                f"has principal point ({cx:g}, {cy:g}) far from the centre of the {width}x{height} image",
                f"K seems made for a {2 * cx:.0f}x{2 * cy:.0f} image (x{sx:.2g}, x{sy:.2g}); scale fx, fy, "
                "cx, cy to the stored frame size",
            )
        )
    for name, f, size in (("fx", fx, width), ("fy", fy, height)):
        fov = 2 * math.degrees(math.atan(size / (2 * f))) if f > 0 else 180.0
        if not 5.0 <= fov <= 170.0:
            out.append(
                (
                    f"has {name}={f:g}, a {fov:.1f} degree field of view over {size} px",
                    "give the focal length in pixels of the stored frames",
                )
            )
    return out


def fraction_behind(ep: Episode, cam: Camera) -> float:
    """Share of (step, arm) end-effector positions with z <= 0 in the camera frame (static cameras)."""
    E = np.asarray(cam.T_world_cam, dtype=np.float64)
    pts = np.concatenate([np.asarray(a.ee_pos, dtype=np.float64) for a in ep.arms.values()])
    if not (np.isfinite(E).all() and np.isfinite(pts).all()):
        return 0.0  # NaN/Inf are reported by their own checks
    if E.ndim == 3:
        E = np.concatenate([E] * len(ep.arms))
        z = np.einsum("ni,ni->n", E[:, :3, 2], pts - E[:, :3, 3])
    else:
        z = (pts - E[:3, 3]) @ E[:3, 2]  # camera z axis in world coordinates, dotted with the offset
    finite = np.isfinite(z)
    return float(np.mean(z[finite] <= 0)) if finite.any() else 0.0


def find_problems(
    ep: Episode, *, require_calibration: bool = False, timestamp_tolerance_s: float = 1e-4
) -> list[Problem]:
    """Every schema violation of `ep` (empty when valid). Reads only frame shapes, never pixels.

    require_calibration: static cameras must carry K and T_world_cam (needed for gripper projection).
    timestamp_tolerance_s: allowed |t[i+1] - t[i] - 1/fps| (LeRobot's own default is 1e-4 s).
    """
    out: list[Problem] = []
    eid = str(ep.episode_id)

    def bad(fld: str, value: str, fix: str) -> None:
        out.append(Problem(eid, fld, value, fix))

    if not eid:
        bad("episode_id", "is empty", "give every episode a unique id")
    if not isinstance(ep.instruction, str) or not ep.instruction.strip():
        bad("instruction", f"is {ep.instruction!r}", "provide the task text (LeRobot: meta/tasks.parquet)")
    if not (isinstance(ep.fps, int | float) and math.isfinite(ep.fps) and ep.fps > 0):
        bad("fps", f"is {ep.fps!r}", "set a positive recording rate in Hz")

    ts = np.asarray(ep.timestamps)
    T = int(ts.shape[0]) if ts.ndim == 1 else -1
    if ts.ndim != 1 or T < 1:
        bad("timestamps", f"has shape {ts.shape}", "store one timestamp per step, shape (T,) with T >= 1")
        return out  # every other check needs T
    if not _finite(ts):
        bad("timestamps", _first_bad(ts), "fix or drop the corrupted rows")
    elif T > 1 and not out:
        dt = np.diff(ts.astype(np.float64))
        err = np.abs(dt - 1.0 / ep.fps)
        if (dt <= 0).any():
            i = int(np.argmax(dt <= 0))
            bad(
                "timestamps",
                f"are not increasing at step {i + 1} ({ts[i]} -> {ts[i + 1]})",
                "sort or re-time",
            )
        elif err.max() > timestamp_tolerance_s:
            i = int(np.argmax(err))
            bad(
                "timestamps",
                f"step {i}->{i + 1} is {dt[i]:.6f} s but fps {ep.fps} implies {1.0 / ep.fps:.6f} s",
                "set the dataset's true fps, re-time the episode, or raise timestamp_tolerance_s",
            )

    # arms -------------------------------------------------------------------------------------------
    if not ep.arms:
        bad("arms", "is empty", "map at least one arm's EE position/orientation/gripper in the spec")
    names = set(ep.arms)
    if "main" in names and len(names) > 1:
        bad("arms", f"mixes 'main' with {sorted(names - {'main'})}", "name bimanual arms 'left' and 'right'")
    for key, arm in ep.arms.items():
        p = f"arms.{key}"
        if key not in ARM_NAMES or arm.name != key:
            bad(p, f"is named {key!r}/{arm.name!r}", f"use one of {ARM_NAMES} as both key and Arm.name")
        for fname, shape in (("ee_pos", (T, 3)), ("ee_rot", (T, 3, 3)), ("gripper", (T,))):
            arr = np.asarray(getattr(arm, fname))
            if arr.shape != shape:
                bad(f"{p}.{fname}", f"has shape {arr.shape}, expected {shape}", "map the right columns")
            elif not np.issubdtype(arr.dtype, np.floating):
                bad(f"{p}.{fname}", f"has dtype {arr.dtype}", "store floats")
            elif not _finite(arr):
                bad(f"{p}.{fname}", _first_bad(arr), "fix or drop the corrupted steps")
        rot = np.asarray(arm.ee_rot)
        if rot.shape == (T, 3, 3) and _finite(rot):
            ok = is_rotation_matrix(rot)
            if not ok.all():
                i = int(np.argmin(ok))
                bad(
                    f"{p}.ee_rot",
                    f"is not a rotation at step {i}",
                    "check the orientation format (quat order xyzw/wxyz, euler vs axis-angle) in the spec",
                )
        g = np.asarray(arm.gripper)
        if g.shape == (T,) and _finite(g) and (g.min() < -1e-3 or g.max() > 1 + 1e-3):
            bad(
                f"{p}.gripper",
                f"spans [{g.min():.4g}, {g.max():.4g}], outside [0, 1]",
                "set gripper_open / gripper_closed (and gripper_reduce) in the embodiment spec",
            )
        if arm.joint_pos is not None:
            j = np.asarray(arm.joint_pos)
            if j.ndim != 2 or j.shape[0] != T:
                bad(f"{p}.joint_pos", f"has shape {j.shape}, expected ({T}, J)", "map the joint columns")
            elif not _finite(j):
                bad(f"{p}.joint_pos", _first_bad(j), "fix or drop the corrupted steps")

    # actions ------------------------------------------------------------------------------------------
    act = np.asarray(ep.actions)
    A = ep.action_spec.dim
    if act.shape != (T, A):
        bad(
            "actions",
            f"has shape {act.shape}, expected ({T}, {A}) from the action spec",
            "fix the spec layout",
        )
    elif not np.issubdtype(act.dtype, np.floating):
        bad("actions", f"has dtype {act.dtype}", "store float actions")
    elif not _finite(act):
        bad("actions", _first_bad(act), "fix or drop the corrupted steps")
    for f in ep.action_spec.fields:
        if f.arm not in ep.arms:
            bad(
                "action_spec.fields",
                f"drives arm {f.arm!r} which has no state",
                f"use one of {sorted(names)}",
            )
        if f.width <= 0:
            bad("action_spec.fields", f"has a block of width {f.width}", "give every block a positive width")

    # cameras and frames ------------------------------------------------------------------------------
    for key, cam in ep.cameras.items():
        p = f"cameras.{key}"
        if cam.name != key:
            bad(
                p,
                f"is stored under {key!r} but named {cam.name!r}",
                "use the same name for key and Camera.name",
            )
        if cam.width <= 0 or cam.height <= 0:
            bad(p, f"has size {cam.width}x{cam.height}", "set the stored image size")
        if cam.K is not None:
            K = np.asarray(cam.K, dtype=np.float64)
            if (
                K.shape != (3, 3)
                or not _finite(K)
                or K[0, 0] <= 0
                or K[1, 1] <= 0
                or K[2].tolist() != [0, 0, 1]
            ):
                bad(f"{p}.K", f"is {K.tolist()}", "give [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
            elif cam.width > 0 and cam.height > 0:
                for fld, why in intrinsics_problems(K, cam.width, cam.height):
                    bad(f"{p}.K", fld, why)
        if cam.T_world_cam is not None:
            E = np.asarray(cam.T_world_cam, dtype=np.float64)
            if E.shape not in ((4, 4), (T, 4, 4)):
                bad(f"{p}.T_world_cam", f"has shape {E.shape}", f"give (4, 4) or per-step ({T}, 4, 4)")
            elif not _finite(E) or not is_rotation_matrix(E[..., :3, :3]).all():
                bad(f"{p}.T_world_cam", "is not a rigid transform", "give a camera-to-world SE(3) pose")
        if cam.is_wrist and cam.arm is not None and cam.arm not in ep.arms:
            bad(
                f"{p}.arm", f"is {cam.arm!r}, not one of the arms {sorted(names)}", "name the arm it rides on"
            )
        shapes_ok = all(np.shape(a.ee_pos) == (T, 3) for a in ep.arms.values())
        pose_ok = cam.T_world_cam is not None and np.shape(cam.T_world_cam) in ((4, 4), (T, 4, 4))
        if not cam.is_wrist and cam.K is not None and pose_ok and ep.arms and shapes_ok:
            behind = fraction_behind(ep, cam)
            if behind > 0.5:
                bad(
                    f"{p}.T_world_cam",
                    f"puts the end effector behind the camera on {behind:.0%} of the steps",
                    "is this an OpenGL pose (y up, z backward)? set extrinsics_convention: opengl for "
                    f"cameras.{key} in the embodiment spec, or check that the pose is camera-to-world",
                )
        if require_calibration and not cam.is_wrist and not cam.calibrated:
            bad(
                p,
                "has no calibration",
                f"add cameras.{key}.K and T_world_cam to the embodiment spec or drop it",
            )
        fr = ep.frames.get(key)
        if fr is None:
            bad(f"frames.{key}", "is missing", "map the camera's image/video column or drop the camera")
            continue
        shape = tuple(fr.shape)
        want = (T, cam.height, cam.width, 3)
        if shape != want:
            extra = " (video has fewer frames than rows)" if len(shape) == 4 and shape[0] < T else ""
            bad(
                f"frames.{key}", f"has shape {shape}, expected {want}{extra}", "re-export or trim the episode"
            )
        elif np.dtype(fr.dtype) != np.uint8:
            bad(f"frames.{key}", f"has dtype {fr.dtype}", "store RGB as uint8")
    for key in set(ep.frames) - set(ep.cameras):
        bad(
            f"frames.{key}",
            "has no camera entry",
            f"add cameras.{key} (size, calibration) or drop the frames",
        )

    # ground truth ----------------------------------------------------------------------------------
    for cam_name, per_obj in (ep.boxes or {}).items():
        if cam_name not in ep.cameras:
            bad(f"boxes.{cam_name}", "names an unknown camera", "store boxes under a camera name")
        for obj, b in per_obj.items():
            b = np.asarray(b)
            if b.shape != (T, 4):
                bad(
                    f"boxes.{cam_name}.{obj}",
                    f"has shape {b.shape}, expected ({T}, 4)",
                    "store xyxy per step",
                )
                continue
            seen = np.isfinite(b).all(-1)
            if (seen & ((b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1]))).any():
                bad(f"boxes.{cam_name}.{obj}", "has x2 < x1 or y2 < y1", "store boxes as x1, y1, x2, y2")
    for cam_name, m in (ep.masks or {}).items():
        cam = ep.cameras.get(cam_name)
        m = np.asarray(m)
        if cam is None or m.shape != (T, cam.height, cam.width) or not np.issubdtype(m.dtype, np.integer):
            bad(f"masks.{cam_name}", f"has shape {m.shape} dtype {m.dtype}", "store (T, H, W) integer ids")
    if ep.masks and ep.mask_labels is None:
        bad("mask_labels", "is missing while masks are present", "map segmentation ids to object names")
    try:
        json.dumps(ep.metadata)
    except TypeError as e:
        bad("metadata", f"is not JSON-serialisable ({e})", "store plain str/int/float/list/dict values")
    return out


def validate(ep: Episode, **kwargs: Any) -> Episode:
    """Raise `EpisodeError` listing every problem of `ep`; return it unchanged when valid."""
    problems = find_problems(ep, **kwargs)
    if problems:
        raise EpisodeError(problems)
    return ep
