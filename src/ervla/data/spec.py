"""Embodiment specs: a small declarative file that maps a foreign dataset's columns onto the Episode schema.

A spec says which columns hold each arm's EE position / orientation / gripper, which columns are cameras
and how they are calibrated, and what the action vector means. Column references are strings:
`"observation.state[0:3]"` (a slice of a vector column), `"observation.state[6]"` (one element) or
`"action"` (the whole column). For HDF5 demos the "columns" are dataset paths under each demo group,
e.g. `"obs/ee_pos"`.

Example (YAML):

    name: libero_panda
    robot_type: panda
    arms:
      main:
        ee_pos: observation.state[0:3]
        ee_rot: observation.state[3:6]
        ee_rot_format: axis_angle
        gripper: observation.state[6:8]
        gripper_reduce: abs_diff        # two finger joints -> opening width
        gripper_open: 0.08              # raw value when fully open
        gripper_closed: 0.0             # raw value when fully closed
    cameras:
      agentview:
        key: observation.images.image
        K: [[...], [...], [0, 0, 1]]
        T_world_cam: [[...] x 4]        # camera-to-world, OpenCV convention unless extrinsics_convention
    actions:
      column: action
      kind: delta_ee
      frame: base
      rotation: axis_angle
      position_scale: 0.05
      rotation_scale: 0.5
      fields: [{arm: main, part: pos, width: 3}, {arm: main, part: rot, width: 3},
               {arm: main, part: gripper, width: 1}]
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ervla.data.episode import ActionSpec
from ervla.geometry import ROTATION_WIDTH, RotationFormat, opengl_to_opencv, rotation_to_matrix
from ervla.untrusted import load_yaml, quote

_REF = re.compile(r"^(?P<col>[^\[\]]+?)(?:\[(?P<a>-?\d*)(?::(?P<b>-?\d*))?\])?$")


@dataclass(frozen=True)
class ColumnRef:
    """A column, or a contiguous slice of a vector column."""

    column: str  # dataset column (LeRobot feature key) or HDF5 path relative to the demo group
    start: int | None = None  # first element of the slice; None = whole column
    stop: int | None = None  # one past the last element; None with start set = the single element `start`
    single: bool = False  # True for "col[i]": the result keeps a trailing axis of width 1

    @classmethod
    def parse(cls, text: str, where: str) -> ColumnRef:
        """Parse "col", "col[i]" or "col[a:b]"; `where` names the spec field in errors."""
        if not isinstance(text, str):
            raise ValueError(
                f"{where}: expected a column reference like 'observation.state[0:3]', got {quote(text)}"
            )
        m = _REF.match(text.strip())
        if not m:
            raise ValueError(
                f"{where}: cannot parse column reference {quote(text)}; write 'col', 'col[i]' or 'col[a:b]'"
            )
        a, b = m.group("a"), m.group("b")
        if a == "" and b is None:
            raise ValueError(
                f"{where}: empty index in {quote(text)}; write 'col[i]' or 'col[a:b]', or drop the brackets"
            )
        if a is None:
            return cls(m.group("col"))
        if b is None and ":" not in text:
            i = int(a)
            return cls(m.group("col"), i, i + 1 if i != -1 else None, single=True)
        return cls(m.group("col"), int(a) if a else None, int(b) if b else None)

    def take(self, values: np.ndarray) -> np.ndarray:
        """values (T, ...) -> (T, k): the referenced part of a column, always with a feature axis."""
        v = np.asarray(values)
        if v.ndim == 1:
            v = v[:, None]
        if self.start is None and self.stop is None:
            return v
        return v[:, self.start : self.stop]

    def __str__(self) -> str:
        if self.start is None and self.stop is None:
            return self.column
        if self.single:
            return f"{self.column}[{self.start}]"
        a = "" if self.start is None else self.start
        b = "" if self.stop is None else self.stop
        return f"{self.column}[{a}:{b}]"


@dataclass(frozen=True)
class ArmSpec:
    """Where one arm's state lives in the dataset and how to convert it."""

    ee_pos: ColumnRef  # (T, 3) EE position
    ee_rot: ColumnRef  # orientation, `ee_rot_format` encoded
    ee_rot_format: RotationFormat  # how the orientation columns are encoded
    gripper: ColumnRef  # raw gripper signal (one value, or finger joints reduced by `gripper_reduce`)
    gripper_open: float = 0.0  # raw value of a fully open gripper (after reduction)
    gripper_closed: float = 1.0  # raw value of a fully closed gripper (after reduction)
    gripper_reduce: Literal["first", "mean", "abs_diff", "sum_abs"] = "first"  # multi-finger -> one value
    joint_pos: ColumnRef | None = None  # optional joint positions (T, J)
    position_scale: float = 1.0  # metres per stored position unit (e.g. 0.001 for millimetres)
    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # gripper reference point in the EE frame (m)

    def gripper_value(self, raw: np.ndarray) -> np.ndarray:
        """raw (T, k) -> the one raw gripper value per step (T,) that gripper_open/closed describe."""
        raw = np.asarray(raw, dtype=np.float64)
        reduce = {
            "first": lambda r: r[:, 0],
            "mean": lambda r: r.mean(-1),
            "abs_diff": lambda r: np.abs(r[:, 0] - r[:, -1]),
            "sum_abs": lambda r: np.abs(r).sum(-1),
        }[self.gripper_reduce]
        return reduce(raw)

    def gripper_closure(self, raw: np.ndarray) -> np.ndarray:
        """raw (T, k) -> closure fraction (T,) in [0, 1] (0 open, 1 closed), clipped."""
        span = self.gripper_closed - self.gripper_open
        if span == 0:
            raise ValueError("gripper_open equals gripper_closed; set the raw values of open and closed")
        return np.clip((self.gripper_value(raw) - self.gripper_open) / span, 0.0, 1.0)

    def gripper_out_of_range(self, raw: np.ndarray, slack: float = 0.5) -> tuple[float, float] | None:
        """(min, max) of the raw gripper values when they leave [open, closed] by more than `slack` of its
        span (a gripper in millimetres read with a 0..1 spec): clipping would hide it. None when they fit."""
        v = self.gripper_value(raw)
        lo, hi = sorted((self.gripper_open, self.gripper_closed))
        pad = slack * (hi - lo)
        finite = v[np.isfinite(v)]
        if finite.size and (finite.min() < lo - pad or finite.max() > hi + pad):
            return float(finite.min()), float(finite.max())
        return None


