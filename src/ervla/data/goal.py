"""The grasp goal: where the gripper will be when it next closes, as an auxiliary training target (an
option; not in the paper).

A policy that must grasp an object by its heading (a toy car across its width) learns the heading only
from the few action steps that turn the jaws just before the grasp: at the CPU scale the drawer policy
found the car and turned its jaws as if it could not see which way it points (docs/results/learning.md,
"The car pick is the wall"). The demonstration itself says more: the end effector's pose at the moment
the expert's gripper command closes is the grasp pose, which a head can be asked to predict from every
earlier frame of the episode. It needs no simulator state, only the episode's own actions and states, so
it works on any dataset with a gripper command.

For frame t, the goal is the first close onset t' >= t (the gripper command crossing `closed_above`
upwards, or already above it at the episode's first frame), and the target is the normalized state at t'
minus the normalized state at t, on `state_dims`: the pose change the arm still has to make before it
grasps. With an affine normalizer (z-score or quantile) that is the raw change over the dims' scale, so a
0.1 m reach and a 30 degree turn read on one scale. Frames after an episode's last close onset have no
goal (masked). Rotation states in a continuous format (rot6d, matrix) subtract as they are; Euler dims
are named in `wrap_dims`, whose raw change is wrapped to [-pi, pi) first.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ervla.data.normalize import pad_to_width
from ervla.geometry import wrap_angle


@dataclass(frozen=True)
class GoalConfig:
    """Which dims make the grasp goal target (`gripper_dim` None = no goal target: the paper)."""

    gripper_dim: int | None = None  # the action dim holding the gripper command (e.g. 6); None = off
    closed_above: float = 0.0  # a command above this closes the jaws (tabletop: -1 open, +1 closed)
    state_dims: tuple[int, ...] = ()  # state dims of the target (empty = every state dim)
    wrap_dims: tuple[int, ...] = ()  # of state_dims: Euler angles whose change is wrapped to [-pi, pi)

    def __post_init__(self) -> None:
        if self.gripper_dim is not None and self.gripper_dim < 0:
            raise ValueError(
                f"sample.goal.gripper_dim={self.gripper_dim}; give an action dim >= 0 (None = off)"
            )
        if any(d < 0 for d in self.state_dims) or len(set(self.state_dims)) != len(self.state_dims):
            raise ValueError(f"sample.goal.state_dims={self.state_dims}; give distinct state dims >= 0")
        extra = sorted(set(self.wrap_dims) - set(self.state_dims)) if self.state_dims else []
        if extra:
            raise ValueError(
                f"sample.goal.wrap_dims has {extra} outside sample.goal.state_dims={self.state_dims}"
            )

    @property
    def enabled(self) -> bool:
        return self.gripper_dim is not None


def close_onsets(actions: np.ndarray, cfg: GoalConfig) -> np.ndarray:
    """actions (L, A) -> the frames (ascending) where the gripper command turns to closed."""
    if cfg.gripper_dim is None:
        raise ValueError("sample.goal.gripper_dim is unset: the grasp goal is off")
    if cfg.gripper_dim >= actions.shape[1]:
        raise ValueError(
            f"sample.goal.gripper_dim={cfg.gripper_dim} but the actions have {actions.shape[1]} dims; "
            "name the gripper command's dim"
        )
    closed = actions[:, cfg.gripper_dim] > cfg.closed_above
    onset = closed.copy()
    onset[1:] &= ~closed[:-1]
    return np.flatnonzero(onset)


def next_close(onsets: np.ndarray, t: int) -> int | None:
    """The first close onset at or after frame t (None: the episode grasps nothing more)."""
    i = int(np.searchsorted(onsets, t, side="left"))
    return int(onsets[i]) if i < len(onsets) else None


def goal_target(
    actions: np.ndarray,
    states: np.ndarray,
    t: int,
    normalize: Callable[[np.ndarray], np.ndarray],
    cfg: GoalConfig,
    width: int,
) -> dict[str, np.ndarray]:
    """actions (L, A), states (L, S), frame t, the states' (affine) normalization (S,) -> (S,) -> "goal"
    (width,) float32, the normalized state change to the next close onset (zeros where masked), and
    "goal_mask" (width,) bool (the target's dims; all False after the episode's last close onset)."""
    S = states.shape[1]
    dims = list(cfg.state_dims) if cfg.state_dims else list(range(S))
    if max(dims) >= S:
        raise ValueError(f"sample.goal.state_dims={tuple(dims)} but the states have {S} dims")
    goal = np.zeros(width, np.float32)
    mask = np.zeros(width, bool)
    t_close = next_close(close_onsets(actions, cfg), t)
    if t_close is None:
        return {"goal": goal, "goal_mask": mask}
    now = states[t].astype(np.float64)
    then = states[t_close].astype(np.float64).copy()
    if cfg.wrap_dims:  # the short way round: now + the wrapped change
        w = list(cfg.wrap_dims)
        then[w] = now[w] + wrap_angle(then[w] - now[w])
    change = normalize(then) - normalize(now)
    padded, real = pad_to_width(change, width, "goal")
    keep = np.zeros(width, bool)
    keep[dims] = True
    mask = keep & real
    goal[mask] = padded[mask]
    return {"goal": goal, "goal_mask": mask}
