"""Do the actions follow the CoT? Swap a frame's CoT for the CoT of another phase of the same episode and
measure how far the chunk moves toward that phase's actions.

Why: the paper argues that action-related CoT fields (Movement, Point trajectory) help because the action
head reads them ("effective embodied CoT should connect semantic understanding to executable motion"), and
that the DiT reads cleaner semantic memory. A success rate cannot show whether a policy's actions are
conditioned on its CoT at all; this measures it directly, for any checkpoint trained with CoT (ERVLA or
the AR CoT+FAST baseline), through the policy's given-CoT path (`ErvlaPolicy.infer(cot=...)`).

Protocol: frames i of a corpus whose annotations hold the checkpoint's CoT fields; for each, j = another
phase of the same episode (t + T/2, as `benchmarks/learning.py`'s image swap). Both CoTs are the
annotations' ground truth, serialized with the checkpoint's own `cot_fields`. Per pair:

    own      = chunk(observation i, CoT i)
    swapped  = chunk(observation i, CoT j)      (only the text changed)
    imaged   = chunk(observation i with frame j's images, CoT i)   (only the images changed)
    follow   = <swapped - own, y_j - y_i> / |y_j - y_i|^2          over the first `--steps` actions' position

y the ground-truth chunks. follow is 0 when the chunk ignores the text, 1 when swapping the text alone
moves it all the way to the other phase's actions; the same projection for `imaged` says how much the
images move it. Printed with a bootstrap 95% interval over frames; ERVLA's flow head at noise 0 (the ODE),
so the difference is the text's, not a noise draw's.

    .venv/bin/python benchmarks/cot_following.py --corpus runs/study/fields/data/corpus
        --checkpoint runs/study/fields/runs/movement/seed-0
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np

log = logging.getLogger("cot_following")


def projection(delta: np.ndarray, gap: np.ndarray) -> float:
    """<delta, gap> / |gap|^2: how much of `gap` (the ground truth's change) `delta` (the chunk's) covers."""
    g = float(np.dot(gap.ravel(), gap.ravel()))
    return float(np.dot(delta.ravel(), gap.ravel()) / g)


def bootstrap(x: list[float], n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean and a percentile-bootstrap 95% interval over the items of x."""
    a = np.asarray(x, dtype=np.float64)
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, len(a), (n, len(a)))].mean(1)
    return float(a.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_differences(results: list[dict]) -> dict[str, dict]:
    """Each later checkpoint minus the first, frame pair by frame pair ({checkpoint: {"follow_text",
    "follow_images": (mean, lo, hi)}}), for those measured on the same pairs (one corpus and --seed give
    the same frames to every checkpoint); pairs differ only where a checkpoint skipped some."""
    if len(results) < 2:
        return {}

    def keys(r: dict) -> list[tuple]:
        return [(x["episode"], x["t"], x["u"]) for x in r["rows"]]

    first, out = results[0], {}
    for r in results[1:]:
        if keys(r) != keys(first):
            log.warning("%s was measured on other frame pairs than %s: no paired difference",
                        r["checkpoint"], first["checkpoint"])  # fmt: skip
            continue
        out[r["checkpoint"]] = {
            k: bootstrap([b[k] - a[k] for a, b in zip(first["rows"], r["rows"], strict=True)])
            for k in ("follow_text", "follow_images")
        }
    return out


def follow(
    checkpoint: Path, corpus: Path, frames: int, steps: int, seed: int, min_gap_mm: float, head: str = "flow"
) -> dict:
    """The swap measurements of one checkpoint on `frames` frames of `corpus` (module docstring); head: the
    ERVLA head whose chunk is compared ("flow": the DiT at noise 0, or the AR model's FAST chunk; "choice":
    the choice branch's best-scored candidate)."""
    from ervla.data.shards import Corpus
    from ervla.model.vlm.processor import serialize_cot
    from ervla.policy import ErvlaPolicy, read_saved_config
    from ervla.train.checkpoint import resolve_checkpoint

    ckpt = resolve_checkpoint("latest", checkpoint) if (checkpoint / "checkpoints").is_dir() else checkpoint
    saved = read_saved_config(ckpt)
    # the flow head (the AR model's FAST chunk) at noise 0: the chunk changes only with what is swapped
    cfg = replace(saved, mode="cot", head=head, noise_scale=0.0, clip_actions=False, max_cot_tokens=4096)
    policy = ErvlaPolicy.load(ckpt, cfg=cfg)
    if not policy.model.cfg.cot:
        raise SystemExit(f"{ckpt}: trained without CoT (model.cot=false); nothing to swap")
    fields = tuple(policy.processor.cfg.cot_fields)
    views = list(policy.observation.views) if policy.observation.views else None
    c = Corpus(corpus)
    rng = np.random.default_rng(seed)
    rows: list[dict] = []
    skipped = {"no annotation": 0, "same text": 0, "small gap": 0}
    order = rng.permutation(c.num_episodes)
    per_episode = max(1, -(-frames // max(1, c.num_episodes)))
    for e in order:
        actions, states = c.episode_arrays(int(e))
        T = len(actions)
        if 2 * steps >= T:
            continue
        for t in rng.choice(T - steps, size=min(per_episode, T - steps), replace=False):
            if len(rows) >= frames:
                break
            t, u = int(t), int((int(t) + T // 2) % (T - steps))
            fi = c.frame(int(c.offsets[e] + t), views)
            fj = c.frame(int(c.offsets[e] + u), views)
            ti, tj = serialize_cot(fi["cot"], fields), serialize_cot(fj["cot"], fields)
            if not ti or not tj:
                skipped["no annotation"] += 1
                continue
            if ti == tj:
                skipped["same text"] += 1
                continue
            yi, yj = actions[t : t + steps, :3], actions[u : u + steps, :3]
            if 1000 * np.abs(yj - yi).mean() < min_gap_mm:
                skipped["small gap"] += 1
                continue
            obs = {"images": fi["images"], "instruction": fi["instruction"], "state": states[t]}

            def chunk(o: dict, text: str) -> np.ndarray:
                policy.reset()
                return policy.infer(o, cot=text)["actions"][:steps, :3]

            own = chunk(obs, ti)
            swapped = chunk(obs, tj)
            imaged = chunk({**obs, "images": fj["images"]}, ti)
            rows.append(
                {
                    "episode": int(e),
                    "t": t,
                    "u": u,
                    "follow_text": projection(swapped - own, yj - yi),
                    "follow_images": projection(imaged - own, yj - yi),
                    "text_change_mm": float(1000 * np.abs(swapped - own).mean()),
                    "image_change_mm": float(1000 * np.abs(imaged - own).mean()),
                    "gap_mm": float(1000 * np.abs(yj - yi).mean()),
                    "own_error_mm": float(1000 * np.abs(own - yi).mean()),
                }
            )
        if len(rows) >= frames:
            break
    # knowledge truncation (ERVLA only): on or off, the DiT reads the CoT (the semantic prefix holds it);
    # off, it reads the control-query turn after it too
    ervla = policy.model.cfg.model_type == "ervla"
    truncation = bool(policy.model.cfg.knowledge_truncation) if ervla else None
    if not rows:
        raise SystemExit(f"{corpus}: no frame pair with two different annotated CoTs ({skipped})")
    out = {"checkpoint": str(ckpt), "cot_fields": list(fields), "model_type": policy.model.cfg.model_type,
           "head": head, "knowledge_truncation": truncation,
           "pairs": len(rows), "skipped": skipped, "steps": steps, "rows": rows}  # fmt: skip
    for key in ("follow_text", "follow_images"):
        out[key] = bootstrap([r[key] for r in rows])
    for key in ("text_change_mm", "image_change_mm", "gap_mm", "own_error_mm"):
        out[key] = float(np.mean([r[key] for r in rows]))
    return out


def kt(result: dict) -> str:
    """', KT on' / ', KT off' for an ERVLA result (knowledge truncation: the DiT reads images, instruction
    and CoT, not the control-query turn after them), '' for a model without the switch."""
    on = result.get("knowledge_truncation")
    return "" if on is None else f", KT {'on' if on else 'off'}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--checkpoint",
        type=Path,
        nargs="+",
        required=True,
        help="policy folders or training run folders (their latest checkpoint), with CoT",
    )
    p.add_argument("--corpus", type=Path, required=True, help="shard folder whose frames hold annotations")
    p.add_argument("--frames", type=int, default=48, help="frame pairs per checkpoint")
    p.add_argument("--steps", type=int, default=8, help="actions of each chunk compared")
    p.add_argument("--seed", type=int, default=0, help="which frames")
    p.add_argument(
        "--min-gap-mm",
        type=float,
        default=1.0,
        help="skip pairs whose ground-truth chunks differ less than this (mm per step)",
    )
    p.add_argument("--head", choices=("flow", "choice"), default="flow",
                   help="the chunk compared: the DiT's flow at noise 0 (AR: its FAST chunk), or the choice "
                        "branch's best-scored candidate")  # fmt: skip
    p.add_argument("--out", type=Path, help="write every measurement here (JSON)")
    args = p.parse_args()
    if args.frames < 2 or args.steps < 1:
        p.error("--frames must be >= 2 and --steps >= 1")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    results = [
        follow(c, args.corpus, args.frames, args.steps, args.seed, args.min_gap_mm, args.head)
        for c in args.checkpoint
    ]
    print(
        f"\nCoT following: {args.corpus}, {args.frames} frame pairs per checkpoint (another phase of "
        f"the same episode), first {args.steps} actions, position; 95% bootstrap intervals over frames"
    )
    print(f"  {'checkpoint':<58} {'fields':<36} {'text swap follows':>24} {'image swap follows':>24}"
          f"  {'text / image / gt change mm':>28}")  # fmt: skip
    for r in results:
        ft, fi = r["follow_text"], r["follow_images"]
        print(f"  {r['checkpoint'][-58:]:<58} {','.join(r['cot_fields'])[:36]:<36} "
              f"{ft[0]:+.2f} [{ft[1]:+.2f}, {ft[2]:+.2f}]".rjust(24) + " "
              + f"{fi[0]:+.2f} [{fi[1]:+.2f}, {fi[2]:+.2f}]".rjust(24)
              + f"  {r['text_change_mm']:.2f} / {r['image_change_mm']:.2f} / {r['gap_mm']:.2f}"
              + f"  ({r['pairs']} pairs; {r['model_type']}, {r['head']} head{kt(r)})")  # fmt: skip
    diffs = paired_differences(results)
    if diffs:
        print("  paired differences against the first checkpoint (the same frame pairs; 95% bootstrap):")
    for name, d in diffs.items():
        ft, fi = d["follow_text"], d["follow_images"]
        print(f"    {name[-58:]:<58} text {ft[0]:+.2f} [{ft[1]:+.2f}, {ft[2]:+.2f}]   "
              f"images {fi[0]:+.2f} [{fi[1]:+.2f}, {fi[2]:+.2f}]")  # fmt: skip
    if args.out is not None:
        from ervla.io_utils import atomic_write_json

        given = {k: str(v) for k, v in vars(args).items()}
        atomic_write_json(args.out, {"results": results, "differences": diffs, "args": given})
        print(f"  wrote {args.out}")


if __name__ == "__main__":
    main()
