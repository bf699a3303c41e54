"""Training samples: action chunks, delta actions, normalization + 60-d padding, seeded image augmentation.

A sample is built from frame t of an episode (arrays of the whole episode are given, so this module does
not know where they are stored -- `ervla.data.corpus` feeds it):

    chunk       actions[t : t + T]; near the episode end the chunk is short and `truncation` decides:
                "pad"    zero-fill the missing steps and mask them out of every loss (action_mask False)
                "repeat" repeat the last action (a "hold" target) and keep the steps in the loss
                `use_ideal_length` (the paper's VLABench option) instead removes frames whose chunk would
                be short from the index set, so every sample has the full horizon.
    delta       a_k - state[t] on `delta.action_dims` (reference `delta.state_dims`), wrapped to [-pi, pi)
                on `delta.wrap_dims` (Euler angles: a rotation of +179 deg -> -179 deg is a -2 deg delta,
                not +358 deg). Used where the dataset stores absolute EE targets (VLABench).
    normalize   Gaussian (x - mean) / std of the *transformed* actions (stats from `sample_stats`),
                then zero-padded to the shared width (paper: 60) with a (T, 60) mask of real steps x dims.
    images      as decoded, with each view's augmentation draws (`ervla.data.images`: random crop,
                photometric distortion; from the numpy Generator handed in, so a seed fixes the sample):
                the processor resizes each image once, to the model's size, applying them on the way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ervla.data.goal import GoalConfig, goal_target
from ervla.data.images import AugmentConfig, draw_augment
from ervla.data.normalize import PAD_WIDTH, Normalizer, pad_to_width
from ervla.data.stats import DatasetStats, stats_from_running
from ervla.data.stats_columnar import ColumnarStats
from ervla.geometry import wrap_angle

ACTION_KEY, STATE_KEY = "action", "observation.state"  # stats keys (as in `ervla.data.stats`)
Truncation = Literal["pad", "repeat"]


@dataclass(frozen=True)
class DeltaConfig:
    """Which action dims become deltas to the current state (empty = the dataset's actions as stored)."""

    action_dims: tuple[int, ...] = ()  # action dims turned into a_k - state[t][state_dims]
    state_dims: tuple[int, ...] = ()  # the matching state dims (same length as action_dims)
    wrap_dims: tuple[int, ...] = ()  # action dims (of action_dims) wrapped to [-pi, pi): Euler angles

    def __post_init__(self) -> None:
        if len(self.action_dims) != len(self.state_dims):
            raise ValueError(
                f"delta.action_dims={self.action_dims} and delta.state_dims={self.state_dims} must have the "
                "same length (one reference state dim per delta action dim)"
            )
        extra = sorted(set(self.wrap_dims) - set(self.action_dims))
        if extra:
            raise ValueError(f"delta.wrap_dims has {extra} outside delta.action_dims={self.action_dims}")

    @property
    def enabled(self) -> bool:
        return bool(self.action_dims)


@dataclass(frozen=True)
class SampleConfig:
    """How a (episode, frame) becomes a training sample."""

    # T, the action chunk length; None = the model's: `TrainConfig.sample_config` fills it from
    # model.backbone.action_horizon, its one place. A number only where samples are built without a model
    horizon: int | None = None
    # padded width of actions and states; None = the model's action_dim (`TrainConfig.sample_config`),
    # or PAD_WIDTH (the paper's shared 60) where samples are built without a model
    width: int | None = None
    truncation: Truncation = "pad"  # short chunks at the episode end: "pad" (masked) or "repeat" last action
    use_ideal_length: bool = False  # drop frames whose chunk would be short (paper: VLABench)
    delta: DeltaConfig = field(default_factory=DeltaConfig)  # delta actions (absolute-EE datasets)
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # image augmentation in training
    # camera views decoded and augmented; None = every view of the corpus (`TrainConfig` sets the model
    # processor's views, so the loader never decodes a camera the policy does not read)
    views: tuple[str, ...] | None = None
    # normalization scales floored at this fraction of the median scale of a feature's dims (stored with
    # the stats, so the deployed policy decodes alike); 0 = plain per-dim z-scores (the paper)
    scale_floor: float = 0.0
    # normalized action targets clipped to [-c, c] in training; 0 = off (the paper). A handful of
    # demonstration steps far outside the rest (measured: one of 120 generated episodes turns the wrist at
    # the action limit for 13 steps, 32 std out) make a batch's loss 30x the usual and each such batch is a
    # loss spike that sets training back; clipping bounds what one step can contribute
    target_clip: float = 0.0
    # the grasp goal target (`ervla.data.goal`; not in the paper): each sample also carries the normalized
    # state change to the episode's next gripper close, for the model's goal head (model.loss_weights.goal)
    goal: GoalConfig = field(default_factory=GoalConfig)

    def __post_init__(self) -> None:
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"sample.horizon={self.horizon}; it must be >= 1 (or None: the model's)")
        if self.width is not None and self.width < 1:
            raise ValueError(f"sample.width={self.width}; it must be >= 1 (or None: the model's action_dim)")
        if self.truncation not in ("pad", "repeat"):
            raise ValueError(f"sample.truncation={self.truncation!r}; use 'pad' or 'repeat'")
        if not 0.0 <= self.scale_floor <= 1.0:
            raise ValueError(
                f"sample.scale_floor={self.scale_floor!r}; give a fraction in [0, 1], e.g. 0.25 (0 = off)"
            )
        if not (self.target_clip == 0.0 or self.target_clip >= 1.0):
            raise ValueError(
                f"sample.target_clip={self.target_clip!r}; give 0 (off) or a bound >= 1 in std units, e.g. 5"
            )

    @property
    def chunk_length(self) -> int:
        """The chunk length, which must be set by now (`TrainConfig.sample_config` sets the model's)."""
        if self.horizon is None:
            raise ValueError(
                "sample.horizon is unset: it is the model's (model.backbone.action_horizon); build the "
                "SampleConfig with TrainConfig.sample_config() or give SampleConfig(horizon=T)"
            )
        return self.horizon

    @property
    def padded_width(self) -> int:
        """The width samples are padded to: `width`, or PAD_WIDTH where no model set it."""
        return PAD_WIDTH if self.width is None else self.width


