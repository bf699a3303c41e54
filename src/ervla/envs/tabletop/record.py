"""Turn a rollout of the tabletop env into a calibrated `Episode` with ground-truth boxes.

Step t of the Episode holds the observation before action t and action t. After the last action the
final state is recorded too, paired with a "hold" action (zero motion, same gripper command), so the last
frame shows the outcome. States are the simulator's true EE pose and jaw closure (never the noisy
observation); frames are what the policy saw. Cameras carry intrinsics and OpenCV camera-to-world
extrinsics (static for "front"/"side", per step for "wrist"); boxes come from the rendered segmentation.
The gripper reference point (`Arm.tcp_offset`) is the palm centre, a point that is always on the gripper's
body, so projecting it through a static camera lands on the rendered gripper (the calibration check).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ervla.data.episode import Arm, Camera, Episode, ee_action_spec
from ervla.envs.tabletop.expert import ExpertConfig, ScriptedExpert
from ervla.envs.tabletop.perturb import stream
from ervla.envs.tabletop.render import boxes_from_mask

log = logging.getLogger(__name__)
ROBOT_TYPE = "ervla_tabletop_gripper"
DART_RHO = (
    0.8  # step-to-step correlation of the executed-action noise (drifts of a few steps, like a policy's)
)


@dataclass(frozen=True)
class RecordConfig:
    """What the recorder stores besides frames, states and actions."""

    boxes: bool = True  # ground-truth xyxy boxes per camera and entity (renders segmentation every step)
    masks: bool = False  # the full (T, H, W) segmentation masks too (large: ~100 KB per step at 128 px)
    max_steps: int | None = None  # stop after this many actions; None = the env's step budget


class Recorder:
    """Accumulates one episode from an env; call `observe` before each `act`, then `finish`."""

    def __init__(self, env, config: RecordConfig = RecordConfig()):
        if env.rig is None:
            raise ValueError("the recorder needs rendered images; make the env with render_images=True")
        self.env, self.cfg = env, config
        self.cams = env.config.cameras
        self.frames: dict[str, list] = {c: [] for c in self.cams}
        self.masks: dict[str, list] = {c: [] for c in self.cams}
        self.boxes: dict[str, list] = {c: [] for c in self.cams}
        self.wrist_T: list[np.ndarray] = []
        self.pos, self.rot, self.grip, self.actions, self.labels = [], [], [], [], []
        self.calibration = env.calibration()
        w = env.world
        self.centres = {  # object centres at the first step (for checks against the GT boxes)
            n: (w.object_pos(n) + w.object_rot(n) @ [0.0, 0.0, k.height / 2]).round(6).tolist()
            for n, k in w.objects.items()
        }

    def observe(self, obs: dict) -> None:
        """Record the observation and true state of the current step."""
        w, rig = self.env.world, self.env.rig
        for c in self.cams:
            self.frames[c].append(obs["images"][c])
            if self.cfg.boxes or self.cfg.masks:
                seg = rig.segmentation(c)
                if self.cfg.masks:
                    self.masks[c].append(seg)
                if self.cfg.boxes:
                    self.boxes[c].append(boxes_from_mask(seg, len(w.entity_names)))
        if "wrist" in self.cams:
            self.wrist_T.append(w.camera_pose("wrist"))
        p, r = w.ee_pose()
        self.pos.append(p)
        self.rot.append(r)
        self.grip.append(w.gripper_closure())

    def act(self, action: np.ndarray, label: str = "") -> None:
        """Record the action taken at the current step (and the expert's subtask label)."""
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.labels.append(label)

    def finish(self, episode_id: str, info: dict, metadata: dict | None = None) -> Episode:
        """The validated-shape Episode (T = number of observe() calls)."""
        env, w = self.env, self.env.world
        T = len(self.pos)
        if len(self.actions) != T:
            raise ValueError(f"recorder has {T} observations but {len(self.actions)} actions; pair them")
        H, W = env.config.image_size
        cameras = {}
        for c in self.cams:
            K, T_wc = self.calibration[c]
            if c == "wrist":
                cameras[c] = Camera(c, W, H, K, np.stack(self.wrist_T), is_wrist=True, arm="main")
            else:
                cameras[c] = Camera(c, W, H, K, T_wc)
        boxes = None
        if self.cfg.boxes:
            names = w.entity_names
            boxes = {c: {n: np.stack(self.boxes[c])[:, i] for i, n in enumerate(names)} for c in self.cams}
        po = env.config.scene.palm_offset
        arm = Arm(
            "main",
            np.asarray(self.pos, dtype=np.float32),
            np.asarray(self.rot, dtype=np.float32),
            np.asarray(self.grip, dtype=np.float32),
            tcp_offset=(0.0, 0.0, -po),
        )
        fps = env.config.control.control_hz
        setup = env.setup
        meta = {
            "source": "ervla.sim",  # the on-disk tag of simulator episodes (the package's name before envs/)
            "robot_type": ROBOT_TYPE,
            "task_id": setup.task.spec.task_id,
            "family": setup.task.spec.family,
            "tier": setup.task.spec.tier,
            "seed": setup.seed,
            "success": bool(info["success"]),
            "progress": float(info["progress"]),
            "subtasks": {k: bool(v) for k, v in info["subtasks"].items()},
            "perturbations": asdict(env.perturbations),
            "layout_spread": float(env.config.layout_spread),  # object placement: 0 fixed .. 1 random
            "objects": [o.name for o in setup.layout.objects],
            "targets": [[t.obj, t.receptacle] for t in setup.task.targets],
            "object_centres_t0": self.centres,
            "segments": _segments(self.labels),
            "tcp_offset_is": "palm centre; the EE position is the tool centre point between the fingertips",
            **(metadata or {}),
        }
        return Episode(
            episode_id=episode_id,
            instruction=setup.task.instruction,
            fps=fps,
            timestamps=np.arange(T, dtype=np.float64) / fps,
            arms={"main": arm},
            actions=np.stack(self.actions).astype(np.float32),
            action_spec=ee_action_spec(("main",), "euler_xyz", position_scale=1.0, rotation_scale=1.0),
            cameras=cameras,
            frames={c: np.stack(self.frames[c]) for c in self.cams},
            boxes=boxes,
            masks={c: np.stack(self.masks[c]) for c in self.cams} if self.cfg.masks else None,
            mask_labels=dict(w.mask_labels) if self.cfg.masks else None,
            metadata=meta,
        )


def _segments(labels: list[str]) -> list[list]:
    """Run-length [start, end_exclusive, label] spans of per-step subtask labels."""
    out: list[list] = []
    for t, lab in enumerate(labels):
        if out and out[-1][2] == lab:
            out[-1][1] = t + 1
        else:
            out.append([t, t + 1, lab])
    return out


def _hold_action(last: np.ndarray | None) -> np.ndarray:
    a = np.zeros(7, dtype=np.float32)
    a[6] = -1.0 if last is None else last[6]
    return a


def record_episode(
    env,
    policy: Callable[[dict], np.ndarray],
    seed: int,
    *,
    task: str | None = None,
    episode_id: str | None = None,
    config: RecordConfig = RecordConfig(),
) -> Episode:
    """Roll `policy(obs) -> action` out from `env.reset(seed=seed)` until success or the budget."""
    obs, info = env.reset(seed=seed, options={"task": task} if task else None)
    rec = Recorder(env, config)
    limit = config.max_steps or env.max_steps
    last = None
    for _ in range(limit):
        rec.observe(obs)
        last = np.asarray(policy(obs), dtype=np.float32)
        rec.act(last, "policy")
        obs, _, terminated, truncated, info = env.step(last)
        if terminated or truncated:
            break
    rec.observe(obs)
    rec.act(_hold_action(last), "policy")
    return rec.finish(episode_id if episode_id is not None else str(seed), info)


def rollout_expert(
    env,
    seed: int,
    *,
    task: str | None = None,
    episode_id: str | None = None,
    expert: ExpertConfig | None = None,
    config: RecordConfig = RecordConfig(),
    record: bool = True,
    expert_seed: int | None = None,
    action_noise: float = 0.0,
) -> tuple[Episode | None, dict]:
    """Run the scripted expert on episode `seed`; returns (Episode or None when record=False, final info).
    expert_seed: the seed of the expert's motion style (speeds, heights, pauses, tremor); None = the
    episode seed. One fixed style over many episodes gives demonstrations a single-frame policy can match.
    action_noise: std (m) of a temporally correlated (AR(1), rho 0.8) offset added to the *executed* TCP
    translation, while the clean expert action is *recorded* (DART, Laskey et al. 2017): the expert tracks
    its plan in absolute poses, so each label is the correction from a perturbed state back to the plan.
    Without it, one layout and one style give identical demonstrations, and a cloned policy that drifts
    a few millimetres has never seen how to come back. Drawn from the episode seed's own stream, so
    demonstrations differ even with one style. The recorded actions then do not replay the episode exactly.

    The expert runs to the end of its plan (it ignores `terminated`, so demonstrations include the final
    release and retreat); without rendering (`record=False`) this is a fast success check.
    """
    obs, info = env.reset(seed=seed, options={"task": task} if task else None)
    style = env.setup.seed if expert_seed is None else int(expert_seed)
    ex = ScriptedExpert(env.world, env.setup.task, style, expert or ExpertConfig())
    rec = Recorder(env, config) if record else None
    limit = config.max_steps or env.max_steps
    last = None
    if action_noise < 0 or not np.isfinite(action_noise):
        raise ValueError(f"action_noise is {action_noise!r}; give a std in metres >= 0 (0 = off)")
    rng, offset = stream(env.setup.seed, "dart"), np.zeros(3)
    lim = env.world.control.max_delta_pos
    for _ in range(limit):
        a = ex.act()
        if ex.done:
            break
        if rec:
            rec.observe(obs)
            rec.act(a, ex.label)
        last = a
        executed = a
        if action_noise > 0:  # stationary AR(1): the offset's std is action_noise at every step
            offset = DART_RHO * offset + rng.normal(0.0, action_noise * np.sqrt(1 - DART_RHO**2), 3)
            executed = a.copy()
            executed[:3] = np.clip(a[:3] + offset, -lim, lim)
        obs, _, _, _, info = env.step(executed)
    info = dict(info, expert_done=ex.done, expert_failed=ex.failed, steps=env.steps)
    if not ex.done:
        log.info("expert ran out of steps on %s seed %d", env.setup.task.spec.task_id, seed)
    if rec is None:
        return None, info
    rec.observe(obs)
    rec.act(_hold_action(last), ex.label)
    meta = {"action_noise": float(action_noise)} if action_noise > 0 else None
    return rec.finish(episode_id if episode_id is not None else str(seed), info, meta), info
