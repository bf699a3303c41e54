"""LIBERO through the adapter (needs the `libero` extra in this interpreter: `make libero`).

Cross-checks against the simulator's own truth: the gripper's rendered pixels (segmentation) against the
projected EE point, and the bddl goal (`check_success`) reached by the scripted expert within the suite cap.
"""

from __future__ import annotations

import numpy as np
import pytest

from ervla.envs.libero.suites import libero_available

pytestmark = [
    pytest.mark.libero,
    pytest.mark.skipif(not libero_available(), reason="needs the libero extra (scripts/setup_libero.sh)"),
]


def _nearest(mask: np.ndarray, uv: np.ndarray) -> float:
    ys, xs = np.nonzero(mask)
    return float(np.min(np.hypot(xs + 0.5 - uv[0], ys + 0.5 - uv[1])))


def test_one_task_steps_with_images_state_calibration_and_success():
    import mujoco

    from ervla.envs.libero.env import LiberoEnv, LiberoEnvConfig
    from ervla.envs.libero.suites import resolve_tasks
    from ervla.geometry import project_points

    task = resolve_tasks("libero_object/0")[0]
    env = LiberoEnv(task, LiberoEnvConfig(image_size=128, segmentation=True))
    try:
        obs, info = env.reset(seed=53)  # episode 53 -> init state 3
        assert info["init_state"] == 3 and info["success"] is False and info["progress"] == 0.0
        assert info["instruction"] == task.language and list(info["subtasks"]) == [
            "in alphabet_soup_1 basket_1_contain_region"
        ]
        for _ in range(12):  # move the gripper off the image's vertical centre line, so a mirror would show
            obs, _, terminated, truncated, info = env.step(np.array([0, 0.8, 0, 0, 0, 0, -1.0]))
        assert not (terminated or truncated) and info["step"] == 12
        assert {k: v.shape for k, v in obs["images"].items()} == {
            "agentview": (128, 128, 3),
            "wrist": (128, 128, 3),
        }
        assert obs["images"]["agentview"].dtype == np.uint8 and obs["images"]["agentview"].std() > 10
        assert obs["state"].shape == (7,) and obs["libero_state"].shape == (8,)
        np.testing.assert_allclose(obs["libero_state"][:3], obs["ee_pos"])
        assert 0.0 <= obs["state"][6] <= 0.2  # the open gripper's closure
        m = env.sim.model._model
        body = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) or "" for b in m.geom_bodyid]
        grip = [g for g, b in enumerate(body) if b.startswith("gripper0")]
        K, T = env.calibration()["agentview"]
        uv, z = project_points(obs["ee_pos"].astype(np.float64), K, T)
        assert z > 0 and abs(uv[0] - 64) > 10, uv
        seg = np.isin(obs["segmentation"]["agentview"], grip)
        assert _nearest(seg, uv) < 4.0  # the projected grip site lands on the rendered gripper
        assert _nearest(seg[:, ::-1], uv) > 8.0  # a left-right mirrored image (openpi's rotation) would not
        Kw, Tw = env.calibration()["wrist"]
        assert not np.allclose(Tw, env.calibration()["agentview"][1]) and Kw[0, 0] < K[0, 0]  # 75 vs 45 deg
    finally:
        env.close()


def test_scripted_expert_solves_a_task_within_its_cap_in_a_worker():
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.eval.libero.protocol import LiberoEvalConfig, evaluate_libero

    cfg = LiberoEvalConfig(tasks="libero_object/0", episodes=1, render=False, progress=False)
    result = evaluate_libero(LiberoExpertPolicy, cfg)
    (rec,) = result.records
    assert rec.success and rec.stop == "success" and rec.progress == 1.0
    assert rec.steps <= 280 and rec.budget == 280
    assert rec.tier == "libero_object" and rec.perturbations == "none"


def test_recorded_rollout_writes_a_calibrated_lerobot_folder_with_gripper_labels(tmp_path):
    from ervla.annotate.project import project_episode
    from ervla.data.lerobot import LeRobotSource
    from ervla.envs.libero.env import LiberoEnv, LiberoEnvConfig
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.envs.libero.record import LiberoRecorder, write_libero_demos
    from ervla.envs.libero.suites import resolve_tasks

    task = resolve_tasks("libero_object_lan/0")[0]
    env = LiberoEnv(task, LiberoEnvConfig(image_size=128))
    try:
        obs, info = env.reset(seed=0)
        pol, rec = LiberoExpertPolicy(env), LiberoRecorder(env)
        pol.reset()
        for _ in range(16):  # the approach phase: the gripper sweeps across the view
            rec.observe(obs)
            a = pol.infer(obs)["actions"][0]
            rec.act(a, pol.phase)
            obs, _, _, _, info = env.step(a)
        rec.observe(obs)
        rec.act(a, pol.phase)
        ep = rec.finish("demo-0", info, task)
    finally:
        env.close()
    assert (
        ep.instruction == info["instruction"] != task.language
    )  # LIBERO-PRO's perturbed text, from the bddl
    (folder,) = write_libero_demos([ep], tmp_path / "demos", encoder_threads=1)
    back = next(iter(LeRobotSource(folder)))
    assert back.instruction == ep.instruction and back.length == ep.length == 17
    np.testing.assert_allclose(back.cameras["agentview"].K, ep.cameras["agentview"].K)
    np.testing.assert_allclose(
        back.cameras["agentview"].T_world_cam, ep.cameras["agentview"].T_world_cam, atol=1e-6
    )
    assert back.cameras["wrist"].is_wrist and back.cameras["wrist"].per_step_extrinsics
    proj = project_episode(back, None, max_jump=200.0)
    assert list(proj) == ["agentview"]  # gripper labels come from the static, calibrated view
    p = proj["agentview"]["main"]
    assert p.valid.mean() > 0.9 and np.isfinite(p.uv[p.valid]).all()
    np.testing.assert_allclose(back.actions, ep.actions, atol=1e-6)