# ---------------------------------------------------------------------------------------------------------
# action chunks


def valid_frames(length: int, cfg: SampleConfig) -> np.ndarray:
    """Frame indices t of an episode of `length` steps that may start a sample."""
    T = cfg.chunk_length  # unset (no model gave it) is an error here, before any sample is built
    last = length - T + 1 if cfg.use_ideal_length else length
    return np.arange(max(last, 0), dtype=np.int64)


def action_chunk(
    actions: np.ndarray, states: np.ndarray, t: int, cfg: SampleConfig
) -> tuple[np.ndarray, np.ndarray]:
    """actions (L, A), states (L, S), frame t -> chunk (T, A) float32 (deltas applied), mask (T,) bool."""
    L, T = len(actions), cfg.chunk_length
    if not 0 <= t < L:
        raise IndexError(f"frame {t} is outside the episode of {L} steps")
    if cfg.use_ideal_length and t + T > L:
        raise ValueError(
            f"frame {t} + horizon {T} passes the episode end ({L} steps) with use_ideal_length; "
            "sample from valid_frames()"
        )
    real = actions[t : t + T].astype(np.float64)
    n = len(real)
    chunk = np.zeros((T, actions.shape[1]), dtype=np.float64)
    chunk[:n] = real
    mask = np.zeros(T, dtype=bool)
    mask[:n] = True
    if n < T and cfg.truncation == "repeat":
        chunk[n:] = real[-1]
        mask[:] = True  # holding the last action is a real target
    d = cfg.delta
    if d.enabled:
        a_dims, s_dims = list(d.action_dims), list(d.state_dims)
        chunk[:, a_dims] -= states[t, s_dims].astype(np.float64)
        if d.wrap_dims:
            w = list(d.wrap_dims)
            chunk[:, w] = wrap_angle(chunk[:, w])
        chunk[~mask] = 0.0  # padding stays exact zeros
    return chunk.astype(np.float32), mask


def chunk_rows(actions: np.ndarray, states: np.ndarray, frames: np.ndarray, cfg: SampleConfig) -> np.ndarray:
    """The real steps of the chunks of `frames`, vectorized: equal to concatenating `action_chunk(...)[0]`
    masked by its step mask over `frames` (same float32 values, same order). -> (R, A) float32."""
    L, T = len(actions), cfg.chunk_length
    idx = np.asarray(frames, dtype=np.int64)[:, None] + np.arange(T)  # (F, T) step of each chunk slot
    mask = idx < L
    if cfg.truncation == "repeat":
        mask[:] = True
    chunk = np.asarray(actions)[np.minimum(idx, L - 1)].astype(np.float64)  # (F, T, A)
    d = cfg.delta
    if d.enabled:
        a_dims, s_dims = list(d.action_dims), list(d.state_dims)
        chunk[:, :, a_dims] -= np.asarray(states)[frames][:, None, s_dims].astype(np.float64)
        if d.wrap_dims:
            w = list(d.wrap_dims)
            chunk[:, :, w] = wrap_angle(chunk[:, :, w])
    return chunk[mask].astype(np.float32)


def sample_stats(episodes: Any, cfg: SampleConfig) -> DatasetStats:
    """Gaussian stats of the *transformed* targets: every real chunk step of every valid frame, and states.

    episodes: iterable of (actions (L, A), states (L, S)). The chunk of frame t holds steps t..t+T-1, so a
    step's action is counted once per chunk that contains it, exactly as the loss sees it.
    """
    ra, rs = ColumnarStats(ACTION_KEY), ColumnarStats(STATE_KEY)
    for actions, states in episodes:
        frames = valid_frames(len(actions), cfg)
        if not len(frames):
            continue
        for i in range(0, len(frames), 4096):  # bounded memory: (4096, T, A) chunk rows at a time
            ra.update(chunk_rows(actions, states, frames[i : i + 4096], cfg))
        rs.update(np.asarray(states)[frames])
    if ra.count == 0:
        raise ValueError(
            f"no valid frames for horizon {cfg.horizon} (use_ideal_length={cfg.use_ideal_length}); "
            "the episodes are shorter than the horizon -- lower it or disable use_ideal_length"
        )
    return stats_from_running({ACTION_KEY: ra, STATE_KEY: rs})


def normalize_targets(
    norm: Normalizer,
    state: np.ndarray,
    chunk: np.ndarray,
    step_mask: np.ndarray,
    width: int,
    clip: float = 0.0,
) -> dict[str, np.ndarray]:
    """Raw state (S,), chunk (T, A), step mask (T,) -> normalized, padded state (width,), actions (T, width),
    action_mask (T, width) bool (real steps x real dims; padded steps stay exact zeros). clip > 0: the
    normalized actions are clipped to [-clip, clip] (`SampleConfig.target_clip`)."""
    s, _ = pad_to_width(norm.normalize(STATE_KEY, state.astype(np.float64)), width, STATE_KEY)
    a, dim_mask = pad_to_width(norm.normalize(ACTION_KEY, chunk.astype(np.float64)), width, ACTION_KEY)
    if clip > 0:
        a = np.clip(a, -clip, clip)
    a[~step_mask] = 0.0
    return {
        "state": s.astype(np.float32),
        "actions": a.astype(np.float32),
        "action_mask": step_mask[:, None] & dim_mask[None, :],
    }


def build_sample(
    frame: Mapping[str, Any],
    actions: np.ndarray,
    states: np.ndarray,
    norm: Normalizer,
    cfg: SampleConfig,
    rng: np.random.Generator | None,
    train: bool = True,
) -> dict[str, Any]:
    """One corpus frame {"images", "instruction", "cot", "frame"} + its episode arrays -> a processor sample
    with normalized, padded "state" (W,), "actions" (T, W), "action_mask" (T, W), and with `cfg.goal` on
    "goal" (W,), "goal_mask" (W,) (`ervla.data.goal`)."""
    t = int(frame["frame"])
    chunk, step_mask = action_chunk(actions, states, t, cfg)
    views = sorted(frame["images"])
    augments = {v: draw_augment(cfg.augment, rng if train else None) for v in views}
    goal = {}
    if cfg.goal.enabled:
        to_norm = lambda x: norm.normalize(STATE_KEY, x)  # noqa: E731
        goal = goal_target(actions, states, t, to_norm, cfg.goal, cfg.padded_width)
    return {
        **goal,
        "images": {v: frame["images"][v] for v in views},  # as decoded: the processor resizes them once
        "augment": {v: a for v, a in augments.items() if a is not None},  # each view's crop + photometric
        "instruction": frame["instruction"],
        "cot": frame.get("cot"),
        **normalize_targets(norm, np.asarray(states[t]), chunk, step_mask, cfg.padded_width, cfg.target_clip),
    }
