"""Does ERVLA learn on a CPU? generate -> annotate -> train (learn-cpu) -> closed loop on unseen seeds.

    python benchmarks/learning.py --target fixed    # clearing/basic/red_can, one fixed layout (spread 0)
    python benchmarks/learning.py --target random-half   # clearing/basic/red_can, layout spread 0.5
    python benchmarks/learning.py --target random   # clearing/basic, fully randomized layouts (spread 1)
    python benchmarks/learning.py --target fixed --steps 300 --episodes 4 --eval-episodes 3   # a quick look
    python benchmarks/learning.py --target random --minutes 60   # the steps a timed probe says fit 60 min

Printed (and written to <out>/learning.json):
  - closed-loop success rate with a 95% Wilson interval on unseen episode seeds of the choice head and of
    the flow head at each --flow-noise-scales (default 1 and 0), beside the scripted expert
    (privileged simulator state) and a uniform random policy on the same seeds, tasks, step budget and
    stop rule;
  - open-loop action error on held-out demonstrations (other seeds than the training ones) in raw action
    units per dim group, against the mean-action baseline (predicting the training mean everywhere);
  - image sensitivity: how much the predicted chunk changes when a frame's images are swapped for those of
    another frame of the same episode (same state and instruction), next to how much the ground truth
    differs between the two frames. A policy that ignores its cameras scores ~0 here.
Stages are cached under --out (delete a stage's folder, or pass --fresh, to rerun it). Training runs on
every core this process may use (the figures say how many and how long).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

log = logging.getLogger("learning")


@dataclass(frozen=True)
class Target:
    """One learning target: the data a policy is cloned from and the episodes it is judged on."""

    tasks: str  # simulator tasks of the data and of the evaluation
    layout_spread: float  # object placement: 0 one fixed layout, 1 fully randomized
    demos: int  # training demonstrations
    steps: int  # learn-cpu training steps
    expert_seed: int | None  # one demonstration style (None: each demonstration its own)
    action_noise: float  # DART noise on the executed demonstration motion (m)
    init_jitter: float  # start-pose jitter of the demonstrations ("robot_init=s"; 0.1 ~ +-1 cm, +-3 deg yaw)
    # evaluation settings, each its own table: "" = the start the demonstrations had. With one layout, an
    # unjittered start and the deterministic choice head, every episode is the same rollout (its interval
    # is then not a rate); a small start jitter makes the episodes independent
    evals: tuple[str, ...]
    # grounding supervision: simulator scenes (`ervla sim vqa`, other seeds than data and evaluation) whose
    # object-box questions are mixed into training at this weight; 0 scenes = demonstrations only (measured
    # on random-half at 3000 steps: 1,800 scenes at weight 0.3 left the answers constant and did not help)
    vqa_scenes: int = 0
    vqa_weight: float = 0.3
    # learn-cpu overrides of this target (before --set ones): the randomized targets add the position-keeping
    # image readout (ervla.model.ervla.readout; without it random-half stayed at 0/20 after 12000 steps)
    overrides: tuple[str, ...] = ()
    # multi-task targets also judge the choice head told another evaluated task's instruction (the
    # instruction-shuffled control, `EvalConfig.instructions="shuffled"`): a policy that follows its
    # instruction drops there to the rate of one that ignores it
    shuffled_control: bool = False


READOUT = ("model.readout.kind=grid",)
TARGETS = {
    # one layout, one demonstration style, one start: the skill as demonstrated, then 3 mm start jitter
    "fixed": Target("clearing/basic/red_can", 0.0, 8, 1500, 7, 0.0, 0.0, ("", "robot_init=0.03")),
    # half the randomization: the red can anywhere in the middle 17 x 23 cm of the object region (and its yaw
    # in +-90 deg), a new placement per episode; 120 demonstrations of one style; measured with the readout:
    # 8000 steps (82.8 min on one core), choice 0.50 [0.30, 0.70], flow 0.45; without it 0/20 after 12000
    "random-half": Target("clearing/basic/red_can", 0.5, 120, 8000, 7, 0.0, 0.0, ("",), overrides=READOUT),
    # every episode its own object positions and yaws; measured with the readout on 2 cores: --minutes 60
    # (seed 2) chose 15,814 steps (0.21 s/step there), 56.1 min, on 40 episodes choice 0.60 [0.45, 0.74],
    # flow 0.82 [0.68, 0.91], flow at noise 0 0.97 [0.87, 1.00]; 7000 steps (seed 1, 0.48 s/step) in 56.2
    # min, choice 0.80 [0.65, 0.90] on 40, flow at noise 0 0.42; 8000 steps (seed 0) in 69.5 min, choice
    # 0.60 [0.39, 0.78] on 20, flow 0.20 (noise 0: 0.50); 6000 steps (seed 0) in 63.2 min, choice 0.27
    # [0.17, 0.39] on 60; 10000 steps (121.7 min on one busy core) choice 0.80 on 20. With learn-cpu's
    # target clip (5 std, its default since 2026-12-24), 10000 steps (28-34 min on one idle core of the
    # current machine), 60 episodes each from a drawn range: flow at noise 0 0.73 / 0.77 / 0.92 on seeds
    # 0 / 1 / 2, choice 0.78 / 0.42 / 0.73; seed 0 again on new demonstrations and episodes: ODE 0.83,
    # choice 0.80, noise 1 0.38, noise 1 drawn once per episode 0.07 (docs/results/learning.md)
    "random": Target("clearing/basic", 1.0, 120, 10000, 7, 0.004, 0.1, ("",), overrides=READOUT),
    # one policy for the basic tier of both families (issue 27 item 3): every task of clearing/basic and
    # drawer/basic, randomized as "random", twice the demonstrations; measured (seed 0, 26000 steps, 91.4
    # min on one core, 60 episodes per family): clearing 0.83 choice / 1.00 flow ODE, drawer 0.02 / 0.10
    # (flow at noise 1: 0.73 / 0.15; docs/results/learning.md)
    "multi-basic": Target(
        "clearing/basic,drawer/basic",
        1.0,
        240,
        26000,
        7,
        0.004,
        0.1,
        ("",),
        overrides=READOUT,
        shuffled_control=True,
    ),
    # the drawer family alone, with multi-basic's drawer share (its 120 drawer demonstrations, half of its
    # 26000 steps): multi-basic's drawer failure is the skill if this fails too, the mix if it does not
    "drawer-basic": Target("drawer/basic", 1.0, 120, 13000, 7, 0.004, 0.1, ("",), overrides=READOUT),
    # then the distractors tier on top of it (targets named among look-alike objects); measured (seed 0, with
    # the grasp goal, 76.1 min on one core, 60 episodes per family and tier): flow ODE 0.10 / 0.02 on clearing
    # basic / distractors, 0.03 / 0.05 on drawer's; the drawer opens in every episode, the pick is lost;
    # without the goal (same data and episodes, 101 min) flow ODE 0.11 overall, +0.06 [+0.01, +0.11]
    # (docs/results/learning.md)
    "multi-distractors": Target(
        "clearing/basic,drawer/basic,clearing/distractors,drawer/distractors",
        1.0,
        360,
        16000,
        7,
        0.004,
        0.1,
        ("",),
        overrides=READOUT,
        shuffled_control=True,
    ),
}
# `--axes`: the suite's seven perturbation axes, each alone at this strength, judged with the choice head
AXIS_STRENGTH = 0.5
VIEWS = ("front", "wrist")


def tiny_config(pairs: list[str]):
    """`--tiny` key=value pairs -> the TinyVLMConfig the work folder's backbone is built with; a value is
    cast to its field's type (patch_size=8: 8 x 8 image tokens per 128-pixel view instead of 4 x 4)."""
    from dataclasses import fields

    from ervla.model.vlm.tiny import TinyVLMConfig

    known = {f.name: f for f in fields(TinyVLMConfig)}
    changes = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known or key == "tokenizer_corpus":
            names = ", ".join(k for k in known if k != "tokenizer_corpus")
            raise SystemExit(f"--tiny {pair!r}: give key=value with a key of TinyVLMConfig ({names})")
        kind = type(getattr(TinyVLMConfig(), key))
        try:
            changes[key] = kind(value) if kind is not bool else value.lower() in ("1", "true", "yes")
        except ValueError:
            raise SystemExit(f"--tiny {pair!r}: {key} takes a {kind.__name__}") from None
    return replace(TinyVLMConfig(), **changes)


