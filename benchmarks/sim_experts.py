"""Scripted-expert success rate per family and tier on seeded episodes (the issue asks >= 95% of 50).

    .venv/bin/python benchmarks/sim_experts.py [--episodes 50] [--seed 0] [--workers 1] [--perturb ""]

Episode i of a tier uses seed `seed + i` and the tier's task number i mod 5 (10 seeds per instruction at
50). Success and progress are the simulator's own predicates; no rendering is needed, so this measures
the expert and the physics only. Prints one row per family/tier and the failures by task and seed.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

import ervla.envs.tabletop as sim


def run_tier(job: tuple[str, str, int, int, str]) -> dict:
    family, tier, episodes, seed, perturb = job
    tasks = sim.tier_tasks(family, tier)
    env = sim.make(f"{family}/{tier}", perturbations=perturb, render_images=False, terminate_on_success=False)
    rows = []
    t0 = time.perf_counter()
    for i in range(episodes):
        task = tasks[i % len(tasks)]
        _, info = sim.rollout_expert(env, seed + i, task=task.task_id, record=False)
        rows.append((task.task_id, seed + i, info["success"], info["progress"], info["steps"], env.max_steps))
    return {"family": family, "tier": tier, "rows": rows, "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=50, help="episodes per family and tier")
    ap.add_argument("--seed", type=int, default=0, help="seed of episode 0")
    ap.add_argument("--workers", type=int, default=1, help="processes (one family/tier each)")
    ap.add_argument("--perturb", default="", help='perturbations, e.g. "layout=1,robot_init=0.5"')
    args = ap.parse_args()
    jobs = [(f, t, args.episodes, args.seed, args.perturb) for f in sim.FAMILIES for t in sim.TIERS]
    t0 = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(run_tier, jobs))
    else:
        results = [run_tier(j) for j in jobs]
    n, s0 = args.episodes, args.seed
    print(
        f"scripted expert, {n} seeded episodes per tier (seeds {s0}..{s0 + n - 1}), perturb={args.perturb!r}"
    )
    head = ("family", "tier", "success", "progress", "steps mean/max", "budget", "s/ep")
    print("{:10s} {:13s} {:>9s} {:>9s} {:>15s} {:>7s} {:>6s}".format(*head))
    failures = []
    for r in results:
        ok = np.array([x[2] for x in r["rows"]])
        prog = np.array([x[3] for x in r["rows"]])
        steps = np.array([x[4] for x in r["rows"]])
        budget = max(x[5] for x in r["rows"])
        rate = f"{ok.sum():3d}/{len(ok):<3d}{100 * ok.mean():4.0f}%"
        length = f"{steps.mean():8.0f}/{steps.max():<6d}"
        print(
            f"{r['family']:10s} {r['tier']:13s} {rate} {prog.mean():9.3f} {length} {budget:7d} "
            f"{r['seconds'] / len(ok):6.2f}"
        )
        failures += [x for x in r["rows"] if not x[2]]
    for task, seed, _, prog, steps, budget in failures:
        print(f"  failed: {task} seed {seed} (progress {prog:.2f}, {steps}/{budget} steps)")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
