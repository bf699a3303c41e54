"""Rotation and camera geometry: round trips, conventions pinned by hand-computed values, and MuJoCo."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from ervla.geometry import (
    ROTATION_WIDTH,
    intrinsics_from_fovy,
    invert_pose,
    is_rotation_matrix,
    look_at,
    matrix_to_rotation,
    opengl_to_opencv,
    pose_matrix,
    project_points,
    rotation_angle_between,
    rotation_to_matrix,
    wrap_angle,
)

FORMATS = sorted(ROTATION_WIDTH)
_finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=_finite).filter(lambda q: np.linalg.norm(q) > 0.1)
positions = arrays(np.float64, (3,), elements=st.floats(-5.0, 5.0, allow_nan=False))


def _rot(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


@pytest.mark.filterwarnings("ignore:Gimbal lock")
@settings(max_examples=60, deadline=None)
@given(q=quats, fmt=st.sampled_from(FORMATS))
def test_every_format_round_trips_through_matrices(q, fmt):
    R = _rot(q)
    values = matrix_to_rotation(R, fmt)
    assert values.shape == (ROTATION_WIDTH[fmt],)
    np.testing.assert_allclose(rotation_to_matrix(values, fmt), R, atol=1e-9)


@pytest.mark.filterwarnings("ignore:Gimbal lock")
@settings(max_examples=30, deadline=None)
@given(q=quats, fmt=st.sampled_from(FORMATS))
def test_batched_shapes_are_kept(q, fmt):
    R = np.broadcast_to(_rot(q), (2, 5, 3, 3))
    values = matrix_to_rotation(R, fmt)
    assert values.shape == (2, 5, ROTATION_WIDTH[fmt])
    assert rotation_to_matrix(values, fmt).shape == (2, 5, 3, 3)


def test_quaternion_orders_are_pinned():
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45)
    s = np.sqrt(0.5)
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rotation_to_matrix([0, 0, s, s], "quat_xyzw"), Rz, atol=1e-12)
    np.testing.assert_allclose(rotation_to_matrix([s, 0, 0, s], "quat_wxyz"), Rz, atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotation(Rz, "quat_wxyz"), [s, 0, 0, s], atol=1e-12)
    # reading a wxyz quaternion as xyzw gives a different rotation: the order matters
    assert not np.allclose(rotation_to_matrix([s, 0, 0, s], "quat_xyzw"), Rz)


def test_euler_is_extrinsic_xyz_and_axis_angle_is_a_rotation_vector():
    a, b, c = 0.3, -0.4, 1.1
    Rx = Rotation.from_rotvec([a, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, b, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, c]).as_matrix()
    np.testing.assert_allclose(rotation_to_matrix([a, b, c], "euler_xyz"), Rz @ Ry @ Rx, atol=1e-12)
    # 90 degrees about x maps y to z
    Rx90 = rotation_to_matrix([np.pi / 2, 0, 0], "axis_angle")
    np.testing.assert_allclose(Rx90 @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_rot6d_is_the_first_two_columns_and_gram_schmidt_repairs_noise():
    R = _rot(np.array([0.2, -0.5, 0.3, 0.8]))
    six = matrix_to_rotation(R, "rot6d")
    np.testing.assert_allclose(six, np.concatenate([R[:, 0], R[:, 1]]), atol=1e-12)
    noisy = np.concatenate([3.0 * R[:, 0], 0.5 * R[:, 1] + 0.2 * R[:, 0]])  # scaled and skewed columns
    repaired = rotation_to_matrix(noisy, "rot6d")
    assert is_rotation_matrix(repaired)
    np.testing.assert_allclose(repaired, R, atol=1e-9)


@pytest.mark.parametrize("fmt", FORMATS)
def test_wrong_width_names_the_format(fmt):
    with pytest.raises(ValueError, match=fmt):
        rotation_to_matrix(np.zeros(ROTATION_WIDTH[fmt] + 1), fmt)


def test_unknown_format_lists_the_known_ones():
    with pytest.raises(ValueError, match="axis_angle"):
        rotation_to_matrix(np.zeros(3), "rodrigues")
    with pytest.raises(ValueError, match="expected rotation matrices"):
        matrix_to_rotation(np.zeros((3, 4)), "matrix")


def test_angle_between_and_wrap_angle():
    R = rotation_to_matrix([0.0, 0.0, 0.7], "axis_angle")
    assert rotation_angle_between(np.eye(3), R) == pytest.approx(0.7)
    np.testing.assert_allclose(wrap_angle([np.pi + 0.1, -np.pi - 0.1, 0.2]), [-np.pi + 0.1, np.pi - 0.1, 0.2])


@settings(max_examples=40, deadline=None)
@given(q=quats, p=positions)
def test_invert_pose_is_the_inverse(q, p):
    T = pose_matrix(p, _rot(q))
    np.testing.assert_allclose(T @ invert_pose(T), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert_pose(T), np.linalg.inv(T), atol=1e-9)
    batch = np.stack([T, np.eye(4)])
    np.testing.assert_allclose(invert_pose(batch)[0], invert_pose(T), atol=1e-12)


def test_opengl_to_opencv_flips_y_and_z():
    # An OpenGL/MuJoCo camera at the origin with identity orientation looks down world -z with y up.
    T = opengl_to_opencv(np.eye(4))
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1])  # OpenCV +z (forward) = GL -z
    np.testing.assert_allclose(T[:3, 1], [0, -1, 0])  # OpenCV +y (down) = GL -y
    K = intrinsics_from_fovy(90.0, 100, 80)
    uv, z = project_points(np.array([[0.0, 0.0, -2.0], [0.0, 1.0, -2.0]]), K, T)
    np.testing.assert_allclose(uv[0], [50.0, 40.0])
    np.testing.assert_allclose(z, [2.0, 2.0])
    assert uv[1, 1] < 40.0  # a point above the camera (GL +y) appears above the image centre


def test_project_points_by_hand():
    K = np.array([[100.0, 0.0, 50.0], [0.0, 120.0, 40.0], [0.0, 0.0, 1.0]])
    # camera 1 m behind the origin along world -y, looking along +y; OpenCV axes x=world x, y=-z, z=+y
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    T = pose_matrix(np.array([0.0, -1.0, 0.0]), R)
    pts = np.array([[0.1, 1.0, 0.2], [0.0, -2.0, 0.0]])  # in front: 2 m deep; behind the camera
    uv, z = project_points(pts, K, T)
    # camera frame of pts[0]: x = 0.1, y = -0.2, z = 2 -> u = 100 * 0.05 + 50, v = 120 * -0.1 + 40
    np.testing.assert_allclose(uv[0], [55.0, 28.0])
    np.testing.assert_allclose(z, [2.0, -1.0])
    assert np.isnan(uv[1]).all()
    # per-step extrinsics broadcast: (T, 4, 4) poses with (T, 3) points
    Ts = np.stack([T, pose_matrix(np.array([0.1, -1.0, 0.0]), R)])
    uv2, _ = project_points(np.repeat(pts[:1], 2, axis=0), K, Ts)
    np.testing.assert_allclose(uv2, [[55.0, 28.0], [50.0, 28.0]])


def test_intrinsics_from_fovy_by_hand():
    K = intrinsics_from_fovy(90.0, 160, 100)
    np.testing.assert_allclose(K, [[50.0, 0.0, 80.0], [0.0, 50.0, 50.0], [0.0, 0.0, 1.0]])


def test_look_at_points_the_optical_axis_at_the_target():
    eye, target = np.array([0.5, -0.8, 0.6]), np.array([0.0, 0.1, 0.05])
    T = look_at(eye, target)
    assert is_rotation_matrix(T[:3, :3])
    fwd = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(T[:3, 2], fwd, atol=1e-12)
    assert T[2, 1] < 0  # image y (down) has a negative world-z component: the image is upright
    K = intrinsics_from_fovy(50.0, 64, 48)
    uv, _ = project_points(target, K, T)
    np.testing.assert_allclose(uv, [32.0, 24.0], atol=1e-9)
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 1], [0, 0, 0])


def test_intrinsics_match_mujoco_rendering():
    """A bright sphere rendered by MuJoCo lands where K (fovy) and opengl_to_opencv(cam pose) project it."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    mujoco = pytest.importorskip("mujoco")
    xml = """<mujoco><asset><material name="glow" rgba="1 1 1 1" emission="1"/></asset><worldbody>
      <camera name="cam" pos="0.2 -0.9 0.7" xyaxes="1 0.2 0 -0.1 0.4 0.9" fovy="55"/>
      <geom name="ball" type="sphere" size="0.07" pos="0.1 0.05 0.1" material="glow"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    H, W = 72, 96
    try:
        renderer = mujoco.Renderer(model, H, W)
    except Exception as e:  # no OpenGL context on this machine
        pytest.skip(f"MuJoCo cannot render here: {e}")
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera="cam")
    seg = renderer.render()
    renderer.close()
    ys, xs = np.nonzero(seg[..., 0] == model.geom("ball").id)
    assert xs.size > 20
    T_gl = pose_matrix(data.cam_xpos[0], data.cam_xmat[0].reshape(3, 3))
    uv, z = project_points(data.geom_xpos[0], intrinsics_from_fovy(55.0, W, H), opengl_to_opencv(T_gl))
    assert z > 0
    np.testing.assert_allclose(uv, [xs.mean() + 0.5, ys.mean() + 0.5], atol=1.0)


def test_continuous_rotation_has_no_jump_over_pi():
    """A top-down gripper turning through angle pi: its axis-angle state flips sign (every component
    jumps), euler angles wrap at +-pi; both plot without a jump once made continuous, and stay the same
    rotations."""
    from ervla.geometry import continuous_rotation, matrix_to_rotation, rotation_to_matrix

    angles = np.linspace(np.pi - 0.4, np.pi + 0.4, 41)  # about a tilted axis, through pi
    axis = np.array([0.6, 0.0, 0.8])
    rv = angles[:, None] * axis
    mats = rotation_to_matrix(rv, "axis_angle")
    for fmt in ("axis_angle", "euler_xyz", "quat_xyzw"):
        raw = matrix_to_rotation(mats, fmt)
        smooth = continuous_rotation(raw, fmt)
        if fmt != "quat_xyzw":
            assert np.abs(np.diff(raw, axis=0)).max() > np.pi, fmt  # the stored form does jump
        assert np.abs(np.diff(smooth, axis=0)).max() < 0.2, fmt
        np.testing.assert_allclose(rotation_to_matrix(smooth, fmt), mats, atol=1e-6)