def ensure_backbone(backbone: Path, tiny) -> None:
    """Build the work folder's tiny backbone once, and refuse a folder built with other `--tiny` sizes (its
    cached training would silently be of another model)."""
    from ervla.io_utils import atomic_write_json
    from ervla.model.vlm.tiny import build_tiny_checkpoint

    record = backbone / "tiny_vlm.json"
    want = {k: v for k, v in asdict(tiny).items() if k != "tokenizer_corpus"}
    if (backbone / "config.json").exists():
        # folders built before --tiny existed hold the default sizes
        have = json.loads(record.read_text()) if record.exists() else None
        default = {k: v for k, v in asdict(type(tiny)()).items() if k != "tokenizer_corpus"}
        if (have or default) != want:
            raise SystemExit(
                f"{backbone} was built with other tiny-VLM sizes ({have or 'the defaults'}) than --tiny asks "
                f"({want}); give another --out for the new sizes"
            )
        return
    build_tiny_checkpoint(backbone, tiny)
    atomic_write_json(record, want)


# a run checkpoints every RESUME_EVERY steps, and a stopped one (a session's end, a crash) continues from its
# last checkpoint: the trainer's exact resume gives the weights of one uninterrupted run (bitwise on CPU,
# tests/train), so a run longer than a session is not lost
RESUME_EVERY = 1000