@dataclass(frozen=True)
class CameraSpec:
    """Where one camera's frames live and how it is calibrated."""

    key: str  # video/image feature key (LeRobot) or obs dataset path (HDF5)
    K: tuple[tuple[float, ...], ...] | None = None  # (3, 3) intrinsics in pixels of the stored frames
    T_world_cam: tuple[tuple[float, ...], ...] | None = None  # (4, 4) static camera-to-world pose
    T_world_cam_column: ColumnRef | None = None  # pose column: `T_world_cam_format` values per row
    T_world_cam_format: str = "matrix"  # "matrix" (16 values, row-major 4x4) or "pos_<rotation format>",
    # e.g. "pos_euler_xyz" = [x, y, z, roll, pitch, yaw] (DROID's camera_extrinsics.*), "pos_quat_xyzw"
    extrinsics_per: Literal["step", "episode"] = "step"  # "episode": the column holds one static pose per
    # episode, repeated on every row (DROID ships per-episode extrinsics); it must not vary within one
    extrinsics_convention: Literal["opencv", "opengl"] = "opencv"  # axes of the given poses
    is_wrist: bool = False  # camera moves with an end-effector
    arm: str | None = None  # arm a wrist camera rides on
    flip: Literal["none", "vertical", "horizontal", "both"] = "none"  # undo renderer flips (LIBERO: both)

    def K_array(self) -> np.ndarray | None:
        """Intrinsics as a (3, 3) float64 array, or None."""
        return None if self.K is None else np.asarray(self.K, dtype=np.float64)

    def static_pose(self) -> np.ndarray | None:
        """Static camera-to-world pose (4, 4) in the OpenCV convention, or None."""
        if self.T_world_cam is None:
            return None
        T = np.asarray(self.T_world_cam, dtype=np.float64)
        return opengl_to_opencv(T) if self.extrinsics_convention == "opengl" else T

    @property
    def pose_width(self) -> int:
        """Values per row of `T_world_cam_column` (16 for a matrix, 3 + rotation width otherwise)."""
        return pose_width(self.T_world_cam_format)

    def convert_poses(self, flat: np.ndarray) -> np.ndarray:
        """Per-step poses (T, pose_width) as stored -> (T, 4, 4) OpenCV camera-to-world."""
        flat = np.asarray(flat, dtype=np.float64)
        if self.T_world_cam_format == "matrix":
            T = flat.reshape(-1, 4, 4)
        else:
            fmt = self.T_world_cam_format.removeprefix("pos_")
            T = np.tile(np.eye(4), (len(flat), 1, 1))
            T[:, :3, :3] = rotation_to_matrix(flat[:, 3:], fmt)
            T[:, :3, 3] = flat[:, :3]
        return opengl_to_opencv(T) if self.extrinsics_convention == "opengl" else T

    def unflip(self, frames: np.ndarray) -> np.ndarray:
        """Undo the stored flip on (..., H, W, 3) frames."""
        if self.flip == "vertical":
            return frames[..., ::-1, :, :]
        if self.flip == "horizontal":
            return frames[..., :, ::-1, :]
        if self.flip == "both":
            return frames[..., ::-1, ::-1, :]
        return frames


