"""Closed-loop evaluation throughput: episodes/minute of `ervla.eval.evaluate`, serial baseline vs fast path.

    .venv/bin/python benchmarks/eval.py [--tasks clearing/basic] [--episodes 2] [--num-envs 8]
                                        [--checkpoint DIR] [--size 128] [--device cpu] [--no-executors]

One policy, one task set, the same seeds; every row is measured in this run on one core (GPU rows use the
device for the policy, the simulator stays on the CPU):
  baseline        the serial path as it was: one env, all three cameras rendered, every failing episode
                  runs its whole step budget
  + cameras       only the cameras the policy consumes are rendered
  + N envs        N episodes in lockstep, their queries answered by ONE batched forward
  + early stop    the stall rule (no progress and no motion for 50 steps ends an episode)
Rows 2 and 3 must give identical records (checked and printed). Episodes per CPU-minute (this process's
CPU time) are printed beside the wall-clock rate: on a shared machine they are the figure to trust.
The policy is `--checkpoint`, or a tiny random ERVLA (T = 4, front camera, a Qwen3-VL of 2 layers) built
in a temp folder. It fails every episode, like the untrained checkpoints the issue measured: with
--action-std 0.01 it wanders about (the stall rule never fires), with 1e-4 it barely moves (it does). Then
the chunk executor modes (broker / ensemble / async, `ervla.serve.executor`) on the same tasks: episodes/min,
queries per episode, SR and PS.

    .venv/bin/python benchmarks/eval.py --threads-check [--job-threads 2]     # issue 29 item 1

instead prints episodes/min of the default evaluation (`ervla eval`'s EvalConfig: one env, early stop,
the policy's views) alone and with a busy torch job beside it (a subprocess running matmuls on
--job-threads threads), with the policy on torch's default threads (one per core of the machine: the
behaviour before `ervla.threads`) and on the threads `ervla.threads.auto_threads` picks; the ratios are the
figure. This run is not pinned: give it the cores to measure on with taskset (`taskset -c 0` on the shared
development machine: torch's default there would be 1, so the "before" rows set the machine's core count,
which is torch's default for an unpinned process).
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa llvmpipe: one rasteriser thread (we measure one core)

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from _common import pin_one_core


def tiny_policy(folder: Path, device: str, action_std: float = 0.01):
    import torch
    from transformers.utils import logging as hf_logging

    import ervla.envs.tabletop as sim
    from ervla.data.stats import DatasetStats, RunningStats
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.model.vlm.tiny import build_tiny_checkpoint, tiny_backbone_cfg
    from ervla.policy import ErvlaPolicy, PolicyConfig

    hf_logging.disable_progress_bar()
    ckpt = build_tiny_checkpoint(folder / "vlm")
    bcfg = tiny_backbone_cfg(ckpt, action_horizon=4)
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=bcfg), VLMBackbone.from_pretrained(bcfg).eval())
    env = sim.make("clearing/basic/empty_can", render_images=False)
    rng = np.random.default_rng(0)
    feats = {}
    dims = (
        ("action", env.action_space.shape[0], action_std),
        ("observation.state", env.observation_space["state"].shape[0], 0.1),
    )
    for key, d, scale in dims:
        rs = RunningStats(key, d)
        rs.update(rng.normal(0.0, scale, (200, d)))
        feats[key] = rs.result()
    proc = ErvlaProcessor.from_pretrained(
        ckpt, ProcessorConfig(views=("front",), max_image_pixels=64 * 64), 4
    )
    return ErvlaPolicy(model, proc, DatasetStats.build(feats), cfg=PolicyConfig(seed=0), device=device)


def run(policy, cfg):
    from ervla.eval import evaluate

    t0, c0 = time.perf_counter(), time.process_time()
    res = evaluate(policy, cfg)
    run.cpu_s = time.process_time() - c0  # CPU seconds of this process: robust to other load on the core
    return res, time.perf_counter() - t0


BUSY_JOB = """
import sys, torch
torch.set_num_threads(int(sys.argv[1]))
a = torch.randn(384, 384)
print("ready", flush=True)
while True:
    a = torch.tanh(a @ a)