def _config(corpus: str, out: Path, backbone: Path, steps: int, overrides: list[str],
            vqa: tuple[str, float] | None):  # fmt: skip
    from ervla.train.config import CorpusEntry, get_train_preset

    cfg = get_train_preset(
        "learn-cpu",
        [f"model.backbone.model_id={backbone}", f"output_dir={out}", f"steps={steps}",
         f"checkpoint.every={min(steps, RESUME_EVERY)}", "checkpoint.keep_last=2", "val.every=0",
         "log.progress=false", *overrides],
    )  # fmt: skip
    corpora = (CorpusEntry("learn", corpus, 1.0),)
    if vqa is not None:
        corpora += (CorpusEntry("scene-vqa", vqa[0], vqa[1]),)
    return replace(cfg, data=replace(cfg.data, corpora=corpora))


# a long run is slower than a short probe of it (measured on one idle machine: 0.48 s/step in a 150-step
# probe, 0.53 over the first 1850 steps of a 7000-step run, 0.482 over all of them; a 60-step probe: 0.415)
PROBE_STEPS, DRIFT = 60, 1.2


def steps_for_minutes(corpus: str, out: Path, backbone: Path, minutes: float, overrides: list[str],
                      vqa: tuple[str, float] | None) -> tuple[int, float]:  # fmt: skip
    """How many learn-cpu steps fit `minutes` on this machine, probe included -> (steps, probe wall s): a
    timed run of PROBE_STEPS (its last two thirds timed, the first pay for the loader's start and cold
    caches), times DRIFT, into what the probe left of the budget."""
    from ervla.train.trainer import Trainer

    t0 = time.perf_counter()
    stamps: list[float] = []

    def stamp(step, m, batch):
        stamps.append(time.perf_counter())
        return batch

    probe = out.parent / "probe"
    Trainer(_config(corpus, probe, backbone, PROBE_STEPS, overrides, vqa), batch_hook=stamp).fit()
    shutil.rmtree(probe, ignore_errors=True)
    k = len(stamps) // 3
    per_step = (stamps[-1] - stamps[k]) / (len(stamps) - 1 - k)
    wall = time.perf_counter() - t0
    steps = int((minutes * 60 - wall) / (per_step * DRIFT))
    if steps < 100:
        raise SystemExit(
            f"--minutes {minutes:g}: {per_step:.2f} s/step here leaves {steps} steps; give more minutes"
        )
    log.info("probe: %.3f s/step -> %d steps fit %g min (x%.2f drift, the probe's %.0f s included)",
             per_step, steps, minutes, DRIFT, wall)  # fmt: skip
    return steps, wall


def train(
    corpus: str,
    out: Path,
    backbone: Path,
    steps: int,
    overrides: list[str],
    vqa: tuple[str, float] | None,
    probe_s: float = 0.0,
) -> tuple[Path, float]:
    import torch

    from ervla.io_utils import atomic_write_json
    from ervla.train.checkpoint import CHECKPOINTS_DIR, LATEST_FILE, resolve_checkpoint
    from ervla.train.loader import training_threads
    from ervla.train.trainer import Trainer

    done = out / "train_wall_s.json"
    if done.exists():
        return resolve_checkpoint("latest", out), json.loads(done.read_text())["wall_s"]
    cfg = _config(corpus, out, backbone, steps, overrides, vqa)
    # the trainer runs on `training_threads` beside its loader workers (cores of their own) and restores
    # the count after, so evaluation has every core again
    threads = min(torch.get_num_threads(), training_threads(cfg.data.num_workers))
    partial = out / "train_wall_partial.json"  # the wall time of the stopped processes before this one
    before = json.loads(partial.read_text())["wall_s"] if partial.exists() else 0.0
    resume = "latest" if (out / CHECKPOINTS_DIR / LATEST_FILE).is_file() else None
    if resume:
        log.info("%s: continuing from its last checkpoint (%s)", out, resolve_checkpoint("latest", out).name)
    t0 = time.perf_counter()

    def clock(step, m, batch):  # the wall time so far, for a process stopped before the end
        if m == 0 and step % cfg.checkpoint.every == 0:
            atomic_write_json(partial, {"wall_s": before + time.perf_counter() - t0, "step": step})
        return batch

    Trainer(cfg, resume=resume, batch_hook=clock).fit()
    wall = before + time.perf_counter() - t0
    # the stage's cache marker (a rerun trusts it, and --minutes reads its steps): written whole or not at all
    atomic_write_json(done, {"wall_s": wall, "steps": steps, "threads": threads, "probe_s": probe_s,
                             "loader_workers": cfg.data.num_workers,
                             "resumed": resume is not None})  # fmt: skip
    partial.unlink(missing_ok=True)
    return resolve_checkpoint("latest", out), wall