@dataclass(frozen=True)
class ActionsSpec:
    """Where the action vector lives and what it means."""

    column: ColumnRef  # action column (LeRobot "action"; HDF5 "actions"), or the first of several
    spec: ActionSpec  # convention and layout of the vector
    more_columns: tuple[ColumnRef, ...] = ()  # further columns appended in order (LeRobot reader only)

    @property
    def columns(self) -> tuple[ColumnRef, ...]:
        """Every column the action vector is concatenated from, in order."""
        return (self.column, *self.more_columns)

    def __str__(self) -> str:
        return str(self.column) if not self.more_columns else str([str(c) for c in self.columns])


@dataclass(frozen=True)
class SceneCamera:
    """One camera's static calibration in one scene (OpenCV camera-to-world, pixels of the stored frames)."""

    K: tuple[tuple[float, ...], ...] | None = None  # (3, 3) intrinsics; None keeps the camera's own
    T_world_cam: tuple[tuple[float, ...], ...] | None = None  # (4, 4) pose; None keeps the camera's own
    image_size: tuple[int, int] | None = None  # (W, H) that K is made for; frames stored at another size
    # (a resized copy of the dataset) get K scaled to theirs. None: K is in pixels of the stored frames

    def K_for(self, width: int, height: int) -> np.ndarray | None:
        """K (3, 3) in pixels of a width x height frame."""
        if self.K is None:
            return None
        K = np.asarray(self.K, dtype=np.float64)
        if self.image_size is None:
            return K
        sx, sy = width / self.image_size[0], height / self.image_size[1]
        return np.diag([sx, sy, 1.0]) @ K


def normalize_task(text: str) -> str:
    """Task text as `scene_by_task` keys it: lower case, "_" as space, single spaces, no final '.'."""
    return " ".join(str(text).lower().replace("_", " ").split()).rstrip(".")


