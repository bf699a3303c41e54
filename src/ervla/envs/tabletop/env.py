"""The gymnasium environment: `ervla.envs.tabletop.make(task, perturbations=..., seed=...)`.

Observation (a dict):
  "images":  {camera: (H, W, 3) uint8} for each rendered camera ("front", "side", "wrist")
  "ee_pos":  (3,) float32 TCP position in the base frame (m)
  "ee_rot":  (3, 3) float32 TCP orientation
  "gripper": (1,) float32 jaw closure, 0 open .. 1 closed
  "state":   (10,) float32 [ee_pos, rot6d(6), gripper], the layout of `Episode.state_vector("rot6d")` (the
             corpus default). rot6d (the first two columns of the rotation matrix) is continuous: an
             axis-angle state of the top-down gripper sits at |angle| = pi and one dim flips sign between
             +pi and -pi dozens of times per episode, which a policy has to learn around.
  optionally "segmentation" {camera: (H, W) int16 entity ids} and "depth" {camera: (H, W) float32 m}
Action: (7,) float32 EE deltas [dx, dy, dz, droll, dpitch, dyaw, gripper]; units and limits in
`ervla.envs.tabletop.world`. Reward is 1 on success, else 0; `terminated` on success, `truncated` at the
step budget.
info: "success", "progress", "subtasks", "lifted" (the objects held above their start height now, any
object of the scene), "instruction", "task_id", "episode_seed", "step".

Determinism: `reset(seed=s)` starts episode s exactly (same objects, layout, perturbations, frames);
`reset()` without a seed draws the next episode seed from the generator seeded by `make(seed=...)`. When the
env holds several tasks (e.g. "drawer/basic"), episode s runs task number s mod len(tasks), unless
`reset(options={"task": task_id})` names one.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ervla.envs.tabletop import perturb
from ervla.envs.tabletop.goals import GoalTracker
from ervla.envs.tabletop.layout import EpisodeSetup, sample_episode
from ervla.envs.tabletop.perturb import Perturbations, stream
from ervla.envs.tabletop.render import CameraRig
from ervla.envs.tabletop.scene import CAMERAS, SceneConfig
from ervla.envs.tabletop.tasks import TASKS, TaskSpec, resolve_tasks
from ervla.envs.tabletop.world import ControlConfig, World
from ervla.geometry import matrix_to_rotation

log = logging.getLogger(__name__)

STATE_ROTATION = "rot6d"  # rotation format of obs["state"] (and of the corpus default `state_rotation`)
STATE_DIM = 3 + 6 + 1  # [ee_pos, rot6d, gripper]


@dataclass(frozen=True)
class EnvConfig:
    """How the environment renders and when episodes end."""

    image_size: tuple[int, int] = (128, 128)  # (H, W) of every camera image
    cameras: tuple[str, ...] = CAMERAS  # which views to render, from ("front", "side", "wrist")
    render_images: bool = True  # False skips all rendering (expert rollouts, physics benchmarks)
    segmentation: bool = False  # also return per-camera entity-id masks (ground truth)
    depth: bool = False  # also return per-camera depth maps (m)
    shadows: bool = False  # shadows and reflections: prettier, ~5x slower on a CPU renderer
    max_steps: int | None = None  # step budget; None = the task's own (grows with objects and drawers)
    terminate_on_success: bool = True  # end the episode at the first successful state
    # 0 = every episode of a task starts from one fixed layout (objects at their region's centre, yaw 0),
    # 1 = the suite's fully randomized positions and yaws; in between shrinks both ranges (learning curves)
    layout_spread: float = 1.0
    scene: SceneConfig = field(default_factory=SceneConfig)  # geometry and physics
    control: ControlConfig = field(default_factory=ControlConfig)  # control rate and action limits

    def __post_init__(self) -> None:
        if not 0.0 <= self.layout_spread <= 1.0:
            raise ValueError(
                f"EnvConfig.layout_spread={self.layout_spread}; use a fraction in [0, 1] (0 fixed, 1 random)"
            )
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"EnvConfig.cameras has unknown views {bad}; choose from {CAMERAS}")


def step_budget(setup: EpisodeSetup) -> int:
    """Default step limit: ~1.5x the scripted expert's typical episode (its longest seeds fit too)."""
    n_targets = len(setup.task.targets)
    n_drawers = len({t.receptacle for t in setup.task.targets if t.receptacle != "basket"})
    return 120 + 120 * n_targets + 160 * n_drawers