def heads(noise_scales: tuple[float, ...], episode_scales: tuple[float, ...] = ()) -> dict[str, dict]:
    """Report name -> PolicyConfig fields: the choice branch's best-scored candidate, then the DiT's flow
    samples at each noise scale (1 = a sample of the learned distribution, 0 = the ODE from zero noise),
    then at each of episode_scales with one noise draw per episode (`PolicyConfig.noise_draw`; closed loop
    only: an open-loop chunk is one draw either way)."""
    out: dict[str, dict] = {"choice head": {"head": "choice"}}
    for s in noise_scales:
        out["flow (DiT)" if s == 1 else f"flow, noise {s:g}"] = {"head": "flow", "noise_scale": s}
    for s in episode_scales:
        out[f"flow, noise {s:g}, one draw per episode"] = {
            "head": "flow",
            "noise_scale": s,
            "noise_draw": "episode",
        }
    return out


def closed_loop(
    ckpt: Path, target: Target, episodes: int, execute: int, perturbations: str, envs: int,
    noise_scales: tuple[float, ...], seed: int, references: bool = True, only: tuple[str, ...] = (),
    task_seeds: str = "distinct", episode_scales: tuple[float, ...] = (),
) -> dict:  # fmt: skip
    """Every head of `heads`, the scripted expert and a random policy, on the same unseen seeds, step
    budget and stop rule; task_seeds: `EvalConfig.task_seeds`."""
    from ervla.eval.cache import cache_path, cached
    from ervla.eval.config import EvalConfig
    from ervla.eval.metrics import phase_rates, wilson
    from ervla.eval.protocol import protocol_line, tabletop_protocol
    from ervla.eval.references import evaluate_references
    from ervla.eval.runner import evaluate
    from ervla.policy import ErvlaPolicy, read_saved_config

    cfg = EvalConfig(tasks=target.tasks, episodes=episodes, seed=seed, layout_spread=target.layout_spread,
                     perturbations=perturbations, cameras=VIEWS, execute_steps=execute,
                     num_envs=envs, progress=True, task_seeds=task_seeds)  # fmt: skip

    def rate(records) -> dict:
        n, k = len(records), sum(x.success for x in records)
        progress = float(np.mean([x.max_progress for x in records]))
        # where the episodes got to: each phase's (open / pick / put) subtasks reached at any step
        phases = phase_rates([x.subtasks for x in records if x.subtasks])
        return {"success_rate": k / n, "ci95": wilson(k, n), "episodes": n, "progress": progress,
                "phases_reached": phases}  # fmt: skip

    def summary(r) -> dict:
        groups: dict[str, list] = {}
        for x in r.records:
            groups.setdefault(f"{x.family}/{x.tier}", []).append(x)
        by = {g: rate(v) for g, v in sorted(groups.items())} if len(groups) > 1 else {}
        return {**rate(r.records), "wall_s": r.wall_s, "by_family_tier": by}

    # each head's result is cached beside the checkpoint, keyed by the head and every evaluation setting:
    # a rerun with another --flow-noise-scales evaluates only the new heads
    # keyed without task_seeds when it is "shared", so caches written before the field (all shared) still hit
    setting = {k: v for k, v in asdict(cfg).items() if k != "progress" and (k, v) != ("task_seeds", "shared")}
    out = {}
    table = heads(noise_scales, episode_scales)
    if target.shuffled_control:
        table["choice head, shuffled instructions"] = {"head": "choice", "instructions": "shuffled"}
    for name, h in table.items():
        if only and name not in only:
            continue

        def run(name: str = name, h: dict = h) -> dict:
            h = dict(h)
            e_cfg = replace(cfg, instructions=h.pop("instructions", "own"))
            # the head's fields over the checkpoint's saved policy config (its snapping / clipping kept)
            policy = ErvlaPolicy.load(ckpt, cfg=replace(read_saved_config(ckpt), **h))
            result = summary(evaluate(policy, e_cfg))
            result["protocol"] = tabletop_protocol(e_cfg, policy)
            log.info("%s: %s", name, protocol_line(result["protocol"]))
            return {"head": h, "setting": setting, "result": result}

        out[name] = cached(cache_path(ckpt.parent.parent, name, [str(ckpt), h, setting]), run)["result"]
    if references:
        # the expert and the random policy depend on the setting only (not on the checkpoint): cached beside
        # the run too, so each --axes axis or rerun evaluates them once
        def refs() -> dict:
            return {
                "setting": setting,
                "result": {k: summary(r) for k, r in evaluate_references(cfg).items()},
            }

        out |= cached(cache_path(ckpt.parent.parent, "references", [setting]), refs)["result"]
    return out


MIN_EVAL_EPISODES = 60  # per head and setting: a 95% Wilson interval is then +-0.12 or tighter


