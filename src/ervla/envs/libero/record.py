"""Scripted LIBERO demonstrations -> calibrated `Episode`s -> LeRobot v3 folders that `ervla annotate` labels.

    eps = record_expert_demos("libero_object", episodes=2)       # successful rollouts only
    write_libero_demos(eps, "runs/libero-demos")                 # one LeRobot folder per camera calibration

Frames are recorded during the rollout (an open-loop replay of LIBERO actions is not bit exact). Step t holds
the observation before action t and action t; the final state is kept with a hold action so the last frame
shows the outcome. Cameras carry the scene's calibration in ervla's convention (OpenCV axes, camera-to-world,
K of the stored, pinhole-oriented frames): "agentview" is static per scene, "wrist" has a per-step pose. The
EE point is robosuite's grip site (between the fingertips), so `Arm.tcp_offset` is zero and projecting it
into agentview lands on the rendered gripper. The instruction is the one the env gave (the bddl's text on
LIBERO-PRO suites); actions are LIBERO's raw OSC_POSE commands with their scales in the action spec.

Episodes of one LeRobot dataset must share static calibration, and the agentview pose differs between LIBERO
scenes, so `write_libero_demos` groups episodes by calibration: one folder per scene layout.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ervla.data.episode import Arm, Camera, Episode, ee_action_spec
from ervla.envs.libero.env import LiberoEnvConfig
from ervla.envs.libero.suites import LiberoTask

log = logging.getLogger(__name__)
ROBOT_TYPE = "panda"
FPS = 20.0


def libero_action_spec():
    """LIBERO's OSC_POSE commands: world-axis deltas, 0.05 m / 0.5 rad per unit, gripper +1 closes."""
    return ee_action_spec(
        ("main",),
        "axis_angle",
        frame="world",
        position_scale=0.05,
        rotation_scale=0.5,
        gripper_close_positive=True,
    )


class LiberoRecorder:
    """Accumulates one episode; `observe(obs)` before each `act(action, label)`, then `finish`."""

    def __init__(self, env):
        if not env.config.render_images:
            raise ValueError("recording LIBERO demos needs render_images=True in the env config")
        self.env = env
        self.views = tuple(env.config.cameras)
        self.static = env.calibration()
        self.frames: dict[str, list] = {v: [] for v in self.views}
        self.wrist_T: list[np.ndarray] = []
        self.pos, self.rot, self.grip, self.joints, self.actions, self.labels = [], [], [], [], [], []

    def observe(self, obs: dict) -> None:
        for v in self.views:
            self.frames[v].append(obs["images"][v])
        if "wrist" in self.views:
            self.wrist_T.append(self.env.calibration()["wrist"][1])
        self.pos.append(obs["ee_pos"])
        self.rot.append(obs["ee_rot"])
        self.grip.append(float(obs["gripper"][0]))
        self.joints.append(obs["joint_pos"])

    def act(self, action: np.ndarray, label: str = "") -> None:
        self.actions.append(np.asarray(action, dtype=np.float32).reshape(7))
        self.labels.append(label)

    def finish(self, episode_id: str, info: dict, task: LiberoTask) -> Episode:
        T = len(self.pos)
        if len(self.actions) != T:
            raise ValueError(f"recorder has {T} observations but {len(self.actions)} actions; pair them")
        S = self.env.config.image_size
        cams = {}
        for v in self.views:
            K, T_wc = self.static[v]
            if v == "wrist":
                cams[v] = Camera(v, S, S, K, np.stack(self.wrist_T), is_wrist=True, arm="main")
            else:
                cams[v] = Camera(v, S, S, K, T_wc)
        arm = Arm(
            "main",
            np.asarray(self.pos, np.float32),
            np.asarray(self.rot, np.float32),
            np.asarray(self.grip, np.float32),
            joint_pos=np.asarray(self.joints, np.float32),
        )
        segments: list[list] = []
        for t, lab in enumerate(self.labels):
            if segments and segments[-1][2] == lab:
                segments[-1][1] = t + 1
            else:
                segments.append([t, t + 1, lab])
        meta = {
            "source": "ervla.eval.libero",
            "robot_type": ROBOT_TYPE,
            "task_id": task.task_id,
            "suite": task.suite,
            "task_name": task.name,
            "suite_language": task.language,
            "init_state": info.get("init_state"),
            "success": bool(info["success"]),
            "progress": float(info["progress"]),
            "subtasks": {k: bool(v) for k, v in info["subtasks"].items()},
            "segments": segments,
            "image_orientation": self.env.config.orientation,
            "tcp_offset_is": "robosuite grip site (between the fingertips); EE position = robot0_eef_pos",
        }
        return Episode(
            episode_id=episode_id,
            instruction=info["instruction"],
            fps=FPS,
            timestamps=np.arange(T, dtype=np.float64) / FPS,
            arms={"main": arm},
            actions=np.stack(self.actions),
            action_spec=libero_action_spec(),
            cameras=cams,
            frames={v: np.stack(self.frames[v]) for v in self.views},
            metadata=meta,
        )


def rollout(env, policy, episode: int, task: LiberoTask, label=None) -> tuple[Episode, dict]:
    """Run `policy` (reset/infer, one action per query used) from episode `episode`, recording every step."""
    obs, info = env.reset(seed=episode)
    policy.reset()
    rec = LiberoRecorder(env)
    last = None
    while True:
        rec.observe(obs)
        out = policy.infer(
            {"images": obs["images"], "instruction": info["instruction"], "state": obs["state"]}
        )
        last = np.asarray(out["actions"][0], np.float32)
        rec.act(last, label() if label else "policy")
        obs, _, terminated, truncated, info = env.step(last)
        if terminated or truncated:
            break
    hold = np.zeros(7, np.float32)
    hold[6] = last[6]
    rec.observe(obs)
    rec.act(hold, label() if label else "policy")
    return rec.finish(f"{task.suite}-{task.index}-{episode}", info, task), info


