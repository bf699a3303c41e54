"""Cross-check the exported camera calibration against the renderer's own pixels.

The gripper reference point (palm centre, `Arm.tcp_offset`) projected through K and T_world_cam must land
on the gripper's rendered segmentation in every static view, at every step of a demonstration (or be
hidden behind something nearer, which the rendered depth proves). Wrist extrinsics, per step, must keep
points fixed on the gripper at fixed pixels, and show the held object at the tool point.
"""

from __future__ import annotations

import numpy as np

import ervla.envs.tabletop as sim
from ervla.geometry import project_points

IMAGE_SIZE = (96, 128)  # non-square: MuJoCo's fovy is vertical, which K must honour


def _reference(arm) -> np.ndarray:
    """World positions (T, 3) of the arm's gripper reference point."""
    pos, rot = arm.ee_pos.astype(np.float64), arm.ee_rot.astype(np.float64)
    return pos + np.einsum("tij,j->ti", rot, np.asarray(arm.tcp_offset))


def _pixels(uv: np.ndarray) -> np.ndarray:
    return np.floor(uv).astype(int)  # pixel (u, v) covers [u, u + 1) x [v, v + 1)


def test_projected_gripper_point_is_on_the_rendered_gripper(drawer_episode):
    ep, info = drawer_episode
    assert info["success"]
    gid = next(k for k, v in ep.mask_labels.items() if v == "gripper")
    ref = _reference(ep.arms["main"])
    for name in ("front", "side"):
        cam = ep.cameras[name]
        assert not cam.per_step_extrinsics and not cam.is_wrist
        uv, z = project_points(ref, cam.K, cam.T_world_cam)
        assert (z > 0).all()
        u, v = _pixels(uv).T
        assert ((u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)).all(), name
        hit = ep.masks[name][np.arange(ep.length), v, u] == gid
        assert hit.mean() >= 0.97, (name, np.flatnonzero(~hit))


def test_every_miss_is_an_occlusion_proven_by_depth():
    task = "drawer/long_horizon/red_blue_cars_lower"  # both drawers, three objects: every kind of motion
    env = sim.make(task, image_size=IMAGE_SIZE, cameras=("front", "side"), terminate_on_success=False)
    env.reset(seed=3)
    w = env.world
    ex = sim.ScriptedExpert(w, env.setup.task, env.setup.seed)
    gid = w.entity_names.index("gripper") + 1
    calib = env.calibration()
    hits = total = 0
    for t in range(400):
        if t % 3 == 0:  # every third step keeps the test fast; the rollout covers every phase
            pos, rot = w.ee_pose()
            point = pos + rot @ np.array([0.0, 0.0, -env.config.scene.palm_offset])
            for name, (K, T) in calib.items():
                uv, z = project_points(point, K, T)
                u, v = _pixels(uv)
                assert 0 <= u < IMAGE_SIZE[1] and 0 <= v < IMAGE_SIZE[0], (t, name)
                total += 1
                if env.rig.segmentation(name)[v, u] == gid:
                    hits += 1
                else:  # something nearer than the gripper point covers that pixel
                    depth = env.rig.depth(name)[v, u]
                    assert depth < z - 0.005, (t, name, depth, z)
        a = ex.act()
        if ex.done:
            break
        env.step(a)
    env.close()
    assert total > 150 and hits / total >= 0.9


def test_wrist_extrinsics_move_with_the_gripper(drawer_episode):
    ep, _ = drawer_episode
    cam = ep.cameras["wrist"]
    assert cam.is_wrist and cam.per_step_extrinsics and cam.T_world_cam.shape == (ep.length, 4, 4)
    arm = ep.arms["main"]
    tcp = arm.ee_pos.astype(np.float64)
    uv, z = project_points(tcp, cam.K, cam.T_world_cam)  # (T, 4, 4) broadcast per step
    assert (z > 0).all()
    assert np.abs(uv - uv[0]).max() < 0.05  # a point fixed on the gripper stays at a fixed pixel
    # While an object is held, the tool point is inside it: the wrist view shows that object there.
    labels = ep.mask_labels
    u, v = _pixels(uv).T
    segs = ep.metadata["segments"]
    held = [t for s0, s1, lab in segs if lab.startswith("put the") for t in range(s0, s1)]
    held = [t for t in held if arm.gripper[t] > 0.3]
    assert len(held) > 10
    seen = [labels.get(int(ep.masks["wrist"][t, v[t], u[t]])) for t in held]
    assert np.mean([s == "blue toy car" for s in seen]) > 0.9, set(seen)


def test_objects_project_inside_their_boxes(drawer_episode):
    ep, _ = drawer_episode
    for obj, centre in ep.metadata["object_centres_t0"].items():  # true centres at step 0
        for name in ("front", "side"):
            cam = ep.cameras[name]
            (u, v), _ = project_points(np.asarray(centre), cam.K, cam.T_world_cam)
            x1, y1, x2, y2 = ep.boxes[name][obj][0]
            assert x1 <= u <= x2 and y1 <= v <= y2, (obj, name, (u, v), (x1, y1, x2, y2))
            assert x2 - x1 < 0.5 * cam.width  # a box around the object, not the whole view


def test_intrinsics_follow_the_vertical_field_of_view(drawer_episode):
    ep, _ = drawer_episode
    H, W = IMAGE_SIZE
    for cam in ep.cameras.values():
        assert (cam.height, cam.width) == (H, W)
        assert cam.K[0, 0] == cam.K[1, 1]  # square pixels
        np.testing.assert_allclose(cam.K[:2, 2], [W / 2, H / 2])
