"""Does a policy use what its VLM knows? The paper's thesis in miniature (issue 24, item 3).

    python benchmarks/semantic.py --vlm runs/vlm --quick                 # a smoke run (minutes)
    python benchmarks/semantic.py --vlm runs/vlm --seeds 0,1,2 --steps 3000 --episodes 20   # both rows

Actions are learned only from tasks that name their target explicitly (the `basic` and `distractors`
tiers of one family, --family, randomized layouts); the policy is then asked to do the `semantic` tier,
whose instructions name the target by category, attribute or function ("the item made of aluminium",
"the item that should be thrown away"). Those facts appear in the VLM pre-training data of
`ervla vlm pretrain` and never in the action data, so a policy can only succeed there through knowledge
its backbone kept. For every row (an ablation of `ervla.train.config.ABLATIONS`, or full-insulation) and
seed, two backbones are trained the same way:
  - "knowledge": the pre-trained VLM (`<vlm>/backbone`);
  - "random": the same architecture and tokenizer at its random initialization (`<vlm>/base`, the
    control: it knows nothing).
Each checkpoint is evaluated closed loop on unseen seeds:
  - trained: the training tiers (can it do the skill at all);
  - paraphrased: the training tiers under the language perturbation (instructions never seen in training);
  - semantic: the semantic tier;
  - long horizon: the `long_horizon` tier (several objects in turn: the plan must track which step it is in;
    never in the action data either);
  - semantic, shuffled: the semantic tier with the instruction-shuffled control (each episode told another
    task's instruction), which must fall to chance.
Printed: SR, and the share of episodes whose own target was picked up at some step (did the policy go for
the object the instruction means, whether or not it then placed it), each with a 95% Wilson interval per
(row, backbone, setting) over all seeds, and the differences the claim needs with two-stage bootstrap
intervals (seeds, then episodes): knowledge - random on semantic, and semantic - shuffled per backbone.
Beside them, each run's knowledge retention (item 2): the held-out VQA accuracy of its backbone before and
after action training (`ervla.vlm.retention`, the same questions as benchmarks/retention.py), so a row is
judged on what it kept as well as on what it does. With `--vqa-weight` the same questions are also asked in
the policy's own /cot prompt (`ervla.vlm.prompt_probe`), the format co-training teaches them in (a second
retention block: chat before -> prompt after).
`--settings` picks (and orders) the settings evaluated, e.g. `--settings semantic,long-horizon` for a CoT
row's first look. For /cot columns it also prints which object each episode lifted first, split by whether
the first CoT named the target or another object (`follows_cot`): where the CoT names another object, a
policy that follows its CoT lifts that one. The table is also drawn (<out>/semantic-<hash>.png: a panel per
row, a bar per backbone and mode), and its cost is printed: the training runs' wall time and that of the
evaluations cached under them.
Every training run and evaluation is cached under --out; `--set` overrides get run folders of their own, and
`--vqa-weight` co-trains every run on the VLM pre-training split (the paper co-trains on VLM data).
`--arms` trains one backbone's runs only (two processes can share one --out, one arm each, once its
train_data exists; a last call with every arm prints the whole table from the caches).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

log = logging.getLogger("semantic")

SETTINGS = ("trained", "paraphrased", "semantic", "long horizon", "semantic, shuffled")
MODES = ("no_cot", "cot")  # policy modes a checkpoint is judged in: act directly, or reason first (CoT rows)


def known_mode(mode: str) -> bool:
    """A policy mode a checkpoint can be judged in: no_cot, cot, or refresh=k (`ervla.policy.config`)."""
    from ervla.policy.config import refresh_every

    try:
        refresh_every(mode)
    except ValueError:
        return False
    return True


def setting_key(setting: str) -> str:
    """A setting's name on the command line (--settings): "semantic, shuffled" -> "semantic-shuffled"."""
    return setting.replace(", ", "-").replace(" ", "-")


def column(setting: str, mode: str) -> str:
    """A table column: the setting, marked with its mode unless it is no_cot (the default)."""
    return setting if mode == "no_cot" else f"{setting} [{mode}]"


# the row comparisons the paper headlines (row a - row b, ablation names of `ervla.train.config.ABLATIONS`),
# printed when both rows ran: what the choice branch buys over end-to-end DiT conditioning, what CoT buys,
# what insulation buys without the choice branch, and what it costs ERVLA
ROW_PAIRS = (
    ("full", "no-choice"),
    ("full", "no-cot"),
    ("no-choice-insulation", "no-choice"),
    ("full", "full-insulation"),
)


@dataclass(frozen=True)
class Settings:
    """What `ervla.experiments.stages.evaluate_checkpoint` reads (its `EvalSettings`)."""

    tasks: str  # simulator tasks of the evaluation
    layout_spread: float  # object placement: 1 = fully randomized
    execute_steps: int  # actions executed per chunk
    perturbations: str  # e.g. "language=1"
    num_envs: int  # episodes in lockstep
    noise_scale: float  # the DiT's flow noise
    eval_seed: int | None  # first episode seed (the --out folder's); None = the studies' former fixed 100,000
    task_seeds: str = "distinct"  # how the tasks share the seeds out (`EvalConfig.task_seeds`; the folder's)


def settings(
    family: str,
    execute: int,
    num_envs: int,
    noise: float,
    eval_seed: int | None = None,
    task_seeds: str = "distinct",
) -> dict[str, tuple[Settings, str]]:
    """Setting name -> (what to evaluate, instructions "own" / "shuffled"); every setting starts its episodes
    at `eval_seed` and shares them out across tasks by `task_seeds`, so all of them, and every row and arm,
    share one drawn range."""
    trained = f"{family}/basic,{family}/distractors"
    semantic = f"{family}/semantic"

    def at(tasks: str, perturbations: str = "") -> Settings:
        return Settings(tasks, 1.0, execute, perturbations, num_envs, noise, eval_seed, task_seeds)

    return {
        "trained": (at(trained), "own"),
        "paraphrased": (at(trained, "language=1"), "own"),
        "semantic": (at(semantic), "own"),
        "long horizon": (at(f"{family}/long_horizon"), "own"),
        "semantic, shuffled": (at(semantic), "shuffled"),
    }


