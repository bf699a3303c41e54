"""LIBERO on this machine: scripted-expert success per task, and env steps/s with and without reflections.

    .venv/bin/python benchmarks/libero.py                        # reduced protocol, see below
    .venv/bin/python benchmarks/libero.py --suites libero_object --tasks 0-9 --inits 3
    .venv/bin/python benchmarks/libero.py --plus --suites libero_spatial,libero_object,libero_goal,libero_10

Reduced protocol (the stated CPU benchmark): each selected task of libero_object and libero_spatial runs
the scripted expert (privileged object poses, no rendering) from init states 0..inits-1 with the standard
settle steps and step caps; the official protocol is 50 init states per task (hours on 2 CPU cores). The
speed part steps one task with two 128x128 cameras for `--speed-steps` random-free no-op-ish actions, with
the floor reflections on (as reported numbers must be) and off (development), and prints the ratio.
Envs run in worker processes (`ervla.envs.libero.worker`) in .libero/venv (scripts/setup_libero.sh).
Other suites: `--suites libero_goal,libero_10`; a task whose goal no expert handles (a TurnOff, a hinged
door to open) is listed as "unsupported: <reason>", counted apart from the success rate, and the run goes
on; the exit code is 1 only when no task ran at all. Each suite's table is headed by the report's protocol
line (the reduced episode count is its one deviation; the expert renders no cameras).

--plus: the scripted expert on LIBERO-Plus through its client (`ervla eval --benchmark libero-plus
--expert`: the client in .libero/plus-venv sends the simulator's privileged state with each observation),
`--plus-tasks` tasks of every family per suite (only tasks whose asset files are here; the report names
what the others miss), LIBERO-Plus's standard otherwise (1 trial per task from its own init state 0, 256 px);
each suite ends with the report's asset lines and protocol line.

Measured --plus 2026-12-24 (one core shared with two training jobs; `--plus --suites libero_object,
libero_spatial,libero_goal,libero_10`, 1 task per family, 1425 s): 21/21 episodes, every family that
builds here in every suite: libero_object 6/6 (camera, robot, noise, language, background tb_18, layout
level1_sample1), libero_spatial 5/5, libero_goal 5/5, libero_10 5/5 (its layout task is the moka pot on
the stove, level1_sample4: 345 steps). Not run, by name: light in all four suites (0 of 1,142 tasks: each
loads scenes/lights/<scene>_light_sync_modified_<n>.xml) and background in spatial / goal / 10 (0 of 828:
scenes/tabletop250/, kitchen250/, liv250/ ... and textures/*_6K.png), all in LIBERO-Plus's assets.zip,
which no PyPI package ships. Protocol line of each suite: "NOT libero-plus's standard: one suite, <suite>
...; 1 task(s) per family (standard: every task of each family); light: 0 of N tasks build here, the rest
miss scenes/lights/ ...; background: ...; layout: K of N tasks build here, the rest miss new_objects/..."
(LIBERO-Plus's own init files, 1 trial per task, 256 px, 5 steps: standard). Three tasks per family
(`--plus --plus-tasks 3 --suites libero_object,libero_goal`, 1188 s): libero_object 18/18, libero_goal
15/15 (in both, layout's three were samples of one base task; the pick now spreads them over base tasks).

Measured 2026-12-24 (one core shared with other jobs), init states 0-1 (`--suites libero_10,libero_goal
--inits 2 --speed-steps 0`), with the moka pot pinched by its lid's knob, two objects for one region placed
apart, the bowl lowered into the open drawer beside the handle above it, the drawer close pushed with the
hand tilted, a stalled knob push retried on the button's bar and the mug put into the microwave by its
handle (e10094d): libero_10 20/20 = 100% (116 s), libero_goal 18/20 = 90% (84 s; goal/3, open the top drawer
and put the bowl inside, 0/2). Before them the same day: libero_goal 18/20, libero_10 12/20 (the two moka pot
tasks, the bowl in the bottom drawer and the mug in the microwave 0/2 each). Every run, per task and the
causes of the failures: docs/libero.md. Earlier (2026-12-15): libero_object 60/60 and libero_spatial 60/60
(inits 0-5).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _expert_success(suite: str, tasks: str, inits: int) -> list[dict]:
    from ervla.envs.libero.expert import LiberoExpertPolicy
    from ervla.envs.libero.worker import resolve_tasks_anywhere
    from ervla.eval.libero.protocol import LiberoEvalConfig, evaluate_libero

    sel = f"{suite}/{tasks}" if tasks else suite
    t0 = time.perf_counter()
    rows: dict[str, dict] = {}
    for task in resolve_tasks_anywhere(sel):
        row = rows.setdefault(task.task_id, {"task": task.task_id, "ok": 0, "n": 0, "steps": [], "why": ""})
        row["name"] = task.name
        cfg = LiberoEvalConfig(tasks=task.task_id, episodes=inits, render=False, progress=False)
        res = evaluate_libero(LiberoExpertPolicy, cfg)  # a task it cannot do: res.unsupported, no records
        row["why"] = res.unsupported.get(task.task_id, "")
        for r in res.records:
            row["ok"] += int(r.success)
            row["n"] += 1
            row["steps"].append(r.steps)
    wall = time.perf_counter() - t0
    from ervla.eval.libero.protocol import protocol_line

    proto = LiberoEvalConfig(tasks=sel, episodes=inits, render=False, progress=False).protocol()
    print(f"\n{suite}: scripted expert, init states 0..{inits - 1} per task ({wall:.0f} s)")
    print(f"{protocol_line(proto)} (the expert reads privileged poses: no cameras rendered)")
    print(f"{'task':<22} {'success':>8} {'mean steps':>11}  name")
    for row in rows.values():
        steps = f"{np.mean(row['steps']):.0f}" if row["steps"] else "-"
        success = f"{row['ok']:>3}/{row['n']:<4}" if not row["why"] else f"{'unsupported':>8}"
        print(f"{row['task']:<22} {success} {steps:>11}  {row['name'][:60]}")
        if row["why"]:
            print(f"{'':<22} unsupported: {row['why'][:120]}")
    ok, n = sum(r["ok"] for r in rows.values()), sum(r["n"] for r in rows.values())
    skipped = sum(bool(r["why"]) for r in rows.values())
    note = f" ({skipped} of {len(rows)} tasks unsupported, not counted)" if skipped else ""
    print(f"{suite} total: {ok}/{n} = {ok / max(n, 1):.0%}{note}")
    return list(rows.values())


def _plus_expert(suite: str, tasks: int, out: str) -> int:
    """The scripted expert on one LIBERO-Plus suite, `tasks` tasks of each of the seven families (the
    command prints its table, the paper's columns, the asset lines and the protocol line); -> episodes."""
    import json
    from pathlib import Path

    from ervla.cli import main as ervla_main

    where = Path(out) / suite
    t0 = time.perf_counter()
    print(f"\nLIBERO-Plus {suite}: scripted expert, {tasks} task(s) per family")
    rc = ervla_main(["eval", "--benchmark", "libero-plus", "--expert", "--tasks", suite,
                     "--perturbations", ",".join(f"{f}={tasks}" for f in _plus_families()),
                     "--out", str(where), "--overwrite"])  # fmt: skip
    print(f"({time.perf_counter() - t0:.0f} s, exit {rc})")
    rep = where / "report.json"
    return len(json.loads(rep.read_text())["records"]) if rep.exists() else 0


def _plus_families() -> tuple[str, ...]:
    from ervla.eval.libero.plus_client import FAMILIES

    return FAMILIES


def _speed(task_sel: str, steps: int) -> None:
    from ervla.envs.libero.env import LiberoEnvConfig
    from ervla.envs.libero.worker import LiberoWorkerEnv, resolve_tasks_anywhere

    task = resolve_tasks_anywhere(task_sel)[0]
    rates = {}
    for refl in (True, False):
        env = LiberoWorkerEnv(task, LiberoEnvConfig(image_size=128, reflections=refl))
        try:
            env.reset(seed=0)
            a = np.array([0, 0, 0.2, 0, 0, 0, -1], dtype=np.float32)
            env.step(a)  # warm-up
            t0 = time.perf_counter()
            for i in range(steps):
                a[2] = 0.2 if (i // 10) % 2 == 0 else -0.2
                env.step(a)
            rates[refl] = steps / (time.perf_counter() - t0)
        finally:
            env.close()
    print(
        f"\nsteps/s, {task.task_id}, agentview + wrist at 128x128, {steps} steps (worker process, IPC incl.)"
    )
    print(f"  reflections on : {rates[True]:.2f} steps/s")
    print(f"  reflections off: {rates[False]:.2f} steps/s  ({rates[False] / rates[True]:.2f}x)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suites", default="libero_object,libero_spatial")
    ap.add_argument("--tasks", default="", help="task range within each suite, e.g. 0-9 (default: all)")
    ap.add_argument("--inits", type=int, default=2, help="init states per task (official protocol: 50)")
    ap.add_argument("--speed-task", default="libero_spatial/0")
    ap.add_argument("--speed-steps", type=int, default=40)
    ap.add_argument("--skip-experts", action="store_true")
    ap.add_argument("--plus", action="store_true", help="LIBERO-Plus families instead (see the docstring)")
    ap.add_argument("--plus-tasks", type=int, default=1, help="--plus: tasks per family and suite")
    ap.add_argument("--plus-out", default="runs/bench-libero-plus", help="--plus: report folders")
    args = ap.parse_args(argv)
    if args.plus:
        suites = [x.strip() for x in args.suites.split(",") if x.strip()]
        ran = sum(_plus_expert(x, args.plus_tasks, args.plus_out) for x in suites)
        return 0 if ran else 1
    from ervla.envs.libero.worker import default_python

    print(f"LIBERO benchmark (workers: {default_python()})")
    ran = 0  # episodes that ran, over every suite
    if not args.skip_experts:
        for suite in filter(None, args.suites.split(",")):
            ran += sum(r["n"] for r in _expert_success(suite.strip(), args.tasks, args.inits))
    if args.speed_steps > 0:
        _speed(args.speed_task, args.speed_steps)
        ran += 1
    if not ran:
        print("nothing ran: every selected task is unsupported (see above)", file=sys.stderr)
    return 0 if ran else 1


if __name__ == "__main__":
    sys.exit(main())
