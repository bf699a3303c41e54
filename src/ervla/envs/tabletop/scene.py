"""The tabletop scene as MJCF, built from primitives for one sampled layout.

Frames and units: the world frame IS the robot base frame (metres, radians). Its origin is the robot base
on the table surface at the table's near edge; +x points away from the robot, +y to its left, +z up; the
table top is z = 0. A cabinet with two drawers stands at the left-back, drawers sliding toward the robot
(-x); a basket stands at the right.

Gripper: a free-floating parallel-jaw gripper whose base is welded (soft equality constraint) to a mocap
body; two slide-jointed fingers are driven by position servos. We chose this over an arm with IK because
on a CPU it is the cheapest robust way to get exact end-effector-space control: there is no IK to fail
near singularities or joint limits, no arm links to occlude the cameras or collide with the cabinet, and
the weld's compliance (unlike teleporting a kinematic body) keeps contacts with objects, handles and the
table physical. The gripper bodies are gravity-compensated so the weld holds them without sag.
The end-effector (EE) frame is the tool centre point between the fingertips: +z is the approach
direction (out of the palm toward the fingertips), +y the finger-opening axis, x = y cross z. The top-down
"home" orientation is a rotation of pi about the base x axis.

A new scene is compiled per episode (MuJoCo compiles it in a few milliseconds), so object sets, textures
and camera poses are plain MJCF, never patched into a live model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ervla.envs.tabletop.catalog import ObjectKind, object_kind
from ervla.geometry import look_at

Vec3 = tuple[float, float, float]
DRAWER_WALL_T = 0.006  # thickness of a drawer's inner walls (m)
DRAWERS = ("lower drawer", "upper drawer")  # drawer names, bottom to top (index = slot in the cabinet)
TABLE_CENTRE_X = 0.45  # the table's centre in x (m); its near edge is just behind the robot base
STATIC_CAMERAS = ("front", "side")  # the two static views, in the order they are exported
CAMERAS = (*STATIC_CAMERAS, "wrist")


@dataclass(frozen=True)
class SceneConfig:
    """Fixed geometry and physics of the tabletop (what does not change between episodes)."""

    timestep: float = 0.002  # physics step (s); 50 substeps per 10 Hz control step
    table_half: tuple[float, float] = (0.50, 0.60)  # table half extents in x, y (m) around TABLE_CENTRE_X
    cabinet_size: Vec3 = (0.26, 0.30, 0.31)  # cabinet depth (x), width (y), height (z) in metres
    cabinet_plinth: float = 0.02  # height of the cabinet's base under the lower drawer (m)
    drawer_slot: float = 0.14  # vertical pitch of the drawers (m); fits objects up to ~11 cm tall
    drawer_wall: float = 0.06  # height of a drawer's inner walls (m)
    drawer_travel: float = 0.22  # slide-joint range (m); the expert opens to ~0.2
    drawer_damping: float = 6.0  # slide-joint damping (N s/m): a drawer stops when released
    handle_standoff: float = 0.028  # distance from the drawer front to the handle bar's axis (m)
    basket_inner: tuple[float, float, float] = (0.085, 0.085, 0.07)  # basket inner half x, half y, wall h
    finger_travel: float = 0.046  # per-finger opening (m): the jaws open to 9.2 cm
    finger_kp: float = 300.0  # finger servo stiffness (N/m): ~6 N grip on a 4 cm object
    finger_timeconst: float = 0.08  # finger set-point filter (s): closing takes ~0.3 s, like a real gripper
    weld_solref: tuple[float, float] = (0.01, 1.0)  # mocap weld stiffness (time constant s, damping ratio)
    friction: Vec3 = (1.2, 0.01, 0.002)  # sliding, torsional, rolling (m) friction: fruit must not roll away
    palm_offset: float = 0.074  # palm centre behind the TCP along -z of the EE frame (m)
    msaa_samples: int = 0  # offscreen anti-aliasing samples; 4 looks smoother but triples CPU render time

    @property
    def drawer_box(self) -> tuple[float, float]:
        """Outer depth (x) and width (y) of a drawer's box, inside the cabinet's 1 cm walls (m)."""
        D, W, _ = self.cabinet_size
        return D - 0.01 - 0.01, W - 0.02 - 0.01

    @property
    def drawer_inner(self) -> tuple[float, float]:
        """Usable inner depth (x from the front panel) and half width (y) of a drawer (m)."""
        depth, width = self.drawer_box
        return depth - DRAWER_WALL_T, width / 2 - DRAWER_WALL_T


@dataclass(frozen=True)
class CameraPose:
    """A static camera, set by where it is and what it looks at."""

    name: str  # "front" or "side"
    eye: Vec3  # camera position in the world frame (m)
    target: Vec3  # the point it looks at (m)
    fovy: float  # vertical field of view (degrees)
    roll: float = 0.0  # rotation about the viewing axis (rad), positive = clockwise in the image


@dataclass(frozen=True)
class Appearance:
    """Lighting and surface colours (what the lighting and table-texture perturbations change)."""

    table_rgb: Vec3 = (0.72, 0.60, 0.45)  # table colour (light wood)
    table_rgb2: Vec3 = (0.66, 0.54, 0.40)  # second texture colour (checker/gradient only)
    table_texture: str = "flat"  # MuJoCo builtin texture: "flat", "checker" or "gradient"
    table_texrepeat: float = 4.0  # texture repeats across the table
    floor_rgb: Vec3 = (0.30, 0.32, 0.35)  # floor colour under/around the table
    light_dir: Vec3 = (0.3, 0.2, -1.0)  # direction of the key light (world frame, unnormalised)
    light_diffuse: Vec3 = (0.65, 0.65, 0.65)  # key light colour/intensity
    ambient: Vec3 = (0.35, 0.35, 0.35)  # ambient light colour/intensity
    headlight: float = 0.25  # camera headlight diffuse intensity (fills shadows)


@dataclass(frozen=True)
class PlacedObject:
    """One object instance on the table."""

    kind: str  # catalog key, e.g. "toy_car/blue"
    name: str  # unique name in the scene (what instructions and GT boxes call it)
    xy: tuple[float, float]  # position of its centre on the table (m)
    yaw: float  # heading about z (rad)


@dataclass(frozen=True)
class SceneLayout:
    """Everything sampled per episode: objects, receptacles, cameras, appearance and robot start."""

    objects: tuple[PlacedObject, ...]  # graspable objects on the table
    cabinet_xy: tuple[float, float] = (0.62, 0.33)  # cabinet front-face x and centre y (m)
    basket_xy: tuple[float, float] = (0.42, -0.36)  # basket centre (m)
    cameras: tuple[CameraPose, ...] = field(default_factory=lambda: DEFAULT_CAMERAS)  # static views
    appearance: Appearance = field(default_factory=Appearance)  # lights and surface colours
    ee_pos: Vec3 = (0.30, 0.0, 0.28)  # initial TCP position (m)
    ee_euler: Vec3 = (np.pi, 0.0, 0.0)  # initial EE orientation, extrinsic xyz (rad): top-down
    gripper: float = 0.0  # initial closure fraction (0 open, 1 closed)


DEFAULT_CAMERAS = (
    CameraPose("front", (-0.02, -0.02, 0.80), (0.55, 0.0, 0.02), 60.0),  # behind the robot, looking ahead
    CameraPose("side", (0.80, -0.85, 0.62), (0.48, 0.04, 0.08), 54.0),  # front-right, facing the cabinet
)
WRIST_FOVY = 80.0  # wrist camera vertical field of view (degrees)
# Wrist camera in the EE frame: behind the palm on the robot side, looking at the space between the jaws.
WRIST_EYE = (-0.06, 0.0, -0.11)  # high and behind, so the housing clears drawer fronts when placing
WRIST_TARGET = (0.0, 0.0, 0.10)


def _f(*vals: float) -> str:
    return " ".join(f"{float(v):.6g}" for v in vals)


def _rgba(rgb, a: float = 1.0) -> str:
    return _f(*rgb, a)


def camera_xyaxes(eye, target, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` of a MuJoCo camera at `eye` looking at `target` (MuJoCo cameras look down -z, y up)."""
    T = look_at(np.asarray(eye), np.asarray(target), np.asarray(up))  # OpenCV: x right, y down, z forward
    c, s = np.cos(roll), np.sin(roll)
    x_cv, y_cv = T[:3, 0], T[:3, 1]
    x = c * x_cv + s * y_cv
    y_down = -s * x_cv + c * y_cv
    return _f(*x, *(-y_down))


