"""`ervla sim generate | tasks | vqa`: the embedded tabletop benchmark's commands (arguments and runners)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated

import tyro

from ervla.envs.tabletop.generate import GenerateArgs
from ervla.envs.tabletop.vqa import SceneVqaArgs

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimTasksArgs:
    """List the benchmark's tasks (id, tier, instruction)."""

    tasks: str = "all"  # a task id, "<family>/<tier>", a family, or "all"


GENERATE_HELP = (
    "Generate scripted-expert demonstrations as a LeRobot v3 dataset. Cost: about 4 s of one CPU core per "
    "clearing/basic episode at 128 x 128 (measured here; drawer and long-horizon tasks run longer); "
    "try --episodes 2 first."
)
SIM_VQA_HELP = (
    "Render object layouts of simulator tasks (no rollout) and write per-view object-box questions as an "
    "action-free VQA corpus (LLaVA layout) to mix into training as grounding supervision; ~0.5 s per scene."
)


@dataclass(frozen=True)
class SimArgs:
    """The embedded MuJoCo tabletop benchmark: generate demonstrations, list tasks."""

    command: tyro.conf.OmitArgPrefixes[  # what to do with the simulator
        Annotated[GenerateArgs, tyro.conf.subcommand("generate", description=GENERATE_HELP)]
        | Annotated[SimTasksArgs, tyro.conf.subcommand("tasks")]
        | Annotated[SceneVqaArgs, tyro.conf.subcommand("vqa", description=SIM_VQA_HELP)]
    ]


def run_sim(args: SimArgs) -> int:
    """Run `ervla sim <command>`; returns the exit code."""
    if isinstance(args.command, SimTasksArgs):
        print_tasks(args.command.tasks)
        return 0
    if isinstance(args.command, SceneVqaArgs):
        from ervla.envs.tabletop.vqa import build_scene_vqa

        build_scene_vqa(args.command)
        return 0
    from ervla.envs.tabletop.generate import generate

    log.info("wrote %s", generate(args.command))
    return 0


def print_tasks(name: str) -> None:
    """The tasks `name` selects as a table: id, tier, instruction."""
    from rich.console import Console
    from rich.table import Table

    from ervla.envs.tabletop.tasks import resolve_tasks

    try:
        tasks = resolve_tasks(name)
    except KeyError as e:
        raise ValueError(f"--tasks {name}: {e.args[0]}") from None
    table = Table(title="embedded tabletop tasks")
    for col in ("task id", "tier", "instruction"):
        table.add_column(col)
    for t in tasks:
        table.add_row(t.task_id, t.task_id.split("/")[1], t.instruction)
    Console().print(table)
