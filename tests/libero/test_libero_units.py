"""LIBERO adapter pieces that need no simulator: suites, geometry helpers, the worker's lifetime rules."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from ervla.envs.libero.env import LiberoEnvConfig, quat2axisangle
from ervla.envs.libero.expert import footprint
from ervla.envs.libero.panda import OPEN_WIDTH
from ervla.envs.libero.suites import STEP_CAPS, base_suite, is_libero_selector, variant


def test_suites_map_to_base_caps_and_variants():
    assert base_suite("libero_10_lan") == "libero_10" and variant("libero_10_lan") == "lan"
    assert base_suite("libero_object") == "libero_object" and variant("libero_object") == "none"
    assert variant("libero_spatial_swap") == "swap"
    assert [STEP_CAPS[s] for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] == [
        220, 280, 300, 520,
    ]  # fmt: skip
    with pytest.raises(ValueError, match="not a LIBERO suite"):
        base_suite("libero_mine")
    assert is_libero_selector("libero_object/0,libero_10_lan")
    assert not is_libero_selector("drawer/basic") and not is_libero_selector("libero_object,clearing")


def test_quat2axisangle_matches_scipy_rotvec():
    from scipy.spatial.transform import Rotation

    rv = np.array([0.3, -1.2, 2.0])
    q = Rotation.from_rotvec(rv).as_quat()  # (x, y, z, w): robosuite's order
    np.testing.assert_allclose(quat2axisangle(q), rv, atol=1e-9)
    np.testing.assert_allclose(quat2axisangle(np.array([0, 0, 0, 1.0])), 0.0)


def test_footprint_finds_narrow_axis_of_a_yawed_box():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    box = {"center": np.zeros(3), "rot": R, "half": np.array([0.05, 0.02, 0.04])}
    u, narrow, wide = footprint(box, steps=180)
    assert narrow == pytest.approx(0.04, abs=1e-3) and wide == pytest.approx(0.10, abs=2e-3)
    # the narrow direction is the box's own y axis, up to sign
    assert abs(abs(u @ R[:2, 1]) - 1.0) < 1e-3
    assert narrow < OPEN_WIDTH


def test_env_config_refuses_bad_values_naming_the_field():
    with pytest.raises(ValueError, match="cameras"):
        LiberoEnvConfig(cameras=("front",))
    with pytest.raises(ValueError, match="orientation"):
        LiberoEnvConfig(orientation="rot180")
    c = LiberoEnvConfig(image_size=256, reflections=False)
    assert LiberoEnvConfig.from_dict(c.to_dict()) == c


def test_worker_answers_errors_and_exits_on_eof():
    from ervla.envs.libero.worker import _read, _write

    p = subprocess.Popen([sys.executable, "-m", "ervla.envs.libero.worker"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)  # fmt: skip
    _write(p.stdin, {"op": "reset", "seed": 0})
    reply = _read(p.stdout)
    assert reply["error"]["type"] == "RuntimeError" and "before 'make'" in reply["error"]["message"]
    p.stdin.close()
    assert p.wait(timeout=30) == 0


def test_worker_dies_with_its_parent():
    """A worker whose parent is SIGKILLed goes too (PR_SET_PDEATHSIG), though its stdin stays open."""
    script = textwrap.dedent(
        """
        import subprocess, sys, time
        from ervla.envs.libero.worker import preexec_die_with_parent
        p = subprocess.Popen([sys.executable, "-m", "ervla.envs.libero.worker"], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, preexec_fn=preexec_die_with_parent)
        print(p.pid, flush=True)
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    os.kill(child, 0)  # alive
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(100):
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            break
        if _zombie(child):
            break
        time.sleep(0.05)
    else:
        os.kill(child, signal.SIGKILL)
        pytest.fail("the LIBERO worker outlived its parent")


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True


class _FakeEnv:
    """What LiberoRecorder reads from an env: config and calibration (a camera 1 m ahead, looking back)."""

    def __init__(self):
        from ervla.geometry import intrinsics_from_fovy, look_at

        self.config = LiberoEnvConfig(image_size=64)
        self.K, self.Kw = intrinsics_from_fovy(45.0, 64, 64), intrinsics_from_fovy(75.0, 64, 64)
        self.T = look_at(np.array([1.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.1]))
        self.t = 0

    def calibration(self):
        self.t += 1
        wrist = np.eye(4)
        wrist[:3, 3] = [0.0, 0.0, 0.3 + 0.001 * self.t]
        return {"agentview": (self.K, self.T), "wrist": (self.Kw, wrist)}


