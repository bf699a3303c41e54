"""LIBERO post-training end to end without downloaded data: scripted demos -> record -> annotate -> train ->
`ervla eval`, with the scripted expert on the same init states as the reference.

    .venv/bin/python benchmarks/libero_post.py                          # CPU recipe (learn-cpu), see below
    .venv/bin/python benchmarks/libero_post.py --tasks libero_object/0-2 --demos 20 --steps 2000
    .venv/bin/python benchmarks/libero_post.py --preset libero-post --image-size 256 --demos 50 \
        --steps 30000 --eval-episodes 50 --device cuda --set batch_size=32      # the paper's recipe, GPU

Stages (each cached under --out; delete its folder or pass --fresh to rerun it):
  1. record:   the scripted expert (privileged object poses) runs init states 0..demos-1 of every task with
               agentview + wrist rendered; successful rollouts are written as calibrated LeRobot folders
               (`ervla.envs.libero.record`, one folder per scene calibration) -> <out>/demos
  2. annotate: `ervla.annotate` on each folder with require_calibration (every frame gets a gripper label
               from the scene's K, T) -> <folder>/annotations/ecot
  3. convert:  frames + annotations -> training shards, state as LIBERO's env gives it (eef pos, axis-angle,
               gripper closure) -> <out>/corpus/<folder>; every folder is one corpus of one embodiment
               ("libero"), so they share normalization stats
  4. train:    --preset (learn-cpu: the tiny random Qwen3-VL built locally, from scratch; libero-post: the
               paper's post-training preset, whose backbone must be available) with the views, chunk and
               corpora set for LIBERO; --set adds dotted overrides -> <out>/train
  5. eval:     `ervla eval --checkpoint <latest> --tasks <tasks> --seed <eval-init>` (a subprocess: the same
               command a user runs) and `ervla eval --expert` on the same tasks and init states
               -> <out>/eval/{policy,expert}/report.json
Printed and written to <out>/libero_post.json: SR with a 95% Wilson interval for the policy and for the
scripted expert, episodes, mean steps, and the wall time of every stage. Evaluation init states start at
--eval-init (default 40, beyond the demonstrations' 0..demos-1), so the policy is judged on starts it was not
trained on. LIBERO rollouts run in env worker processes in .libero/venv (scripts/setup_libero.sh).

Measured 2026-12-15 with the defaults (libero_object/0-1, 10 demos per task, learn-cpu 1500 steps), all on one
CPU core shared with other jobs: 20/20 demos kept, 2750/2750 frames with gripper labels; recording ~35 min,
annotate 4 s, convert 0.4 min, train 19.6 min (loss 3.53 -> 0.18). Closed loop on init states 40..47:
policy 7/16 = 0.44 (95% CI [0.23, 0.67]; task 0 2/8, task 1 5/8) vs scripted expert 16/16 = 1.00 ([0.81,
1.00]); eval 29 min for the policy, 3.8 min for the expert. (Init states 40..42 alone: 4/6 vs 6/6.)
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

log = logging.getLogger("libero_post")
VIEWS = ("agentview", "wrist")
EMBODIMENT = "libero"


def record(out: Path, tasks: str, demos: int, image_size: int) -> dict:
    """Stage 1 -> rollouts.json's summary (cached when it exists)."""
    from ervla.envs.libero.env import LiberoEnvConfig
    from ervla.envs.libero.record import record_expert_demos, write_libero_demos
    from ervla.io_utils import atomic_write_text

    done = out / "rollouts.json"
    if done.exists():
        return json.loads(done.read_text())
    t0 = time.perf_counter()
    kept, rows = record_expert_demos(tasks, demos, config=LiberoEnvConfig(image_size=image_size))
    out.mkdir(parents=True, exist_ok=True)
    folders = write_libero_demos(kept, out, overwrite=True) if kept else []
    ok = sum(r["success"] for r in rows)
    summary = {"rollouts": rows, "succeeded": ok, "written": len(kept), "folders": [str(f) for f in folders],
               "wall_s": time.perf_counter() - t0}  # fmt: skip
    atomic_write_text(done, json.dumps(summary, indent=1))
    if not kept:
        raise RuntimeError(f"no scripted rollout of {tasks} succeeded; nothing to train on ({done})")
    return summary