def _object_xml(obj: PlacedObject, kind: ObjectKind, idx: int, cfg: SceneConfig) -> str:
    quat = _f(np.cos(obj.yaw / 2), 0, 0, np.sin(obj.yaw / 2))
    geoms = []
    for j, g in enumerate(kind.geoms):
        col = 'contype="1" conaffinity="1"' if g.collide else 'contype="0" conaffinity="0"'
        geoms.append(
            f'<geom name="obj{idx}_g{j}" type="{g.type}" size="{_f(*g.size)}" pos="{_f(*g.pos)}" '
            f'euler="{_f(*g.euler)}" rgba="{_rgba(g.rgb)}" mass="{g.mass:.6g}" {col} class="object"/>'
        )
    return (
        f'<body name="obj{idx}" pos="{_f(*obj.xy, 0.0005)}" quat="{quat}">'
        f'<freejoint name="obj{idx}_free"/>{"".join(geoms)}</body>'
    )


def _box(name: str, half, pos, rgba: str, cls: str = "static") -> str:
    return f'<geom name="{name}" type="box" size="{_f(*half)}" pos="{_f(*pos)}" rgba="{rgba}" class="{cls}"/>'


def _cabinet_xml(layout: SceneLayout, cfg: SceneConfig) -> str:
    D, W, H = cfg.cabinet_size
    t, p, S = 0.01, cfg.cabinet_plinth, cfg.drawer_slot
    wood = _rgba((0.55, 0.40, 0.28))
    parts = [
        _box("cab_side_l", (D / 2, t / 2, H / 2), (D / 2, W / 2 - t / 2, H / 2), wood),
        _box("cab_side_r", (D / 2, t / 2, H / 2), (D / 2, -W / 2 + t / 2, H / 2), wood),
        _box("cab_top", (D / 2, W / 2, t / 2), (D / 2, 0, H - t / 2), wood),
        _box("cab_base", (D / 2, W / 2, p / 2), (D / 2, 0, p / 2), wood),
        _box("cab_back", (t / 2, W / 2, H / 2), (D - t / 2, 0, H / 2), wood),
    ]
    (Dd, Wi), hw, tw, tb, ft = cfg.drawer_box, cfg.drawer_wall, DRAWER_WALL_T, 0.008, 0.012
    front_rgba = _rgba((0.80, 0.74, 0.62))
    grey = "0.2 0.2 0.22 1"
    for i in range(len(DRAWERS)):
        hz, hl = S / 2, cfg.handle_standoff
        wz = 0.012 + hw / 2  # centre height of the inner walls, on top of the bottom plate
        geoms = [
            _box(
                f"d{i}_front", (ft / 2, W / 2 - 0.004, (S - 0.006) / 2), (-ft / 2, 0, hz), front_rgba, "part"
            ),
            _box(f"d{i}_bottom", (Dd / 2, Wi / 2, tb / 2), (Dd / 2, 0, 0.004 + tb / 2), wood, "part"),
            _box(f"d{i}_side_l", (Dd / 2, tw / 2, hw / 2), (Dd / 2, Wi / 2 - tw / 2, wz), wood, "part"),
            _box(f"d{i}_side_r", (Dd / 2, tw / 2, hw / 2), (Dd / 2, -Wi / 2 + tw / 2, wz), wood, "part"),
            _box(f"d{i}_back", (tw / 2, Wi / 2, hw / 2), (Dd - tw / 2, 0, wz), wood, "part"),
            f'<geom name="d{i}_handle" type="capsule" size="0.008 0.03" pos="{_f(-ft - hl, 0, hz)}" '
            f'rgba="{grey}" class="part"/>',
            _box(f"d{i}_post_t", (hl / 2, 0.005, 0.005), (-ft - hl / 2, 0, hz + 0.028), grey, "part"),
            _box(f"d{i}_post_b", (hl / 2, 0.005, 0.005), (-ft - hl / 2, 0, hz - 0.028), grey, "part"),
            f'<site name="drawer{i}_handle" pos="{_f(-ft - hl, 0, hz)}" size="0.005" group="4"/>',
        ]
        parts.append(
            f'<body name="drawer{i}" pos="0 0 {p + i * S:.6g}">'
            f'<joint name="drawer{i}_slide" type="slide" axis="-1 0 0" range="0 {cfg.drawer_travel:.6g}" '
            f'damping="{cfg.drawer_damping:.6g}" frictionloss="0.3" armature="0.05"/>{"".join(geoms)}</body>'
        )
    x, y = layout.cabinet_xy
    return f'<body name="cabinet" pos="{_f(x, y, 0)}">{"".join(parts)}</body>'


