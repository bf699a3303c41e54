"""`ervla study backbones`: the paper's VLM-to-VLA study, one recipe over every backbone family.

Each backbone trains the same small recipe (the preset, steps, seeds, corpus and overrides are shared; only
`model.backbone.model_id` changes) and is evaluated closed loop on the same unseen episode seeds. One table:
parameters (all / the VLM), tokens per sample (mean over the trained batches), step time (median wall
seconds per optimizer step after the first), the first and last training losses (total, flow, CoT LM),
and the closed-loop success rate with its 95% Wilson interval and mean task progress.

Backbones (`--families`): a tiny family name (`ervla.model.vlm.tiny.ALL_TINY_FAMILIES`: a random checkpoint of
that family is built locally, so the harness runs offline on a CPU) or anything `model.backbone.model_id`
takes (hub id, folder, `BACKBONE_PRESETS` name): on a GPU, `--families qwen3-vl-4b paligemma2-3b ...
--preset transfer-libero --corpus ...` runs the paper's study with the real checkpoints. A family that
cannot be an ERVLA backbone gets a row that says why (refused at load time, nothing trained).

The tiny rows measure the harness and the relative cost of each family's prompt layout at equal tiny
widths; their success rates say nothing about the families' real capability (random weights, minutes).
"""

from __future__ import annotations

import itertools
import json
import logging
import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

QUICK_FAMILIES = ("qwen3_vl", "gemma3")  # `--quick`: two families, seconds each (the suite)
# families ERVLA refuses, shown in the tiny table with the reason: (HF config class, its model_type)
REFUSED_TINY = {"gemma4": "Gemma4Config", "florence2": "Florence2Config"}
ABLATIONS_OUT = Path("runs/study/ablations")  # StudyArgs.out's default (the ablation study's)
# the paper's VLM-to-VLA results on LIBERO (appendix table "Comparison on LIBERO and VLABench"): backbone
# (a `BACKBONE_PRESETS` name) -> suite -> (F, C+F) success rate in %. The same experiment as a row only with
# --benchmark libero, the paper's recipe (--preset transfer-libero at its own steps, no --set) and whole
# suites; every other row shows none (`paper_libero`)
_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
_PAPER_ROWS = {
    "paligemma2-3b": (90.2, 86.4, 87.6, 86.0, 82.4, 78.4, 75.8, 70.8),
    "florence-2-large": (87.6, 86.6, 90.2, 86.2, 78.2, 78.6, 72.8, 70.2),
    "cosmos-reason2-2b": (92.0, 89.6, 89.6, 90.6, 84.6, 84.2, 76.0, 76.8),
    "qwen2.5-vl-3b": (94.2, 93.0, 92.0, 93.8, 86.6, 88.2, 80.8, 81.4),
    "gemma-4-e2b": (90.6, 92.6, 93.0, 93.0, 85.8, 87.4, 78.4, 80.6),
    "qwen3-vl-2b": (95.0, 95.6, 94.8, 97.4, 89.6, 92.0, 84.8, 87.2),
    "qwen2.5-vl-7b": (91.0, 95.2, 94.0, 95.4, 87.2, 90.4, 80.6, 84.8),
    "qwen3-vl-4b": (95.8, 96.4, 96.8, 96.6, 91.6, 91.8, 86.0, 88.6),
    "qwen3-vl-8b": (90.8, 97.2, 97.0, 97.2, 86.4, 93.2, 83.6, 87.0),
}
PAPER_LIBERO_TRANSFER: dict[str, dict[str, tuple[float, float]]] = {
    name: {suite: (v[2 * i], v[2 * i + 1]) for i, suite in enumerate(_SUITES)}
    for name, v in _PAPER_ROWS.items()
}
TRANSFER_PRESET = "transfer-libero"  # the paper's VLM-to-VLA recipe on LIBERO (ervla.train.config)
BACKBONES_OUT = Path("runs/study/backbones")  # used instead when --out is left at that default


def default_families() -> tuple[str, ...]:
    """Every tiny family, then the refused ones (their rows say why)."""
    from ervla.model.vlm.tiny import ALL_TINY_FAMILIES

    return (*ALL_TINY_FAMILIES, *REFUSED_TINY)


def _backbone(family: str, out: Path) -> str:
    """A tiny family name -> a locally built checkpoint folder (once); anything else is a model_id."""
    from ervla.model.vlm.tiny import ALL_TINY_FAMILIES, build_tiny_family

    folder = out / "backbones" / family
    if family in REFUSED_TINY:  # a config alone: the refusal happens before any weights would be read
        import transformers

        if not (folder / "config.json").exists():
            getattr(transformers, REFUSED_TINY[family])().save_pretrained(folder)
        return str(folder)
    if family not in ALL_TINY_FAMILIES:
        return family
    if not (folder / "config.json").exists():
        build_tiny_family(folder, family)
    return str(folder)


