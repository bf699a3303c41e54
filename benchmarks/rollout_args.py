"""The flags and policy loading that the per-episode diagnostics share (benchmarks/grasp_attempts.py,
benchmarks/handover.py): a checkpoint acted with one head, on episodes from a drawn or given seed."""

from __future__ import annotations

import argparse
import random
from dataclasses import replace
from pathlib import Path


def add_rollout_args(p: argparse.ArgumentParser) -> None:
    """--checkpoint, --episodes, --seed, --task-seeds, --head, --noise-scale, --execute, --out."""
    p.add_argument("--checkpoint", type=Path, required=True, help="a policy or training checkpoint folder")
    p.add_argument("--episodes", type=int, default=6, help="episodes per task")
    p.add_argument("--seed", type=int, default=None, help="first episode seed (default: drawn, recorded)")
    from ervla.eval.config import TASK_SEED_MODES

    p.add_argument(
        "--task-seeds",
        choices=TASK_SEED_MODES,
        default="distinct",
        help="distinct: task k runs seeds seed + k * episodes + j (layouts of its own); shared: every task "
        "seed + j (the protocol before 2026-12-25: one seed placed the target alike in every task)",
    )
    p.add_argument("--head", choices=("flow", "choice"), default="flow")
    p.add_argument("--noise-scale", type=float, default=0.0)
    p.add_argument("--execute", type=int, default=4, help="actions executed per chunk")
    p.add_argument("--out", type=Path, required=True)


def load_rollout_policy(args: argparse.Namespace):
    """(the checkpoint's policy acting with --head / --noise-scale over its saved settings, the first episode
    seed: --seed, else drawn from [1e6, 1e9) so no fixed range is tuned on)."""
    from ervla.policy import ErvlaPolicy, read_saved_config

    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(10**6, 10**9)
    saved = read_saved_config(args.checkpoint)
    policy = ErvlaPolicy.load(
        args.checkpoint, cfg=replace(saved, head=args.head, noise_scale=args.noise_scale)
    )
    return policy, seed