def record_expert_demos(
    tasks: str,
    episodes: int = 1,
    *,
    first_init: int = 0,
    config: LiberoEnvConfig | None = None,
    python: str | None = None,
    keep_failures: bool = False,
    env_factory=None,
) -> tuple[list[Episode], list[dict]]:
    """Scripted-expert rollouts of every task of `tasks` (a suite selector), filtered by success.

    -> (episodes kept, one summary row per rollout {task_id, episode, success, steps}). Envs run in a
    worker subprocess (see `ervla.envs.libero.worker`) unless env_factory(task, config) says otherwise.
    """
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.envs.libero.worker import LiberoWorkerEnv, resolve_tasks_anywhere

    cfg = config or LiberoEnvConfig()
    make = env_factory or (lambda t, c: LiberoWorkerEnv(t, c, python=python))
    kept, rows = [], []
    for task in resolve_tasks_anywhere(tasks, python):
        env = make(task, cfg)
        try:
            pol = LiberoExpertPolicy(env)
            for j in range(first_init, first_init + episodes):
                ep, info = rollout(env, pol, j, task, label=lambda p=pol: p.phase)
                ok, n = bool(info["success"]), int(info["step"])
                rows.append({"task_id": task.task_id, "episode": j, "success": ok, "steps": n})
                log.info("%s episode %d: success=%s steps=%d", task.task_id, j, info["success"], info["step"])
                if info["success"] or keep_failures:
                    kept.append(ep)
        finally:
            env.close()
    return kept, rows


def calibration_key(ep: Episode) -> str:
    """A short hash of an episode's static camera calibration (episodes sharing it share a dataset)."""
    h = hashlib.sha256()
    for n in sorted(ep.cameras):
        c = ep.cameras[n]
        h.update(n.encode())
        if c.K is not None:
            h.update(np.asarray(c.K, np.float64).tobytes())
        if c.T_world_cam is not None and not c.per_step_extrinsics:
            h.update(np.asarray(c.T_world_cam, np.float64).round(9).tobytes())
    return h.hexdigest()[:8]


def write_libero_demos(
    episodes: Iterable[Episode], root: str | Path, *, overwrite: bool = False, **kw
) -> list[Path]:
    """Write episodes as LeRobot v3 folders under `root`, one per calibration: `root/<suite>-<hash>`.

    kw goes to `ervla.data.lerobot_write.write_lerobot_dataset` (codec, crf, ...). -> the folders written.
    """
    from ervla.data.lerobot_write import write_lerobot_dataset

    groups: dict[str, list[Episode]] = {}
    for ep in episodes:
        suite = ep.metadata.get("suite", "libero")
        groups.setdefault(f"{suite}-{calibration_key(ep)}", []).append(ep)
    if not groups:
        raise ValueError("no episodes to write (did every rollout fail? see the rollout summary)")
    out = []
    for name, eps in sorted(groups.items()):
        kw.setdefault("progress", False)
        path = write_lerobot_dataset(
            eps,
            Path(root) / name,
            overwrite=overwrite,
            robot_type=ROBOT_TYPE,
            spec_name=f"libero_{name}",
            **kw,
        )
        out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    """`python -m ervla.envs.libero.record --tasks libero_object/0-1 --episodes 2 --out runs/libero-demos`.

    Scripted-expert rollouts (rendered agentview + wrist), kept when they succeed, written as calibrated
    LeRobot folders (one per scene calibration) plus `rollouts.json` (every rollout's outcome). Then
    `ervla annotate <folder>` labels them (gripper labels from the calibrated agentview). Exit code 1 when
    no rollout succeeded (nothing written).
    """
    import argparse
    import json

    from ervla.io_utils import atomic_write_text

    ap = argparse.ArgumentParser(description=main.__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", required=True, help="suite selector, e.g. libero_object/0-1 or libero_spatial")
    ap.add_argument("--episodes", type=int, default=1, help="rollouts per task (init states first-init..)")
    ap.add_argument("--first-init", type=int, default=0, help="init state of the first rollout")
    ap.add_argument("--image-size", type=int, default=128, help="square camera size (128 or 256)")
    ap.add_argument("--no-reflections", action="store_true", help="faster renders; not for reported data")
    ap.add_argument("--keep-failures", action="store_true", help="also write the failed rollouts")
    ap.add_argument("--out", required=True, type=Path, help="root folder of the LeRobot datasets")
    ap.add_argument("--overwrite", action="store_true", help="replace existing dataset folders")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = LiberoEnvConfig(image_size=args.image_size, reflections=not args.no_reflections)
    kept, rows = record_expert_demos(
        args.tasks, args.episodes, first_init=args.first_init, config=cfg, keep_failures=args.keep_failures
    )
    args.out.mkdir(parents=True, exist_ok=True)
    ok = sum(r["success"] for r in rows)
    folders = write_libero_demos(kept, args.out, overwrite=args.overwrite) if kept else []
    summary = {"rollouts": rows, "succeeded": ok, "written": len(kept), "folders": [str(f) for f in folders]}
    atomic_write_text(args.out / "rollouts.json", json.dumps(summary, indent=1))
    print(f"{ok}/{len(rows)} rollouts succeeded; {len(kept)} episodes, {len(folders)} folders in {args.out}")
    for f in folders:
        print(f"  {f}")
    return 0 if kept else 1


if __name__ == "__main__":
    raise SystemExit(main())