def test_recorder_and_writer_keep_calibration_and_give_gripper_labels(tmp_path):
    from ervla.annotate.project import project_episode
    from ervla.data.lerobot import LeRobotSource
    from ervla.envs.libero.record import LiberoRecorder, calibration_key, write_libero_demos
    from ervla.envs.libero.suites import LiberoTask

    task = LiberoTask("libero_object_lan", 0, "pick", "pick up the soup", "x.bddl", "x.npz")
    rec = LiberoRecorder(_FakeEnv())
    rng = np.random.default_rng(0)
    for t in range(12):
        rec.observe({
            "images": {v: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for v in ("agentview", "wrist")},
            "ee_pos": np.array([0.0, 0.01 * t, 0.2], np.float32), "ee_rot": np.eye(3, dtype=np.float32),
            "gripper": np.array([0.1], np.float32), "joint_pos": np.zeros(7, np.float32),
        })  # fmt: skip
        rec.act(np.array([0, 0.2, 0, 0, 0, 0, -1.0]), "approach" if t < 6 else "descend")
    info = {"success": True, "progress": 1.0, "subtasks": {"in soup basket": True}, "init_state": 0}
    ep = rec.finish("d0", info | {"instruction": "grab the soup"}, task)
    assert ep.metadata["segments"] == [[0, 6, "approach"], [6, 12, "descend"]]
    (folder,) = write_libero_demos([ep], tmp_path / "demos", encoder_threads=1)
    assert folder.name == f"libero_object_lan-{calibration_key(ep)}"
    back = next(iter(LeRobotSource(folder)))
    assert back.instruction == "grab the soup" and back.length == 12
    np.testing.assert_allclose(
        back.cameras["agentview"].T_world_cam, ep.cameras["agentview"].T_world_cam, atol=1e-6
    )
    assert back.cameras["wrist"].per_step_extrinsics and back.action_spec.position_scale == 0.05
    proj = project_episode(back, None, max_jump=200.0)
    assert list(proj) == ["agentview"]
    p = proj["agentview"]["main"]
    assert p.valid.all()
    assert abs(p.uv[0, 0] - 32) < 1.0  # the EE at y=0 sits on the image's vertical centre line
    assert np.all(np.diff(p.uv[:, 0]) != 0)  # and moves sideways as y grows
    from ervla.annotate import annotate_dataset, load_annotations

    summary = annotate_dataset(folder, workers=1, progress=False, require_calibration=True)
    assert summary.ok
    frames = load_annotations(folder / "annotations" / "ecot")
    labelled = [f for f in frames.values() if "agentview" in f["Acting"].get("gripper_pose", {})]
    assert len(frames) == len(labelled) == 12  # every frame gets its gripper label from the scene's K, T
    u, _ = labelled[0]["Acting"]["gripper_pose"]["agentview"]
    assert abs(u - 500) < 20  # [0, 1000] of the view: the EE on the centre line


def _box(center, half, yaw=0.0) -> dict:
    """A `scene.body_box`-shaped dict (body origin at the box centre) and its 8 world corners."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", yaw).as_matrix()
    c, h = np.asarray(center, float), np.asarray(half, float)
    signs = np.array([[a, b, z] for a in (-1, 1) for b in (-1, 1) for z in (-1, 1)], float)
    pts = c + (signs * h) @ R.T
    return {"pos": c, "rot": R, "center": c, "half": h, "lo": pts.min(0), "hi": pts.max(0)}, pts


def test_rect_gaps_measure_separation_and_overlap():
    from ervla.envs.libero.expert import rect_gaps

    _, pts = _box([0.3, 0.0, 0.05], [0.05, 0.05, 0.05])
    far = rect_gaps(pts[None], np.zeros(2), np.array([1.0, 0.0]), 0.1, 0.02)
    assert far[0] == pytest.approx(0.3 - 0.05 - 0.1, abs=1e-9)
    near = rect_gaps(pts[None], np.zeros(2), np.array([1.0, 0.0]), 0.3, 0.02)
    assert near[0] < 0  # the rectangle reaches into the box
    side = rect_gaps(pts[None], np.zeros(2), np.array([0.0, 1.0]), 0.1, 0.02)  # turned: 0.02 across x
    assert side[0] == pytest.approx(0.3 - 0.05 - 0.02, abs=1e-9)


def test_grasp_plan_moves_the_hand_away_from_a_tall_neighbour():
    """The cream-cheese case of libero_object/1: the hand's long axis ran into the can beside it."""
    from ervla.envs.libero.expert import plan_grasp

    cheese, cheese_pts = _box([0.046, -0.103, 0.009], [0.041, 0.021, 0.009])
    can, can_pts = _box([0.1, -0.203, 0.038], [0.031, 0.031, 0.038])
    priv = {"objects": {"cheese": cheese, "can": can}, "ee_pos": np.array([-0.14, 0.0, 0.27])}
    alone = plan_grasp(priv | {"obstacles": {"corners": cheese_pts[None], "owner": ["cheese"]}}, "cheese")
    xy, axis, _ = alone.world(cheese)
    assert abs(abs(axis[1]) - 1) < 1e-6  # closes across the narrow (y) side
    assert xy == pytest.approx([0.046, -0.103], abs=1e-6)  # in the middle when nothing is near
    obs = {"corners": np.stack([cheese_pts, can_pts]), "owner": ["cheese", "can"]}
    g = plan_grasp(priv | {"obstacles": obs}, "cheese")
    xy, axis, _ = g.world(cheese)
    assert abs(abs(axis[1]) - 1) < 1e-6 and xy[0] < 0.046 - 0.01  # slid along the long axis, off the can
    assert g.clearance > 0 and not g.rim


