"""Where in a multi-step task a policy fails: hand it the episode after the scripted expert has done the
first subtask(s), on the same episodes it runs from the start.

    python benchmarks/handover.py --checkpoint runs/drawer/d0/train/checkpoints/step-00013000 \
        --tasks drawer/basic --episodes 6 --after 1 --out runs/drawer/handover

For each episode seed, the policy runs twice: from the start (its own closed loop, as `ervla eval` runs it)
and after a handover: the expert (`ExpertPolicy`, privileged state) acts until the task's first --after
subtasks are done (e.g. "open the top drawer"), then the policy acts for the rest of the same step budget,
told the same instruction. A policy that fails from the start but succeeds after the handover can do the
later phases from where the expert leaves the scene, so its failure is in reaching that state on its own
(its own opening leaves the arm, the drawer or the timing where the demonstrations never were); one that
fails after the handover too cannot do the later phase itself. Printed: success and each phase reached
(`ervla.eval.metrics.phase_of`: open / pick / put) from the start and after the handover, where the
policy closed its jaws (within NEAR_MM of the target, of a drawer handle, or elsewhere), with 95% Wilson
intervals and the difference of the success rates (bootstrap). Episode seeds are drawn (or --seed), recorded.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np

from grasp_attempts import folded_yaw_error, jaw_yaw
from rollout_args import add_rollout_args, load_rollout_policy

log = logging.getLogger("handover")

CLOSING = 0.05  # jaw closure (0 open, 1 closed) above which the jaws count as closing (grasp_attempts.py)
NEAR_MM = 50.0  # a close this near a target or handle (horizontal TCP distance, mm) is at it


def run(env, policy, expert, seed: int, after: int, execute: int) -> dict:
    """One episode from `seed`: the expert acts until the first `after` subtasks are done (0: never), then
    `policy`, `execute` actions per chunk, until success or the env's budget -> success, steps, the expert's
    share and every subtask reached at any step."""
    from ervla.eval.runner import checked_actions, reset_policy

    obs, info = env.reset(seed=seed)
    names = list(info["subtasks"])
    if after >= len(names):  # the expert would finish the task: nothing left to hand over
        raise ValueError(
            f"--after {after}: {info['task_id']} has {len(names)} subtasks ({', '.join(names)}); hand over "
            f"after fewer than {len(names)}"
        )
    handed = after == 0
    if not handed:
        expert.reset()
    else:
        reset_policy(policy, seed)
    reached = dict.fromkeys(names, False)
    queue: list = []
    steps, expert_steps, done = 0, 0, False
    world, target = env.world, env.setup.task.targets[0].obj
    closes = {"target": 0, "handle": 0, "elsewhere": 0}  # the policy's closes of the jaws, by where
    points: list[dict] = []  # each of those closes: where the TCP and the target were (x, y in m)
    closure = world.gripper_closure()
    goals: list[dict] = []  # a goal-head policy's predicted next grasp while that grasp is the target's
    while not done:
        if not handed and all(info["subtasks"][n] for n in names[:after]):
            handed = True
            reset_policy(policy, seed)
        if handed:
            if not queue:
                out = policy.infer({"images": obs.get("images", {}), "instruction": info["instruction"],
                                    "state": obs["state"]})  # fmt: skip
                queue = list(checked_actions(out)[:execute])
                if "grasp_state" in out and next_grasp_is_target(names, reached):
                    goals.append(goal_error(out["grasp_state"], world, target, steps))
            action = queue.pop(0)
        else:
            action = expert.infer({})["actions"][0]
            expert_steps += 1
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        reached = {n: reached[n] or bool(info["subtasks"][n]) for n in names}
        now = world.gripper_closure()
        if handed and closure <= CLOSING < now:
            site = close_site(world, target)
            closes[site] += 1
            pos, rot = world.ee_pose()
            r = world.object_rot(target)
            # the jaws' turn against the target's heading, folded by their half-turn symmetry (a car is
            # grasped across its width; for a can or bottle it means nothing)
            yaw = folded_yaw_error(jaw_yaw(rot), float(np.arctan2(r[1, 0], r[0, 0])))
            points.append({"step": steps, "site": site, "tcp": pos[:2].tolist(),
                           "target": world.object_pos(target)[:2].tolist(),
                           "yaw_deg": float(np.degrees(yaw))})  # fmt: skip
        closure, done = now, terminated or truncated
    return {"seed": seed, "task": info["task_id"], "success": bool(info["success"]), "steps": steps,
            "expert_steps": expert_steps, "handed_over": handed, "subtasks": reached,
            "closes": closes, "close_points": points, "goal_points": goals}  # fmt: skip


def next_grasp_is_target(names: list[str], reached: dict[str, bool]) -> bool:
    """Whether the episode's next grasp is its first target's: every subtask before the first pick is done
    (a drawer opened) and that pick is not."""
    from ervla.eval.metrics import phase_of

    pick = next((i for i, n in enumerate(names) if phase_of(n) == "pick"), None)
    return pick is not None and all(reached[n] for n in names[:pick]) and not reached[names[pick]]


def goal_error(grasp_state: np.ndarray, world, target: str, step: int) -> dict:
    """A goal-head policy's predicted grasp (its "grasp_state": position, rotation, gripper) against the
    target where it lies now: the horizontal miss (mm) and the jaws' yaw error to its heading (degrees,
    folded as at a close)."""
    from ervla.envs.tabletop.env import STATE_ROTATION
    from ervla.geometry import rotation_to_matrix

    g = np.asarray(grasp_state, np.float64)
    rot = rotation_to_matrix(g[3:9], STATE_ROTATION)
    r = world.object_rot(target)
    yaw = folded_yaw_error(jaw_yaw(rot), float(np.arctan2(r[1, 0], r[0, 0])))
    miss = 1000 * float(np.linalg.norm(g[:2] - world.object_pos(target)[:2]))
    return {"step": step, "miss_mm": miss, "yaw_deg": float(np.degrees(yaw))}


def tracking(points: list[list[dict]]) -> dict | None:
    """Does the policy go where the target is? Over the episodes' first close not at a handle: the least-
    squares slope of the TCP's x (y) on the target's x (y), their spreads and the median horizontal miss.
    None with fewer than 3 such closes."""
    first = [next((c for c in ps if c["site"] != "handle"), None) for ps in points]
    first = [c for c in first if c is not None]
    if len(first) < 3:
        return None
    tcp, tgt = np.array([c["tcp"] for c in first]), np.array([c["target"] for c in first])
    slope = [float(np.polyfit(tgt[:, i], tcp[:, i], 1)[0]) for i in range(2)]
    return {"n": len(first), "slope": slope, "tcp_std_mm": (1000 * tcp.std(0)).tolist(),
            "target_std_mm": (1000 * tgt.std(0)).tolist(),
            "median_miss_mm": float(1000 * np.median(np.linalg.norm(tcp - tgt, axis=1)))}  # fmt: skip


def close_site(world, target: str) -> str:
    """Where the jaws close: within NEAR_MM (horizontally) of the target, of a drawer handle, or elsewhere."""
    from ervla.envs.tabletop.scene import DRAWERS

    tcp = world.ee_pose()[0][:2]
    if 1000 * np.linalg.norm(tcp - world.object_pos(target)[:2]) <= NEAR_MM:
        return "target"
    if any(1000 * np.linalg.norm(tcp - world.handle_pos(d)[:2]) <= NEAR_MM for d in DRAWERS):
        return "handle"
    return "elsewhere"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="drawer/basic", help="tasks or tiers joined by ','")
    p.add_argument("--after", type=int, default=1, help="subtasks the expert does before the handover")
    add_rollout_args(p)
    args = p.parse_args()
    if args.after < 1:
        p.error(f"--after {args.after}: hand over after at least 1 subtask (0 is the run from the start)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    import ervla.envs.tabletop as sim
    from ervla.eval.config import EvalConfig, task_episode_seed
    from ervla.eval.metrics import PHASES, phase_rates, sr_difference, wilson
    from ervla.eval.references import ExpertPolicy

    policy, seed = load_rollout_policy(args)
    rows: dict[str, list[dict]] = {"from the start": [], "after the handover": []}
    for k, spec in enumerate(EvalConfig(tasks=args.tasks).task_specs()):
        env = sim.make(spec.task_id, layout_spread=1.0, cameras=("front", "wrist"), image_size=(128, 128))
        expert = ExpertPolicy(env)
        for j in range(args.episodes):
            s = task_episode_seed(seed, args.episodes, args.task_seeds, k, j)  # the layouts `ervla eval` runs
            for name, after in (("from the start", 0), ("after the handover", args.after)):
                rows[name].append(run(env, policy, expert, s, after, args.execute))
            start, handed = rows["from the start"][-1], rows["after the handover"][-1]
            log.info(
                "%s seed %d: start %s, handover %s", spec.task_id, s, start["success"], handed["success"]
            )
        env.close()
    report = {"checkpoint": str(args.checkpoint), "tasks": args.tasks, "episodes_per_task": args.episodes,
              "after": args.after, "seed": seed, "task_seeds": args.task_seeds, "head": args.head,
              "noise_scale": args.noise_scale, "execute": args.execute, "summary": {},
              "episodes": rows}  # fmt: skip
    print(f"\n{args.tasks}, {args.episodes} episodes per task from seed {seed} ({args.task_seeds} across "
          f"tasks), {args.head} head (noise "
          f"{args.noise_scale:g}); handover after {args.after} subtask(s):")  # fmt: skip
    families = sorted({r["task"].split("/")[0] for r in rows["from the start"]})
    for fam in families:
        for name, all_rs in rows.items():
            rs = [r for r in all_rs if r["task"].split("/")[0] == fam]
            k, n = sum(r["success"] for r in rs), len(rs)
            lo, hi = wilson(k, n)
            phases = phase_rates([r["subtasks"] for r in rs])
            where = {w: sum(r["closes"][w] for r in rs) for w in ("target", "handle", "elsewhere")}
            t = tracking([r["close_points"] for r in rs])
            report["summary"][f"{fam}, {name}"] = {"success_rate": k / n, "ci95": [lo, hi], "episodes": n,
                                                   "phases": phases, "policy_closes": where,
                                                   "first_close_tracking": t}  # fmt: skip
            ph = ", ".join(f"{ph} {phases[ph]:.2f}" for ph in PHASES if phases.get(ph) is not None)
            print(f"  {fam}, {name:<20} SR {k}/{n} = {k / n:.2f} [{lo:.2f}, {hi:.2f}]; reached: {ph}; the "
                  f"policy's closes at the target {where['target']}, a handle {where['handle']}, elsewhere "
                  f"{where['elsewhere']}")  # fmt: skip
            at = [c for r in rs for c in r["close_points"] if c["site"] == "target"]
            if at:
                yaws = [c["yaw_deg"] for c in at]
                miss = [1000 * float(np.linalg.norm(np.subtract(c["tcp"], c["target"]))) for c in at]
                report["summary"][f"{fam}, {name}"]["target_closes"] = {"yaw_deg": yaws, "miss_mm": miss}
                near = sum(y <= 15 for y in yaws)
                print(f"    closes at the target (n={len(at)}): median miss {np.median(miss):.0f} mm, yaw "
                      f"error median {np.median(yaws):.0f} deg ({near} within 15)")  # fmt: skip
            goals = [g for r in rs for g in r.get("goal_points") or []]
            if goals:  # a goal-head policy: does its representation hold the target's place and heading?
                yaws, miss = [g["yaw_deg"] for g in goals], [g["miss_mm"] for g in goals]
                report["summary"][f"{fam}, {name}"]["goal_head"] = {
                    "queries": len(goals), "median_yaw_deg": float(np.median(yaws)),
                    "within_15_deg": sum(y <= 15 for y in yaws), "median_miss_mm": float(np.median(miss)),
                }  # fmt: skip
                print(f"    the goal head's predicted grasp while the target's pick is next (n={len(goals)} "
                      f"queries): median miss {np.median(miss):.0f} mm, yaw error median "
                      f"{np.median(yaws):.0f} deg ({sum(y <= 15 for y in yaws)} within 15)")  # fmt: skip
            if t is not None:
                sl, ts, gs = t["slope"], t["tcp_std_mm"], t["target_std_mm"]
                print(f"    first close not at a handle, per episode (n={t['n']}): TCP on target slope x "
                      f"{sl[0]:.2f}, y {sl[1]:.2f} (1 = follows the target, 0 = goes to one place); TCP "
                      f"spread {ts[0]:.0f} / {ts[1]:.0f} mm, target spread {gs[0]:.0f} / {gs[1]:.0f} mm; "
                      f"median miss {t['median_miss_mm']:.0f} mm")  # fmt: skip
    d = sr_difference([[r["success"] for r in rows["after the handover"]]],
                      [[r["success"] for r in rows["from the start"]]])  # fmt: skip
    report["summary"]["handover_minus_start"] = list(d)
    print(
        f"  after the handover - from the start: {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}] (bootstrap, episodes)"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "handover.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