def cot_names_target(record: dict) -> bool | None:
    """Whether the first CoT the policy wrote in the episode names the episode's first target (the object of
    its first pick subtask, "pick up the <name>"); None without a CoT (a /no_cot episode, an older record).
    For the semantic tier this is the mechanism itself: the instruction does not name the object, so a CoT
    that does resolved "the thing you can eat" to "the apple"."""
    cots = record.get("cot") or []
    target = first_target(record)
    if not cots or target is None:
        return None
    return target in cots[0].lower()


def first_target(record: dict) -> str | None:
    """The object of the episode's first pick subtask ("pick up the <name>"), lower case; None without one
    (a task that picks nothing, a record from before `subtasks`)."""
    from ervla.eval.metrics import phase_of

    picks = [name for name in record.get("subtasks") or {} if phase_of(name) == "pick"]
    return picks[0].split(" the ", 1)[-1].strip().lower() if picks else None


def cot_object(record: dict) -> str | None:
    """The scene object the first CoT of the episode names (a catalog name, the longest that occurs, so
    "red toy car" wins over "toy car"); None without a CoT or when it names no object."""
    from ervla.envs.tabletop.catalog import CATALOG

    cots = record.get("cot") or []
    if not cots:
        return None
    text = cots[0].lower()
    names = [k.name for k in CATALOG.values() if k.name.lower() in text]
    return max(names, key=len) if names else None


def follows_cot(record: dict) -> tuple[str, str] | None:
    """Did the episode act on what its first CoT said? -> (whom the CoT named: "target" / "other",
    what was lifted first: "named" / "target" / "another" / "nothing"); None without a CoT naming an object or
    in records from before `lifted`. The closed-loop form of the mechanism: when the CoT names another
    object than the task's, a policy whose actions follow its CoT picks that object up, not the target."""
    named, target = cot_object(record), first_target(record)
    if named is None or target is None or "lifted" not in record:
        return None
    whom = "target" if named.lower() == target else "other"
    first = record["lifted"][0].lower() if record["lifted"] else None
    if first is None:
        return whom, "nothing"
    if first == named.lower():
        return whom, "named"
    return whom, "target" if first == target else "another"


def cot_drift(record: dict) -> tuple[bool, bool] | None:
    """How an episode's CoT moved over its queries -> (its CoTs name two or more objects, one of them
    releases an object ("release the ...", the rule planner's last phase) in an episode that lifted
    nothing); None without a CoT or in records from before `lifted`. A CoT regenerated at each query that
    switches objects, or runs ahead of the robot to the release, gives the actions reading it orders the
    scene does not support."""
    cots = record.get("cot") or []
    if not cots or "lifted" not in record:
        return None
    names = {x for x in (cot_object({"cot": [c]}) for c in cots) if x is not None}
    ahead = any("release the" in c.lower() for c in cots) and not record["lifted"]
    return len(names) >= 2, ahead


