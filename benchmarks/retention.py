"""Knowledge retention: what action training does to what the VLM knew (paper: knowledge truncation /
insulation keep it; the end-to-end No-Choice variant forgets most).

    python benchmarks/retention.py --vlm runs/vlm   # rows full, no-choice, no-choice-insulation
    python benchmarks/retention.py --vlm runs/vlm --rows full,full+vqa --seeds 0,1,2 --steps 800 --episodes 10
    python benchmarks/retention.py --vlm runs/vlm --rows full --set optim.vlm_lr_scale=0.1   # a slower VLM

For every row (an ablation of `ervla.train.config.ABLATIONS`; a '+vqa' suffix co-trains the pre-training's
knowledge questions at --vqa-weight beside the actions, LM loss only) and seed: train
learn-cpu on the fixed-layout task (clearing/basic/red_can, 8 demonstrations, as benchmarks/learning.py
--target fixed) starting from the pre-trained VLM of `ervla vlm pretrain` (its `backbone/` folder), then
  - evaluate that checkpoint's VLM on the pre-training's held-out knowledge splits (scenes, compositions):
    short-answer accuracy and mean answer NLL, on the same questions as the VLM before action training,
    with the paired difference and a 95% bootstrap interval over questions;
  - run the closed loop on unseen seeds (start jittered by 3 mm so episodes are independent): the choice
    head where the row has one, and the flow head at noise 0.
Every stage is cached under --out (a rerun only does what is missing); results go to <out>/retention.json.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

log = logging.getLogger("retention")


def _rows() -> dict[str, tuple[str, ...]]:
    """Row name -> learn-cpu overrides: the paper's ablations (`ervla.train.config.ABLATIONS`, the one table
    `ervla train --ablation` and the studies read) plus choice with knowledge insulation."""
    from ervla.train.config import ABLATIONS

    return {**ABLATIONS, "full-insulation": ("model.knowledge_insulation=true",)}


def closed_loop(ckpt: Path, heads: dict[str, dict], episodes: int, cache: Path) -> dict:
    from ervla.eval.config import EvalConfig
    from ervla.eval.metrics import wilson
    from ervla.eval.runner import evaluate
    from ervla.io_utils import atomic_write_json
    from ervla.policy import ErvlaPolicy, PolicyConfig

    if cache.is_file():
        return json.loads(cache.read_text())
    cfg = EvalConfig(
        tasks="clearing/basic/red_can",
        episodes=episodes,
        seed=100_000,
        layout_spread=0.0,
        perturbations="robot_init=0.03",
        cameras=("front", "wrist"),
        execute_steps=4,
        num_envs=min(8, episodes),
        progress=False,
    )
    out = {}
    for name, h in heads.items():
        r = evaluate(ErvlaPolicy.load(ckpt, cfg=PolicyConfig(**h)), cfg)
        n, k = len(r.records), sum(x.success for x in r.records)
        out[name] = {"success_rate": k / n, "ci95": wilson(k, n), "episodes": n}
    atomic_write_json(cache, out, indent=None)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--vlm", type=Path, required=True, help="an `ervla vlm pretrain` folder (backbone/, corpora/)"
    )
    p.add_argument(
        "--rows",
        default="full,no-choice,no-choice-insulation",
        help="rows joined by ',': an ablation of ervla.train.config.ABLATIONS or full-insulation, "
        "each optionally with a '+vqa' suffix",
    )
    p.add_argument("--seeds", default="0", help="training seeds joined by ','")
    p.add_argument("--steps", type=int, default=800, help="learn-cpu steps per row")
    p.add_argument("--episodes", type=int, default=10, help="closed-loop episodes per head (0 = none)")
    p.add_argument("--questions", type=int, default=600, help="held-out short questions per split")
    p.add_argument(
        "--vqa-weight",
        type=float,
        default=0.5,
        help="mixture weight of the knowledge training split in rows named '<row>+vqa'",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        help="a learn-cpu override for every row (dotted=value, repeatable), e.g. optim.vlm_lr_scale=0.1; "
        "such runs get folders of their own",
    )
    p.add_argument("--out", type=Path, default=Path("runs/retention"))
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from ervla.eval.cache import cache_key
    from ervla.experiments.stages import build_sim_corpus
    from ervla.train.config import get_train_preset
    from ervla.vlm.retention import knowledge, retention
    from learning import train

    table = _rows()
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r.removesuffix("+vqa") not in table]
    if bad:
        p.error(f"--rows {bad}: choose from {sorted(table)}")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    backbone = args.vlm / "backbone"
    if not (backbone / "config.json").is_file():
        p.error(f"{backbone} has no config.json; run `ervla vlm pretrain --out {args.vlm}` first")
    out = args.out
    corpus = build_sim_corpus(out / "train_data", "clearing/basic/red_can", 0.0, 8, 0, 7, workers=1)
    before = knowledge(backbone, args.vlm, args.questions, out / "knowledge_before.json")
    report: dict = {
        "vlm": str(args.vlm),
        "steps": args.steps,
        "episodes": args.episodes,
        "before": {
            s: {k: v for k, v in r.items() if k not in ("correct", "questions")} for s, r in before.items()
        },
        "rows": {},
    }
    # extra --set overrides name their runs (a hash), so they never reuse a run trained without them
    extra = f"-{cache_key(sorted(args.set))[:8]}" if args.set else ""
    report["overrides"] = list(args.set)
    for row in rows:
        for seed in seeds:
            run = out / f"{row}-s{seed}{extra}"
            overrides = [
                *table[row.removesuffix("+vqa")],
                f"seed={seed}",
                f"model.backbone.model_id={backbone}",
                *args.set,
            ]
            # '+vqa': the VLM's own knowledge questions co-trained beside the actions (LM loss only)
            vqa = (str(args.vlm / "corpora" / "train"), args.vqa_weight) if row.endswith("+vqa") else None
            ckpt, wall = train(
                corpus, run / "train", out / "unused-tiny-backbone", args.steps, overrides, vqa
            )
            after = knowledge(ckpt / "backbone", args.vlm, args.questions, run / "knowledge_after.json")
            has_choice = get_train_preset("learn-cpu", overrides).model.choice
            heads = {"flow, noise 0": {"noise_scale": 0.0}} | (
                {"choice head": {"head": "choice"}} if has_choice else {}
            )
            cl = closed_loop(ckpt, heads, args.episodes, run / "closed_loop.json") if args.episodes else {}
            res = {"train_min": wall / 60, "closed_loop": cl}
            for s, r in retention(before, [after]).items():
                res[s] = {"accuracy": r["after"], "answer_nll": after[s]["answer_nll"]} | {
                    k: r[k] for k in ("delta", "delta_ci95", "nll_delta")
                }
            report["rows"][f"{row}/s{seed}"] = res
            (out / "retention.json").write_text(json.dumps(report, indent=2))
    print(
        f"\nknowledge retention after {args.steps} learn-cpu steps on clearing/basic/red_can (fixed layout), "
        f"from {backbone}"
    )
    for s in ("scenes", "compositions"):
        b = report["before"][s]
        print(
            f"  held-out {s}: before action training accuracy {b['short_accuracy']:.3f}, answer NLL "
            f"{b['answer_nll']:.3f} ({b['short_n']} questions)"
        )
    print(
        f"  {'row/seed':<18} {'split':<13} {'accuracy':>8} {'delta [95% CI]':>24} {'NLL delta':>10}"
        "  closed loop"
    )
    for name, res in report["rows"].items():
        cl = ", ".join(
            f"{h} {v['success_rate']:.2f} [{v['ci95'][0]:.2f}, {v['ci95'][1]:.2f}]"
            for h, v in res["closed_loop"].items()
        )
        for s in ("scenes", "compositions"):
            r = res[s]
            ci = f"{r['delta']:+.3f} [{r['delta_ci95'][0]:+.3f}, {r['delta_ci95'][1]:+.3f}]"
            print(
                f"  {name:<18} {s:<13} {r['accuracy']:>8.3f} {ci:>24} {r['nll_delta']:>+10.3f}  "
                f"{cl if s == 'scenes' else ''}"
            )


if __name__ == "__main__":
    main()
