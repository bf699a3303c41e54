"""Success under inference latency: SR and seam jerk against the delay D for the chunk executors (broker,
ensemble, async, rtc) on a checkpoint that succeeds (issue 30 item 3).

    python benchmarks/latency.py --checkpoint runs/retention/full-s0/train/checkpoints/step-00000800
    python benchmarks/latency.py --checkpoint CKPT --delays 0,200,400 --executors broker,rtc --episodes 5

Every cell is `ervla eval --latency-ms D --executor E` on the same episodes: while the policy thinks for
d = ceil(D / control period) steps the env keeps executing the previous chunk, and the new chunk takes
effect d steps after the observation it was asked with (`ervla.eval.runner`). The default protocol is the
one the learn-cpu checkpoints of benchmarks/retention.py were judged with: clearing/basic/red_can at layout
spread 0, the start jittered by 3 mm (robot_init=0.03), the front and wrist cameras, 4 actions per chunk,
unseen seeds from 100000. Seam jerk: the mean over episodes of each episode's mean ||a_s - 2 a_(s-1) +
a_(s-2)|| over the arm dims at its chunk seams (`EpisodeRecord.seam_jerk`, action units): how hard the
motion kinks where one chunk hands over to the next. With --head flow, rtc inpaints the committed prefix
(`ervla.model.ervla.rtc`); with --head choice it picks the candidate most consistent with it.

Recorded (2026-12-24, one shared core, the checkpoint of benchmarks/retention.py's full / 0 row, 3
episodes per cell): docs/results/benchmarks.md, "Success under latency".
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

log = logging.getLogger("latency")

EXECUTORS = ("broker", "ensemble", "async", "rtc")


def run_cell(policy, executor: str, delay_ms: float, args: argparse.Namespace) -> dict:
    """One executor at one delay: SR with its 95% Wilson interval, mean seam jerk, mean steps, wall time."""
    from ervla.envs.tabletop.world import ControlConfig
    from ervla.eval.config import EvalConfig
    from ervla.eval.metrics import wilson
    from ervla.eval.runner import evaluate

    cfg = EvalConfig(
        tasks=args.tasks,
        episodes=args.episodes,
        seed=args.seed,
        layout_spread=args.layout_spread,
        perturbations=args.perturbations,
        cameras=("front", "wrist"),
        execute_steps=args.execute_steps,
        executor=executor,
        latency_ms=delay_ms,
        progress=False,
    )
    t0 = time.perf_counter()
    recs = evaluate(policy, cfg).records
    n, k = len(recs), sum(r.success for r in recs)
    jerks = [r.seam_jerk for r in recs if r.seam_jerk is not None]
    return {
        "executor": executor,
        "latency_ms": delay_ms,
        "latency_steps": cfg.latency_steps(ControlConfig().control_hz),  # the tabletop's rate
        "episodes": n,
        "success_rate": k / n,
        "ci95": list(wilson(k, n)),
        "seam_jerk": sum(jerks) / len(jerks) if jerks else None,
        "steps": sum(r.steps for r in recs) / n,
        "wall_s": time.perf_counter() - t0,
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| executor | D (ms) | d (steps) | SR [95% CI] | seam jerk | steps | wall s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["ci95"]
        jerk = "-" if r["seam_jerk"] is None else f"{r['seam_jerk']:.4f}"
        lines.append(
            f"| {r['executor']} | {r['latency_ms']:g} | {r['latency_steps']} | {r['success_rate']:.2f} "
            f"[{lo:.2f}, {hi:.2f}] | {jerk} | {r['steps']:.0f} | {r['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="policy folder (a learn-cpu checkpoint)")
    p.add_argument("--head", choices=("choice", "flow"), default="choice", help="action head to act with")
    p.add_argument("--noise-scale", type=float, default=None, help="flow noise temperature (flow head)")
    p.add_argument("--delays", default="0,200,400", help="inference delays D in ms, joined by ','")
    p.add_argument("--executors", default=",".join(EXECUTORS), help="executors to compare, joined by ','")
    p.add_argument("--episodes", type=int, default=3, help="episodes per executor and delay")
    p.add_argument("--seed", type=int, default=100_000, help="episode j uses seed + j (unseen in training)")
    p.add_argument("--tasks", default="clearing/basic/red_can", help="tasks (ervla eval --tasks)")
    p.add_argument("--layout-spread", type=float, default=0.0, help="object placement (0 = fixed layout)")
    p.add_argument("--perturbations", default="robot_init=0.03", help="perturbation setting of every episode")
    p.add_argument("--execute-steps", type=int, default=4, help="actions per chunk (ensemble: query period)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    import torch

    from ervla.policy import ErvlaPolicy, read_saved_config, with_flags

    torch.set_num_threads(args.threads)
    bad = [e for e in args.executors.split(",") if e not in EXECUTORS]
    if bad:
        p.error(f"--executors {','.join(bad)}: unknown; use some of {','.join(EXECUTORS)}")
    # --head / --noise-scale over the checkpoint's saved PolicyConfig (its snapping / clipping kept)
    policy = ErvlaPolicy.load(args.checkpoint, cfg=with_flags(read_saved_config(args.checkpoint), args))
    rows = []
    for delay in (float(d) for d in args.delays.split(",")):
        for executor in args.executors.split(","):
            rows.append(run_cell(policy, executor, delay, args))
            r = rows[-1]
            log.info("%s D=%g ms: SR %.2f, seam jerk %s (%.0f s)", executor, delay, r["success_rate"],
                     r["seam_jerk"], r["wall_s"])  # fmt: skip
    print(f"{args.checkpoint} ({args.head} head), {args.episodes} episodes per cell, seeds {args.seed}+")
    print(table(rows))
    if args.out is not None:
        from ervla.io_utils import atomic_write_json

        atomic_write_json(args.out, {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows})


if __name__ == "__main__":
    main()
