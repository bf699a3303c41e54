"""`ervla study ablations`: the paper's ablation rows, trained and evaluated on one corpus, seeds, budget
(`ervla study fields`, the ECoT field ablation, and `ervla study backbones` run through the same stages).

Rows (paper Tables 2-3, appendix C "ERVLA Ablations"), each one override set of the same preset:
    ERVLA               choice + knowledge truncation + end-to-end flow gradients + CoT (p_cot 0.5)
    No Choice (E2E)     model.choice=false
    No CoT              model.cot=false
    No Choice + KI      model.choice=false, model.knowledge_insulation=true
    Choice w/o KT       model.knowledge_truncation=false
    AR CoT+FAST         model.model_type=ar_fast (the autoregressive CoT + FAST-token baseline)
Every row trains `seeds` runs on one corpus (the same data, the same step budget), and every checkpoint is
evaluated closed loop on the same unseen episode seeds in each of `modes` (no_cot; cot / refresh=k where
affordable). The table gives SR with a 95% Wilson interval over all episodes of all seeds, progress, SR per
tier, and the paper's LIBERO-Plus total beside each row with both rankings. At CPU scale (tiny random VLM,
minutes of training, one simulated task) intervals are wide: the table says which differences it resolves
(non-overlapping intervals) and which it does not. The same command runs at GPU scale on a real benchmark:
`--preset libero-post --corpus data/corpus/... --benchmark libero --tasks libero_object --episodes 50`
(or `--benchmark libero-plus --tasks libero_object --perturbations camera,robot`): the evaluation stage
calls what `ervla eval --tasks libero_*` / `--benchmark libero-plus` call, in LIBERO's side environment
(.libero/venv; a study where it does not run is refused by name before anything trains). Every result
records its evaluations' protocol (`ervla.eval.protocol`) and the table ends with its deviations.

The data: `--corpus` (a shard folder), or by default one built here from the simulator (scripted expert ->
annotate -> shards), cached under the output folder. `--quick` shrinks everything to seconds (the suite).
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ervla.eval.metrics import sr_difference
from ervla.eval.seeds import folder_eval_seed, folder_task_seeds
from ervla.experiments.stages import (
    BASE_OVERRIDES,
    build_sim_corpus,
    check_benchmark,
    checkpoint_protocol,
    evaluate_checkpoint,
    protocol_footer,
    study_protocol,
    summarize,
)
from ervla.io_utils import atomic_write_json

log = logging.getLogger(__name__)

# row -> the ablation it trains, by its name in `ervla.train.config.ABLATIONS` (the one table of the paper's
# ablations, which `ervla train --ablation` reads too), on top of BASE_OVERRIDES; the AR baseline is another
# model family rather than an ablation, so its row names its override itself
ROWS: dict[str, str | tuple[str, ...]] = {
    "ERVLA": "full",
    "No Choice (E2E)": "no-choice",
    "No CoT": "no-cot",
    "No Choice + KI": "no-choice-insulation",
    "Choice w/o KT": "no-truncation",
    "AR CoT+FAST": ("model.model_type=ar_fast",),
}
# the paper's LIBERO-Plus totals (Table 2) of the same experiments. The AR CoT+FAST row has none: Table 2's
# autoregressive entries are other models (ECoT 24.3, pi0-FAST 61.6), and the paper's own CoT+FAST variant
# appears only in its VLM-to-VLA study, so a figure beside it would compare different experiments
PAPER_LIBERO_PLUS = {
    "ERVLA": 86.9,
    "Choice w/o KT": 84.7,
    "No Choice + KI": 76.5,
    "No CoT": 70.8,
    "No Choice (E2E)": 61.9,
}


# the comparisons the paper headlines (row a minus row b), each printed with its interval under the table
HEADLINE_PAIRS = (("ERVLA", "No Choice (E2E)"), ("ERVLA", "No CoT"), ("No Choice + KI", "No Choice (E2E)"))


@dataclass(frozen=True)
class StudyArgs:
    """Train + evaluate the paper's ablation rows on one corpus with the same seeds and budget; one table."""

    # which study: the paper's ablation table, or its VLM-to-VLA backbone study (ervla.experiments.backbones)
    # "fields": the paper's ECoT field ablation with the AR CoT+FAST model (ervla.experiments.fields)
    study: tyro.conf.Positional[Literal["ablations", "backbones", "fields"]]
    preset: str = "learn-cpu"  # training preset of every row (GPU scale: libero-post)
    corpus: Path | None = None  # shard folder; None = build one from the simulator under out/data
    backbone: str | None = None  # model.backbone.model_id; None = the preset's (learn-cpu: a tiny local one)
    steps: int = 2000  # training steps of every run (the same budget for every row)
    seeds: tuple[int, ...] = (0, 1)  # training seeds per row
    rows: tuple[str, ...] = ()  # which rows (names as in the table); () = every row of the study
    # where every row is evaluated, through the library calls of `ervla eval`: the embedded tabletop, LIBERO
    # (--tasks libero_* suites, its standard init states and 256 px cameras; needs --corpus of LIBERO data and
    # LIBERO's side environment .libero/venv) or LIBERO-Plus (--tasks one base suite, --perturbations its
    # families, through the policy server)
    benchmark: Literal["tabletop", "libero", "libero-plus"] = "tabletop"
    tasks: str = "clearing/basic/red_can"  # tasks of the data and the evaluation (LIBERO: suites)
    layout_spread: float = 0.0  # object placement: 0 one fixed layout, 1 fully randomized
    demos: int = 10  # demonstrations generated when no --corpus is given
    expert_seed: int | None = 7  # one demonstration style (None: a new style per demonstration)
    episodes: int = 10  # evaluation episodes per task, per seed and mode
    max_steps: int | None = None  # evaluation step budget; None = the task's own
    execute_steps: int | None = None  # actions executed per chunk before re-querying; None: 4 (LIBERO: 5)
    modes: tuple[str, ...] = ("no_cot",)  # policy modes evaluated: "no_cot", "cot", "refresh=k"
    # flow sampling noise of the DiT's evaluation (PolicyConfig.noise_scale): 1 = a sample of the learned
    # distribution (the paper's / pi0's sampler), 0 = the ODE from the noise's mean; the AR row has no flow
    noise_scale: float = 1.0
    # first episode seed of every evaluation; None = drawn once per --out folder (from 1,000,000 up) and
    # recorded in <out>/eval_seed.json, so rows and seeds share episodes and no fixed range can be tuned on (a
    # folder evaluated before the record keeps 100,000, the former fixed range, so its caches still hit)
    eval_seed: int | None = None
    # how the tasks share those seeds out (`EvalConfig.task_seeds`): "distinct" = a range per task, "shared"
    # = every task seed + j (one layout per seed for all tasks); None = the --out folder's record (a folder
    # recorded before the field keeps "shared", the protocol of its cached evaluations)
    task_seeds: Literal["distinct", "shared"] | None = None
    # evaluation perturbations, e.g. "robot_init=0.03": with one layout and an unjittered start a
    # deterministic head (the choice branch) repeats one rollout in every episode
    perturbations: str = ""
    jobs: int = 1  # (row, seed) runs trained + evaluated at once, one process each, the cores split evenly
    num_envs: int = 8  # evaluation episodes run in lockstep, one batched policy forward per step
    # extra overrides for every row (dotted=value), as `ervla train` takes them: --set a=1 b=2 --set c=3
    set: Annotated[tuple[tuple[str, ...], ...], tyro.conf.UseAppendAction] = ()
    out: Path = Path("runs/study/ablations")  # runs, table.md and study.json
    quick: bool = False  # seconds: 1 demo at 64 px, 2 steps, 1 short episode, 1 seed (a smoke run)
    # backbones study: tiny family names or model ids (hub id / folder / preset); () = every tiny family
    families: tuple[str, ...] = ()
    # an `ervla vlm pretrain` folder: every row starts from its backbone/ (unless --backbone) and reports the
    # backbone's held-out VQA accuracy before / after action training beside its SR (knowledge retention)
    knowledge: Path | None = None
    knowledge_questions: int = 600  # held-out short-answer questions per split for retention (0 = all)
    # backbones study: "cot" trains each backbone with the preset's CoT (C+F for the AR preset), "no_cot"
    # without (F); both give the paper's VLM-to-VLA comparison of the two
    arms: tuple[str, ...] = ("cot",)

    def __post_init__(self) -> None:
        # every --set flag's values, flat and in command-line order (Python callers may pass strings)
        flat = tuple(o for g in self.set for o in ((g,) if isinstance(g, str) else g))
        object.__setattr__(self, "set", flat)


