"""How many pixels of each camera the policy gets of the object it must pick, at the start and at the grasp.

    python benchmarks/target_pixels.py                                   # drawer vs clearing, basic tier
    python benchmarks/target_pixels.py --tasks drawer/basic --episodes 10 --size 128

A policy that places clearing's cans and bottles 60 of 60 times closes its jaws on the toy car of the drawer
tasks 2 times in 40 (benchmarks/grasp_attempts.py, docs/results/learning.md). One candidate cause is what
the images show of the car: the scripted expert runs each task from drawn seeds with the policy's cameras
(front, wrist) at --size, and at the episode's start and at the step its jaws start to close on the target,
the target's pixels per view are counted from the simulator's segmentation (the object's own geoms, nothing
of the gripper in front of it). Printed: per task the median and range of those counts, and per family the
median; a family whose target covers a few pixels gives a vision readout little to find it by.
"""

from __future__ import annotations

import argparse
import json
import logging
import random
from pathlib import Path

import numpy as np

log = logging.getLogger("target_pixels")

NEAR_MM = 50.0  # a close this near the target (horizontal TCP distance) is a grasp of it


def target_pixels(world, rig, target: str, views: tuple[str, ...]) -> dict[str, int]:
    """Pixels of `target`'s segmentation entity in each view (the entity ids are 1 + `world.entity_names`)."""
    ent = world.entity_names.index(target) + 1
    return {v: int((rig.segmentation(v) == ent).sum()) for v in views}


def episode(task: str, seed: int, size: int, views: tuple[str, ...]) -> dict:
    """The expert's episode of `task` from `seed` -> the target's pixels per view at its start and grasp."""
    import ervla.envs.tabletop as sim
    from ervla.envs.tabletop.render import CameraRig
    from ervla.eval.references import ExpertPolicy

    env = sim.make(task, layout_spread=1.0, render_images=False)
    try:
        env.reset(seed=seed)
        expert = ExpertPolicy(env)
        expert.reset()
        world, target = env.world, env.setup.task.targets[0].obj
        rig = CameraRig(world, size, size)
        try:
            out = {
                "task": task,
                "seed": seed,
                "target": target,
                "start": target_pixels(world, rig, target, views),
            }
            # the grasp: the step the expert's gripper command turns from open to close near the target
            # (the measured closure of a wide can's jaws barely moves, so the command is what is read)
            command, done, steps = None, False, 0
            while not done and "grasp" not in out:
                action = expert.infer({})["actions"][0]
                pos, _ = world.ee_pose()
                near = 1000 * float(np.linalg.norm(pos[:2] - world.object_pos(target)[:2])) <= NEAR_MM
                if command is not None and action[-1] > command + 0.5 and near and not world.is_held(target):
                    out["grasp"], out["grasp_step"] = target_pixels(world, rig, target, views), steps
                command = float(action[-1])
                _, _, terminated, truncated, _ = env.step(action)
                steps += 1
                done = terminated or truncated
        finally:
            rig.close()
    finally:
        env.close()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="drawer/basic,clearing/basic", help="tasks or tiers joined by ','")
    p.add_argument("--episodes", type=int, default=5, help="expert episodes per task")
    p.add_argument("--size", type=int, default=128, help="square image size of every view (the policy's)")
    p.add_argument("--seed", type=int, default=None, help="first episode seed (default: drawn, printed)")
    p.add_argument("--out", type=Path, default=None, help="write target_pixels.json here")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from ervla.eval.config import EvalConfig

    views = ("front", "wrist")
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(10**6, 10**9)
    specs = EvalConfig(tasks=args.tasks).task_specs()
    rows = [episode(s.task_id, seed + j, args.size, views) for s in specs for j in range(args.episodes)]
    px = f"{args.size}x{args.size} ({args.size**2} px)"
    print(f"\ntarget pixels per view at {px}, expert episodes from seed {seed}:")
    print(f"  {'task':<34} " + " ".join(f"{f'{v} {when}':>22}" for when in ("start", "grasp") for v in views))
    summary: dict[str, dict] = {}
    by_family: dict[str, dict[str, list[int]]] = {}
    for s in specs:
        mine = [r for r in rows if r["task"] == s.task_id]
        cells = []
        for when in ("start", "grasp"):
            for v in views:
                xs = [r[when][v] for r in mine if when in r]
                by_family.setdefault(s.family, {}).setdefault(f"{v} {when}", []).extend(xs)
                summary.setdefault(s.task_id, {})[f"{v} {when}"] = xs
                cells.append(f"{np.median(xs):.0f} [{min(xs)}, {max(xs)}]" if xs else "-")
        print(f"  {s.task_id:<34} " + " ".join(f"{c:>22}" for c in cells))
    print("  medians per family:")
    for fam, d in by_family.items():
        print(f"  {fam:<34} " + " ".join(f"{np.median(d[k]) if d[k] else float('nan'):>22.0f}" for k in d))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "target_pixels.json").write_text(
            json.dumps({"seed": seed, "size": args.size, "tasks": args.tasks, "episodes": rows}, indent=2)
        )


if __name__ == "__main__":
    main()