def annotate(folder: Path) -> dict:
    """Stage 2 on one LeRobot folder -> {frames, frames with an agentview gripper label, seconds}."""
    from ervla.annotate import annotate_dataset, load_annotations

    s = annotate_dataset(folder, workers=1, progress=False, require_calibration=True)
    if not s.ok:
        raise RuntimeError(f"annotation of {folder} failed: {s.failed or 'incomplete'}; see {s.out}")
    frames = load_annotations(s.out)
    labelled = sum("agentview" in f["Acting"].get("gripper_pose", {}) for f in frames.values())
    return {"frames": len(frames), "gripper_labelled": labelled, "out": str(s.out)}


def convert(folder: Path, shards: Path) -> str:
    """Stage 3: one annotated folder -> shards with the env's 7-D state layout (cached)."""
    from ervla.annotate.schema import default_out, load_annotations
    from ervla.data.corpus import convert_dataset

    if (shards / "corpus.json").exists():
        return str(shards)
    ann = load_annotations(default_out(folder), by="id")
    # state_rotation axis_angle: obs["state"] of `LiberoEnv` (state="ervla") is [pos, axis-angle, closure]
    return convert_dataset(folder, str(shards), folder.name, annotations=ann, state_rotation="axis_angle")


def train(args, corpora: list[str], out: Path) -> tuple[Path, float, dict]:
    """Stage 4 -> (latest checkpoint, wall seconds, first/last loss)."""
    from ervla.train.checkpoint import resolve_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.trainer import Trainer

    done = out / "train_done.json"
    if done.exists():
        d = json.loads(done.read_text())
        return resolve_checkpoint("latest", out), d["wall_s"], d["loss"]
    ov = [f"model.processor.views={','.join(VIEWS)}", f"output_dir={out}", f"steps={args.steps}",
          f"checkpoint.every={args.steps}", "checkpoint.keep_last=1", "val.every=0",
          "log.progress=false", "log.tensorboard=false"]  # fmt: skip
    if args.preset == "learn-cpu":
        from ervla.model.vlm.tiny import build_tiny_checkpoint

        backbone = args.out / "tiny-backbone"
        if not (backbone / "config.json").exists():
            build_tiny_checkpoint(backbone)
        ov.append(f"model.backbone.model_id={backbone}")
    cfg = get_train_preset(args.preset, [*ov, *args.set])
    entries = tuple(CorpusEntry(Path(c).name, c, 1.0, embodiment=EMBODIMENT) for c in corpora)
    cfg = replace(cfg, data=replace(cfg.data, corpora=entries, val_corpora=()))
    t0 = time.perf_counter()
    records = Trainer(cfg).fit()
    wall = time.perf_counter() - t0
    loss = {"first": float(records[0]["loss"]), "last": float(records[-1]["loss"]), "steps": len(records)}
    done.write_text(json.dumps({"wall_s": wall, "loss": loss, "steps": args.steps}))
    return resolve_checkpoint("latest", out), wall, loss