"""


def threads_check(args) -> None:
    """Episodes/min of the default evaluation, torch's default threads vs ervla.threads, alone / beside a
    busy torch job (see the module docstring)."""
    import subprocess
    import sys

    import torch

    from ervla.eval import EvalConfig
    from ervla.eval.runner import policy_views
    from ervla.threads import auto_threads, cores_available

    before_n = os.cpu_count() or 1  # torch's default for a process that may run on every core
    print(f"cores available to this process {cores_available()} (taskset), machine {before_n}; "
          f"load average now {os.getloadavg()[0]:.2f}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        policy = tiny_policy(Path(tmp), "cpu", args.action_std)
        views = policy_views(policy)
        cfg = EvalConfig(tasks=args.tasks, episodes=args.episodes, seed=1000, image_size=(args.size,) * 2,
                         progress=False, cameras=views)  # fmt: skip
        n_eps = len(cfg.jobs())
        print(f"{n_eps} episodes of {args.tasks} with the default settings (stall rule on, views {views})")
        torch.set_num_threads(1)
        run(policy, replace(cfg, episodes=1))  # warm-up: first-call costs out of the rows
        print(f"  {'policy threads':30s} {'n':>3s} {'beside':>14s} {'ep/min':>8s} {'vs alone':>9s}  rule")
        rates = {}
        for beside in (False, True):
            job = None
            if beside:
                job = subprocess.Popen([sys.executable, "-c", BUSY_JOB, str(args.job_threads)],
                                       stdout=subprocess.PIPE, text=True)  # fmt: skip
                job.stdout.readline()  # it is computing
            try:
                for label in ("before: torch default", "after: ervla.threads auto"):
                    if label.startswith("before"):
                        n, why = before_n, "one per core of the machine"
                    else:
                        n, why = auto_threads()
                    torch.set_num_threads(n)
                    _, dt = run(policy, cfg)
                    rate = 60 * n_eps / dt
                    rates[label, beside] = rate
                    ref = rates.get((label, False), rate)
                    where = f"{args.job_threads}-thread job" if beside else "alone"
                    print(f"  {label:30s} {n:3d} {where:>14s} {rate:8.2f} {rate / ref:8.2f}x  {why}")
            finally:
                if job is not None:
                    job.kill()
                    job.wait()
        b, a = rates["before: torch default", True], rates["after: ervla.threads auto", True]
        print(f"beside the job: after / before = {a / b:.2f}x episodes per minute")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="clearing/basic", help="tasks to evaluate (ervla eval --tasks)")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task")
    ap.add_argument("--num-envs", type=int, default=8, help="lockstep environments of the fast path")
    ap.add_argument(
        "--checkpoint", type=Path, default=None, help="policy folder (default: a tiny random ERVLA)"
    )
    ap.add_argument("--size", type=int, default=128, help="rendered image height and width")
    ap.add_argument("--device", default="cpu", help="torch device of the policy")
    ap.add_argument("--no-executors", action="store_true", help="skip the chunk-executor comparison")
    ap.add_argument("--exec-episodes", type=int, default=1, help="episodes per task of the executor rows")
    ap.add_argument(
        "--action-std", type=float, default=0.01,
        help="tiny policy: action std of its stats (0.01 wanders about; 1e-4 barely moves, so it stalls)",
    )  # fmt: skip
    ap.add_argument(
        "--threads-check",
        action="store_true",
        help="only the thread comparison: default vs ervla.threads, alone / beside a torch job",
    )
    ap.add_argument("--job-threads", type=int, default=2, help="--threads-check: threads of the busy job")
    args = ap.parse_args()
    if args.threads_check:
        return threads_check(args)
    print(pin_one_core())
    import torch

    torch.set_num_threads(1)
    from ervla.eval import EvalConfig
    from ervla.eval.runner import policy_views

    with tempfile.TemporaryDirectory() as tmp:
        if args.checkpoint is not None:
            from ervla.policy import ErvlaPolicy

            policy = ErvlaPolicy.load(args.checkpoint, device=args.device)
        else:
            policy = tiny_policy(Path(tmp), args.device, args.action_std)
        views = policy_views(policy) or ("front", "side", "wrist")
        size = (args.size, args.size)
        base = EvalConfig(tasks=args.tasks, episodes=args.episodes, seed=1000, image_size=size,
                          progress=False, stall_steps=0, cameras=None)  # fmt: skip
        n_eps = len(base.jobs())
        print(f"{n_eps} episodes of {args.tasks} ({args.size}px), policy views {views}, device {args.device}")
        rows = [
            ("baseline: serial, all cameras, full budget", base),
            (f"+ cameras: only {','.join(views)}", replace(base, cameras=views)),
            (
                f"+ {args.num_envs} envs, one batched forward",
                replace(base, cameras=views, num_envs=args.num_envs),
            ),
            (
                "+ early stop (stall_steps=50)",
                replace(base, cameras=views, num_envs=args.num_envs, stall_steps=50),
            ),
        ]
        results = []
        base_rate = base_cpu = None
        print(
            f"  {'configuration':46s} {'ep/min':>8s} {'speed-up':>9s} {'ep/CPU-min':>10s} {'speed-up':>9s} "
            f"{'steps':>7s} {'queries':>8s}  SR    PS"
        )
        for name, cfg in rows:
            res, dt = run(policy, cfg)
            rate = 60 * n_eps / dt
            base_rate = base_rate or rate
            cpu_rate = 60 * n_eps / run.cpu_s
            base_cpu = base_cpu or cpu_rate
            s = res.summary()["overall"]
            steps, queries = sum(r.steps for r in res.records), sum(r.queries for r in res.records)
            print(f"  {name:46s} {rate:8.2f} {rate / base_rate:8.2f}x {cpu_rate:10.2f} "
                  f"{cpu_rate / base_cpu:8.2f}x {steps:7d} {queries:8d}  "
                  f"{s['success_rate']:.2f}  {s['progress_score']:.2f}")  # fmt: skip
            results.append(res)
        same = [(r.task_id, r.seed, r.steps, r.queries, r.success) for r in results[1].records] == [
            (r.task_id, r.seed, r.steps, r.queries, r.success) for r in results[2].records
        ]
        print(f"  lockstep records identical to serial ones: {same}")
        stops = {}
        for r in results[3].records:
            stops[r.stop] = stops.get(r.stop, 0) + 1
        mean_steps = np.mean([r.steps for r in results[3].records])
        print(f"  early stop: episodes ended by {stops}; mean steps {mean_steps:.0f}")
        if args.no_executors:
            return
        print(f"chunk executors on {args.tasks} (serial, one env, early stop on, policy views only):")
        print(f"  {'mode':28s} {'ep/min':>8s} {'queries/ep':>10s} {'steps/ep':>9s}  SR    PS")
        modes = [("broker, execute_steps=4", "broker", None), ("broker, execute_steps=2", "broker", 2),
                 ("ensemble, every step", "ensemble", None), ("ensemble, every 2 steps", "ensemble", 2),
                 ("async, execute_steps=2", "async", None)]  # fmt: skip
        for name, mode, k in modes:
            cfg = replace(base, episodes=args.exec_episodes, cameras=views, stall_steps=50, executor=mode,
                          execute_steps=k)  # fmt: skip
            res, dt = run(policy, cfg)
            n_eps = len(cfg.jobs())
            s = res.summary()["overall"]
            q = np.mean([r.queries for r in res.records])
            st = np.mean([r.steps for r in res.records])
            print(f"  {name:28s} {60 * n_eps / dt:8.2f} {q:10.1f} {st:9.1f}  {s['success_rate']:.2f}  "
                  f"{s['progress_score']:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