def target_picked(record: dict) -> bool:
    """Whether every pick subtask of the episode's own task was reached at some step (its `subtasks`)."""
    from ervla.eval.metrics import phase_of

    reached = record.get("subtasks") or {}
    flags = [done for name, done in reached.items() if phase_of(name) == "pick"]
    return bool(flags) and all(flags)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--vlm", type=Path, required=True, help="an `ervla vlm pretrain` folder (backbone/, base/)"
    )
    p.add_argument("--family", choices=("clearing", "drawer"), default="clearing", help="task family")
    p.add_argument("--rows", default="full,full-insulation", help="ablations joined by ','")
    p.add_argument("--seeds", default="0", help="training seeds joined by ','")
    p.add_argument("--steps", type=int, default=3000, help="learn-cpu steps per run")
    p.add_argument("--demos", type=int, default=60, help="demonstrations of the training tiers")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task and setting")
    p.add_argument("--head", choices=("flow", "choice"), default="choice", help="action head evaluated")
    p.add_argument("--noise-scale", type=float, default=0.0, help="flow noise of the flow head")
    p.add_argument("--execute", type=int, default=4, help="actions executed per chunk")
    p.add_argument("--num-envs", type=int, default=8, help="evaluation episodes in lockstep")
    p.add_argument(
        "--readout",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the position-keeping image readout (model.readout.kind=grid; not in the paper): randomized "
        "layouts stayed at 0/20 without it (benchmarks/learning.py, random-half)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        help="a learn-cpu override for every run (dotted=value, repeatable), e.g. optim.vlm_lr_scale=0.1; "
        "such runs get folders of their own",
    )
    p.add_argument("--arms", default="knowledge,random", help="backbones trained, joined by ','")
    p.add_argument(
        "--vqa-weight",
        type=float,
        default=0.0,
        help="co-train every run on the VLM pre-training's own training split (<vlm>/corpora/train, the "
        "paper's co-training with VLM data) at this mixture weight beside the demonstrations' 1 (0 = none). "
        "Retention is measured on the held-out scenes and compositions, which that split never holds. Such "
        "runs get folders of their own; a --versus-set baseline is always the table without it",
    )
    p.add_argument(
        "--versus-set",
        action="append",
        default=None,
        help="the --set overrides of a baseline table in the same --out (repeatable; 'none' = the table "
        "without overrides), e.g. the same study trained without CoT: each row's cached no_cot evaluations "
        "and retention there are compared with this table's, seed for seed (nothing is trained for it)",
    )
    p.add_argument(
        "--modes",
        default="no_cot",
        help="policy modes every checkpoint is judged in, joined by ',': no_cot, cot (the VLM writes its CoT "
        "first; needs a row trained with CoT, e.g. --set model.cot=true --set model.processor.p_cot=0.5), "
        "refresh=k (the CoT written every k queries, reused in between)",
    )
    p.add_argument(
        "--settings",
        default=",".join(map(setting_key, SETTINGS)),
        help="evaluation settings, joined by ',' (in the order they run; the rest are left out): "
        + ", ".join(map(setting_key, SETTINGS)),
    )
    p.add_argument(
        "--questions", type=int, default=600, help="held-out VQA questions per split for retention (0 = none)"
    )
    p.add_argument(
        "--eval-seed",
        type=int,
        help="first episode seed of every evaluation (default: drawn once per --out folder and recorded in "
        "<out>/eval_seed.json; a folder evaluated before the record keeps the former fixed 100,000)",
    )
    p.add_argument(
        "--cached-only",
        action="store_true",
        help="train and evaluate nothing: print the table from the runs and evaluations already cached (a "
        "seed, row or setting not yet made is left out, and each difference uses the seeds both sides have)",
    )
    p.add_argument("--quick", action="store_true", help="a smoke run: 4 demos, 20 steps, 1 episode")
    p.add_argument("--out", type=Path, default=Path("runs/semantic"))
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    from ervla.eval.metrics import wilson
    from ervla.eval.seeds import folder_eval_seed, folder_task_seeds
    from ervla.experiments.stages import build_sim_corpus, evaluate_checkpoint
    from ervla.io_utils import atomic_write_json
    from ervla.train.config import ABLATIONS
    from ervla.vlm.prompt_probe import checkpoint_knowledge
    from ervla.vlm.retention import knowledge
    from learning import train

    table = {**ABLATIONS, "full-insulation": ("model.knowledge_insulation=true",)}
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in table]
    if bad:
        p.error(f"--rows {bad}: choose from {sorted(table)}")
    for row in rows:  # a --set of the key a row is defined by would silently make it another row
        own = {o.split("=", 1)[0] for o in table[row]}
        clash = [o for o in args.set if o.split("=", 1)[0] in own]
        if clash:
            p.error(f"--set {clash} overrides row {row!r}'s own switch {table[row]}; drop it, or name "
                    "the row whose switch it is")  # fmt: skip
    if args.vqa_weight < 0:
        p.error(f"--vqa-weight {args.vqa_weight}: give a mixture weight >= 0 (0 = no VQA co-training)")
    vqa = None
    if args.vqa_weight > 0:
        split = args.vlm / "corpora" / "train"
        if not (split / "vqa.json").is_file():
            p.error(f"--vqa-weight: {split} holds no vqa.json; give the `ervla vlm pretrain --out` folder "
                    "that wrote it as --vlm, or drop --vqa-weight")  # fmt: skip
        vqa = (str(split), args.vqa_weight)
    backbones = {"knowledge": args.vlm / "backbone", "random": args.vlm / "base"}
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    if not arms or set(arms) - set(backbones):
        p.error(f"--arms {args.arms!r}: choose from {sorted(backbones)}")
    backbones = {a: f for a, f in backbones.items() if a in arms}
    for name, folder in backbones.items():
        if not (folder / "config.json").is_file():
            p.error(f"{folder} has no config.json ({name} backbone); run `ervla vlm pretrain --out "
                    f"{args.vlm}` with the tiny-knowledge base first")  # fmt: skip
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or not all(known_mode(m) for m in modes):
        p.error(f"--modes {args.modes!r}: choose from {', '.join(MODES)}, or refresh=k (the CoT written on "
                "queries 0, k, 2k, ... and reused in between)")  # fmt: skip
    by_key = {setting_key(name): name for name in SETTINGS}
    keys = [n.strip() for n in args.settings.split(",") if n.strip()]
    if not keys or set(keys) - set(by_key):
        p.error(f"--settings {args.settings!r}: choose from {', '.join(by_key)}")
    chosen = [by_key[k] for k in keys]
    columns = [column(name, mode) for name in chosen for mode in modes]
    demos, steps, episodes, max_steps = args.demos, args.steps, args.episodes, None
    if args.quick:
        demos, steps, episodes, max_steps = 4, 20, 1, 40
    tiers = f"{args.family}/basic,{args.family}/distractors"
    corpus = build_sim_corpus(args.out / "train_data", tiers, 1.0, demos, 0, None, workers=1)
    seed0 = folder_eval_seed(args.out, args.eval_seed, legacy_if_evaluated=True)
    task_seeds = folder_task_seeds(args.out)  # a folder evaluated before the field keeps "shared"
    every = settings(args.family, args.execute, args.num_envs, args.noise_scale, seed0, task_seeds)
    evals = {name: every[name] for name in chosen}
    # (row, arm, setting) -> per seed, per episode: success, and "the target was picked up at some step"
    # (every pick subtask of the task reached: a policy that goes for the named object, whether or not it
    # then places it; a wrong object picked does not count)
    runs: dict[tuple[str, str, str], list[list[bool]]] = {}
    picks: dict[tuple[str, str, str], list[list[bool]]] = {}
    # (row, arm, setting) -> per seed, per episode: its episode seed, the layout's label. Under shared task
    # seeds (a folder evaluated before 2026-12-25) one seed is one layout for every task: the differences
    # resample those clusters together (`sr_difference`)
    layouts: dict[tuple[str, str, str], list[list[int]]] = {}
    named: dict[tuple[str, str, str], list[bool]] = {}  # (row, arm, cot column) -> "the CoT names the target"
    # (row, arm, cot column) -> per episode whose first CoT names an object, `follows_cot`'s pair
    followed: dict[tuple[str, str, str], list[tuple[str, str]]] = {}
    drift: dict[tuple[str, str, str], list[tuple[bool, bool]]] = {}  # (row, arm, cot column) -> `cot_drift`
    wrote: dict[tuple[str, str, str], list[int]] = {}  # (row, arm, cot column) -> [episodes with a CoT, all]
    kept: dict[tuple[str, str], list[dict]] = {}  # (row, arm) -> per seed, knowledge() after action training
    # (row, arm) -> per seed, the same questions asked in the policy's /cot prompt (rows co-trained on VQA
    # learn the answers in that format: `ervla.vlm.prompt_probe`; rows without VQA answer nothing there)
    kept_prompt: dict[tuple[str, str], list[dict]] = {}
    trained: list[Path] = []  # the training run folders of the table (for its cost)
    before = {
        arm: knowledge(folder, args.vlm, args.questions, args.out / f"knowledge_before-{arm}.json")
        for arm, folder in backbones.items()
        if args.questions
    }
    # extra --set overrides name their runs (a hash), so they never reuse a run trained without them
    extra = folder_suffix(args.set, args.vqa_weight)
    for row in rows:
        for arm, backbone in backbones.items():
            for seed in seeds:
                run = run_folder(args.out, row, args.readout, arm, seed, args.set, args.vqa_weight)
                overrides = run_overrides(table[row], args.readout, seed, args.set)
                if args.cached_only and not (run / "train" / "train_wall_s.json").exists():
                    continue  # never trained (or not to its end)
                ckpt, _ = train(corpus, run / "train", backbone, steps, overrides, vqa)
                trained.append(run / "train")
                if any(m != "no_cot" for m in modes):
                    check_cot_trained(ckpt)
                after_file = run / "knowledge_after.json"
                if args.questions and not (args.cached_only and not after_file.exists()):
                    after = knowledge(ckpt / "backbone", args.vlm, args.questions, after_file)
                    kept.setdefault((row, arm), []).append(after)
                prompt_file = run / "knowledge_after_prompt.json"
                wanted = args.questions and args.vqa_weight > 0
                if wanted and not (args.cached_only and not prompt_file.exists()):
                    after = checkpoint_knowledge(ckpt, args.vlm, args.questions, prompt_file)
                    kept_prompt.setdefault((row, arm), []).append(after)
                for name, (st, instr) in evals.items():
                    for mode in modes:
                        recs = evaluate_checkpoint(
                            st, ckpt, mode, episodes, max_steps, args.head, instr, args.cached_only
                        )
                        if recs is None:  # --cached-only: not evaluated yet
                            continue
                        col = column(name, mode)
                        runs.setdefault((row, arm, col), []).append([bool(r["success"]) for r in recs])
                        layouts.setdefault((row, arm, col), []).append([int(r["seed"]) for r in recs])
                        picks.setdefault((row, arm, col), []).append([target_picked(r) for r in recs])
                        said = [x for x in map(cot_names_target, recs) if x is not None]
                        if mode != "no_cot":
                            named.setdefault((row, arm, col), []).extend(said)
                            acted = [x for x in map(follows_cot, recs) if x is not None]
                            followed.setdefault((row, arm, col), []).extend(acted)
                            moved = [x for x in map(cot_drift, recs) if x is not None]
                            drift.setdefault((row, arm, col), []).extend(moved)
                            n_wrote = sum(bool(r.get("cot")) for r in recs)  # an empty CoT acts /no_cot
                            w = wrote.setdefault((row, arm, col), [0, 0])
                            w[0], w[1] = w[0] + n_wrote, w[1] + len(recs)
    versus: tuple[dict, dict, dict, dict] = ({}, {}, {}, {})
    if args.versus_set is not None:
        base_set = [o for o in args.versus_set if o != "none"]
        folders = {
            (row, arm, seed): [run_folder(args.out, row, args.readout, arm, seed, args.set, args.vqa_weight),
                               run_folder(args.out, row, args.readout, arm, seed, base_set)]
            for row in rows for arm in backbones for seed in seeds
        }  # fmt: skip
        versus = load_versus(
            folders, table, backbones, base_set, args, corpus, steps, evals, episodes, max_steps
        )
    report: dict = {"vlm": str(args.vlm), "family": args.family, "steps": steps, "demos": demos,
                    "episodes_per_task": episodes, "head": args.head, "noise_scale": args.noise_scale,
                    "readout": args.readout, "seeds": seeds, "modes": modes, "eval_seed": seed0,
                    "task_seeds": task_seeds,
                    "overrides": list(args.set), "vqa_weight": args.vqa_weight, "arms": list(backbones),
                    "rows": {}}  # fmt: skip
    print(f"\nOn unseen seeds after {steps} learn-cpu steps on {tiers} ({demos} demos), {args.head} head, "
          f"seeds {seeds}, episodes from seed {seed0:,} ({task_seeds} across tasks):")  # fmt: skip
    if task_seeds == "shared":  # the intervals below: Wilson per cell counts episodes; differences do not
        print(f"  (shared task seeds: a setting's {episodes} episodes per task are {episodes} layouts; the "
              "cells' Wilson intervals count every episode, the differences resample layouts)")  # fmt: skip
    for title, metric, key in (("SR", runs, "success_rate"), ("target picked up", picks, "target_picked")):
        print(f"  {title}:\n  {'row':<20} {'backbone':<10} " + " ".join(f"{s:>20}" for s in columns))
        for row in rows:
            for arm in backbones:
                cells = []
                for name in columns:
                    if (row, arm, name) not in metric:  # --cached-only: not evaluated
                        cells.append("-")
                        continue
                    flat = [x for run in metric[(row, arm, name)] for x in run]
                    k, n = sum(flat), len(flat)
                    lo, hi = wilson(k, n)
                    cells.append(f"{k / n:.2f} [{lo:.2f}, {hi:.2f}]")
                    cell = report["rows"].setdefault(f"{row}/{arm}", {}).setdefault(name, {"episodes": n})
                    cell.update(
                        {key: k / n, f"{key}_ci95": [lo, hi], f"{key}_by_seed": metric[(row, arm, name)]}
                    )
                print(f"  {row:<20} {arm:<10} " + " ".join(f"{c:>20}" for c in cells))
    if named:
        print("\n  the first CoT names the episode's target (episodes with a CoT; an episode whose every CoT "
              "came out empty acted /no_cot):")  # fmt: skip
        for (row, arm, col), said in named.items():
            lo, hi = wilson(sum(said), len(said)) if said else (0.0, 1.0)
            n_wrote, total = wrote[(row, arm, col)]
            print(f"  {row:<20} {arm:<10} {col:<28} {sum(said)}/{len(said)} [{lo:.2f}, {hi:.2f}]; "
                  f"{n_wrote} of {total} episodes wrote a CoT")  # fmt: skip
            cell = report["rows"][f"{row}/{arm}"][col]
            cell["cot_names_target"], cell["episodes_with_cot"] = [sum(said), len(said)], [n_wrote, total]
        print_naming_difference(named, report)
    if any(followed.values()):
        print_following(followed, report)
    if any(drift.values()):
        print_drift(drift, report)
    if kept:
        print_retention(rows, list(backbones), before, kept, report)
    if kept_prompt:
        print_retention(rows, list(backbones), before, kept_prompt, report, prompt=True)
    print("\ndifferences (two-stage bootstrap over seeds, then episodes):")
    for title, metric, key in (("SR", runs, "success"), ("target picked", picks, "picked")):
        for row in rows:
            label, cell = f"  {row}, {title}", report["rows"]
            for mode in modes:
                sem, tag = column("semantic", mode), "" if mode == "no_cot" else f"_{mode}"
                if len(backbones) == 2:  # the semantic tier, and the trained ones: does pre-training help
                    pairs = ((sem, "semantic_vs_random"), (column("trained", mode), "trained_vs_random"))
                    for name, field in pairs:
                        show_difference(f"{label}: {name}, knowledge - random", metric,
                                        (row, "knowledge", name), (row, "random", name), cell,
                                        f"{row}/knowledge", f"{field}_{key}{tag}", layouts)  # fmt: skip
                for arm in backbones:
                    show_difference(f"{label}: {arm}, {sem} - shuffled control", metric, (row, arm, sem),
                                    (row, arm, column("semantic, shuffled", mode)), cell, f"{row}/{arm}",
                                    f"semantic_vs_shuffled_{key}{tag}", layouts)  # fmt: skip
            if "cot" in modes and "no_cot" in modes:  # the paper's CoT claim on the same checkpoints
                for arm in backbones:
                    for name in ("semantic", "long horizon", "trained"):
                        show_difference(f"{label}: {arm}, {name}, cot - no_cot", metric,
                                        (row, arm, column(name, "cot")), (row, arm, name), cell,
                                        f"{row}/{arm}", f"cot_vs_no_cot_{name}_{key}", layouts)  # fmt: skip
    print_row_differences(rows, list(backbones), runs, kept, report, columns, layouts)
    if args.versus_set is not None:
        cols = [(column(name, mode), name) for name in chosen for mode in modes]
        print_versus(rows, list(backbones), runs, kept, *versus, args.versus_set, report, cols, layouts)
    report["cost"] = print_cost(trained)
    name = "semantic" + extra + ("" if len(backbones) == 2 else f"-{arms[0]}")
    atomic_write_json(args.out / f"{name}.json", report)
    log.info("wrote %s", args.out / f"{name}.json")
    panels = study_panels(report, rows, list(backbones), chosen, modes)
    if panels:
        from ervla.eval.learning_plot import draw_panels

        title = f"semantic study ({args.family}): closed-loop success rate"
        sub = f"{steps} steps, {args.head} head, seeds {seeds}, {episodes} per task from seed {seed0:,}"
        log.info("picture: %s", draw_panels(panels, args.out / f"{name}.png", title, sub))