def _recipe(args: StudyArgs, row: str, seed: int, corpus: str, steps: int, run: Path) -> dict:
    """What trains one (row, seed) run: its preset, corpus and overrides (the rerun check compares it)."""
    ov = [*_row_overrides(row, args), f"seed={seed}", f"steps={steps}", f"output_dir={run}",
          f"checkpoint.every={steps}", "checkpoint.keep_last=1", "val.every=0", "log.progress=false",
          "log.tensorboard=false"]  # fmt: skip
    if args.backbone is not None:
        ov.append(f"model.backbone.model_id={args.backbone}")
    return {"preset": args.preset, "corpus": corpus, "overrides": ov}


def _train(args: StudyArgs, row: str, seed: int, corpus: str, steps: int, run: Path) -> Path:
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.trainer import Trainer

    done = run / "study_done.json"
    recipe = _recipe(args, row, seed, corpus, steps, run)
    ov = recipe["overrides"]
    if done.exists():
        prev = json.loads(done.read_text())
        if prev.get("recipe") != recipe:
            raise ValueError(f"{run} was trained with another recipe ({prev.get('recipe')}); pass another "
                             "--out (or delete that run) to train this one")  # fmt: skip
        return resolve_checkpoint("latest", run)
    cfg = get_train_preset(args.preset, ov)
    cfg = replace(cfg, data=replace(cfg.data, corpora=(CorpusEntry("study", corpus, 1.0),)))
    records = Trainer(cfg).fit()
    # the marker a rerun trusts: written whole or not at all
    atomic_write_json(done, {"row": row, "seed": seed, "steps": steps, "recipe": recipe, "last": records[-1]})
    return resolve_checkpoint("latest", run)


