"""Can the policy's backbone resolve a semantic instruction on the robot's own frames? (issue 24, item 3)

    python benchmarks/reference_probe.py --checkpoints CKPT [CKPT ...] --family clearing --episodes 12

The semantic tier names its target by a property ("the item that should be thrown away"). Pre-training
asks exactly such referring questions about its own scenes ("Which object on the table should be thrown
away?", type `reference`). This asks them about the semantic episodes' first frames (the robot's cameras
at reset, before any action), so the knowledge is measured where the policy needs it, separately from
whether the policy uses it:
  - reference, prompt: the referring question in the policy's /cot prompt (the format VQA co-training
    teaches: `ervla.vlm.prompt_probe`), the greedy answer against the episode's target;
  - reference, chat: the same question in the pre-training's chat format (`ervla.vlm.pretrain.generate`);
  - CoT names target (checkpoints trained with CoT): the policy's own first CoT for the episode's
    instruction (greedy, as `--mode cot` writes it), whether it names the target.
Tasks without a pre-training template for their reference (a spatial or a contrastive one: "the can on
the left", "the drink container that is not a can") are listed and skipped. Episode seeds: task k's
episode j starts at --seed + k * episodes + j (`ervla.eval.config.task_episode_seed`, distinct). Printed per
checkpoint and task: the rates with 95% Wilson intervals beside chance (naming one of the scene's objects
at random: the mean of 1 / objects), and each checkpoint's pooled rates.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger("reference_probe")

VIEWS = ("front", "wrist")  # the cameras the policy and the knowledge scenes both use
# semantic task -> the pre-training's referring question for its target (`ervla.vlm.scenes`: PROPERTIES'
# phrases, "Which object is not ...", COLOUR_FACTS); a task absent here has no such template
REFERENCE = {
    "clearing/semantic/thrown_away": "Which object on the table should be thrown away?",
    "clearing/semantic/messy": "Which object on the table should be thrown away?",
    "clearing/semantic/aluminium": "Which object on the table is made of aluminium?",
    "drawer/semantic/not_fruit": "Which object is not a fruit?",
    "drawer/semantic/toy_lower": "Which object on the table is a toy?",
    "drawer/semantic/toy_above_lower": "Which object on the table is a toy?",
    "drawer/semantic/banana_coloured_car": "Which toy car has the colour of a banana?",
    "drawer/semantic/edible_lower": "Which object on the table can you eat?",
}


def first_frames(family: str, episodes: int, seed: int) -> list[dict]:
    """Every semantic task's episodes at reset -> [{"task", "seed", "instruction", "target", "images"}]."""
    from ervla.envs import tabletop
    from ervla.eval.config import task_episode_seed

    out = []
    for k, spec in enumerate(tabletop.resolve_tasks(f"{family}/semantic")):
        env = tabletop.make(spec.task_id, cameras=VIEWS)
        for j in range(episodes):
            s = task_episode_seed(seed, episodes, "distinct", k, j)
            obs, info = env.reset(seed=s)
            picks = [n for n in info["subtasks"] if n.startswith("pick up the ")]
            out.append({
                "task": spec.task_id, "seed": s, "instruction": info["instruction"],
                "target": picks[0].removeprefix("pick up the ").strip().lower() if picks else None,
                "objects": len(env.setup.layout.objects),  # naming one of them at random: 1 / objects
                "images": dict(obs["images"]),
            })  # fmt: skip
        env.close()
    return out


def asked(frames: list[dict]) -> list[int]:
    """The frames whose task has a pre-training reference (and a target to score it against)."""
    return [i for i, f in enumerate(frames) if f["task"] in REFERENCE and f["target"]]


def ask_chat(
    vlm: Any, frames: list[dict], idx: list[int], max_pixels: int, batch: int = 12
) -> dict[int, str]:
    """The reference of each frame in `idx`, asked in the pre-training's chat format -> {frame: answer}."""
    from ervla.vlm.pretrain import generate

    out = {}
    for lo in range(0, len(idx), batch):
        ref = idx[lo : lo + batch]
        recs = [{"images": frames[i]["images"], "views": list(VIEWS),
                 "qa": [(REFERENCE[frames[i]["task"]], "")]} for i in ref]  # fmt: skip
        out.update(
            {i: t.strip().lower() for i, t in zip(ref, generate(vlm, recs, max_pixels, 24), strict=True)}
        )
    return out


