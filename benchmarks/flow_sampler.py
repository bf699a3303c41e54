"""Why is the flow head weaker as a sample (noise 1) than as the ODE from zero noise? An open-loop split.

    python benchmarks/flow_sampler.py --checkpoint runs/learning/random/train/checkpoints/latest \\
        --held-out runs/learning/random/held_out/corpus

For held-out demonstration frames, K flow samples per frame (one noise draw each) at every noise scale and
number of Euler steps asked for, and the choice head once. Printed per setting, on the position dims in mm per
step of the first --chunk actions (raw action units, as `benchmarks/learning.py` reports):

  - sample MAE: the error of one sample (what a closed loop executes);
  - mean-of-K MAE: the error of the average of the K samples (the learned conditional mean, nearly);
  - the squared-error split E|s - y|^2 = |s_bar - y|^2 + E|s - s_bar|^2 (exact for the empirical mean s_bar):
    "bias^2" and "spread^2";
  - calibration = spread^2 / bias^2, the samples' own spread against the error of their mean. An honest
    sampler of an uncertain posterior puts the truth where another sample would land, so the ratio is ~1
    (and a sample's squared error is ~2x its mean's: the price of sampling, not a defect); > 1 means the
    samples spread more than the model is actually wrong (a sampler or training defect: too few steps, a time
    distribution that under-trains the noisy end); < 1 overconfident.

`--closed-loop all,pos,rot,grip` then asks which action dims' sampling noise costs the closed loop: the flow
head at noise scale 1 with the initial noise kept only on those dims (zero elsewhere: there the sample is
the ODE's), on `benchmarks/learning.py`'s closed-loop protocol for the random target (clearing/basic,
layout spread 1, execute 4 of 8, the work folder's recorded seeds), so "all" reproduces its noise-1 row and
"none" its noise-0 row.

Nothing is trained: it reads one checkpoint. Run it on a checkpoint of `benchmarks/learning.py`.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

log = logging.getLogger("flow_sampler")


def frames(corpus, per_episode: int, chunk: int, seed: int = 0) -> list[tuple[int, int]]:
    """(episode, t) pairs: `per_episode` frames of each episode with a whole `chunk` of ground truth ahead."""
    rng = np.random.default_rng(seed)
    out = []
    for e in range(corpus.num_episodes):
        T = len(corpus.episode_arrays(e)[0])
        if chunk >= T:
            continue
        for t in rng.choice(T - chunk, size=min(per_episode, T - chunk), replace=False):
            out.append((e, int(t)))
    return out


def decompose(samples: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """samples (F, K, H, 3), truth (F, H, 3) in metres -> per-step figures in mm (MAE) and mm^2 (splits)."""
    mean = samples.mean(1)
    mm = 1000.0
    sq = ((samples - truth[:, None]) * mm) ** 2
    bias2 = ((mean - truth) * mm) ** 2
    spread2 = ((samples - mean[:, None]) * mm) ** 2
    # per action step: squared norms over xyz, averaged over frames, samples and steps
    e2, b2, s2 = sq.sum(-1).mean(), bias2.sum(-1).mean(), spread2.sum(-1).mean()
    return {
        "sample_mae_mm": float(np.abs(samples - truth[:, None]).mean() * mm),
        "mean_mae_mm": float(np.abs(mean - truth).mean() * mm),
        "sample_sq_mm2": float(e2),
        "bias_sq_mm2": float(b2),
        "spread_sq_mm2": float(s2),
        "calibration": float(s2 / b2) if b2 > 0 else float("nan"),
    }


# the leading action dims of learn-cpu's 7-d arm (the padded tail carries no real action)
DIM_GROUPS = {
    "all": range(0, 7),
    "none": range(0),
    "pos": range(0, 3),
    "rot": range(3, 6),
    "grip": range(6, 7),
}


def closed_loop_mask(ckpt: Path, mask: str, per_task: int) -> dict:
    """The flow head at noise 1 with its initial noise zeroed outside `mask`'s dims, closed loop on
    learning.py's random-target protocol and the work folder's recorded seeds -> SR, interval, progress."""
    import json

    import torch

    from ervla.eval.config import EvalConfig
    from ervla.eval.metrics import wilson
    from ervla.eval.runner import evaluate
    from ervla.policy import ErvlaPolicy, read_saved_config

    keep = sorted({d for part in mask.split("+") for d in DIM_GROUPS[part]})

    class MaskedNoise(ErvlaPolicy):
        """A diagnostic only: noise 1 on the kept dims, the noise mean (0) on the others."""

        def _noise(self, ep):
            z = super()._noise(ep)
            m = torch.zeros(z.shape[-1], dtype=z.dtype)
            m[keep] = 1.0
            return z * m

    work = ckpt.parents[2]  # <out>/train/checkpoints/step-N -> <out>
    seed = json.loads((work / "eval_seed.json").read_text())["seed"]
    cfg = EvalConfig(tasks="clearing/basic", episodes=per_task, seed=seed, layout_spread=1.0,
                     cameras=("front", "wrist"), execute_steps=4, num_envs=8, progress=True)  # fmt: skip
    policy = MaskedNoise.load(ckpt, cfg=replace(read_saved_config(ckpt), noise_scale=1.0, head="flow"))
    records = evaluate(policy, cfg).records
    n, k = len(records), sum(r.success for r in records)
    return {"mask": mask, "dims": keep, "success_rate": k / n, "successes": k, "episodes": n,
            "ci95": wilson(k, n), "progress": float(np.mean([r.max_progress for r in records])),
            "eval_seed": seed}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="a checkpoint folder, run folder or 'latest'"
    )
    p.add_argument("--held-out", required=True,
                   help="corpus of held-out demonstrations (learning.py's <out>/held_out)")  # fmt: skip
    p.add_argument("--samples", type=int, default=8, help="flow samples (noise draws) per frame")
    p.add_argument("--frames", type=int, default=6, help="frames per held-out episode")
    p.add_argument("--chunk", type=int, default=8, help="leading actions of each chunk compared")
    p.add_argument("--noise-scales", default="1,0.5,0", help="noise scales judged, joined by ','")
    p.add_argument("--num-steps", default="10", help="Euler step counts judged, joined by ',' (10 = pi0's)")
    p.add_argument("--closed-loop", default="",
                   help="noise masks judged closed loop, joined by ',': all, none, pos, rot, grip, or "
                        "'+' of them")  # fmt: skip
    p.add_argument("--episodes", type=int, default=12, help="closed-loop episodes per task (5 tasks)")
    p.add_argument("--skip-open-loop", action="store_true", help="only the closed-loop masks")
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = p.parse_args()
    from _common import number_list  # this script's folder is on sys.path when it runs

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        scales, steps = number_list(args.noise_scales), number_list(args.num_steps, int)
    except ValueError:
        p.error("--noise-scales / --num-steps: numbers joined by ',' (1,0.5,0 / 5,10,20)")
    if not scales or min(scales) < 0 or not steps or min(steps) < 1 or args.samples < 2:
        p.error("--noise-scales >= 0, --num-steps >= 1, --samples >= 2")

    from ervla.data.corpus import Corpus
    from ervla.policy import ErvlaPolicy, read_saved_config
    from ervla.train.checkpoint import resolve_checkpoint

    ckpt = args.checkpoint
    if not (ckpt / "policy.json").exists():
        ckpt = resolve_checkpoint("latest", ckpt)
    masks = [m.strip() for m in args.closed_loop.split(",") if m.strip()]
    for m in masks:
        if any(part not in DIM_GROUPS for part in m.split("+")):
            p.error(f"--closed-loop {m!r}: use {', '.join(DIM_GROUPS)} or '+' of them (pos+rot)")
    closed = {m: closed_loop_mask(ckpt, m, args.episodes) for m in masks}
    for m, r in closed.items():
        print(f"  closed loop, flow at noise 1 on [{m}] dims: SR {r['success_rate']:.2f} "
              f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] ({r['successes']}/{r['episodes']}), "
              f"max progress {r['progress']:.2f}")  # fmt: skip
    if args.skip_open_loop:
        if args.out:
            from ervla.io_utils import atomic_write_json

            atomic_write_json(args.out, {"checkpoint": str(ckpt), "closed_loop": closed}, indent=2)
        return
    ho = Corpus(args.held_out)
    saved = read_saved_config(ckpt)  # its snapping / clipping kept; only the head and sampler change
    base = ErvlaPolicy.load(ckpt, cfg=replace(saved, head="choice"))
    views = base.views
    picks = frames(ho, args.frames, args.chunk)
    obs, truth = [], []
    for e, t in picks:
        actions, states = ho.episode_arrays(e)
        f = ho.frame(int(ho.offsets[e] + t), views)
        obs.append({"images": f["images"], "instruction": f["instruction"], "state": states[t]})
        truth.append(actions[t : t + args.chunk, :3])
    truth = np.stack(truth)

    def run(policy, k: int) -> np.ndarray:
        out = np.empty((len(obs), k, args.chunk, 3))
        for i, o in enumerate(obs):
            for j in range(k):
                policy.reset(episode_seed=j)  # one noise draw per sample, the same draws for every setting
                out[i, j] = policy.infer(o)["actions"][: args.chunk, :3]
        return out

    rows = {"choice head": decompose(run(base, 2), truth)}  # deterministic: its two "samples" agree
    for n in steps:
        for s in scales:
            pol = ErvlaPolicy.load(ckpt, cfg=replace(saved, head="flow", noise_scale=s, num_steps=n))
            k = args.samples if s > 0 else 2
            rows[f"flow, noise {s:g}, {n} steps"] = decompose(run(pol, k), truth)
            log.info("done: noise %g, %d steps", s, n)
    print(f"\nflow sampler, {ckpt} on {len(picks)} held-out frames of {ho.num_episodes} episodes, "
          f"{args.samples} samples each; first {args.chunk} actions, position, per step")  # fmt: skip
    print(f"  {'setting':28s} {'sample MAE':>11s} {'mean-of-K MAE':>14s} {'E|s-y|^2':>10s} {'bias^2':>9s} "
          f"{'spread^2':>9s} {'spread^2/bias^2':>16s}")  # fmt: skip
    for name, r in rows.items():
        print(f"  {name:28s} {r['sample_mae_mm']:8.2f} mm {r['mean_mae_mm']:11.2f} mm "
              f"{r['sample_sq_mm2']:10.2f} {r['bias_sq_mm2']:9.2f} {r['spread_sq_mm2']:9.2f} "
              f"{r['calibration']:16.2f}")  # fmt: skip
    if args.out:
        from ervla.io_utils import atomic_write_json

        atomic_write_json(args.out, {"checkpoint": str(ckpt), "frames": len(picks), "samples": args.samples,
                                     "chunk": args.chunk, "rows": rows, "closed_loop": closed},
                          indent=2)  # fmt: skip
        print(f"  figures: {args.out}")


if __name__ == "__main__":
    main()