def _table(args: StudyArgs) -> dict[str, str | tuple[str, ...]]:
    """The study's rows: the paper's ablations, or the ECoT field settings of `study fields`."""
    if args.study == "fields":
        from ervla.experiments.fields import FIELD_ROWS

        return dict(FIELD_ROWS)
    return dict(ROWS)


def _row_overrides(row: str, args: StudyArgs) -> list[str]:
    """The overrides that make `row` (the trainer applies them in order: the last one of a key wins)."""
    from ervla.train.config import ABLATIONS  # on first use: `ervla --help` does not load the trainer

    spec = _table(args)[row]
    return [*BASE_OVERRIDES, *(ABLATIONS[spec] if isinstance(spec, str) else spec), *args.set]


def row_modes(row: str, args: StudyArgs) -> tuple[str, ...]:
    """The modes `row` is evaluated in: a row trained without CoT labels (model.cot=false, as "No CoT" is, or
    every row under --set model.cot=false) never learned to write one, so only no_cot (the policy refuses a
    cot mode for such a model). Read from the config the trainer builds, not from the override strings."""
    from ervla.train.config import get_train_preset

    if args.study == "fields":
        from ervla.experiments.fields import field_row_modes

        return field_row_modes(row)
    if get_train_preset(args.preset, _row_overrides(row, args)).model.cot:
        return args.modes
    return tuple(m for m in args.modes if m == "no_cot")


def _finished(
    args: StudyArgs,
    row: str,
    seeds: tuple[int, ...],
    corpus: str,
    steps: int,
    out: Path,
    episodes: int,
    max_steps: int | None,
) -> bool:
    """Whether every seed of `row` is trained with this study's recipe and evaluated in each of its modes
    with these settings (and, with --knowledge, measured after): a table from the caches alone."""
    from ervla.train.checkpoint import resolve_checkpoint

    for seed in seeds:
        run = out / "runs" / _slug(row) / f"seed-{seed}"
        done = run / "study_done.json"
        if not done.exists():
            return False
        if json.loads(done.read_text()).get("recipe") != _recipe(args, row, seed, corpus, steps, run):
            return False
        ckpt = resolve_checkpoint("latest", run)
        for mode in row_modes(row, args):
            if evaluate_checkpoint(args, ckpt, mode, episodes, max_steps, cached_only=True) is None:
                return False
        after = run / f"knowledge_after-q{args.knowledge_questions}.json"
        if args.knowledge is not None and not after.exists():
            return False
    return True