def probe(ckpt: Path, frames: list[dict], batch: int = 12) -> list[dict]:
    """One checkpoint on every frame -> per frame {"prompt", "chat", "cot"} answers (a key is absent where
    not asked). A folder that is no ERVLA checkpoint is a plain VLM (e.g. the pre-trained backbone, before
    any action training): asked in the chat format only, at `vlm eval`'s image cap."""
    from transformers import AutoImageProcessor

    from ervla.vlm.pretrain import PretrainConfig, Vlm
    from ervla.vlm.prompt_probe import load_checkpoint

    answers: list[dict] = [{} for _ in frames]
    if not (ckpt / "ervla_config.json").is_file():
        for i, text in ask_chat(Vlm.load(ckpt), frames, asked(frames), PretrainConfig().max_pixels).items():
            answers[i]["chat"] = text
        return answers
    model, proc = load_checkpoint(ckpt)
    model.eval()
    vlm = Vlm.from_backbone(model.backbone, AutoImageProcessor.from_pretrained(ckpt / "backbone"))
    for i, text in ask_chat(vlm, frames, asked(frames), proc.cfg.max_image_pixels, batch).items():
        answers[i]["chat"] = text
    ref_all = asked(frames)
    for lo in range(0, len(frames), batch):
        idx = list(range(lo, min(lo + batch, len(frames))))
        ref = [i for i in idx if i in ref_all]
        if ref:  # the reference in the policy's /cot prompt
            prompts = [{"images": frames[i]["images"], "views": VIEWS,
                        "instruction": REFERENCE[frames[i]["task"]]} for i in ref]  # fmt: skip
            new = model.backbone.generate_cot(proc.generation_prompt(prompts), max_new_tokens=24)
            for i, row in zip(ref, new, strict=True):
                answers[i]["prompt"] = proc.decode_cot(row).strip().lower()
        if model.cfg.cot and model.cfg.processor.p_cot > 0:  # the policy's own reasoning for its instruction
            prompts = [{"images": frames[i]["images"], "instruction": frames[i]["instruction"]} for i in idx]
            new = model.backbone.generate_cot(proc.generation_prompt(prompts), max_new_tokens=48)
            for i, row in zip(idx, new, strict=True):
                answers[i]["cot"] = proc.decode_cot(row).strip().lower()
    return answers


def group_of(name: str) -> str:
    """A run's name without its training seed ("full-readout-knowledge-s1-30ed5d6f" ->
    "full-readout-knowledge-30ed5d6f"): the runs of one recipe pool as seeds."""
    return re.sub(r"-s\d+-", "-", name)