def print_naming_difference(named: dict, report: dict) -> None:
    """Print (and keep) how much more often the first CoT names the target when told the semantic instruction
    than when told another task's (the shuffled control), per row, arm and mode: does the VLM resolve the
    reference, whatever the actions then do. Episodes pooled over seeds, resampled one by one."""
    from ervla.eval.metrics import sr_difference

    head = "semantic ["  # `column`'s "<setting> [<mode>]": the semantic tier's columns of a CoT mode
    for (row, arm, col), said in named.items():
        if not col.startswith(head):
            continue
        ctrl = named.get((row, arm, column("semantic, shuffled", col[len(head) : -1])))
        if not said or not ctrl:
            continue
        d = sr_difference([said], [ctrl])
        print(f"  {row:<20} {arm:<10} {col:<28} names the target, semantic - shuffled: {d[0]:+.2f} "
              f"[{d[1]:+.2f}, {d[2]:+.2f}]")  # fmt: skip
        report["rows"][f"{row}/{arm}"][col]["cot_names_target_vs_shuffled"] = list(d)


def print_drift(drift: dict, report: dict) -> None:
    """Print (and keep) `cot_drift`'s counts per row, arm and /cot column."""
    print("\n  the CoT over an episode's queries (episodes with a CoT): names two or more objects; "
          "releases an object in an episode that lifted nothing:")  # fmt: skip
    for (row, arm, col), pairs in drift.items():
        if not pairs:
            continue
        n, many, ahead = len(pairs), sum(a for a, _ in pairs), sum(b for _, b in pairs)
        print(f"  {row:<20} {arm:<10} {col:<28} {many}/{n} = {many / n:.2f}; {ahead}/{n} = {ahead / n:.2f}")
        report["rows"][f"{row}/{arm}"][col]["cot_drift"] = {"episodes": n, "objects_2plus": many,
                                                             "release_without_lift": ahead}  # fmt: skip