def _slug(row: str) -> str:
    """A row's folder name ("Choice w/o KT" -> choice-w-o-kt: a "/" would nest folders)."""
    return re.sub(r"[^a-z0-9]+", "-", row.lower().replace("+", "plus")).strip("-")


def _run_one(job: tuple[StudyArgs, str, int, str, int, Path, int, int | None, int]) -> tuple:
    """Train one (row, seed) and evaluate it in every mode -> (row, seed, {mode: records}, knowledge after,
    {mode: protocol record}); a process of its own when jobs > 1."""
    args, row, seed, corpus, steps, run, episodes, max_steps, threads = job
    if threads:
        import torch

        torch.set_num_threads(threads)
    ckpt = _train(args, row, seed, corpus, steps, run)
    evals = {
        mode: evaluate_checkpoint(args, ckpt, mode, episodes, max_steps) for mode in row_modes(row, args)
    }
    protocols = {mode: checkpoint_protocol(args, ckpt, mode, episodes, max_steps) for mode in evals}
    after = None
    if args.knowledge is not None:
        from ervla.vlm.retention import knowledge

        q = args.knowledge_questions
        after = knowledge(ckpt / "backbone", args.knowledge, q, run / f"knowledge_after-q{q}.json")
    return row, seed, evals, after, protocols


def format_table(result: dict) -> str:
    """Markdown: one line per (row, mode), the paper's number and both rankings, then what it resolves."""
    ret = result.get("retention") or {}
    lines = [
        "| row | mode | SR | 95% CI | progress | SR by tier | paper LIBERO-Plus | rank (ours / paper) |"
        + (" VQA scenes before -> after (change, 95% CI) |" if ret else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if ret else ""),
    ]
    entries = [(row, mode, s) for row, modes in result["rows"].items() for mode, s in modes.items()]
    # every row is ranked in one mode, the same for all (no_cot, which every row has), not in its own best
    # one: a row evaluated in more modes would otherwise get more chances at a high rank
    rank_in = {row: _rank_mode(modes) for row, modes in result["rows"].items()}
    sr = {row: modes[rank_in[row]]["success_rate"] for row, modes in result["rows"].items()}
    rank_ours = {row: 1 + sum(v > sr[row] for v in sr.values()) for row in sr}  # ties share a rank
    paper = sorted((r for r in result["rows"] if r in PAPER_LIBERO_PLUS), key=lambda r: -PAPER_LIBERO_PLUS[r])
    rank_paper = {row: i + 1 for i, row in enumerate(paper)}
    for row, mode, s in entries:
        lo, hi = s["ci95"]
        tiers = ", ".join(f"{t} {v:.2f}" for t, v in s["by_tier"].items())
        lines.append(
            f"| {row} | {mode} | {s['success_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | {s['progress']:.2f} | "
            f"{tiers} | {f'{PAPER_LIBERO_PLUS[row]:.1f}' if row in PAPER_LIBERO_PLUS else '-'} | "
            f"{rank_ours[row]} / {rank_paper.get(row, '-')} |"
            + (f" {_retention_cell(ret[row]['scenes'])} |" if ret else "")
        )
    best = {row: modes[rank_in[row]] for row, modes in result["rows"].items()}
    resolved = [
        f"{a} > {b}" for a in best for b in best if a != b and best[a]["ci95"][0] > best[b]["ci95"][1]
    ]
    runs = result.get("successes") or {}
    pairs = [(a, b) for a, b in HEADLINE_PAIRS if a in runs and b in runs]
    if pairs:
        # each row in the ranking's mode; the interval resamples seeds, then episodes
        lines += [
            "",
            "Differences the paper headlines (two-stage bootstrap over training seeds, then episodes):",
        ]
        for a, b in pairs:
            d, lo, hi = sr_difference(runs[a][rank_in[a]], runs[b][rank_in[b]])
            paper = PAPER_LIBERO_PLUS[a] - PAPER_LIBERO_PLUS[b]
            lines.append(
                f"- {a} ({rank_in[a]}) - {b} ({rank_in[b]}): {d:+.2f} [{lo:+.2f}, {hi:+.2f}]; paper "
                f"(LIBERO-Plus total): {paper:+.1f} points"
            )
    lines.append("")
    lines.append(
        "Ranks and the resolved list read each row in no_cot (the mode every row has). "
        "Resolved at 95% (non-overlapping intervals): "
        + (", ".join(resolved) if resolved else "none")
        + f". {result['note']}"
    )
    return "\n".join(lines + protocol_footer(result))