@dataclass(frozen=True)
class EmbodimentSpec:
    """How to read one robot's dataset into Episodes."""

    name: str  # spec name, e.g. "libero_panda"
    arms: dict[str, ArmSpec]  # arms by schema name ("main" or "left"/"right")
    cameras: dict[str, CameraSpec]  # schema camera name -> where its frames live
    actions: ActionsSpec  # the action column and its convention
    robot_type: str = "unknown"  # LeRobot `robot_type`
    fps: float | None = None  # override the dataset's fps (None: trust the dataset)
    extra: dict[str, Any] = field(default_factory=dict)  # reader-specific options, kept verbatim
    # per-scene static calibration (LIBERO: the agentview pose differs between its scenes): scene name ->
    # camera name -> calibration; an episode's scene is found from its task text through scene_by_task
    scenes: dict[str, dict[str, SceneCamera]] = field(default_factory=dict)
    scene_by_task: dict[str, str] = field(default_factory=dict)  # normalize_task(task) -> scene name

    def scene_of(self, task: str) -> str | None:
        """The scene an episode with this task text was recorded in (None: not listed)."""
        return self.scene_by_task.get(normalize_task(task)) if self.scene_by_task else None

    # ---- (de)serialisation ------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "spec") -> EmbodimentSpec:
        """Build from a parsed YAML/JSON mapping; every unknown or missing key is an error naming it."""
        top = {"name", "arms", "cameras", "actions", "robot_type", "fps", "extra", "scenes", "scene_by_task"}
        _check_keys(d, top, {"name", "arms"}, where)
        arms = {}
        for arm_name, a in (d.get("arms") or {}).items():
            w = f"{where}.arms.{arm_name}"
            _check_keys(
                a,
                {
                    "ee_pos",
                    "ee_rot",
                    "ee_rot_format",
                    "gripper",
                    "gripper_open",
                    "gripper_closed",
                    "gripper_reduce",
                    "joint_pos",
                    "position_scale",
                    "tcp_offset",
                },
                {"ee_pos", "ee_rot", "ee_rot_format", "gripper"},
                w,
            )
            fmt = a["ee_rot_format"]
            if fmt not in ROTATION_WIDTH:
                raise ValueError(f"{w}.ee_rot_format is {quote(fmt)}; use one of {sorted(ROTATION_WIDTH)}")
            arms[arm_name] = ArmSpec(
                ee_pos=ColumnRef.parse(a["ee_pos"], f"{w}.ee_pos"),
                ee_rot=ColumnRef.parse(a["ee_rot"], f"{w}.ee_rot"),
                ee_rot_format=fmt,
                gripper=ColumnRef.parse(a["gripper"], f"{w}.gripper"),
                gripper_open=float(a.get("gripper_open", 0.0)),
                gripper_closed=float(a.get("gripper_closed", 1.0)),
                gripper_reduce=_choice(
                    a.get("gripper_reduce", "first"),
                    ("first", "mean", "abs_diff", "sum_abs"),
                    f"{w}.gripper_reduce",
                ),
                joint_pos=ColumnRef.parse(a["joint_pos"], f"{w}.joint_pos") if a.get("joint_pos") else None,
                position_scale=float(a.get("position_scale", 1.0)),
                tcp_offset=_vector3(a.get("tcp_offset", (0.0, 0.0, 0.0)), f"{w}.tcp_offset"),
            )
        if not arms:
            raise ValueError(f"{where}.arms is empty; map at least one arm (ee_pos, ee_rot, gripper)")
        cams = {}
        for cam_name, c in (d.get("cameras") or {}).items():
            w = f"{where}.cameras.{cam_name}"
            _check_keys(
                c,
                {
                    "key",
                    "K",
                    "T_world_cam",
                    "T_world_cam_column",
                    "T_world_cam_format",
                    "extrinsics_convention",
                    "extrinsics_per",
                    "is_wrist",
                    "arm",
                    "flip",
                },
                {"key"},
                w,
            )
            K = _matrix(c.get("K"), (3, 3), f"{w}.K")
            E = _matrix(c.get("T_world_cam"), (4, 4), f"{w}.T_world_cam")
            col = c.get("T_world_cam_column")
            pose_fmt = str(c.get("T_world_cam_format", "matrix"))
            try:
                pose_width(pose_fmt)
            except ValueError as e:
                raise ValueError(f"{w}.T_world_cam_format: {e}") from e
            cams[cam_name] = CameraSpec(
                key=c["key"],
                K=K,
                T_world_cam=E,
                T_world_cam_column=ColumnRef.parse(col, f"{w}.T_world_cam_column") if col else None,
                T_world_cam_format=pose_fmt,
                extrinsics_convention=_choice(
                    c.get("extrinsics_convention", "opencv"),
                    ("opencv", "opengl"),
                    f"{w}.extrinsics_convention",
                ),
                extrinsics_per=_choice(
                    c.get("extrinsics_per", "step"), ("step", "episode"), f"{w}.extrinsics_per"
                ),
                is_wrist=bool(c.get("is_wrist", False)),
                arm=c.get("arm"),
                flip=_choice(c.get("flip", "none"), ("none", "vertical", "horizontal", "both"), f"{w}.flip"),
            )
        if "actions" not in d:
            raise ValueError(f"{where} is missing 'actions'; give the action column and its convention")
        act = dict(d["actions"])
        if "column" not in act:
            raise ValueError(
                f"{where}.actions is missing 'column'; name the action column (LeRobot: 'action')"
            )
        raw_cols = act.pop("column")
        listed = raw_cols if isinstance(raw_cols, list) else [raw_cols]
        if not listed:
            raise ValueError(f"{where}.actions.column is an empty list; name at least one column")
        columns = [ColumnRef.parse(c, f"{where}.actions.column[{i}]") for i, c in enumerate(listed)]
        if len(columns) > 1 and (d.get("extra") or {}).get("reader") == "hdf5":
            raise ValueError(
                f"{where}.actions.column lists {len(columns)} columns, but the HDF5 reader takes one; "
                "name a single dataset (concatenating columns is a LeRobot-reader feature)"
            )
        try:
            aspec = ActionSpec.from_dict(act)
        except ValueError as e:
            raise ValueError(f"{where}.actions: {e}") from e
        scenes = _scenes(d.get("scenes") or {}, cams, f"{where}.scenes")
        by_task = {}
        for task, scene in (d.get("scene_by_task") or {}).items():
            if scene not in scenes:
                raise ValueError(
                    f"{where}.scene_by_task[{quote(task)}] is {quote(scene)}, not one of the scenes "
                    f"{sorted(scenes)}; add the scene or fix the name"
                )
            by_task[normalize_task(task)] = str(scene)
        return cls(
            name=str(d["name"]),
            arms=arms,
            cameras=cams,
            actions=ActionsSpec(columns[0], aspec, tuple(columns[1:])),
            robot_type=str(d.get("robot_type", "unknown")),
            fps=float(d["fps"]) if d.get("fps") is not None else None,
            extra=dict(d.get("extra") or {}),
            scenes=scenes,
            scene_by_task=by_task,
        )

    def to_dict(self) -> dict[str, Any]:
        """Inverse of `from_dict` (JSON/YAML ready)."""
        arms = {}
        for n, a in self.arms.items():
            arms[n] = {
                "ee_pos": str(a.ee_pos),
                "ee_rot": str(a.ee_rot),
                "ee_rot_format": a.ee_rot_format,
                "gripper": str(a.gripper),
                "gripper_open": a.gripper_open,
                "gripper_closed": a.gripper_closed,
                "gripper_reduce": a.gripper_reduce,
                "position_scale": a.position_scale,
                "tcp_offset": list(a.tcp_offset),
            }
            if a.joint_pos is not None:
                arms[n]["joint_pos"] = str(a.joint_pos)
        cams = {}
        for n, c in self.cameras.items():
            cams[n] = {
                "key": c.key,
                "extrinsics_convention": c.extrinsics_convention,
                "extrinsics_per": c.extrinsics_per,
                "is_wrist": c.is_wrist,
                "arm": c.arm,
                "flip": c.flip,
            }
            if c.K is not None:
                cams[n]["K"] = [list(r) for r in c.K]
            if c.T_world_cam is not None:
                cams[n]["T_world_cam"] = [list(r) for r in c.T_world_cam]
            if c.T_world_cam_column is not None:
                cams[n]["T_world_cam_column"] = str(c.T_world_cam_column)
                cams[n]["T_world_cam_format"] = c.T_world_cam_format
        cols = [str(c) for c in self.actions.columns]
        out = {
            "name": self.name,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "arms": arms,
            "cameras": cams,
            "actions": {"column": cols[0] if len(cols) == 1 else cols, **self.actions.spec.to_dict()},
            "extra": self.extra,
        }
        if self.scenes:
            out["scenes"] = {
                s: {
                    c: {
                        k: [list(r) for r in v]
                        for k, v in (("K", sc.K), ("T_world_cam", sc.T_world_cam))
                        if v
                    }
                    | ({"image_size": list(sc.image_size)} if sc.image_size else {})
                    for c, sc in cams_.items()
                }
                for s, cams_ in self.scenes.items()
            }
            out["scene_by_task"] = dict(self.scene_by_task)
        return out

    @classmethod
    def load(cls, path: str | Path) -> EmbodimentSpec:
        """Read a spec from a .yaml/.yml/.json file."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(
                f"embodiment spec {path} does not exist; pass a YAML/JSON file or a built-in name"
            )
        text = path.read_text()
        d = json.loads(text) if path.suffix == ".json" else load_yaml(text, str(path))
        if not isinstance(d, dict):
            raise ValueError(f"embodiment spec {path} must be a mapping at the top level")
        return cls.from_dict(d, where=str(path))


def builtin_specs() -> list[str]:
    """Names of the specs shipped with ervla (src/ervla/specs/*.yaml)."""
    return sorted(p.name[:-5] for p in resources.files("ervla.specs").iterdir() if p.name.endswith(".yaml"))


def resolve_spec(spec: EmbodimentSpec | str | Path | None) -> EmbodimentSpec | None:
    """A spec object, a built-in name, or a path -> EmbodimentSpec (None passes through)."""
    if spec is None or isinstance(spec, EmbodimentSpec):
        return spec
    text = str(spec)
    if text in builtin_specs():
        d = load_yaml(
            resources.files("ervla.specs").joinpath(f"{text}.yaml").read_text(), f"built-in spec {text}"
        )
        return EmbodimentSpec.from_dict(d, where=f"built-in spec {text!r}")
    if Path(text).exists():
        return EmbodimentSpec.load(text)
    raise ValueError(
        f"unknown embodiment spec {quote(text)}: not a file and not one of the built-ins {builtin_specs()}"
    )


def pose_width(fmt: str) -> int:
    """Values per row of a pose column stored as `fmt` ("matrix" or "pos_<rotation format>")."""
    if fmt == "matrix":
        return 16
    rot = fmt.removeprefix("pos_")
    if not fmt.startswith("pos_") or rot not in ROTATION_WIDTH:
        allowed = ["matrix"] + [f"pos_{r}" for r in sorted(ROTATION_WIDTH) if r != "matrix"]
        raise ValueError(f"pose format {quote(fmt)} is not known; use one of {allowed}")
    return 3 + ROTATION_WIDTH[rot]


def _scenes(d: Any, cams: dict[str, CameraSpec], where: str) -> dict[str, dict[str, SceneCamera]]:
    if not isinstance(d, dict):
        raise ValueError(f"{where} must map scene names to cameras, got {type(d).__name__}")
    out: dict[str, dict[str, SceneCamera]] = {}
    for scene, per_cam in d.items():
        if not isinstance(per_cam, dict):
            raise ValueError(f"{where}.{scene} must map camera names to {{K, T_world_cam}}")
        out[str(scene)] = {}
        for cam, cal in per_cam.items():
            w = f"{where}.{scene}.{cam}"
            if cam not in cams:
                raise ValueError(f"{w}: {quote(cam)} is not one of the spec's cameras {sorted(cams)}")
            _check_keys(cal, {"K", "T_world_cam", "image_size"}, set(), w)
            pose = _matrix(cal.get("T_world_cam"), (4, 4), f"{w}.T_world_cam")
            if pose is not None and cams[cam].is_wrist:
                raise ValueError(f"{w}.T_world_cam: {cam!r} is a wrist camera; it has no static pose")
            size = cal.get("image_size")
            if size is not None:
                ok = (
                    isinstance(size, list | tuple)
                    and len(size) == 2
                    and all(isinstance(x, int) for x in size)
                )
                if not ok or min(size) <= 0:
                    raise ValueError(f"{w}.image_size is {quote(size)}; give [width, height] in pixels")
                size = (int(size[0]), int(size[1]))
            out[str(scene)][cam] = SceneCamera(_matrix(cal.get("K"), (3, 3), f"{w}.K"), pose, size)
    return out


def _choice(value: Any, allowed: tuple[str, ...], where: str) -> Any:
    if value not in allowed:
        raise ValueError(f"{where} is {quote(value)}; use one of {list(allowed)}")
    return value


def _check_keys(d: Any, allowed: set[str], required: set[str], where: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a mapping, got {type(d).__name__}")
    unknown = set(d) - allowed
    if unknown:
        raise ValueError(f"{where} has unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    missing = required - set(d)
    if missing:
        raise ValueError(f"{where} is missing {sorted(missing)}; add them (see ervla.data.spec)")


def _matrix(value: Any, shape: tuple[int, int], where: str) -> tuple[tuple[float, ...], ...] | None:
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where} must be a {shape[0]}x{shape[1]} matrix of numbers ({e})") from e
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{where} must be a finite {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    return tuple(tuple(float(x) for x in row) for row in arr)


def _vector3(value: Any, where: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where} must be 3 numbers (x, y, z in metres), got {quote(value)}") from e
    if len(v) != 3:
        raise ValueError(f"{where} must be 3 numbers (x, y, z in metres), got {len(v)}")
    return v  # type: ignore[return-value]