def _basket_xml(layout: SceneLayout, cfg: SceneConfig) -> str:
    hx, hy, h = cfg.basket_inner
    t = 0.008
    rgba = _rgba((0.25, 0.45, 0.55))
    parts = [
        _box("bk_bottom", (hx + t, hy + t, 0.003), (0, 0, 0.003), rgba),
        _box("bk_wall_f", (t / 2, hy + t, h / 2), (hx + t / 2, 0, h / 2), rgba),
        _box("bk_wall_b", (t / 2, hy + t, h / 2), (-hx - t / 2, 0, h / 2), rgba),
        _box("bk_wall_l", (hx, t / 2, h / 2), (0, hy + t / 2, h / 2), rgba),
        _box("bk_wall_r", (hx, t / 2, h / 2), (0, -hy - t / 2, h / 2), rgba),
    ]
    return f'<body name="basket" pos="{_f(*layout.basket_xy, 0)}">{"".join(parts)}</body>'


def _gripper_xml(layout: SceneLayout, cfg: SceneConfig) -> str:
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("xyz", layout.ee_euler).as_quat()  # xyzw
    quat = _f(q[3], q[0], q[1], q[2])
    pos = _f(*layout.ee_pos)
    po, ft = cfg.palm_offset, cfg.finger_travel
    dark, grey = "0.15 0.15 0.17 1", "0.55 0.56 0.6 1"
    wrist_axes = camera_xyaxes(WRIST_EYE, WRIST_TARGET, up=(1.0, 0.0, 0.0))
    fingers = "".join(
        f'<body name="finger_{side}" pos="0 0 0"><joint name="finger_{side}" type="slide" axis="0 {sign} 0" '
        f'range="0 {ft:.6g}" damping="3" armature="0.01"/>'
        f'<geom name="finger_{side}_g" type="box" size="0.010 0.006 0.034" pos="0 {sign * 0.006} -0.026" '
        f'rgba="{dark}" class="finger" mass="0.04"/></body>'
        for side, sign in (("l", 1), ("r", -1))
    )
    return (
        f'<body name="ee_target" mocap="true" pos="{pos}" quat="{quat}"/>'
        f'<body name="gripper" pos="{pos}" quat="{quat}" gravcomp="1"><freejoint name="gripper_free"/>'
        f'<geom name="palm" type="box" size="0.022 0.052 0.014" pos="0 0 {-po:.6g}" rgba="{grey}" '
        'class="gripper" mass="0.3"/>'
        f'<geom name="wrist" type="cylinder" size="0.028 0.03" pos="0 0 {-po - 0.044:.6g}" rgba="{dark}" '
        'class="gripper" mass="0.2"/>'
        f'<geom name="wrist_cam_housing" type="box" size="0.025 0.016 0.012" '
        f'pos="{_f(-0.045, 0, WRIST_EYE[2])}" rgba="{dark}" class="gripper" mass="0.01"/>'
        f'<site name="tcp" pos="0 0 0" size="0.004" group="4"/>'
        f'<camera name="wrist" pos="{_f(*WRIST_EYE)}" xyaxes="{wrist_axes}" fovy="{WRIST_FOVY:.6g}"/>'
        f"{fingers}</body>"
    )