class TabletopEnv(gym.Env):
    """The embedded MuJoCo tabletop as a gymnasium environment (see the module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str | TaskSpec | Sequence[TaskSpec] = "drawer/basic",
        perturbations: Perturbations | None = None,
        seed: int | None = None,
        config: EnvConfig | None = None,
        render_mode: str | None = "rgb_array",
    ):
        if isinstance(task, str):
            self.tasks = resolve_tasks(task)
        else:
            self.tasks = (task,) if isinstance(task, TaskSpec) else tuple(task)
        if not self.tasks:
            raise ValueError("TabletopEnv needs at least one task")
        self.perturbations = perturbations or Perturbations()
        self.config = config or EnvConfig()
        self.render_mode = render_mode
        H, W = self.config.image_size
        c = self.config.control
        self.action_space = spaces.Box(c.action_low, c.action_high, dtype=np.float32)
        obs = {
            "ee_pos": spaces.Box(-2.0, 2.0, (3,), np.float32),  # the workspace is well inside +-2 m
            "ee_rot": spaces.Box(-1.0, 1.0, (3, 3), np.float32),
            "gripper": spaces.Box(0.0, 1.0, (1,), np.float32),
            "state": spaces.Box(-2.0, 2.0, (STATE_DIM,), np.float32),  # metres and rot6d entries (<= 1)
        }
        if self.config.render_images:
            cams = self.config.cameras
            obs["images"] = spaces.Dict({k: spaces.Box(0, 255, (H, W, 3), np.uint8) for k in cams})
            if self.config.segmentation:
                obs["segmentation"] = spaces.Dict({k: spaces.Box(0, 100, (H, W), np.int16) for k in cams})
            if self.config.depth:
                obs["depth"] = spaces.Dict({k: spaces.Box(0.0, np.inf, (H, W), np.float32) for k in cams})
        self.observation_space = spaces.Dict(obs)
        self._first_seed = seed
        self.world: World | None = None
        self.rig: CameraRig | None = None
        self.setup: EpisodeSetup | None = None

    # --- gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        spec = self._pick_task(episode_seed, (options or {}).get("task"))
        self.setup = sample_episode(
            spec, episode_seed, self.perturbations, self.config.scene, spread=self.config.layout_spread
        )
        self.close()
        self.world = World(self.setup.layout, self.config.scene, self.config.control)
        if self.config.render_images:
            self.rig = CameraRig(self.world, *self.config.image_size, shadows=self.config.shadows)
        self.tracker = GoalTracker(self.setup.task, self.world)
        self.noise_rng = stream(episode_seed, "perturb/noise")
        self.steps = 0
        self.max_steps = self.config.max_steps or step_budget(self.setup)
        self._last_eval = self.tracker.update(self.world)
        return self._observe(), self._info()

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        self.world.step(action)
        self.steps += 1
        self._last_eval = self.tracker.update(self.world)
        success = self._last_eval["success"]
        terminated = bool(success and self.config.terminate_on_success)
        truncated = self.steps >= self.max_steps
        return self._observe(), float(success), terminated, truncated, self._info()

    def render(self):
        if self.rig is None:
            return None
        return self.rig.rgb(self.config.cameras[0])

    def close(self) -> None:
        if self.rig is not None:
            self.rig.close()
            self.rig = None

    # --- helpers ------------------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        """The current episode's instruction (paraphrased under the language perturbation)."""
        return self.setup.task.instruction if self.setup else ""

    def _pick_task(self, episode_seed: int, task_id: str | None) -> TaskSpec:
        if task_id is None:
            return self.tasks[episode_seed % len(self.tasks)]
        for t in self.tasks:
            if t.task_id == task_id:
                return t
        if task_id in TASKS:
            return TASKS[task_id]
        raise KeyError(
            f"reset(options={{'task': {task_id!r}}}) names no task; known: {[t.task_id for t in self.tasks]}"
        )

    def calibration(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{camera: (K (3, 3), T_world_cam (4, 4) OpenCV camera-to-world)} at the current step."""
        H, W = self.config.image_size
        w = self.world
        return {c: (w.camera_intrinsics(c, H, W), w.camera_pose(c)) for c in self.config.cameras}

    def _observe(self) -> dict:
        w, pz = self.world, self.perturbations
        pos, rot = w.ee_pose()
        grip = w.gripper_closure()
        if pz.noise > 0:
            pos, rot, grip = perturb.noisy_proprio(pos, rot, grip, pz.noise, self.noise_rng)
        state = np.concatenate([pos, matrix_to_rotation(rot, STATE_ROTATION), [grip]]).astype(np.float32)
        obs = {
            "ee_pos": pos.astype(np.float32),
            "ee_rot": rot.astype(np.float32),
            "gripper": np.array([grip], dtype=np.float32),
            "state": state,
        }
        if self.rig is not None:
            images = {c: self.rig.rgb(c) for c in self.config.cameras}
            if pz.noise > 0:
                images = {c: perturb.noisy_image(im, pz.noise, self.noise_rng) for c, im in images.items()}
            obs["images"] = images
            if self.config.segmentation:
                obs["segmentation"] = {c: self.rig.segmentation(c) for c in self.config.cameras}
            if self.config.depth:
                obs["depth"] = {c: self.rig.depth(c) for c in self.config.cameras}
        return obs

    def _info(self) -> dict:
        ev = self._last_eval
        return {
            "success": ev["success"],
            "progress": ev["progress"],
            "subtasks": dict(ev["subtasks"]),
            "lifted": tuple(ev["lifted"]),
            "instruction": self.instruction,
            "task_id": self.setup.task.spec.task_id,
            "episode_seed": self.setup.seed,
            "step": self.steps,
        }


def make(
    task: str | TaskSpec = "drawer/basic",
    perturbations: Perturbations | str | None = None,
    seed: int | None = None,
    **config,
) -> TabletopEnv:
    """A tabletop env for a task id, "<family>/<tier>", a family, or "all".

    perturbations: a `Perturbations`, or text like "camera=0.5,lighting=1" (default: none).
    config: `EnvConfig` fields, e.g. image_size=(96, 96), render_images=False.
    """
    if isinstance(perturbations, str):
        perturbations = Perturbations.parse(perturbations)
    return TabletopEnv(task, perturbations, seed, EnvConfig(**config))