def test_rim_grasp_takes_the_clear_side_of_a_bowl():
    from ervla.envs.libero.expert import plan_grasp

    bowl, _ = _box([0.0, 0.0, 0.925], [0.055, 0.055, 0.025])
    pieces = [  # the wall as 16 small boxes on a ring, like LIBERO's bowls
        _box([0.048 * np.cos(a), 0.048 * np.sin(a), 0.93], [0.007, 0.012, 0.02], a)[1]
        for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ]
    wall, wall_pts = _box([-0.17, 0.0, 1.0], [0.03, 0.15, 0.1])  # tall, on the gripper's (-x) side
    ee = np.array([-0.2, 0.0, 1.17])
    g = plan_grasp({
        "objects": {"bowl": bowl, "wall": wall}, "ee_pos": ee,
        "obstacles": {"corners": np.stack(pieces), "owner": ["bowl"] * 16},
    }, "bowl")  # fmt: skip
    xy, axis, z = g.world(bowl)
    assert g.rim and xy[0] < -0.04 and abs(axis[0]) > 0.9  # no neighbour: the rim facing the gripper
    assert 0.9 < z < 0.95
    g = plan_grasp({
        "objects": {"bowl": bowl, "wall": wall}, "ee_pos": ee,
        "obstacles": {"corners": np.stack([*pieces, wall_pts]), "owner": ["bowl"] * 16 + ["wall"]},
    }, "bowl")  # fmt: skip
    xy, axis, _ = g.world(bowl)
    assert g.clearance > 0.012 and xy[0] > -0.03  # the hand would hit the wall there: another side


def test_libero_plus_client_names_families_and_builds_the_servers_observation():
    """The LIBERO-Plus driver (runs in its own venv) without the simulator: task-name families, base tasks."""
    from ervla.eval.libero import plus_client as pc

    base = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
    cases = {
        f"{base}_view_0_0_100_2_4_initstate_0": "camera",
        f"{base}_view_0_0_100_0_0_initstate_11": "robot",
        f"{base}_view_0_0_100_0_0_initstate_0_noise_2": "noise",
        f"{base}_language_2_view_0_0_100_0_0_initstate_0": "language",
        f"{base}_light_1": "light",
        f"{base}_table_1": "background",
        f"{base}_tb_3": "background",
        f"{base}_add_10": "layout",
        f"{base}_level1_sample2": "layout",
        base: "none",
    }
    for name, fam in cases.items():
        assert pc.family(name) == fam, name
        if fam not in ("layout", "none"):
            assert pc.base_name(name) == base, name
    picked = pc.pick_tasks(list(cases), ("camera", "background"), per_family=2)
    assert picked == {"camera": [f"{base}_view_0_0_100_2_4_initstate_0"],
                      "background": [f"{base}_table_1", f"{base}_tb_3"]}  # fmt: skip
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("z", 90, degrees=True).as_quat()  # x, y, z, w
    img = np.arange(8 * 8 * 3, dtype=np.uint8).reshape(8, 8, 3)
    o = {"robot0_gripper_qpos": np.array([0.04, -0.04]), "robot0_eef_quat": q, "robot0_eef_pos": np.ones(3),
         "agentview_image": img, "robot0_eye_in_hand_image": img}  # fmt: skip
    obs = pc.observation(o, "go", {"agentview": "front", "wrist": "wrist"}, "rot6d")
    assert set(obs["images"]) == {"front", "wrist"} and obs["state"].shape == (10,)
    np.testing.assert_array_equal(obs["images"]["front"], img[::-1])  # pinhole orientation, as LiberoEnv
    R = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(obs["state"][3:9], np.r_[R[:, 0], R[:, 1]], atol=1e-6)
    assert obs["state"][9] == pytest.approx(0.0)  # fingers 8 cm apart: open
    obs = pc.observation(o, "go", {"agentview": "agentview"}, "ervla")
    assert list(obs["images"]) == ["agentview"] and obs["state"].shape == (7,)
    np.testing.assert_allclose(obs["state"][3:6], Rotation.from_quat(q).as_rotvec(), atol=1e-6)