def ervla_eval(what: list[str], out: Path, args) -> tuple[dict, float]:
    """Stage 5: one `ervla eval` subprocess (cached by its report) -> (summary row, wall seconds)."""
    from ervla.eval.metrics import wilson

    report = out / "report.json"
    t0 = time.perf_counter()
    if not report.exists():
        cmd = [sys.executable, "-m", "ervla", "eval", *what, "--tasks", args.tasks,
               "--episodes", str(args.eval_episodes), "--seed", str(args.eval_init),
               "--image-size", str(args.image_size), str(args.image_size), "--out", str(out),
               "--overwrite", "--no-progress"]  # fmt: skip
        log.info("running: %s", " ".join(cmd))
        subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    recs = json.loads(report.read_text())["records"]
    n, k = len(recs), sum(bool(r["success"]) for r in recs)
    per_task: dict[str, list[int]] = {}
    for r in recs:
        per_task.setdefault(r["task_id"], [0, 0])
        per_task[r["task_id"]][0] += int(bool(r["success"]))
        per_task[r["task_id"]][1] += 1
    row = {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "ci95": wilson(k, n),
        "mean_steps": sum(r["steps"] for r in recs) / max(n, 1),
        "max_progress": sum(r["max_progress"] for r in recs) / max(n, 1),
        "per_task": {t: f"{a}/{b}" for t, (a, b) in per_task.items()},
    }
    return row, wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="libero_object/0-1", help="LIBERO task selector (demos and eval)")
    p.add_argument("--demos", type=int, default=10, help="scripted rollouts per task (init states 0..)")
    p.add_argument("--preset", default="learn-cpu", choices=("learn-cpu", "libero-post"))
    p.add_argument("--steps", type=int, default=1500, help="training steps")
    p.add_argument("--set", action="append", default=[], help="extra train overrides (dotted=value)")
    p.add_argument("--image-size", type=int, default=128, help="square camera size of demos and eval")
    p.add_argument("--eval-episodes", type=int, default=3, help="closed-loop episodes per task")
    p.add_argument("--eval-init", type=int, default=40, help="init state of the first eval episode")
    p.add_argument("--execute-steps", type=int, default=4, help="actions run per chunk before re-querying")
    p.add_argument("--device", default="cpu", help="torch device of the evaluated policy")
    p.add_argument("--out", type=Path, default=Path("runs/libero-post"))
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.fresh and args.out.exists():
        shutil.rmtree(args.out)
    import torch

    cores = len(os.sched_getaffinity(0))
    torch.set_num_threads(cores)
    times: dict[str, float] = {}

    rec = record(args.out / "demos", args.tasks, args.demos, args.image_size)
    # the recording's own wall time (also when cached; absent for demos written by `ervla.envs.libero.record`)
    times["record"] = rec.get("wall_s", float("nan"))
    folders = [Path(f) for f in rec["folders"]]
    n_roll = len(rec["rollouts"])
    log.info("demos: %d/%d rollouts succeeded, %d folders", rec["succeeded"], n_roll, len(folders))

    t0 = time.perf_counter()
    ann = {f.name: annotate(f) for f in folders}
    times["annotate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    corpora = [convert(f, args.out / "corpus" / f.name) for f in folders]
    times["convert"] = time.perf_counter() - t0

    ckpt, times["train"], loss = train(args, corpora, args.out / "train")
    log.info("trained %s: loss %.3f -> %.3f", ckpt, loss["first"], loss["last"])

    pol_args = ["--checkpoint", str(ckpt), "--device", args.device]
    pol_args += ["--execute-steps", str(args.execute_steps)]
    policy, times["eval_policy"] = ervla_eval(pol_args, args.out / "eval" / "policy", args)
    expert, times["eval_expert"] = ervla_eval(["--expert"], args.out / "eval" / "expert", args)

    frames = sum(a["frames"] for a in ann.values())
    labelled = sum(a["gripper_labelled"] for a in ann.values())
    report = {"tasks": args.tasks, "demos_per_task": args.demos, "preset": args.preset, "steps": args.steps,
              "overrides": args.set, "image_size": args.image_size, "cores": cores,
              "eval_init_states": [args.eval_init, args.eval_init + args.eval_episodes - 1],
              "execute_steps": args.execute_steps, "record": {k: rec[k] for k in ("succeeded", "written")},
              "rollouts": len(rec["rollouts"]), "annotated_frames": frames, "gripper_labelled": labelled,
              "loss": loss, "checkpoint": str(ckpt), "policy": policy, "expert": expert,
              "stage_wall_s": times}  # fmt: skip
    (args.out / "libero_post.json").write_text(json.dumps(report, indent=2))
    print(
        f"\nLIBERO post-training, {args.tasks}: {rec['succeeded']}/{n_roll} scripted demos kept "
        f"({args.demos} per task, init states 0..{args.demos - 1}), {labelled}/{frames} annotated frames "
        f"with gripper labels; {args.preset} {args.steps} steps on {cores} core(s), loss {loss['first']:.3f} "
        f"-> {loss['last']:.3f}"
    )
    print(f"eval: init states {args.eval_init}..{args.eval_init + args.eval_episodes - 1} per task, "
          f"execute {args.execute_steps} actions per chunk, {args.image_size} px")  # fmt: skip
    for name, r in (("policy", policy), ("scripted expert", expert)):
        lo, hi = r["ci95"]
        per = ", ".join(f"{t} {v}" for t, v in r["per_task"].items())
        print(f"  {name:16s} SR {r['success_rate']:.2f}  95% CI [{lo:.2f}, {hi:.2f}]  "
              f"({r['successes']}/{r['episodes']}; mean steps {r['mean_steps']:.0f}, "
              f"max progress {r['max_progress']:.2f}; {per})")  # fmt: skip
    print("stage wall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items()))
    print(f"report: {args.out / 'libero_post.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
