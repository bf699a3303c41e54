"""Synthetic, calibrated episodes drawn with a pinhole camera model (no simulator, no downloads).

They exist so that I/O, normalization and annotation code can be exercised end to end on any machine:
frames are rendered *from* the calibration, so the projected gripper point and the ground-truth boxes are
consistent with the pixels by construction. The MuJoCo tabletop (`ervla.envs.tabletop`) is the realistic
source.
"""

from __future__ import annotations

import numpy as np

from ervla.data.episode import Arm, Camera, Episode, ee_action_spec
from ervla.geometry import (
    intrinsics_from_fovy,
    look_at,
    pose_matrix,
    project_points,
    rotation_to_matrix,
    wrap_angle,
)

_OBJECT_COLORS = {"red block": (200, 40, 40), "blue block": (40, 60, 200), "green bowl": (40, 170, 70)}


def _trajectory(rng: np.random.Generator, T: int, start: np.ndarray, goal: np.ndarray, near: np.ndarray):
    """Approach -> grasp -> lift -> transport -> release: positions (T, 3), yaw (T,), gripper (T,)."""
    grasp = goal + np.array([0.0, 0.0, 0.02])
    side = rng.choice([-1.0, 1.0])  # put it down beside `near`, on a random side
    place = near + np.array([side * rng.uniform(0.07, 0.1), rng.uniform(-0.03, 0.03), 0.08])
    up = np.array([0.0, 0.0, 1.0])
    keys = np.stack([start, grasp + 0.08 * up, grasp, grasp, grasp + 0.12 * up, place, place])
    knots = np.linspace(0, T - 1, len(keys))
    t = np.arange(T)
    pos = np.stack([np.interp(t, knots, keys[:, i]) for i in range(3)], axis=-1)
    pos += rng.normal(0, 0.0005, size=pos.shape)  # controller jitter, as on a real robot
    yaw = np.interp(t, knots[[0, 2, -1]], [0.0, rng.uniform(-0.6, 0.6), 0.0])
    grip = np.where((t >= knots[3]) & (t < knots[-2]), 1.0, 0.0)
    grip = np.convolve(np.pad(grip, 2, mode="edge"), np.ones(5) / 5, mode="valid")  # finite closing speed
    return pos, yaw, grip


def _draw(img: np.ndarray, box: np.ndarray, color: tuple[int, int, int]) -> None:
    H, W = img.shape[:2]
    x1, y1, x2, y2 = np.clip(np.round(box), 0, [W, H, W, H]).astype(int)
    img[y1:y2, x1:x2] = color