def open_loop(ckpt: Path, held_out: str, train_corpus: str, head: dict) -> dict:
    """Held-out demonstrations: raw-unit action MAE of the policy vs the mean action, and image swaps."""
    from ervla.data.corpus import Corpus
    from ervla.policy import ErvlaPolicy, read_saved_config

    policy = ErvlaPolicy.load(ckpt, cfg=replace(read_saved_config(ckpt), **head))
    tr, ho = Corpus(train_corpus), Corpus(held_out)
    mean = np.concatenate([tr.episode_arrays(e)[0] for e in range(tr.num_episodes)]).mean(0)
    err, base, swap, gt_diff = [], [], [], []
    rng = np.random.default_rng(0)
    for e in range(ho.num_episodes):
        actions, states = ho.episode_arrays(e)
        T = len(actions)
        for t in rng.choice(T - 8, size=min(6, T - 8), replace=False):
            t = int(t)
            f = ho.frame(int(ho.offsets[e] + t), VIEWS)
            obs = {"images": f["images"], "instruction": f["instruction"], "state": states[t]}
            policy.reset()
            a = policy.infer(obs)["actions"][:8]
            gt = actions[t : t + 8]
            err.append(np.abs(a - gt).mean(0))
            base.append(np.abs(mean - gt).mean(0))
            u = int((t + T // 2) % (T - 8))  # another phase of the same episode
            other = ho.frame(int(ho.offsets[e] + u), VIEWS)
            policy.reset()
            b = policy.infer({**obs, "images": other["images"]})["actions"][:8]
            swap.append(np.abs(b - a).mean(0))
            gt_diff.append(np.abs(actions[u : u + 8] - gt).mean(0))

    def groups(x):
        x = np.mean(x, 0)
        return {"pos_mm": float(1000 * x[:3].mean()), "rot_mrad": float(1000 * x[3:6].mean()),
                "gripper": float(x[6])}  # fmt: skip

    return {"policy": groups(err), "mean_action": groups(base), "image_swap_change": groups(swap),
            "ground_truth_change": groups(gt_diff), "samples": len(err)}  # fmt: skip


# what two learning.json must share to have run the same episodes (a report before the field task_seeds ran
# "shared" seeds)
SAME_EPISODES = ("tasks", "layout_spread", "eval_seed", "task_seeds", "eval_episodes_per_task")


def versus(out: Path | list[Path], other: Path | list[Path]) -> dict:
    """Print and return SR(out) - SR(other) for every (closed-loop setting, head) both sides judged, with
    `sr_difference`'s bootstrap interval. A side may be several work folders of one recipe (its training
    seeds): the interval is then two-stage, seeds resampled, then episodes. Every folder must have run the
    same episodes (SAME_EPISODES): then, with a seed range per task, every episode is a layout of its own
    and resampling episodes is right. Under shared task seeds (one layout for every task of a seed) the
    interval counts correlated episodes as independent; the printout says so."""
    from ervla.eval.metrics import sr_difference

    sides = [
        [out] if isinstance(out, Path) else list(out),
        [other] if isinstance(other, Path) else list(other),
    ]
    reports: list[list[dict]] = []
    for folders in sides:
        reps = []
        for folder in folders:
            rep = folder / "learning.json"
            if not rep.exists():
                raise SystemExit(
                    f"--versus: {rep} does not exist; run the benchmark with --out {folder} first"
                )
            r = json.loads(rep.read_text())
            reps.append({**r, "task_seeds": r.get("task_seeds", "shared")})
        reports.append(reps)
    first, first_dir = reports[0][0], sides[0][0]
    for reps, folders in zip(reports, sides, strict=True):
        for r, folder in zip(reps, folders, strict=True):
            differ = [
                f"{k} {first.get(k)!r} vs {r.get(k)!r}" for k in SAME_EPISODES if first.get(k) != r.get(k)
            ]
            if differ:
                fix = "evaluate both on one protocol (--eval-seed, --task-seeds, --eval-episodes) first"
                raise SystemExit(
                    f"--versus: {first_dir} and {folder} ran other episodes ({'; '.join(differ)}); {fix}"
                )
    a = first
    names = [", ".join(str(f) for f in folders) for folders in sides]
    print(f"\n{names[0]} - {names[1]}: the same {a['tasks']} episodes ({a['eval_episodes_per_task']} per "
          f"task from seed {a['eval_seed']}, {a['task_seeds']} across tasks); bootstrap over "
          + ("training seeds, then episodes:" if max(map(len, sides)) > 1 else "episodes:"))  # fmt: skip
    if a["task_seeds"] == "shared":
        print(
            "  (shared task seeds: the episodes of one seed share a layout; these intervals are too narrow)"
        )

    def successes(r: dict) -> list[bool]:
        k = round(r["success_rate"] * r["episodes"])
        return [True] * k + [False] * (r["episodes"] - k)

    result: dict = {}
    for setting, heads_a in a["closed_loop"].items():
        for head in heads_a:
            if head in ("expert", "random"):
                continue
            cells = [[r["closed_loop"].get(setting, {}).get(head) for r in reps] for reps in reports]
            if any(c is None for side in cells for c in side):
                continue
            runs = [[successes(c) for c in side] for side in cells]
            d = sr_difference(*runs)
            result[f"{setting or 'start as demonstrated'} / {head}"] = list(d)
            rates = [" / ".join(f"{c['success_rate']:.2f}" for c in side) for side in cells]
            print(f"  {setting or 'start as demonstrated'}, {head}: {rates[0]} vs "
                  f"{rates[1]}: {d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]")  # fmt: skip
    return result


def draw(out: Path) -> Path:
    """<out>/learning.png from <out>/learning.json: SR with its 95% interval per family/tier and head beside
    the expert and random, and the choice head per perturbation axis when the run judged them."""
    from ervla.eval.learning_plot import PLOT_FILE, plot_learning

    rep = out / "learning.json"
    if not rep.exists():
        raise SystemExit(f"--plot-only: {rep} does not exist; run the benchmark with --out {out} first")
    return plot_learning(json.loads(rep.read_text()), out / PLOT_FILE)


def main() -> None:
    from ervla.eval.config import TASK_SEED_MODES
    from ervla.eval.seeds import EVAL_SEED_RANGE, folder_eval_seed, folder_task_seeds

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", choices=sorted(TARGETS), default="fixed")
    p.add_argument("--episodes", type=int, help="training demonstrations (default per target)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="training steps (default per target)")
    budget.add_argument("--minutes", type=float,
                        help="train the steps that fit this budget here, a timed probe included")  # fmt: skip
    p.add_argument("--eval-episodes", type=int,
                   help="closed-loop episodes per task (default: the fewest that give >= "
                        f"{MIN_EVAL_EPISODES} per head over the target's tasks)")  # fmt: skip
    p.add_argument(
        "--eval-seed",
        type=int,
        help=f"first episode seed of the closed loop (default: drawn once per work folder from "
        f"[{EVAL_SEED_RANGE[0]:,}, {EVAL_SEED_RANGE[1]:,}) and recorded in <out>/eval_seed.json)",
    )
    p.add_argument(
        "--task-seeds",
        choices=TASK_SEED_MODES,
        help="how the tasks share the seeds out: distinct (a range per task, its own layouts) or shared "
        "(every task seed + j: one seed placed the target alike in every task, the protocol before "
        "2026-12-25); "
        "default: the work folder's record (shared for a folder recorded before the field)",
    )
    p.add_argument(
        "--curve",
        type=int,
        default=0,
        help="also checkpoint the run this many times and judge the choice head and the flow "
        "head at noise 0 at each (a learning curve on the same seeds; 0 = final only)",
    )
    p.add_argument("--axes", action="store_true",
                   help=f"also judge the choice head under each of the suite's seven perturbation axes alone "
                        f"(strength {AXIS_STRENGTH:g})")  # fmt: skip
    p.add_argument("--execute", type=int, default=4, help="actions executed per chunk before re-querying")
    p.add_argument("--num-envs", type=int, default=8,
                   help="closed-loop episodes in lockstep, one batched policy forward per step")  # fmt: skip
    p.add_argument("--flow-noise-scales", default="1,0",
                   help="noise scales (temperatures) the flow head is judged at (1 = a sample, 0 = the "
                        "deterministic ODE from zero noise)")  # fmt: skip
    p.add_argument(
        "--episode-noise-scales",
        default="",
        help="also judge the flow head closed loop at these noise scales with one noise draw per episode "
        "instead of one per chunk (PolicyConfig.noise_draw='episode'), e.g. 1",
    )
    p.add_argument("--set", action="append", default=[], help="extra learn-cpu overrides (dotted=value)")
    p.add_argument("--vqa-scenes", type=int, help="simulator scenes of object-box VQA mixed into training")
    p.add_argument("--vqa-weight", type=float, help="mixture weight of that VQA corpus (demonstrations: 1)")
    p.add_argument("--tiny", action="append", default=[],
                   help="tiny-VLM size key=value (a TinyVLMConfig field; patch_size=8 gives 8 x 8 tokens per "
                        "view), built into the work folder's backbone once")  # fmt: skip
    p.add_argument("--out", type=Path, default=None, help="work folder (default runs/learning/<target>)")
    p.add_argument("--fresh", action="store_true", help="delete the work folder first")
    p.add_argument(
        "--plot-only",
        action="store_true",
        help="only redraw <out>/learning.png from <out>/learning.json (no training, no evaluation)",
    )
    p.add_argument(
        "--versus",
        help="only compare <out>/learning.json with this work folder's (no training, no evaluation): each "
        "head's SR difference per closed-loop setting with a bootstrap interval; refused unless both ran "
        "the same episodes (tasks, layout spread, eval seed, task seeds, episodes per task). Folders joined "
        "by ',' are one recipe's training seeds, pooled (a two-stage bootstrap); --pool adds --out's",
    )
    p.add_argument(
        "--pool",
        default="",
        help="with --versus: more work folders of --out's recipe (its other training seeds), joined by ','",
    )
    args = p.parse_args()
    if args.plot_only:
        print(f"  picture: {draw(args.out or Path('runs/learning') / args.target)}")
        return
    if args.versus is not None:
        mine = [args.out or Path("runs/learning") / args.target] + [
            Path(x) for x in args.pool.split(",") if x
        ]
        versus(mine, [Path(x) for x in args.versus.split(",") if x])
        return
    try:
        scales = tuple(float(x) for x in args.flow_noise_scales.split(",") if x.strip())
    except ValueError:
        p.error(f"--flow-noise-scales {args.flow_noise_scales!r}: use numbers >= 0 joined by ',' (1,0)")
    if not scales or min(scales) < 0:
        p.error(f"--flow-noise-scales {args.flow_noise_scales!r}: use numbers >= 0 joined by ',' (1,0)")
    try:
        episode_scales = tuple(float(x) for x in args.episode_noise_scales.split(",") if x.strip())
    except ValueError:
        p.error(f"--episode-noise-scales {args.episode_noise_scales!r}: use numbers >= 0 joined by ',' (1)")
    if episode_scales and min(episode_scales) < 0:
        p.error(f"--episode-noise-scales {args.episode_noise_scales!r}: use numbers >= 0 joined by ',' (1)")
    tiny = tiny_config(args.tiny)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    import torch

    from ervla.experiments.stages import build_sim_corpus

    target = TARGETS[args.target]
    vqa = {"vqa_scenes": args.vqa_scenes, "vqa_weight": args.vqa_weight}
    vqa = {k: v for k, v in vqa.items() if v is not None}
    target = replace(target, demos=args.episodes or target.demos, steps=args.steps or target.steps, **vqa)
    tasks, spread, n_demo, n_steps = target.tasks, target.layout_spread, target.demos, target.steps
    jitter = f"robot_init={target.init_jitter:g}" if target.init_jitter else ""
    out = args.out or Path("runs/learning") / args.target
    if args.fresh and out.exists():
        shutil.rmtree(out)
    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    workers = max(1, min(2, cores))
    noise = target.action_noise
    c_train = build_sim_corpus(out / "train_data", tasks, spread, n_demo, 0, target.expert_seed,
                               workers=workers, action_noise=noise, perturbations=jitter)  # fmt: skip
    # held-out demonstrations: other seeds (other starts / layouts) and their own styles, no DART noise
    c_held = build_sim_corpus(out / "held_out", tasks, spread, max(2, n_demo // 10), 50_000, workers=workers,
                              perturbations=jitter)  # fmt: skip
    vqa = None
    if target.vqa_scenes:
        from ervla.envs.tabletop.vqa import SceneVqaArgs, build_scene_vqa

        v_dir = out / "scene_vqa"
        if not (v_dir / "vqa.json").exists():
            build_scene_vqa(SceneVqaArgs(tasks=tasks, scenes=target.vqa_scenes, out=v_dir,
                                         layout_spread=spread, views=VIEWS, perturbations=jitter,
                                         overwrite=True))  # fmt: skip
        vqa = (str(v_dir), target.vqa_weight)
    overrides = [*target.overrides, *args.set]
    from ervla.eval.config import EvalConfig

    n_tasks = len(EvalConfig(tasks=tasks).task_specs())
    per_task = args.eval_episodes or -(-MIN_EVAL_EPISODES // n_tasks)
    seed0 = folder_eval_seed(out, args.eval_seed)  # drawn once per work folder, recorded
    task_seeds = args.task_seeds or folder_task_seeds(out)
    if args.curve == 1 or args.curve < 0:
        p.error(f"--curve {args.curve}: give 0 (final checkpoint only) or a count >= 2")
    ensure_backbone(out / "tiny-backbone", tiny)
    probe_s = 0.0
    if args.minutes is not None:
        done = out / "train" / "train_wall_s.json"
        if done.exists():  # the trained stage is cached: its steps are those its probe chose
            cached = json.loads(done.read_text())
            n_steps, probe_s = cached["steps"], cached.get("probe_s", 0.0)
        else:
            n_steps, probe_s = steps_for_minutes(c_train, out / "train", out / "tiny-backbone", args.minutes,
                                                 overrides, vqa)  # fmt: skip
    if args.curve:  # checkpoints at every n_steps // curve steps and at the end, all kept
        every = max(1, n_steps // args.curve)
        overrides += [f"checkpoint.every={every}", f"checkpoint.keep_last={args.curve + 1}"]
    ckpt, wall = train(c_train, out / "train", out / "tiny-backbone", n_steps, overrides, vqa, probe_s)
    ol = {name: open_loop(ckpt, c_held, c_train, h) for name, h in heads(scales).items()}
    cl = {p: closed_loop(ckpt, target, per_task, args.execute, p, args.num_envs, scales, seed0,
                         task_seeds=task_seeds, episode_scales=episode_scales)
          for p in target.evals}  # fmt: skip
    if args.axes:
        from ervla.envs.tabletop.perturb import AXES

        for axis in AXES:
            cl[f"{axis}={AXIS_STRENGTH:g}"] = closed_loop(
                ckpt, target, per_task, args.execute, f"{axis}={AXIS_STRENGTH:g}", args.num_envs, (),
                seed0, references=True, only=("choice head",), task_seeds=task_seeds)  # fmt: skip
    curve = {}
    if args.curve:
        from ervla.train.checkpoint import list_checkpoints

        for c in list_checkpoints(out / "train")[:-1]:  # the last one is the final checkpoint above
            curve[c.name] = closed_loop(c, target, per_task, args.execute, target.evals[0], args.num_envs,
                                        (0.0,), seed0, references=False,
                                        only=("choice head", "flow, noise 0"),
                                        task_seeds=task_seeds)  # fmt: skip
    report = {"target": args.target, **asdict(target), "demonstrations": n_demo,
              "steps": n_steps, "train_wall_min": wall / 60, "probe_min": probe_s / 60, "cores": cores,
              "checkpoint": str(ckpt), "tiny": args.tiny,
              "overrides": overrides, "eval_seed": seed0, "task_seeds": task_seeds,
              "eval_episodes_per_task": per_task,
              "closed_loop": cl, "curve": curve, "open_loop": ol}  # fmt: skip
    from ervla.eval.protocol import protocol_line
    from ervla.io_utils import atomic_write_json

    atomic_write_json(out / "learning.json", report, indent=2)
    print(
        f"\nlearning benchmark: {tasks} (layout spread {spread:g}), {n_demo} demos, {n_steps} steps of "
        f"learn-cpu in {wall / 60:.1f} min on {cores} core(s)"
        + (
            f" (steps chosen by a {probe_s / 60:.1f}-min probe to fit {args.minutes:g} min)"
            if probe_s
            else ""
        )
        + f"; DART {target.action_noise * 1000:g} mm, "
        f"start jitter {target.init_jitter:g}; eval seeds from {seed0} ({per_task} per task x {n_tasks} "
        f"task(s), {task_seeds} across tasks), execute {args.execute}, "
        f"{args.num_envs} envs in lockstep"
        + (f"; scene VQA {target.vqa_scenes}, weight {target.vqa_weight:g}" if target.vqa_scenes else "")
        + (f"; overrides {' '.join(overrides)}" if overrides else "")
        + (f"; tiny VLM {' '.join(args.tiny)}" if args.tiny else "")
    )
    for pert, table in cl.items():
        print(f"  closed loop, {pert if pert else 'start as demonstrated'}:")
        records = [r["protocol"] for r in table.values() if "protocol" in r]
        if records:  # the heads differ only in head / noise: the first one's line stands for the block
            print(f"    {protocol_line(records[0])}")
        for name, r in table.items():
            lo, hi = r["ci95"]
            print(f"    {name:16s} SR {r['success_rate']:.2f}  95% CI [{lo:.2f}, {hi:.2f}]  "
                  f"max progress {r['progress']:.2f}  ({r['episodes']} episodes)")  # fmt: skip
            for g, b in r.get("by_family_tier", {}).items():
                phases = ", ".join(f"{k} {v:.2f}" for k, v in (b.get("phases_reached") or {}).items())
                print(f"      {g:24s} SR {b['success_rate']:.2f}  95% CI [{b['ci95'][0]:.2f}, "
                      f"{b['ci95'][1]:.2f}]  ({b['episodes']} episodes)"
                      + (f"  reached: {phases}" if phases else ""))  # fmt: skip
    for name, table in curve.items():
        cells = [f"{h} {r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"
                 for h, r in table.items()]  # fmt: skip
        print(f"  learning curve, {name}: " + ", ".join(cells))
    for head, o in ol.items():
        print(f"  {head}, open loop on {o['samples']} held-out chunks (MAE per step: mm / mrad / gripper):")
        for name in ("policy", "mean_action", "image_swap_change", "ground_truth_change"):
            g = o[name]
            print(f"    {name:20s} {g['pos_mm']:7.2f} mm  {g['rot_mrad']:7.2f} mrad  {g['gripper']:6.3f}")
    print(f"  report: {out / 'learning.json'}")
    print(f"  picture: {draw(out)}")


if __name__ == "__main__":
    main()