def print_groups(hits_of: dict[str, dict[str, list[bool]]], report: dict) -> None:
    """Every recipe (runs grouped by `group_of`, seeds pooled by a two-stage bootstrap) against the first
    checkpoint given, in its chat format (the reference: e.g. the pre-trained VLM before action training)."""
    from ervla.eval.metrics import sr_difference

    names = list(hits_of)
    if len(names) < 2 or not hits_of[names[0]].get("chat"):
        return
    base = hits_of[names[0]]["chat"]
    groups: dict[str, list[str]] = {}
    for n in names[1:]:
        groups.setdefault(group_of(n), []).append(n)
    print(f"\n  references resolved, each recipe - {names[0]} (chat; seeds pooled, two-stage bootstrap):")
    report["versus_first"] = {}
    for g, members in groups.items():
        for fmt in ("prompt", "chat"):
            runs = [hits_of[m][fmt] for m in members if hits_of[m].get(fmt)]
            if not runs:
                continue
            d = sr_difference(runs, [base])
            rate = sum(map(sum, runs)) / sum(map(len, runs))
            print(
                f"  {g:<44} {fmt:<7} {len(runs)} seed(s), {rate:.2f}: {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"
            )
            report["versus_first"][f"{g}/{fmt}"] = {"seeds": len(runs), "rate": rate, "difference": list(d)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", type=Path, nargs="+", required=True,
                   help="ERVLA checkpoint folders, or plain VLM folders (asked in chat format)")  # fmt: skip
    p.add_argument("--family", choices=("clearing", "drawer"), default="clearing", help="task family")
    p.add_argument("--episodes", type=int, default=12, help="episodes (first frames) per semantic task")
    p.add_argument("--seed", type=int, default=100_000, help="first episode seed")
    p.add_argument("--out", type=Path, default=None, help="write the per-frame answers here (JSON)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    import torch

    from ervla.eval.metrics import wilson
    from ervla.io_utils import atomic_write_json

    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: probe at least one episode per task")
    torch.manual_seed(0)
    frames = first_frames(args.family, args.episodes, args.seed)
    skipped = sorted({f["task"] for f in frames if f["task"] not in REFERENCE})
    tasks = sorted({f["task"] for f in frames})
    print(f"\nsemantic first frames of {args.family}: {len(tasks)} tasks x {args.episodes} episodes from "
          f"seed {args.seed} (distinct per task); no pre-training template, skipped: "
          f"{', '.join(skipped) or '-'}")  # fmt: skip
    report: dict = {"family": args.family, "episodes": args.episodes, "seed": args.seed, "checkpoints": {}}

    def cell(hits: list[bool]) -> str:
        if not hits:
            return f"{'-':>22}"
        lo, hi = wilson(sum(hits), len(hits))
        return f"{sum(hits):>3}/{len(hits):<3} [{lo:.2f}, {hi:.2f}]".rjust(22)

    hits_of: dict[str, dict[str, list[bool]]] = {}  # run name -> format -> per asked frame, right or not
    for ckpt in args.checkpoints:
        answers = probe(ckpt.resolve(), frames)
        full = ckpt.resolve()
        name = (
            full.parents[2].name if full.parent.name == "checkpoints" else f"{full.parent.name}/{full.name}"
        )
        print(f"\n  {name} ({ckpt}):")
        print(f"  {'task':<38}{'reference, prompt':>22}{'reference, chat':>22}{'CoT names target':>22}"
              f"{'chance':>8}")  # fmt: skip
        pooled: dict[str, list[bool]] = {"prompt": [], "chat": [], "cot": []}
        rows = {}
        for task in tasks:
            mine = [(f, a) for f, a in zip(frames, answers, strict=True) if f["task"] == task]
            hits = {
                "prompt": [a["prompt"] == f["target"] for f, a in mine if "prompt" in a],
                "chat": [a["chat"] == f["target"] for f, a in mine if "chat" in a],
                "cot": [f["target"] in a["cot"] for f, a in mine if "cot" in a and f["target"]],
            }
            for k, v in hits.items():
                pooled[k] += v
            chance = sum(1 / f["objects"] for f, _ in mine) / len(mine)
            rows[task] = {k: [sum(v), len(v)] for k, v in hits.items()} | {"chance": chance}
            print(
                f"  {task:<38}"
                + "".join(cell(hits[k]) for k in ("prompt", "chat", "cot"))
                + f"{chance:>8.2f}"
            )
        asked = [f for f in frames if f["task"] in REFERENCE]
        chance_ref = sum(1 / f["objects"] for f in asked) / max(1, len(asked))
        chance_all = sum(1 / f["objects"] for f in frames) / len(frames)
        print(f"  {'all':<38}" + "".join(cell(pooled[k]) for k in ("prompt", "chat", "cot"))
              + f"{chance_ref:>8.2f} (references) / {chance_all:.2f} (all)")  # fmt: skip
        examples = [(f["task"], f["target"], a) for f, a in zip(frames, answers, strict=True)][
            :: max(1, args.episodes)
        ]
        for task, target, a in examples:
            print(f"    e.g. {task}: target {target!r}; " + "; ".join(f"{k} {v!r}" for k, v in a.items()))
        cots = [a["cot"] for a in answers if "cot" in a]
        if cots:  # what the span holds: the training's subtask, a VQA-style answer, or nothing
            n = len(cots)
            sub, yes_no = sum(c.startswith("subtask:") for c in cots), sum(c in ("yes", "no") for c in cots)
            empty = sum(not c for c in cots)
            print(f"    first CoT: {sub}/{n} in the subtask format ('subtask: ...'), {yes_no}/{n} a yes/no "
                  f"answer, {empty}/{n} empty")  # fmt: skip
        hits_of[name] = {k: v for k, v in pooled.items() if k != "cot"}
        report["checkpoints"][str(ckpt)] = {
            "tasks": rows, "pooled": {k: [sum(v), len(v)] for k, v in pooled.items()},
            "chance": {"references": chance_ref, "all": chance_all},
            "answers": [{"task": f["task"], "seed": f["seed"], "target": f["target"], **a}
                        for f, a in zip(frames, answers, strict=True)],
        }  # fmt: skip
    print_groups(hits_of, report)
    if args.out is not None:
        atomic_write_json(args.out, report)
        print(f"\n  answers: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