def print_following(followed: dict, report: dict) -> None:
    """Print (and put in `report`) what the first object lifted was, by whom the first CoT named: the
    policy follows its CoT where it lifts the object named, above all where that is not the target."""
    from ervla.eval.metrics import wilson

    print("\n  the first object lifted, by whom the first CoT named (episodes whose CoT names an object):")
    for (row, arm, col), pairs in followed.items():
        cell = report["rows"][f"{row}/{arm}"][col]
        out = cell.setdefault("first_lifted_by_cot", {})
        for whom in ("target", "other"):
            got = [what for w, what in pairs if w == whom]
            if not got:
                continue
            counts = {what: got.count(what) for what in ("named", "target", "another", "nothing")}
            k, n = counts["named"], len(got)
            lo, hi = wilson(k, n)
            out[whom] = {**counts, "episodes": n, "named_rate_ci95": [lo, hi]}
            rest = ", ".join(f"{v} {what}" for what, v in counts.items() if what != "named" and v)
            print(f"  {row:<20} {arm:<10} {col:<28} CoT names the {whom:<6}: lifts it {k}/{n} = {k / n:.2f} "
                  f"[{lo:.2f}, {hi:.2f}]" + (f"; first lifted: {rest}" if rest else ""))  # fmt: skip


def study_panels(report: dict, rows: list[str], arms: list[str], names: list[str], modes: list[str]) -> list:
    """The picture of the table, as `ervla.eval.learning_plot` panels: one per row, a group of bars per
    setting, one bar per backbone and mode ("knowledge", "knowledge, cot", ...) with its Wilson interval;
    what was not evaluated is left out."""
    from ervla.eval.learning_plot import Group, Panel

    panels = []
    for row in rows:
        groups = []
        for name in names:
            bars = []
            for arm in arms:
                for mode in modes:
                    cell = report["rows"].get(f"{row}/{arm}", {}).get(column(name, mode))
                    if cell and "success_rate" in cell:
                        label = arm if mode == "no_cot" else f"{arm}, {mode}"
                        stats = {"success_rate": cell["success_rate"], "ci95": cell["success_rate_ci95"],
                                 "episodes": cell["episodes"]}  # fmt: skip
                        bars.append((label, stats))
            if bars:
                groups.append(Group(name, tuple(bars), ()))
        if groups:
            panels.append(Panel(f"{row}: SR by setting", tuple(groups)))
    return panels