def test_one_canonical_axis_angle_for_every_7d_state_path_including_w_below_zero():
    """The 7-D ervla state's axis-angle is canonical (angle <= pi) on every path: the shared function equals
    scipy's as_rotvec and ervla.geometry on quaternions with w < 0 (where robosuite's quat2axisangle, the
    LIBERO-dataset form, names the same rotation with the flipped vector), and the LIBERO-Plus client's
    observation uses it (it used robosuite's form, so half of a top-down Panda's frames flipped sign)."""
    from scipy.spatial.transform import Rotation

    from ervla.eval.libero import plus_client as pc
    from ervla.geometry import matrix_to_rotation
    from ervla_client.rotations import quat_xyzw_to_matrix, quat_xyzw_to_rotvec, robosuite_quat2axisangle

    rng = np.random.default_rng(0)
    qs = rng.normal(size=(200, 4))
    qs[:100, 3] = -np.abs(qs[:100, 3])  # half with w < 0
    qs[0] = [1.0, 0.0, 0.0, -1e-3]  # a near half turn, as a top-down gripper has
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)  # unit quaternions, as robots report them
    for q in qs:
        rv = Rotation.from_quat(q).as_rotvec()
        np.testing.assert_allclose(quat_xyzw_to_rotvec(q), rv, atol=1e-9)
        np.testing.assert_allclose(quat_xyzw_to_rotvec(-q), rv, atol=1e-9)  # q and -q: one rotation
        np.testing.assert_allclose(matrix_to_rotation(quat_xyzw_to_matrix(q), "axis_angle"), rv, atol=1e-7)
        # robosuite's form: the same rotation, but not the canonical vector when w < 0
        np.testing.assert_allclose(Rotation.from_rotvec(robosuite_quat2axisangle(q)).as_matrix(),
                                   Rotation.from_quat(q).as_matrix(), atol=1e-9)  # fmt: skip
    assert not np.allclose(robosuite_quat2axisangle(qs[0]), quat_xyzw_to_rotvec(qs[0]), atol=1e-3)
    np.testing.assert_allclose(quat_xyzw_to_rotvec(np.array([0, 0, 0, 1.0])), 0.0)
    img = np.zeros((4, 4, 3), np.uint8)
    o = {"robot0_gripper_qpos": np.array([0.04, -0.04]), "robot0_eef_quat": qs[0],
         "robot0_eef_pos": np.ones(3), "agentview_image": img, "robot0_eye_in_hand_image": img}  # fmt: skip
    state = pc.observation(o, "go", {"agentview": "front"}, "ervla")["state"]
    np.testing.assert_allclose(state[3:6], Rotation.from_quat(qs[0]).as_rotvec(), atol=1e-6)


def test_the_libero_protocol_record_says_standard_or_lists_the_deviations():
    """LiberoEvalConfig's defaults are the standard protocol (50 episodes per task, 256 px, 5 actions per
    query, the suite's caps); anything else is listed by name in the record every report carries."""
    from ervla.eval.libero.protocol import STANDARD, LiberoEvalConfig, protocol_line

    std = LiberoEvalConfig(tasks="libero_object")
    assert std.deviations() == [] and std.protocol()["standard"] is True
    assert protocol_line(std.protocol()).startswith("protocol: standard")
    assert (std.episodes, std.image_size, std.execute_steps) == tuple(STANDARD.values())
    cpu = LiberoEvalConfig(
        tasks="libero_object", episodes=10, image_size=128, execute_steps=None, first_init=3
    )
    dev = cpu.to_dict()["protocol"]["deviations"]
    assert len(dev) == 4 and any("10 episodes" in d for d in dev) and any("128 px" in d for d in dev)
    assert any("the whole chunk" in d for d in dev) and any("init states from 3" in d for d in dev)
    assert "NOT the standard" in protocol_line(cpu.protocol())