def make_episode(
    seed: int = 0,
    length: int = 40,
    image_size: tuple[int, int] = (96, 128),
    fps: float = 10.0,
    episode_id: str | None = None,
) -> Episode:
    """A single-arm pick-and-place episode with a front, a side and a wrist camera.

    image_size is (H, W). Actions are 7-D EE deltas [dpos(3) m, deuler_xyz(3) rad, gripper(1) in {-1, 1}],
    with a_t = state_{t+1} - state_t, so integrating the actions reproduces the trajectory.
    """
    rng = np.random.default_rng(seed)
    H, W = image_size
    T = length
    objects = {n: np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.25, -0.05), 0.0]) for n in _OBJECT_COLORS}
    target = "red block"
    pos, yaw, grip = _trajectory(rng, T, np.array([0.0, 0.0, 0.3]), objects[target], objects["green bowl"])
    euler = np.stack([np.full(T, np.pi), np.zeros(T), yaw], axis=-1)  # gripper pointing down
    rot = rotation_to_matrix(euler, "euler_xyz")

    K = intrinsics_from_fovy(55.0, W, H)
    cams = {
        "front": Camera("front", W, H, K, look_at([0.0, -0.9, 0.6], [0.0, -0.05, 0.05])),
        "side": Camera("side", W, H, K, look_at([0.8, -0.1, 0.5], [0.0, -0.1, 0.05])),
    }
    # The wrist camera rides 6 cm behind the tool point, looking along the gripper's z axis.
    T_ee = pose_matrix(pos, rot)
    T_cam_in_ee = pose_matrix(np.array([0.0, 0.06, -0.06]), np.eye(3))
    cams["wrist"] = Camera("wrist", W, H, K, T_ee @ T_cam_in_ee, is_wrist=True, arm="main")

    frames: dict[str, np.ndarray] = {}
    boxes: dict[str, dict[str, np.ndarray]] = {}
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (0, 1)]) * [0.025, 0.025, 0.05]
    for name, cam in cams.items():
        base = np.linspace(90, 160, H, dtype=np.float64)[:, None, None] * np.ones((1, W, 3))
        base += rng.normal(0, 3, size=(H, W, 3))
        video = np.repeat(base[None], T, axis=0)
        boxes[name] = {}
        for obj, centre in objects.items():
            held = obj == target
            track = np.repeat(centre[None], T, axis=0)
            if held:  # the grasped block follows the tool point while the gripper is closed
                attached = grip > 0.5
                track[attached] = pos[attached] - [0.0, 0.0, 0.02]
                after = np.argmax(np.cumsum(attached) == attached.sum()) if attached.any() else 0
                if attached.any():
                    track[after + 1 :] = pos[after] - [0.0, 0.0, 0.02]
            pts = track[:, None, :] + corners[None]
            E = cam.T_world_cam[:, None] if cam.per_step_extrinsics else cam.T_world_cam
            uv, z = project_points(pts, cam.K, E)
            bx = np.concatenate([np.nanmin(uv, 1), np.nanmax(uv, 1)], axis=-1)
            vis = (z > 0).all(1) & (bx[:, 2] > 0) & (bx[:, 0] < W) & (bx[:, 3] > 0) & (bx[:, 1] < H)
            bx = np.clip(bx, 0, [W, H, W, H])
            bx[~vis] = np.nan
            boxes[name][obj] = bx.astype(np.float32)
            for t in np.flatnonzero(vis):
                _draw(video[t], bx[t], _OBJECT_COLORS[obj])
        if not cam.is_wrist:  # the gripper itself, a dark disk around the projected tool point
            uv, z = project_points(pos, cam.K, cam.T_world_cam)
            yy, xx = np.mgrid[0:H, 0:W] + 0.5
            for t in range(T):
                if z[t] > 0:
                    r = max(2.0, 0.02 * K[0, 0] / z[t])
                    video[t][(xx - uv[t, 0]) ** 2 + (yy - uv[t, 1]) ** 2 <= r * r] = (30, 30, 30)
        frames[name] = np.clip(video, 0, 255).astype(np.uint8)

    nxt = np.concatenate([euler[1:], euler[-1:]])
    d_euler = wrap_angle(np.concatenate([nxt[:-1] - euler[:-1], np.zeros((1, 3))]))
    dpos = np.concatenate([pos[1:] - pos[:-1], np.zeros((1, 3))])
    g_cmd = np.where(np.concatenate([grip[1:], grip[-1:]]) > 0.5, 1.0, -1.0)
    actions = np.concatenate([dpos, d_euler, g_cmd[:, None]], axis=-1).astype(np.float32)
    arm = Arm(
        "main",
        pos.astype(np.float32),
        rot.astype(np.float32),
        grip.astype(np.float32),
        tcp_offset=(0.0, 0.0, 0.0),
    )
    return Episode(
        episode_id=episode_id if episode_id is not None else str(seed),
        instruction=f"put the {target} next to the green bowl",
        fps=fps,
        timestamps=np.arange(T, dtype=np.float64) / fps,
        arms={"main": arm},
        actions=actions,
        action_spec=ee_action_spec(("main",), "euler_xyz"),
        cameras=cams,
        frames=frames,
        boxes=boxes,
        metadata={"source": "ervla.synthetic", "seed": int(seed), "robot_type": "synthetic_point_gripper"},
    )
