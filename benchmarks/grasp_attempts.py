"""Why a policy misses a grasp: where the jaws are, and how they are turned, when they start to close.

    python benchmarks/grasp_attempts.py --checkpoint runs/multi/b0/train/checkpoints/step-00026000 \
        --tasks drawer/basic/red_car,drawer/basic/blue_car --episodes 6 --out runs/multi/grasp_attempts

A toy car is not symmetric under a turn about the vertical: the scripted expert closes its fingers across
the car's width (jaw yaw = the car's heading, mod pi), while cans and bottles can be taken at any yaw. A
policy that finds the car but cannot read its heading from the images closes the jaws at a yaw error
spread over [0, pi/2]. For every episode this replays the policy closed loop (the flow head at noise 0 by
default, `--execute` actions per chunk, the task's step budget) and, at every close of the jaws (the
measured closure rising through 0.05 while the target is not held), records the TCP's horizontal distance
to the target (mm), its height above it (mm), the jaw-yaw error to the target's heading folded to [0, 90]
degrees (for a yaw-symmetric object it means nothing), and whether the target was held 25 steps later.
A close within NEAR_MM of the target is a grasp attempt on it; the others (a drawer handle, the air) are
counted apart. The scripted expert runs on the same episode seeds as the reference.
Printed: per policy, the attempts, how many held, the median of each error, and every attempt's yaw error.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np

from rollout_args import add_rollout_args, load_rollout_policy

log = logging.getLogger("grasp_attempts")

CLOSING = 0.05  # jaw closure (0 open, 1 closed) above which the jaws count as closing
HELD_AFTER = 25  # steps after an attempt at which "held" is read
NEAR_MM = 50.0  # a close this near the target (horizontal TCP distance) is a grasp attempt on it


def jaw_yaw(rot: np.ndarray) -> float:
    """Yaw of the jaws from their finger axis (EE y), as the scripted expert defines it."""
    y = rot[:, 1]
    return float(np.arctan2(y[0], -y[1]))


def folded_yaw_error(jaw: float, heading: float) -> float:
    """|jaw - heading| folded by the jaws' half-turn symmetry into [0, pi/2] (radians)."""
    d = (jaw - heading) % np.pi
    return float(min(d, np.pi - d))


def episode(env, policy, seed: int, execute: int) -> dict:
    """One closed-loop episode; every grasp attempt on the first target -> a dict of its errors."""
    from ervla.eval.runner import checked_actions, reset_policy

    obs, info = env.reset(seed=seed)
    if policy is not None:
        reset_policy(policy, seed)
    world, target = env.world, env.setup.task.targets[0].obj
    attempts: list[dict] = []
    pending: list[tuple[int, dict]] = []
    closure, queue, steps, done = world.gripper_closure(), [], 0, False
    while not done:
        if not queue:
            out = policy.infer({"images": obs.get("images", {}), "instruction": info["instruction"],
                                "state": obs["state"]})  # fmt: skip
            queue = list(checked_actions(out)[:execute])
        obs, _, terminated, truncated, info = env.step(queue.pop(0))
        steps += 1
        now = world.gripper_closure()
        if closure <= CLOSING < now and not world.is_held(target):
            pos, rot = world.ee_pose()
            p, r = world.object_pos(target), world.object_rot(target)
            yaw = folded_yaw_error(jaw_yaw(rot), float(np.arctan2(r[1, 0], r[0, 0])))
            attempt = {"step": steps, "xy_mm": 1000 * float(np.linalg.norm(pos[:2] - p[:2])),
                       "z_mm": 1000 * float(pos[2] - p[2]), "yaw_deg": float(np.degrees(yaw))}  # fmt: skip
            attempts.append(attempt)
            pending.append((steps + HELD_AFTER, attempt))
        for due, a in [x for x in pending if x[0] <= steps]:
            a["held"] = world.is_held(target) or bool(info["subtasks"].get(f"pick up the {target}"))
            pending.remove((due, a))
        closure = now
        done = terminated or truncated
    for _, a in pending:
        a["held"] = world.is_held(target)
    return {"seed": seed, "task": env.setup.task.spec.task_id, "success": bool(info["success"]),
            "steps": steps, "attempts": attempts}  # fmt: skip


def summary(episodes: list[dict]) -> dict:
    """Closes within NEAR_MM of the target (horizontally) are grasp attempts on it; the others (a drawer
    handle, the air) are counted apart."""
    closes = [a for e in episodes for a in e["attempts"]]
    flat = [a for a in closes if a["xy_mm"] <= NEAR_MM]
    med = {k: float(np.median([a[k] for a in flat])) if flat else None for k in ("xy_mm", "z_mm", "yaw_deg")}
    return {"episodes": len(episodes), "success": sum(e["success"] for e in episodes),
            "closes_elsewhere": len(closes) - len(flat), "attempts": len(flat),
            "held": sum(bool(a["held"]) for a in flat), "median": med,
            "yaw_deg": sorted(round(a["yaw_deg"], 1) for a in flat)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="drawer/basic/red_car,drawer/basic/blue_car,drawer/basic/yellow_car")
    add_rollout_args(p)
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    import ervla.envs.tabletop as sim
    from ervla.eval import ExpertPolicy
    from ervla.eval.config import task_episode_seed

    policy, seed = load_rollout_policy(args)
    rows: dict[str, list[dict]] = {"policy": [], "expert": []}
    for k, task in enumerate(args.tasks.split(",")):
        for j in range(args.episodes):
            s = task_episode_seed(seed, args.episodes, args.task_seeds, k, j)
            env = sim.make(task.strip(), layout_spread=1.0, cameras=("front", "wrist"), image_size=(128, 128))
            rows["policy"].append(episode(env, policy, s, args.execute))
            env.close()
            env = sim.make(task.strip(), layout_spread=1.0, render_images=False)
            rows["expert"].append(episode(env, ExpertAfterReset(ExpertPolicy, env), s, 10**6))
            env.close()
            log.info("%s seed %d: policy %s", task, s, rows["policy"][-1]["attempts"])
    report = {"checkpoint": str(args.checkpoint), "tasks": args.tasks, "seed": seed,
              "task_seeds": args.task_seeds, "head": args.head,
              "noise_scale": args.noise_scale, "execute": args.execute,
              "summary": {k: summary(v) for k, v in rows.items()}, "episodes": rows}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "grasp_attempts.json").write_text(json.dumps(report, indent=2))
    print(f"\ngrasp attempts on {args.tasks}, {args.episodes} episodes per task from seed {seed}:")
    for name, s in report["summary"].items():
        m = s["median"]
        fmt = {k: ("-" if v is None else f"{v:.0f}") for k, v in m.items()}
        head = (
            f"  {name:7s} success {s['success']}/{s['episodes']}, attempts {s['attempts']}, held {s['held']}"
        )
        print(f"{head} (closes elsewhere {s['closes_elsewhere']}); median xy {fmt['xy_mm']} mm, "
              f"z {fmt['z_mm']} mm, yaw error {fmt['yaw_deg']} deg")  # fmt: skip
        print(f"          yaw errors (deg): {s['yaw_deg']}")
    print(f"  report: {args.out / 'grasp_attempts.json'}")


class ExpertAfterReset:
    """The scripted expert, built for the env after its reset (it reads the episode's state)."""

    def __init__(self, factory, env):
        self.factory, self.env, self.inner = factory, env, None

    def reset(self) -> None:
        self.inner = self.factory(self.env)
        self.inner.reset()

    def infer(self, obs) -> dict:
        return self.inner.infer(obs)


if __name__ == "__main__":
    main()