def _train(
    args: Any, family: str, model_id: str, seed: int, corpus: str, steps: int, run: Path, arm: str = "cot"
) -> dict:
    """Train one (backbone, seed) run -> measurements + the checkpoint path (cached in run/). arm "no_cot"
    trains without CoT supervision (model.cot=false): the paper's F against C+F."""
    from ervla.experiments.stages import BASE_OVERRIDES
    from ervla.io_utils import atomic_write_json
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.trainer import Trainer

    done = run / "study_done.json"
    if done.exists():
        return json.loads(done.read_text())
    ov = [*BASE_OVERRIDES, *args.set, f"model.backbone.model_id={model_id}", f"seed={seed}", f"steps={steps}",
          f"output_dir={run}", f"checkpoint.every={steps}", "checkpoint.keep_last=1", "val.every=0",
          "log.progress=false", "log.tensorboard=false"]  # fmt: skip
    if arm == "no_cot":
        ov.append("model.cot=false")
    cfg = get_train_preset(args.preset, ov)
    cfg = replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("study", corpus, 1.0),)))
    stamps: list[float] = []
    tokens: list[float] = []

    def hook(step: int, micro: int, batch: dict) -> dict:
        if micro == 0:
            stamps.append(time.perf_counter())
        mask = batch["attention_mask"]
        n = int(batch["sample_len"].numel()) if "sample_len" in batch else int(mask.shape[0])
        tokens.append(float(mask.sum()) / max(1, n))
        return batch

    trainer = Trainer(cfg, batch_hook=hook)
    model = trainer.unwrapped
    n_all = sum(p.numel() for p in model.parameters())
    n_vlm = sum(p.numel() for p in model.backbone.vlm.parameters())
    start = time.perf_counter()
    records = trainer.fit()
    stamps.append(time.perf_counter())
    gaps = [b - a for a, b in itertools.pairwise(stamps)] or [stamps[-1] - start]
    result = {
        "family": family,
        "model_id": model_id,
        "model_type": model.backbone.vlm.config.model_type,
        "adapter": model.backbone.adapter.family,
        "seed": seed,
        "steps": steps,
        "params": n_all,
        "vlm_params": n_vlm,
        "tokens_per_sample": statistics.fmean(tokens) if tokens else 0.0,
        "step_s": statistics.median(gaps),
        # an AR CoT+FAST model has no flow or choice loss: those are None in its rows
        "first": {k: records[0].get(k) for k in ("loss", "flow", "vlm", "choice")},
        "last": {k: records[-1].get(k) for k in ("loss", "flow", "vlm", "choice")},
        "checkpoint": str(resolve_checkpoint("latest", run)),
    }
    atomic_write_json(done, result)  # the marker a rerun trusts: written whole or not at all
    return result


def paper_libero(args: Any, family: str, arm: str, steps: int) -> str | None:
    """The paper's LIBERO SR (%) of this backbone and arm (F = no_cot, C+F = cot) per evaluated suite, e.g.
    "object 96.6"; None where the row is not the paper's experiment (another benchmark, recipe, step budget,
    a --set override, part of a suite, or a backbone the paper did not run)."""
    from ervla.model.vlm.adapters import BACKBONE_PRESETS
    from ervla.train.config import get_train_preset

    if getattr(args, "benchmark", "tabletop") != "libero" or args.preset != TRANSFER_PRESET or args.set:
        return None
    if steps != get_train_preset(TRANSFER_PRESET).steps:
        return None
    key = family if family in PAPER_LIBERO_TRANSFER else next(
        (k for k, v in BACKBONE_PRESETS.items() if v == family and k in PAPER_LIBERO_TRANSFER), None
    )  # fmt: skip
    suites = [n.strip() for n in args.tasks.split(",") if n.strip()]
    if key is None or not suites or any(s not in _SUITES for s in suites):
        return None
    i = 0 if arm == "no_cot" else 1
    return ", ".join(f"{s.removeprefix('libero_')} {PAPER_LIBERO_TRANSFER[key][s][i]:.1f}" for s in suites)


