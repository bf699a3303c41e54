"""Rotation and camera geometry in pure functions.

Conventions (stated once, used everywhere):
- Rotation matrices are (..., 3, 3) and act on column vectors; quaternions are scalar-last (x, y, z, w).
- Euler angles are extrinsic "xyz" (roll about x, then pitch about y, then yaw about z, all about fixed
  axes), which is what robosuite/LIBERO and most EE-delta controllers use.
- Cameras follow OpenCV: x right, y down, z forward (out of the lens). Extrinsics are camera-to-world
  `T_world_cam` (4, 4). Renderers that look down -z with y up (OpenGL, MuJoCo) are converted once with
  `opengl_to_opencv`.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

RotationFormat = Literal["matrix", "quat_xyzw", "quat_wxyz", "euler_xyz", "axis_angle", "rot6d"]
ROTATION_WIDTH: dict[str, int] = {
    "matrix": 9,
    "quat_xyzw": 4,
    "quat_wxyz": 4,
    "euler_xyz": 3,
    "axis_angle": 3,
    "rot6d": 6,
}

# OpenGL/MuJoCo camera axes (x right, y up, looking down -z) -> OpenCV axes (x right, y down, +z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def rotation_to_matrix(values: np.ndarray, fmt: RotationFormat) -> np.ndarray:
    """values (..., ROTATION_WIDTH[fmt]) -> rotation matrices (..., 3, 3) float64."""
    values = np.asarray(values, dtype=np.float64)
    if fmt not in ROTATION_WIDTH:
        raise ValueError(f"unknown rotation format {fmt!r}; use one of {sorted(ROTATION_WIDTH)}")
    width = ROTATION_WIDTH[fmt]
    if values.shape[-1] != width:
        raise ValueError(f"rotation format {fmt!r} needs {width} values per row, got shape {values.shape}")
    lead = values.shape[:-1]
    flat = values.reshape(-1, width)
    if fmt == "matrix":
        mats = flat.reshape(-1, 3, 3)
    elif fmt == "quat_xyzw":
        mats = Rotation.from_quat(flat).as_matrix()
    elif fmt == "quat_wxyz":
        mats = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix()
    elif fmt == "euler_xyz":
        mats = Rotation.from_euler("xyz", flat).as_matrix()
    elif fmt == "axis_angle":
        mats = Rotation.from_rotvec(flat).as_matrix()
    else:  # rot6d: the first two columns of the matrix, Gram-Schmidt completed (Zhou et al. 2019)
        a, b = flat[:, 0:3], flat[:, 3:6]
        x = a / np.linalg.norm(a, axis=-1, keepdims=True)
        b = b - (x * b).sum(-1, keepdims=True) * x
        y = b / np.linalg.norm(b, axis=-1, keepdims=True)
        z = np.cross(x, y)
        mats = np.stack([x, y, z], axis=-1)
    return mats.reshape(*lead, 3, 3)


def matrix_to_rotation(mats: np.ndarray, fmt: RotationFormat) -> np.ndarray:
    """rotation matrices (..., 3, 3) -> values (..., ROTATION_WIDTH[fmt]) float64."""
    mats = np.asarray(mats, dtype=np.float64)
    if mats.shape[-2:] != (3, 3):
        raise ValueError(f"expected rotation matrices (..., 3, 3), got shape {mats.shape}")
    lead = mats.shape[:-2]
    flat = mats.reshape(-1, 3, 3)
    if fmt == "matrix":
        out = flat.reshape(-1, 9)
    elif fmt == "rot6d":
        out = np.concatenate([flat[:, :, 0], flat[:, :, 1]], axis=-1)
    else:
        rot = Rotation.from_matrix(flat)
        if fmt == "quat_xyzw":
            out = rot.as_quat()
        elif fmt == "quat_wxyz":
            out = rot.as_quat()[:, [3, 0, 1, 2]]
        elif fmt == "euler_xyz":
            out = rot.as_euler("xyz")
        elif fmt == "axis_angle":
            out = rot.as_rotvec()
        else:
            raise ValueError(f"unknown rotation format {fmt!r}; use one of {sorted(ROTATION_WIDTH)}")
    return out.reshape(*lead, ROTATION_WIDTH[fmt])


def rotation_angle_between(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Geodesic angle ||log(R_a^T R_b)|| in radians; r_a, r_b (..., 3, 3) -> (...)."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi): deltas of Euler angles must not jump by 2*pi."""
    return (np.asarray(x) + np.pi) % (2.0 * np.pi) - np.pi


def pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """position (..., 3), rotation (..., 3, 3) -> homogeneous transforms (..., 4, 4)."""
    position = np.asarray(position, dtype=np.float64)
    rotation = np.asarray(rotation, dtype=np.float64)
    out = np.zeros((*position.shape[:-1], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = position
    out[..., 3, 3] = 1.0
    return out


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) without a general matrix inverse."""
    rot_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T, dtype=np.float64)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def opengl_to_opencv(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenGL/MuJoCo camera (looks down -z, y up) -> OpenCV convention."""
    return np.asarray(T_world_cam_gl, dtype=np.float64) @ _GL_TO_CV


def intrinsics_from_fovy(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """Pinhole K (3, 3) for a vertical field of view, square pixels, principal point at the centre.

    Pixel centres are at integer + 0.5 (the OpenCV/MuJoCo convention), so the principal point is W/2, H/2.
    """
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def project_points(
    points_world: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """points (..., 3) world -> pixels (..., 2) and depth Z (...) in the camera frame.

    T_world_cam is (4, 4) or broadcastable (..., 4, 4) (per-step wrist cameras). Pixels for Z <= 0 are NaN.
    """
    K = np.asarray(K, dtype=np.float64)
    T_cam_world = invert_pose(np.asarray(T_world_cam, dtype=np.float64))
    p = np.asarray(points_world, dtype=np.float64)
    p_cam = (T_cam_world[..., :3, :3] @ p[..., None])[..., 0] + T_cam_world[..., :3, 3]
    z = p_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p_cam[..., :2] / z[..., None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    uv = np.where((z > 0)[..., None], uv, np.nan)
    return uv, z


def is_rotation_matrix(mats: np.ndarray, atol: float = 1e-3) -> np.ndarray:
    """(..., 3, 3) -> bool (...): orthonormal with determinant +1 within atol."""
    mats = np.asarray(mats, dtype=np.float64)
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(mats, -1, -2) @ mats - eye).max(axis=(-1, -2)) < atol
    det = np.abs(np.linalg.det(mats) - 1.0) < atol
    return ortho & det


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world pose (4, 4) of a camera at `eye` looking at `target` (+z forward, y down)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: `up` is parallel to the viewing direction; pick another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose_matrix(eye, np.stack([x, y, z], axis=-1))


def continuous_rotation(values: np.ndarray, fmt: RotationFormat) -> np.ndarray:
    """A (T, k) rotation series -> the same rotations written without jumps, for plotting over time.

    Euler angles wrap at +-pi (np.unwrap). An axis-angle vector flips when its angle passes pi: r and
    r - 2 pi r/|r| are one rotation, and every component jumps at once, not by 2 pi (np.unwrap cannot
    see it); each step takes the representative (angle + 2 pi k along the same axis) nearest the previous
    one. A quaternion q and -q are one rotation: the sign nearest the previous step. rot6d and matrices
    are continuous already."""
    v = np.asarray(values, dtype=np.float64).copy()
    if len(v) < 2:
        return v
    if fmt == "euler_xyz":
        return np.unwrap(v, axis=0)
    if fmt in ("quat_xyzw", "quat_wxyz"):
        for t in range(1, len(v)):
            if np.dot(v[t], v[t - 1]) < 0:
                v[t] = -v[t]
        return v
    if fmt == "axis_angle":
        for t in range(1, len(v)):
            angle = np.linalg.norm(v[t])
            if not np.isfinite(angle) or angle < 1e-9:
                continue
            axis = v[t] / angle
            options = [(angle + 2 * np.pi * k) * axis for k in (-2, -1, 0, 1, 2)]
            v[t] = min(options, key=lambda r: float(np.linalg.norm(r - v[t - 1])))
        return v
    return v
