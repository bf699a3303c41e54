"""Is the knowledge gone, or only its format? Held-out VQA asked in two formats, before and after action
training (issue 24, item 2).

    python benchmarks/prompt_retention.py --vlm runs/vlm-aux --runs RUN [RUN ...]   # RUN: a run folder

The retention metric of the studies (`ervla.vlm.retention.knowledge`) asks a backbone its held-out
questions in the pre-training's chat format. A row co-trained on VQA (`semantic.py --vqa-weight`) learns
the answers in ERVLA's prompt instead (the question as the instruction, `/cot`, the answer in the CoT
span: `ervla.data.vqa.build_vqa_sample`). This asks the same questions (the same subset, question for
question) in both formats (`ervla.vlm.prompt_probe`):
  - chat: before = the pre-trained VLM (`backbone.model_id` of each run's checkpoint), after = the run's
    backbone (its `knowledge_after.json` when it holds these questions, else evaluated here);
  - ERVLA prompt: before = the model the run started from (its config with that backbone, fresh heads
    and fresh special-token embeddings), after = the run's checkpoint.
Every run folder is a `semantic.py` / `retention.py` run (train/checkpoints/latest) or a checkpoint folder.
Printed per run and held-out split: the four accuracies (teacher-forced exact match of short answers),
the mean answer NLL, and the differences with 95% intervals, paired question for question, that resample
held-out scenes with all their questions (`ervla.vlm.retention.paired_scene_ci`): prompt after - chat
before (is the knowledge there, in the format it was trained in), and prompt after - chat after (how much
the format hides); then every run against the first (--runs order):
prompt after and chat after, run - first. Per question type, prompt after beside chance. Results go to
<out>/prompt_retention.json; every evaluation is cached under --out.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger("prompt_retention")


def checkpoint_of(run: Path) -> Path:
    """A run folder (train/checkpoints/latest) or a checkpoint folder -> the checkpoint folder."""
    from ervla.train.checkpoint import resolve_checkpoint

    if (run / "ervla_config.json").is_file():
        return run.resolve()
    try:
        ckpt = resolve_checkpoint("latest", run / "train")
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(
            f"--runs {run}: no ERVLA checkpoint there ({e}); give a semantic.py / retention.py run folder "
            "(train/checkpoints/latest) or a checkpoint folder (ervla_config.json)"
        ) from e
    if not (ckpt / "ervla_config.json").is_file():
        raise SystemExit(f"--runs {run}: {ckpt} has no ervla_config.json (not an ERVLA checkpoint)")
    return Path(ckpt).resolve()


def chat_after(run: Path, ckpt: Path, vlm: Path, questions: int, cache: Path) -> dict:
    """The run's own chat-format evaluation when it asked these questions, else one cached under --out."""
    from ervla.vlm.retention import SPLITS, knowledge

    own = run / "knowledge_after.json"
    if own.is_file():
        kept = json.loads(own.read_text())
        if all(kept[s].get("short_n") == len(kept[s]["correct"]) == questions for s in SPLITS):
            return kept
        log.info("%s asked other questions than --questions %d: evaluating again", own, questions)
    return knowledge(ckpt / "backbone", vlm, questions, cache)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vlm", type=Path, required=True, help="the `ervla vlm pretrain --out` folder")
    p.add_argument("--runs", type=Path, nargs="+", required=True, help="run or checkpoint folders")
    p.add_argument("--questions", type=int, default=600, help="held-out short questions per split")
    p.add_argument("--out", type=Path, default=Path("runs/prompt-retention"), help="caches and the report")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    from ervla.io_utils import atomic_write_json, read_json_object
    from ervla.vlm.prompt_probe import checkpoint_knowledge, initial_knowledge
    from ervla.vlm.retention import SPLITS, knowledge, paired_scene_ci

    def scene_difference(a: dict, b: dict, split: str) -> tuple[float, float, float]:
        """a - b on the same questions, paired, scenes resampled (`paired_scene_ci`)."""
        if a[split]["questions"] != b[split]["questions"]:
            raise SystemExit(
                f"split {split}: two evaluations asked other questions; rerun with one --questions"
            )
        return paired_scene_ci(b[split]["correct"], a[split]["correct"], a[split]["questions"])

    if args.questions <= 0:
        raise SystemExit(f"--questions {args.questions}: ask at least one question per split")
    args.out.mkdir(parents=True, exist_ok=True)
    labels = [r.resolve().name for r in args.runs]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--runs name one folder twice or two folders alike ({labels}); give distinct runs")
    rows = {}
    for run, label in zip(args.runs, labels, strict=True):
        ckpt = checkpoint_of(run)
        model_id = Path(read_json_object(ckpt / "ervla_config.json")["backbone"]["model_id"])
        if not (model_id / "config.json").is_file():
            raise SystemExit(f"{ckpt} started from {model_id}, which is not a backbone folder here")
        cache = args.out / label
        cache.mkdir(exist_ok=True)
        rows[label] = {
            "checkpoint": str(ckpt),
            "started_from": str(model_id),
            "chat before": knowledge(model_id, args.vlm, args.questions,
                                     args.out / f"chat_before-{model_id.parent.name}-{model_id.name}.json"),
            "chat after": chat_after(run, ckpt, args.vlm, args.questions, cache / "chat_after.json"),
            "prompt before": initial_knowledge(ckpt, args.vlm, args.questions, cache / "prompt_before.json"),
            "prompt after": checkpoint_knowledge(ckpt, args.vlm, args.questions, cache / "prompt_after.json"),
        }  # fmt: skip
    report: dict = {"vlm": str(args.vlm), "questions": args.questions, "runs": {}}
    cols = ("chat before", "chat after", "prompt before", "prompt after")
    print(f"\nheld-out VQA, {args.questions} short questions per split, teacher-forced exact match (chat: "
          "the pre-training format; prompt: ERVLA's /cot prompt, the answer in the CoT span):")  # fmt: skip
    print(f"  {'run':44s} {'split':13s}" + "".join(f"{c:>15s}" for c in cols) + "   NLL chat / prompt after")
    for label, row in rows.items():
        rep = report["runs"].setdefault(
            label, {"checkpoint": row["checkpoint"], "started_from": row["started_from"]}
        )
        for s in SPLITS:
            acc = [row[c][s]["short_accuracy"] for c in cols]
            nll = (row["chat after"][s]["answer_nll"], row["prompt after"][s]["answer_nll"])
            print(
                f"  {label:44s} {s:13s}"
                + "".join(f"{a:15.3f}" for a in acc)
                + f"   {nll[0]:.2f} / {nll[1]:.2f}"
            )
            d_kept = scene_difference(row["prompt after"], row["chat before"], s)
            d_hidden = scene_difference(row["prompt after"], row["chat after"], s)
            rep[s] = {c: row[c][s]["short_accuracy"] for c in cols} | {
                "nll_chat_after": nll[0], "nll_prompt_after": nll[1],
                "prompt_after_minus_chat_before": list(d_kept),
                "prompt_after_minus_chat_after": list(d_hidden),
                "types_prompt_after": row["prompt after"][s]["types"],
            }  # fmt: skip
    print("\n  differences (paired on the same questions; 95% intervals resampling held-out scenes):")
    for label in rows:
        for s in SPLITS:
            d = report["runs"][label][s]
            a, b = d["prompt_after_minus_chat_before"], d["prompt_after_minus_chat_after"]
            print(f"  {label:44s} {s:13s} prompt after - chat before {a[0]:+.3f} [{a[1]:+.3f}, {a[2]:+.3f}]"
                  f"   prompt after - chat after {b[0]:+.3f} [{b[1]:+.3f}, {b[2]:+.3f}]")  # fmt: skip
    first = labels[0]
    for label in labels[1:]:
        for s in SPLITS:
            cells = []
            for c in ("prompt after", "chat after"):
                d = scene_difference(rows[label][c], rows[first][c], s)
                report["runs"][label][s][f"{c} - {first}"] = list(d)
                cells.append(f"{c} {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]")
            print(f"  {label} - {first}, {s}: " + "   ".join(cells))
    for col in ("prompt after", "chat after", "chat before"):
        print(f"\n  per question type, {col} (accuracy / chance, n):")
        for label, row in rows.items():
            for s in SPLITS:
                types = row[col][s]["types"]
                cells = [f"{t} {v['accuracy']:.2f}/{v['chance']:.2f} ({v['n']})" for t, v in types.items()]
                print(f"  {label:44s} {s:13s} " + ", ".join(cells))
    atomic_write_json(args.out / "prompt_retention.json", report)
    print(f"\n  report: {args.out / 'prompt_retention.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
