"""benchmarks/libero_post.py's stages on recorded-looking demos (no simulator): LIBERO demos -> annotate
(gripper labels on every frame) -> shards in the env's 7-D state layout -> learn-cpu for a few steps -> a
policy that takes LIBERO's observation (agentview + wrist, 7-D state) and returns 7-D OSC chunks."""

from __future__ import annotations

import importlib.util
from argparse import Namespace
from pathlib import Path

import numpy as np

from ervla.envs.libero.env import LiberoEnvConfig

ROOT = Path(__file__).resolve().parents[2]
VIEWS = ("agentview", "wrist")


def _bench():
    spec = importlib.util.spec_from_file_location("libero_post", ROOT / "benchmarks" / "libero_post.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _Env:
    """What LiberoRecorder reads from an env: its config and a calibration (a camera 1 m ahead)."""

    def __init__(self):
        from ervla.geometry import intrinsics_from_fovy, look_at

        self.config = LiberoEnvConfig(image_size=64)
        self.K = intrinsics_from_fovy(45.0, 64, 64)
        self.T = look_at(np.array([1.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.1]))

    def calibration(self):
        wrist = np.eye(4)
        wrist[:3, 3] = [0.0, 0.0, 0.3]
        return {"agentview": (self.K, self.T), "wrist": (self.K, wrist)}


def _demos(n: int = 2, T: int = 16):
    from ervla.envs.libero.record import LiberoRecorder
    from ervla.envs.libero.suites import LiberoTask

    task = LiberoTask("libero_object", 0, "pick", "pick up the soup", "x.bddl", "x.npz")
    rng = np.random.default_rng(0)
    eps = []
    for e in range(n):
        rec = LiberoRecorder(_Env())
        for t in range(T):
            rot = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], np.float32)  # pointing down
            rec.observe({
                "images": {v: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for v in VIEWS},
                "ee_pos": np.array([0.01 * e, 0.01 * t, 0.2 - 0.005 * t], np.float32), "ee_rot": rot,
                "gripper": np.array([0.0 if t < T // 2 else 0.9], np.float32),
                "joint_pos": np.zeros(7, np.float32),
            })  # fmt: skip
            rec.act(np.array([0, 0.2, -0.1, 0, 0, 0, -1.0 if t < T // 2 else 1.0]), "go")
        info = {
            "success": True,
            "progress": 1.0,
            "subtasks": {},
            "init_state": e,
            "instruction": task.language,
        }
        eps.append(rec.finish(f"d{e}", info, task))
    return eps


def test_stages_give_a_policy_for_libero_observations(tmp_path):
    from ervla.envs.libero.record import write_libero_demos
    from ervla.policy import ErvlaPolicy

    lp = _bench()
    (folder,) = write_libero_demos(_demos(), tmp_path / "demos", encoder_threads=1)
    ann = lp.annotate(folder)
    assert ann["frames"] == ann["gripper_labelled"] == 2 * 16  # every frame labelled from the calibration
    shards = lp.convert(folder, tmp_path / "corpus" / folder.name)
    from ervla.data.corpus import Corpus

    c = Corpus(shards)
    assert c.meta["state_dim"] == 7 and c.meta["action_dim"] == 7  # pos, axis-angle, closure: LiberoEnv's
    assert sorted(c.views) == ["agentview", "wrist"]
    args = Namespace(
        preset="learn-cpu",
        steps=2,
        out=tmp_path,
        set=["batch_size=2", "model.processor.max_image_pixels=4096"],
    )
    ckpt, wall, loss = lp.train(args, [shards], tmp_path / "train")
    assert loss["steps"] == 2 and np.isfinite(loss["last"]) and wall > 0
    policy = ErvlaPolicy.load(ckpt)
    spec = policy.observation
    assert spec.views == ("agentview", "wrist") and spec.state_dim == 7 and spec.embodiment == lp.EMBODIMENT
    rng = np.random.default_rng(1)
    obs = {"images": {v: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for v in ("agentview", "wrist")},
           "instruction": "pick up the soup", "state": np.zeros(7, np.float32)}  # fmt: skip
    out = policy.infer(obs)["actions"]
    assert out.shape == (8, 7) and np.isfinite(out).all()  # learn-cpu's chunk of 8 OSC_POSE commands
    assert set(np.unique(out[:, 6])) <= {-1.0, 1.0}  # the gripper command snaps to LIBERO's two levels