def format_table(result: dict) -> str:
    """Markdown: one line per backbone (refused ones say why), the paper's LIBERO figure where the row is
    the paper's experiment ('-' elsewhere)."""
    lines = [
        "| backbone | model_type | params (M) | VLM (M) | tokens/sample | step (s) | loss first -> last | "
        "flow last | CoT LM last | SR | 95% CI | progress | paper LIBERO SR % (F / C+F as the arm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result["rows"].items():
        if "refused" in row:
            lines.append(f"| {name} | {row.get('model_type', '?')} | refused: {row['refused']} |" + " |" * 10)
            continue
        lo, hi = row["ci95"]
        lines.append(
            f"| {name} | {row['model_type']} | {row['params'] / 1e6:.2f} | {row['vlm_params'] / 1e6:.2f} | "
            f"{row['tokens_per_sample']:.0f} | {row['step_s']:.3f} | {row['first_loss']:.3f} -> "
            f"{row['last_loss']:.3f} | {_num(row['last_flow'])} | {_num(row['last_vlm'])} | "
            f"{row['success_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | {row['progress']:.2f} | "
            f"{row.get('paper_libero') or '-'} |"
        )
    lines.append("")
    lines.append(result["note"])
    line = (result.get("protocol") or {}).get("line")
    return "\n".join([*lines, "", line] if line else lines)


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def _mean(values: list) -> float | None:
    """Mean of the values that exist (None where a model has no such loss)."""
    xs = [float(v) for v in values if v is not None]
    return sum(xs) / len(xs) if xs else None


def run_backbone_study(args: Any) -> dict:
    """Train + evaluate every backbone of `args.families`; writes out/study.json and out/table.md."""
    import numpy as np

    from ervla.eval.seeds import folder_eval_seed, folder_task_seeds
    from ervla.experiments.stages import (
        build_sim_corpus,
        check_benchmark,
        checkpoint_protocol,
        evaluate_checkpoint,
        study_protocol,
        summarize,
    )
    from ervla.model.vlm.adapters import UnsupportedBackbone, load_config, resolve_model_id

    families = tuple(args.families) or (QUICK_FAMILIES if args.quick else default_families())
    steps, seeds, episodes, max_steps = args.steps, args.seeds, args.episodes, args.max_steps
    size, demos = (128, 128), args.demos
    if args.quick:
        steps, seeds, episodes, max_steps, size, demos = 2, seeds[:1], 1, 8, (64, 64), 1
    check_benchmark(args, args.corpus)  # a LIBERO study that cannot run is refused before anything trains
    out = BACKBONES_OUT if Path(args.out) == ABLATIONS_OUT else Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args = replace(args, eval_seed=folder_eval_seed(out, args.eval_seed, legacy_if_evaluated=True))
    args = replace(args, task_seeds=args.task_seeds or folder_task_seeds(out))
    corpus = str(args.corpus) if args.corpus is not None else build_sim_corpus(
        out / "data", args.tasks, args.layout_spread, demos, expert_seed=args.expert_seed, image_size=size
    )  # fmt: skip
    arms = tuple(getattr(args, "arms", ("cot",)))
    bad = [a for a in arms if a not in ("cot", "no_cot")]
    if bad or not arms:
        raise ValueError(f"--arms {arms}: choose from cot (C+F: the preset's CoT), no_cot (F: without CoT)")
    rows: dict[str, dict] = {}
    protos: dict[str, dict[str, list[dict]]] = {}  # row -> mode -> one protocol record per seed
    for family, arm in itertools.product(families, arms):
        name = family if arm == "cot" else f"{family} w/o CoT"
        model_id = resolve_model_id(_backbone(family, out))
        try:
            config = load_config(model_id)
        except UnsupportedBackbone as e:
            rows[name] = {"refused": str(e), "model_type": family}
            log.warning("%s refused: %s", family, e)
            continue
        runs, records = [], []
        folder = family if arm == "cot" else f"{family}-no-cot"  # the C+F runs keep their cached folders
        modes = args.modes if arm == "cot" else ("no_cot",)  # a model trained without CoT writes none
        for seed in seeds:
            run = _train(args, family, model_id, seed, corpus, steps, out / "runs" / folder / f"seed-{seed}",
                         arm)  # fmt: skip
            runs.append(run)
            for mode in modes:
                ckpt = Path(run["checkpoint"])
                records += evaluate_checkpoint(args, ckpt, mode, episodes, max_steps)
                rec = checkpoint_protocol(args, ckpt, mode, episodes, max_steps)
                protos.setdefault(name, {}).setdefault(mode, []).append(rec)
        s = summarize(records)
        rows[name] = {
            "arm": arm,
            "model_id": model_id,
            "model_type": config.model_type,
            "params": runs[0]["params"],
            "vlm_params": runs[0]["vlm_params"],
            "tokens_per_sample": float(np.mean([r["tokens_per_sample"] for r in runs])),
            "step_s": float(np.median([r["step_s"] for r in runs])),
            "first_loss": float(np.mean([r["first"]["loss"] for r in runs])),
            "last_loss": float(np.mean([r["last"]["loss"] for r in runs])),
            "last_flow": _mean([r["last"]["flow"] for r in runs]),
            "last_vlm": _mean([r["last"]["vlm"] for r in runs]),
            "paper_libero": paper_libero(args, family, arm, steps),  # None: not the paper's experiment
            **s,
        }
        log.info("%s: SR %.2f, %.3f s/step", name, s["success_rate"], rows[name]["step_s"])
    result = {
        "preset": args.preset, "corpus": corpus, "steps": steps, "seeds": list(seeds), "tasks": args.tasks,
        "episodes_per_seed": episodes, "modes": list(args.modes), "families": list(families), "rows": rows,
        "protocol": study_protocol(protos),
        "note": (f"{len(seeds)} seed(s) x {episodes} episode(s) per backbone, {steps} steps each, preset "
                 f"{args.preset}; tiny families are random checkpoints of equal width (SR and losses "
                 "compare the harness, not the families' real capability); step time on this machine."),
    }  # fmt: skip
    (out / "study.json").write_text(json.dumps(result, indent=2))
    table = format_table(result)
    (out / "table.md").write_text(table + "\n")
    log.info("backbone table written to %s", out / "table.md")
    print(table)  # the result, as a table on stdout
    return result