def print_cost(trained: list[Path]) -> dict:
    """What the table cost: the training runs' wall time (each on the cores it had) and that of the
    evaluations cached under them (`stages.evaluation_wall_s`; those cached before the field are counted,
    untimed)."""
    import json

    from ervla.experiments.stages import evaluation_wall_s

    train_s = sum(json.loads((t / "train_wall_s.json").read_text())["wall_s"] for t in trained)
    evals = [evaluation_wall_s(t) for t in trained]
    eval_s, timed, n = (sum(e[i] for e in evals) for i in range(3))
    print(f"\n  cost: {len(trained)} training runs, {train_s / 3600:.1f} h of training wall time; "
          f"{n} evaluations, {timed} of them timed: {eval_s / 3600:.1f} h")  # fmt: skip
    return {"training_runs": len(trained), "train_wall_h": train_s / 3600, "evaluations": n,
            "evaluations_timed": timed, "eval_wall_h": eval_s / 3600}  # fmt: skip


def print_retention(
    rows: list[str],
    arms: list[str],
    before: dict[str, dict],
    kept: dict[tuple[str, str], list[dict]],
    report: dict,
    prompt: bool = False,
) -> None:
    """Each row's held-out VQA accuracy before / after action training (mean over seeds), the paired change
    with its 95% interval (questions of every seed pooled), into `report` too. prompt: `kept` was asked in
    the policy's /cot prompt (`ervla.vlm.prompt_probe`); before stays the pre-trained VLM in its chat
    format (a fresh model has never seen the prompt: it answers nothing there)."""
    from ervla.vlm.retention import SPLITS, retention

    if prompt:
        print("\n  knowledge retention asked in the policy's /cot prompt (chat before -> prompt after):")
    else:
        print("\n  knowledge retention (held-out VQA, short answers):")
    print(f"  {'row':<20} {'backbone':<10} " + " ".join(f"{s:>34}" for s in SPLITS))
    for row in rows:
        for arm in arms:
            if (row, arm) not in kept:  # --cached-only: not measured
                continue
            r = retention(before[arm], kept[(row, arm)])
            cells = [
                f"{r[s]['before']:.3f} -> {r[s]['after']:.3f} ({r[s]['delta']:+.3f} "
                f"[{r[s]['delta_ci95'][0]:+.3f}, {r[s]['delta_ci95'][1]:+.3f}])"
                for s in SPLITS
            ]
            print(f"  {row:<20} {arm:<10} " + " ".join(f"{c:>34}" for c in cells))
            key = "retention_prompt" if prompt else "retention"
            cell = {s: dict(r[s]) for s in SPLITS}
            if prompt:  # an NLL change would subtract a chat-format NLL from a prompt-format one
                for s in SPLITS:
                    del cell[s]["nll_delta"]
                    nll = [a[s]["answer_nll"] for a in kept[(row, arm)]]
                    cell[s]["answer_nll_after"] = sum(nll) / len(nll)
            report["rows"].setdefault(f"{row}/{arm}", {})[key] = cell | {
                "after_by_seed": {s: [a[s]["short_accuracy"] for a in kept[(row, arm)]] for s in SPLITS}
            }