def build_mjcf(layout: SceneLayout, cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF text of the scene for `layout` (compile with `mujoco.MjModel.from_xml_string`)."""
    ap = layout.appearance
    tx, ty = cfg.table_half
    fr = _f(*cfg.friction)
    objects = "".join(_object_xml(o, object_kind(o.kind), i, cfg) for i, o in enumerate(layout.objects))
    cams = "".join(
        f'<camera name="{c.name}" pos="{_f(*c.eye)}" xyaxes="{camera_xyaxes(c.eye, c.target, c.roll)}" '
        f'fovy="{c.fovy:.6g}"/>'
        for c in layout.cameras
    )
    d = np.asarray(ap.light_dir, dtype=np.float64)
    d = d / np.linalg.norm(d)
    kp = cfg.finger_kp
    act = "".join(  # position servos (kp, damping 8) on a first-order filtered set point
        f'<general name="finger_{s}" joint="finger_{s}" dyntype="filterexact" '
        f'dynprm="{cfg.finger_timeconst:.6g}" gainprm="{kp:.6g}" biastype="affine" biasprm="0 {-kp:.6g} -8" '
        f'ctrlrange="0 {cfg.finger_travel:.6g}" forcerange="-12 12"/>'
        for s in ("l", "r")
    )
    sr = _f(*cfg.weld_solref)
    return f"""<mujoco model="ervla_tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="{cfg.timestep:.6g}" integrator="implicitfast" cone="elliptic" impratio="5"/>
<visual><headlight ambient="{_f(*ap.ambient)}" diffuse="{_f(ap.headlight, ap.headlight, ap.headlight)}"
 specular="0 0 0"/><quality shadowsize="1024" offsamples="{cfg.msaa_samples}"/>
 <global offwidth="640" offheight="640"/></visual>
<default>
 <default class="static"><geom contype="1" conaffinity="1" friction="{fr}" condim="3"/></default>
 <default class="part"><geom contype="1" conaffinity="1" friction="{fr}" condim="3" mass="0.05"/></default>
 <default class="object"><geom condim="6" friction="{fr}" solref="0.004 1" priority="1"/></default>
 <default class="gripper"><geom contype="1" conaffinity="1" friction="{fr}" condim="3"/></default>
 <default class="finger"><geom contype="1" conaffinity="1" friction="{fr}" condim="4" solref="0.004 1"
  priority="2"/></default>
</default>
<asset>
 <texture name="table_tex" type="2d" builtin="{ap.table_texture}" rgb1="{_f(*ap.table_rgb)}"
  rgb2="{_f(*ap.table_rgb2)}" width="128" height="128" mark="random" random="0.03"
  markrgb="{_f(*ap.table_rgb2)}"/>
 <material name="table_mat" texture="table_tex" texrepeat="{_f(ap.table_texrepeat, ap.table_texrepeat)}"/>
 <texture name="floor_tex" type="2d" builtin="checker" rgb1="{_f(*ap.floor_rgb)}"
  rgb2="{_f(*(0.85 * np.asarray(ap.floor_rgb)))}" width="64" height="64"/>
 <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
 <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.6 0.68" rgb2="0.2 0.22 0.26" width="64"
  height="64"/>
</asset>
<worldbody>
 <light name="key" directional="true" dir="{_f(*d)}" pos="0 0 2" diffuse="{_f(*ap.light_diffuse)}"
  specular="0.1 0.1 0.1" castshadow="true"/>
 <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="floor_mat" class="static"/>
 <geom name="table" type="box" size="{_f(tx, ty, 0.025)}" pos="{_f(TABLE_CENTRE_X, 0, -0.025)}"
  material="table_mat" class="static"/>
 {cams}
 {_cabinet_xml(layout, cfg)}
 {_basket_xml(layout, cfg)}
 {objects}
 {_gripper_xml(layout, cfg)}
</worldbody>
<contact><exclude body1="finger_l" body2="finger_r"/></contact>
<equality><weld name="ee_weld" body1="gripper" body2="ee_target" solref="{sr}"/></equality>
<actuator>{act}</actuator>
</mujoco>
"""