def _rank_mode(modes: dict) -> str:
    """The mode a row is ranked and compared in: no_cot where evaluated (every row can run it), else its
    first mode."""
    return "no_cot" if "no_cot" in modes else next(iter(modes))


def _retention_cell(r: dict) -> str:
    lo, hi = r["delta_ci95"]
    return f"{r['before']:.2f} -> {r['after']:.2f} ({r['delta']:+.2f} [{lo:+.2f}, {hi:+.2f}])"


def run_study(args: StudyArgs) -> dict:
    """Train and evaluate every row; writes out/study.json and out/table.md; returns the result."""
    from ervla.policy import PolicyConfig, with_flags

    with_flags(PolicyConfig(), args)  # PolicyConfig validates --noise-scale (one place), before any training
    if args.study == "backbones":
        from ervla.experiments.backbones import run_backbone_study

        return run_backbone_study(args)
    from ervla.vlm.retention import retention

    if args.knowledge is not None and not (Path(args.knowledge) / "backbone" / "config.json").is_file():
        raise ValueError(
            f"--knowledge {args.knowledge} has no backbone/config.json; give the folder "
            "`ervla vlm pretrain --out` wrote"
        )
    table_rows = _table(args)
    unknown = [r for r in args.rows if r not in table_rows]
    if unknown:
        raise ValueError(f"--rows {unknown} unknown; choose from {list(table_rows)}")
    asked = tuple(args.rows) or tuple(table_rows)
    args = replace(args, rows=asked)
    steps, seeds, episodes, max_steps = args.steps, args.seeds, args.episodes, args.max_steps
    size, demos = (128, 128), args.demos
    if args.quick:
        steps, seeds, episodes, max_steps, size, demos = 2, seeds[:1], 1, 8, (64, 64), 1
    check_benchmark(args, args.corpus)  # a LIBERO study that cannot run is refused before anything trains
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    args = replace(args, eval_seed=folder_eval_seed(out, args.eval_seed, legacy_if_evaluated=True))
    args = replace(args, task_seeds=args.task_seeds or folder_task_seeds(out))
    corpus = str(args.corpus) if args.corpus is not None else build_sim_corpus(
        out / "data", args.tasks, args.layout_spread, demos, expert_seed=args.expert_seed, image_size=size
    )  # fmt: skip
    before = None
    if args.knowledge is not None:
        from ervla.vlm.retention import knowledge

        kb = Path(args.knowledge) / "backbone"
        if args.backbone is None:
            args = replace(args, backbone=str(kb))
        q = args.knowledge_questions
        before = knowledge(Path(args.backbone), args.knowledge, q, out / f"knowledge_before-q{q}.json")
    if args.backbone is None:
        from ervla.model.config import TINY_BACKBONE_DIR
        from ervla.train.config import get_train_preset

        if get_train_preset(args.preset).model.backbone.model_id == TINY_BACKBONE_DIR:
            # the CPU presets' random tiny Qwen3-VL: built locally, once, beside the study's runs
            from ervla.model.vlm.tiny import build_tiny_checkpoint

            tiny = out / "tiny-backbone"
            if not (tiny / "config.json").exists():
                build_tiny_checkpoint(tiny)
            args = replace(args, backbone=str(tiny))
    # rows of an earlier invocation on this folder, finished with this recipe and protocol, join the table
    # from their caches (nothing trains or evaluates for them): the table grows run by run instead of
    # showing only the rows of the last command
    joined = tuple(
        r for r in table_rows
        if r not in asked and row_modes(r, args)
        and _finished(args, r, tuple(seeds), corpus, steps, out, episodes, max_steps)
    )  # fmt: skip
    if joined:
        log.info("rows already in %s join the table from their caches: %s", out, ", ".join(joined))
        args = replace(args, rows=tuple(r for r in table_rows if r in asked or r in joined))
    modes = {row: row_modes(row, args) for row in args.rows}
    jobs = []
    for row in args.rows:
        if not modes[row]:
            continue  # nothing to evaluate it in: not trained either
        jobs += [(row, seed, out / "runs" / _slug(row) / f"seed-{seed}") for seed in seeds]
    n_par = max(1, min(args.jobs, len(jobs)))
    threads = max(1, len(os.sched_getaffinity(0)) // n_par) if n_par > 1 else 0
    payload = [(args, row, seed, corpus, steps, run, episodes, max_steps, threads) for row, seed, run in jobs]
    done: dict[tuple[str, int], dict[str, list[dict]]] = {}
    afters: dict[tuple[str, int], dict] = {}
    protos: dict[tuple[str, int], dict[str, dict]] = {}
    if n_par == 1:
        for job in payload:
            row, seed, res, after, proto = _run_one(job)
            done[(row, seed)], afters[(row, seed)], protos[(row, seed)] = res, after, proto
    else:
        from ervla.annotate.executors import PoolExecutor

        pool = PoolExecutor(n_par)  # spawned workers that die with this process
        try:
            for row, seed, res, after, proto in pool.map_unordered(_run_one, payload):
                done[(row, seed)], afters[(row, seed)], protos[(row, seed)] = res, after, proto
                log.info("%s seed %d done (%d of %d runs)", row, seed, len(done), len(payload))
        finally:
            pool.close()
    rows: dict[str, dict] = {}
    for row in args.rows:
        if not modes[row]:
            log.warning("%s is not evaluated: it has no CoT, and --modes %s holds no no_cot", row, args.modes)
            continue
        per_mode = {m: [r for seed in seeds for r in done[(row, seed)][m]] for m in modes[row]}
        rows[row] = {m: summarize(recs) for m, recs in per_mode.items()}
        log.info("%s: %s", row, {m: round(s["success_rate"], 2) for m, s in rows[row].items()})
    result = {
        "preset": args.preset, "corpus": corpus, "steps": steps, "seeds": list(seeds), "tasks": args.tasks,
        "benchmark": args.benchmark, "layout_spread": args.layout_spread, "episodes_per_seed": episodes,
        "modes": list(args.modes),
        "perturbations": args.perturbations, "overrides": [*BASE_OVERRIDES, *args.set],
        "noise_scale": args.noise_scale,
        # how every evaluation ran: one record per row, mode and seed, and the deviations of them all
        "protocol": study_protocol(
            {row: {m: [protos[(row, seed)][m] for seed in seeds] for m in ms} for row, ms in rows.items()}
        ),
        "rows": rows,
        "successes": {  # episode successes per training seed: the differences' two-stage bootstrap
            row: {m: [[bool(r["success"]) for r in done[(row, seed)][m]] for seed in seeds] for m in ms}
            for row, ms in rows.items()
        },
        "knowledge": None if args.knowledge is None else str(args.knowledge),
        "retention": {} if before is None else {
            row: retention(before, [afters[(row, seed)] for seed in seeds]) for row in rows
        },
        "note": f"{len(seeds)} seed(s) x {episodes} episode(s) per row and mode, {steps} steps each, " + (
            f"the DiT sampled at noise scale {args.noise_scale:g}; the paper's numbers are LIBERO-Plus "
            "totals of the same ablations with Qwen3-VL-4B, pre-trained on its ECoT corpus and post-trained "
            "on LIBERO, so only orderings compare." if args.study != "fields" else
            "the AR CoT+FAST model in every row; the paper's are VLABench averages of Qwen3-VL-4B "
            "runs, so only signs and orderings compare."),
    }  # fmt: skip
    (out / "study.json").write_text(json.dumps(result, indent=2))
    if args.study == "fields":
        from ervla.experiments.fields import format_fields_table

        table = format_fields_table(result)
    else:
        table = format_table(result)
    (out / "table.md").write_text(table + "\n")
    log.info("table written to %s", out / "table.md")
    print(table)  # the result, as a table on stdout (not wrapped inside a log line)
    return result