def show_difference(
    label: str,
    metric: dict,
    a: tuple,
    b: tuple,
    rows: dict,
    row: str,
    field: str,
    layouts: dict | None = None,
) -> None:
    """Print metric[a] - metric[b] with its two-stage bootstrap interval and keep it in rows[row][field];
    nothing where a side was not evaluated (--cached-only). layouts: `difference`'s."""
    if a not in metric or b not in metric:
        return
    d = difference(metric, a, metric, b, layouts or {})
    print(f"{label}: {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]")
    rows.setdefault(row, {})[field] = list(d)


def difference(
    metric_a: dict, a: tuple, metric_b: dict, b: tuple, layouts_a: dict, layouts_b: dict | None = None
) -> tuple[float, float, float]:
    """metric_a[a] - metric_b[b] (per seed, per episode) with `sr_difference`'s interval, each side's episodes
    clustered by their layout label where `layouts_a` / `layouts_b` (default: layouts_a) hold one for the
    key: episodes of one episode seed are one cluster (distinct task seeds make every episode its own)."""
    from ervla.eval.metrics import sr_difference

    layouts_b = layouts_a if layouts_b is None else layouts_b
    return sr_difference(metric_a[a], metric_b[b], clusters_a=layouts_a.get(a), clusters_b=layouts_b.get(b))


def retention_difference(a: list[dict], b: list[dict], split: str) -> tuple[float, float, float]:
    """Held-out VQA accuracy after training, side a - side b (per seed: `knowledge()`'s records), with
    `sr_difference`'s interval; the questions of one held-out scene (ids "<scene>/<n>"; 600 questions fell
    on 135-147 scenes in runs/vlm-aux) are resampled together, as they share one image."""
    from ervla.eval.metrics import sr_difference

    def sides(kept: list[dict]) -> tuple[list[list[bool]], list[list[str]]]:
        correct = [[bool(c) for c in k[split]["correct"]] for k in kept]
        scenes = [[str(q).split("/", 1)[0] for q in k[split]["questions"]] for k in kept]
        return correct, scenes

    (ca, sa), (cb, sb) = sides(a), sides(b)
    return sr_difference(ca, cb, clusters_a=sa, clusters_b=sb)


def check_cot_trained(ckpt: Path) -> None:
    """`--modes cot` judges a policy that writes its CoT first: refuse a checkpoint trained without CoT text
    (its VLM never learned to write one, and `cot` mode would decode noise before acting)."""
    from ervla.io_utils import read_json_object

    model = read_json_object(Path(ckpt) / "ervla_config.json")
    cot, p_cot = bool(model.get("cot")), float((model.get("processor") or {}).get("p_cot", 0.0))
    if not cot or p_cot <= 0:
        raise SystemExit(
            f"--modes cot / refresh=k: {ckpt} was trained without CoT (model.cot={cot}, "
            f"model.processor.p_cot={p_cot:g}); train the rows with --set model.cot=true "
            "--set model.processor.p_cot=0.5, or judge them with --modes no_cot"
        )


def folder_suffix(sets: list[str], vqa_weight: float = 0.0) -> str:
    """What names a run (and its table's files) beyond its row, arm and seed: "-" and a hash of the --set
    overrides and of the VQA co-training weight when there is one (a pseudo-override, so a run without VQA
    keeps the folder it always had); "" for neither."""
    from ervla.eval.cache import cache_key

    key = [*sets, f"vqa_weight={vqa_weight:g}"] if vqa_weight > 0 else list(sets)
    return f"-{cache_key(sorted(key))[:8]}" if key else ""


def run_folder(
    out: Path, row: str, readout: bool, arm: str, seed: int, sets: list[str], vqa_weight: float = 0.0
) -> Path:
    """One training run's folder under --out: row, readout, backbone, seed, and a hash of the --set
    overrides and VQA co-training (so runs trained with other overrides never share a folder)."""
    return out / f"{row}{'-readout' if readout else ''}-{arm}-s{seed}{folder_suffix(sets, vqa_weight)}"


def run_overrides(row_switches: tuple[str, ...], readout: bool, seed: int, sets: list[str]) -> list[str]:
    """The learn-cpu overrides of one training run: the row's switches, the readout, the seed, the --set."""
    from learning import READOUT

    return [*row_switches, *(READOUT if readout else ()), f"seed={seed}", "data.num_workers=0", *sets]


def load_versus(
    folders: dict, table: dict, backbones: dict, base_set: list[str], args, corpus, steps: int, evals: dict,
    episodes: int, max_steps: int | None
) -> tuple[dict, dict, dict, dict]:  # fmt: skip
    """The --versus-set table's cached runs: per (row, arm, setting) and seed, the no_cot episodes' success;
    per (row, arm) and seed, the retention after training; per row, whether this table trained with CoT and
    that one without; per (row, arm, setting) and seed, the episodes' seeds (their layouts, `difference`).
    folders: (row, arm, seed) -> [this run folder, the baseline's]. Nothing is trained or evaluated: a seed
    or setting the baseline never made is left out."""
    from ervla.experiments.stages import evaluate_checkpoint
    from ervla.vlm.retention import knowledge
    from learning import train

    runs: dict[tuple[str, str, str], list[list[bool]]] = {}
    layouts: dict[tuple[str, str, str], list[list[int]]] = {}
    kept: dict[tuple[str, str], list[dict]] = {}
    cot: dict[str, bool] = {}
    for (row, arm, seed), (mine, base) in folders.items():
        if not (base / "train" / "train_wall_s.json").exists():
            continue
        overrides = run_overrides(table[row], args.readout, seed, base_set)
        ckpt, _ = train(corpus, base / "train", backbones[arm], steps, overrides, None)
        cot[row] = trained_with_cot(mine / "train") and not trained_with_cot(base / "train")
        if (base / "knowledge_after.json").exists() and args.questions:
            after = knowledge(ckpt / "backbone", args.vlm, args.questions, base / "knowledge_after.json")
            kept.setdefault((row, arm), []).append(after)
        for name, (st, instr) in evals.items():
            recs = evaluate_checkpoint(st, ckpt, "no_cot", episodes, max_steps, args.head, instr, True)
            if recs is not None:
                runs.setdefault((row, arm, name), []).append([bool(r["success"]) for r in recs])
                layouts.setdefault((row, arm, name), []).append([int(r["seed"]) for r in recs])
    return runs, kept, cot, layouts


