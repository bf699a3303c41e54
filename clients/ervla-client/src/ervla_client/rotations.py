"""Quaternion conversions shared by every path that turns a robot's (x, y, z, w) quaternion into a state
(the LIBERO env, the LIBERO-Plus client, robot computers), numpy only.

Two axis-angle conventions exist and must not be mixed:
  - canonical (`quat_xyzw_to_rotvec`): rotation angle in [0, pi], as scipy's `Rotation.as_rotvec` and
    `ervla.geometry` write it; the 7-D ervla state [pos, axis-angle, closure] uses this one.
  - robosuite's `transform_utils.quat2axisangle` (`robosuite_quat2axisangle`): angle 2 * arccos(w), which is
    above pi whenever w < 0. It names the same rotation with the opposite axis (the vector flips sign near a
    half turn: about half the frames of a top-down Panda). LIBERO's datasets store it; only the 8-D LIBERO
    dataset state uses it.
"""

from __future__ import annotations

import numpy as np


def _unit(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"quaternion {q.tolist()} is not a finite non-zero (x, y, z, w)")
    return q / n


def quat_xyzw_to_rotvec(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) -> canonical rotation vector (3,): angle in [0, pi] (q and -q give the same vector)."""
    q = _unit(q)
    if q[3] < 0:
        q = -q
    s = float(np.linalg.norm(q[:3]))
    angle = 2.0 * np.arctan2(s, q[3])
    # small angles: angle / s -> 2 / w, without dividing by a vanishing s
    scale = angle / s if s > 1e-12 else 2.0 / q[3]
    return q[:3] * scale


def robosuite_quat2axisangle(q: np.ndarray) -> np.ndarray:
    """robosuite's `transform_utils.quat2axisangle` (x, y, z, w) -> (3,), as LIBERO's datasets store it
    (not canonical for w < 0: see the module docstring)."""
    q = np.asarray(q, dtype=np.float64).copy()
    q[3] = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(q[3]) / den


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(x, y, z, w) -> rotation matrix (3, 3)."""
    x, y, z, w = _unit(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip
