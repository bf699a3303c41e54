"""Quality control (paper B.7): the four filter families and their counters.

1. episodes  - trajectories with missing images, invalid states or inconsistent action lengths are removed
               (`check_episode`, before any annotation work);
2. gripper   - projected gripper points behind the camera, outside the image, or jumping unrealistically
               between adjacent frames are dropped (`ervla.annotate.project`);
3. boxes     - boxes with invalid geometry, tiny area or an unstable (ambiguous) category are dropped
               (`ervla.annotate.ground`);
4. fields    - CoT fields that are empty or inconsistent with the available observations are pruned
               (`ervla.annotate.schema.build_frames`).
Every drop increments a named counter; `by_family` groups them for the run report.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping

import numpy as np

from ervla.annotate.config import QualityConfig
from ervla.annotate.project import Projection, static_views
from ervla.data.episode import Episode, find_problems

FAMILIES: dict[str, tuple[str, ...]] = {
    "episodes": ("invalid_episode", "too_short", "no_static_view", "missing_images"),
    "gripper": ("gripper_behind", "gripper_outside", "gripper_jump"),
    "boxes": ("box_invalid", "box_small", "box_ambiguous"),
    "fields": (
        "reasoning_missing",
        "movement_missing",
        "gripper_pose_empty",
        "waypoint_empty",
        "subtask_end_inconsistent",
        "grounding_unknown_view",
    ),
}
# what each counter counts, in words for the run summary (the counter names stay in report.json)
MEANING: dict[str, str] = {
    "invalid_episode": "episodes dropped as invalid (states, actions or lengths)",
    "too_short": "episodes dropped as too short",
    "no_static_view": "episodes dropped for having no static camera",
    "missing_images": "episodes dropped for missing images",
    "gripper_behind": "gripper points dropped: behind the camera",
    "gripper_outside": "gripper points dropped: outside the image",
    "gripper_jump": "gripper points dropped: jumping between adjacent frames",
    "box_invalid": "boxes dropped: invalid geometry",
    "box_small": "boxes dropped: too small",
    "box_ambiguous": "boxes dropped: ambiguous category",
    "reasoning_missing": "frames without subtask reasoning",
    "movement_missing": "frames without a movement description",
    "gripper_pose_empty": "frames with no gripper point in any view",
    "waypoint_empty": "frames with no future waypoints in any view",
    "subtask_end_inconsistent": "frames whose subtask end lay before the frame (clamped to it)",
    "grounding_unknown_view": "box sets dropped: a view the episode does not have",
}


def describe(counts: Mapping[str, int]) -> str:
    """'28 gripper points dropped: outside the image (gripper_outside); ...' for the non-zero counters."""
    return "; ".join(f"{n} {MEANING.get(k, k)} ({k})" for k, n in counts.items() if n)


def check_episode(ep: Episode, cfg: QualityConfig) -> list[tuple[str, str]]:
    """Family 1: [(counter, message)] reasons to drop the episode (empty = keep). Reads no pixels."""
    out: list[tuple[str, str]] = []
    for p in find_problems(ep):
        key = "missing_images" if p.field.startswith("frames.") else "invalid_episode"
        out.append((key, str(p)))
    if ep.length < cfg.min_length:
        out.append(("too_short", f"episode {ep.episode_id!r} has {ep.length} steps (< {cfg.min_length})"))
    if cfg.require_static_view and not static_views(ep):
        out.append(
            (
                "no_static_view",
                f"episode {ep.episode_id!r} has no calibrated static camera; add K and T_world_cam to the "
                "spec or set quality.require_static_view=False",
            )
        )
    return out


def gripper_counts(projections: Mapping[str, Mapping[str, Projection]]) -> Counter:
    """Family 2 counters summed over views and arms."""
    c: Counter = Counter()
    for per in projections.values():
        for p in per.values():
            c["gripper_behind"] += int(np.count_nonzero(p.behind))
            c["gripper_outside"] += int(np.count_nonzero(p.outside))
            c["gripper_jump"] += int(np.count_nonzero(p.jump))
    return c


def by_family(counts: Mapping[str, int]) -> dict[str, dict[str, int]]:
    """Flat counters -> {family: {counter: n}} with every known counter present (zeros included)."""
    out = {fam: {k: int(counts.get(k, 0)) for k in keys} for fam, keys in FAMILIES.items()}
    known = {k for keys in FAMILIES.values() for k in keys}
    other = {k: int(v) for k, v in counts.items() if k not in known}
    if other:
        out["other"] = other
    return out


def total(counters: Iterable[Mapping[str, int]]) -> Counter:
    """Sum of many counters."""
    c: Counter = Counter()
    for x in counters:
        c.update({k: int(v) for k, v in x.items()})
    return c