def trained_with_cot(train_dir: Path) -> bool:
    """Whether a run trained with CoT text (its train_config.json: model.cot and a p_cot > 0)."""
    from ervla.io_utils import read_json_object

    model = read_json_object(Path(train_dir) / "train_config.json").get("model") or {}
    return bool(model.get("cot")) and float((model.get("processor") or {}).get("p_cot", 0.0)) > 0


def print_versus(
    rows: list[str],
    arms: list[str],
    runs: dict[tuple[str, str, str], list[list[bool]]],
    kept: dict[tuple[str, str], list[dict]],
    versus: dict[tuple[str, str, str], list[list[bool]]],
    versus_kept: dict[tuple[str, str], list[dict]],
    versus_cot: dict[str, bool],
    versus_layouts: dict[tuple[str, str, str], list[list[int]]],
    versus_set: list[str],
    report: dict,
    cols: list[tuple[str, str]],
    layouts: dict[tuple[str, str, str], list[list[int]]] | None = None,
) -> None:
    """This table's row - the same row of the --versus-set table (its no_cot mode), per column of this table
    (cols: (column, its setting); a [cot] column is this table's test-time CoT against the baseline acting
    directly) and retained split, with two-stage bootstrap intervals; where this table trained with CoT and
    that one without, the paper's ERVLA - No CoT (LIBERO-Plus) beside it."""
    from ervla.vlm.retention import SPLITS

    print(f"\nthis table - the table of --versus-set {' '.join(versus_set)} (same rows, seeds and episodes):")
    for row in rows:
        paper = paper_delta(row, "no-cot") if versus_cot.get(row) else None
        cite = f"; paper's ERVLA - No CoT, LIBERO-Plus: {paper:+.1f} points" if paper is not None else ""
        for arm in arms:
            out: dict = {"paper_libero_plus_points": paper}
            cells = []
            for col, name in cols:
                if (row, arm, col) in runs and (row, arm, name) in versus:
                    d = difference(
                        runs, (row, arm, col), versus, (row, arm, name), layouts or {}, versus_layouts
                    )
                    out[col] = list(d)
                    cells.append(f"{col} {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]")
            if (row, arm) in kept and (row, arm) in versus_kept:
                for split in SPLITS:
                    d = retention_difference(kept[(row, arm)], versus_kept[(row, arm)], split)
                    out[f"retention_{split}"] = list(d)
                    cells.append(f"retained {split} {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]")
            if not cells:
                continue
            print(f"  {row}, {arm}{cite}:")
            for c in cells:
                print(f"    {c}")
            report.setdefault("versus", {"versus_set": list(versus_set)})[f"{row}/{arm}"] = out


def paper_delta(a: str, b: str) -> float | None:
    """The paper's LIBERO-Plus total of row a minus row b (Table 2, SR points), None where it has no row."""
    from ervla.experiments.ablations import PAPER_LIBERO_PLUS, ROWS

    name = {key: title for title, key in ROWS.items() if isinstance(key, str)}
    pa, pb = PAPER_LIBERO_PLUS.get(name.get(a, "")), PAPER_LIBERO_PLUS.get(name.get(b, ""))
    return None if pa is None or pb is None else pa - pb


def print_row_differences(
    rows: list[str],
    arms: list[str],
    runs: dict[tuple[str, str, str], list[list[bool]]],
    kept: dict[tuple[str, str], list[dict]],
    report: dict,
    columns: tuple[str, ...] | list[str] = SETTINGS,
    layouts: dict[tuple[str, str, str], list[list[int]]] | None = None,
) -> None:
    """For each of ROW_PAIRS whose rows both ran: SR(a) - SR(b) per setting and held-out VQA accuracy after
    action training (a - b) per split, each with a two-stage bootstrap interval (training seeds, then
    episodes / questions), beside the paper's LIBERO-Plus difference of the same rows (the paper measures
    no retention: its claim there is a direction, not a number)."""
    from ervla.vlm.retention import SPLITS

    pairs = [(a, b) for a, b in ROW_PAIRS if a in rows and b in rows]
    if not pairs:
        return
    print("\nrow differences, a - b (two-stage bootstrap over seeds, then episodes / questions):")
    for a, b in pairs:
        paper = paper_delta(a, b)
        cite = f"paper, LIBERO-Plus total: {paper:+.1f} points" if paper is not None else "paper: no such row"
        for arm in arms:
            out: dict = {"paper_libero_plus_points": paper}
            cells = []
            for name in columns:
                if (a, arm, name) not in runs or (b, arm, name) not in runs:  # --cached-only: not evaluated
                    continue
                d = difference(runs, (a, arm, name), runs, (b, arm, name), layouts or {})
                out[name] = list(d)
                cells.append(f"{name} {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]")
            if (a, arm) in kept and (b, arm) in kept:
                for split in SPLITS:
                    d = retention_difference(kept[(a, arm)], kept[(b, arm)], split)
                    out[f"retention_{split}"] = list(d)
                    cells.append(f"retained {split} {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]")
            if not cells:  # --cached-only: neither a setting nor retention on both sides
                continue
            print(f"  {a} - {b}, {arm} ({cite}):")
            for c in cells:
                print(f"    {c}")
            report.setdefault("row_differences", {})[f"{a}-{b}/{arm}"] = out


if __name__ == "__main__":
    main()
