"""Tabletop env throughput on one core: env steps/s with two 128x128 cameras, against physics alone.

    .venv/bin/python benchmarks/sim.py [--task drawer/basic/blue_car] [--seed 0] [--size 128] [--repeats 3]

Records one scripted-expert episode's actions, then replays them (the same contacts every time) through
fresh environments pinned to one CPU with one rasteriser thread: no rendering (the physics baseline),
the two static cameras (the target: >= 60 steps/s), all three cameras, and three cameras plus the
segmentation the recorder renders for ground-truth boxes. The best of `--repeats` runs is reported.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa llvmpipe: one rasteriser thread (we measure one core)

import argparse
import time

import numpy as np

import ervla.envs.tabletop as sim
from _common import pin_one_core
from ervla.envs.tabletop.expert import ScriptedExpert


def expert_actions(task: str, seed: int) -> list[np.ndarray]:
    env = sim.make(task, render_images=False, terminate_on_success=False)
    env.reset(seed=seed)
    ex = ScriptedExpert(env.world, env.setup.task, env.setup.seed)
    actions = []
    while True:
        a = ex.act()
        if ex.done:
            return actions
        actions.append(a)
        env.step(a)


def replay(task: str, seed: int, actions, repeats: int, seg: bool = False, **config) -> float:
    """Best steps/s of stepping `actions` (observations rendered as configured), reset excluded."""
    best = 0.0
    for _ in range(repeats):
        env = sim.make(task, terminate_on_success=False, **config)
        env.reset(seed=seed)
        cams = env.config.cameras if env.rig is not None else ()
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
            if seg:
                for c in cams:
                    env.rig.segmentation(c)
        best = max(best, len(actions) / (time.perf_counter() - t0))
        env.close()
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--task", default="drawer/basic/blue_car", help="task id whose expert actions are replayed"
    )
    ap.add_argument("--seed", type=int, default=0, help="episode seed")
    ap.add_argument("--size", type=int, default=128, help="image height and width")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions; the best is reported")
    args = ap.parse_args()
    pin_one_core()  # one core for everything below

    actions = expert_actions(args.task, args.seed)
    size = (args.size, args.size)
    rows = [
        ("physics only (no rendering)", dict(render_images=False), False),
        (
            f"front + side, {args.size}x{args.size} RGB",
            dict(image_size=size, cameras=("front", "side")),
            False,
        ),
        (f"front + side + wrist, {args.size}x{args.size} RGB", dict(image_size=size), False),
        ("3 cameras RGB + segmentation (recorder)", dict(image_size=size), True),
    ]
    print(f"task {args.task} seed {args.seed}: {len(actions)} expert steps at 10 Hz control, one core")
    base = None
    for name, cfg, seg in rows:
        rate = replay(args.task, args.seed, actions, args.repeats, seg=seg, **cfg)
        base = base or rate
        print(f"  {name:42s} {rate:8.1f} steps/s   {rate / base:6.3f}x physics   {1000 / rate:6.2f} ms/step")
    print("target: >= 60 steps/s with the two 128x128 static cameras")


if __name__ == "__main__":
    main()
