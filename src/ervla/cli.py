"""`ervla <command>`: one console script, typed subcommands (tyro), each a frozen dataclass config.

The commands only parse and dispatch; the work lives in library modules so that it can be called from
Python and tested without a shell.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ervla.annotate.cli import AnnotateArgs, AnnotateVizArgs
from ervla.data.report import InspectArgs  # the argument dataclass lives with its code
from ervla.eval.cli import EvalArgs
from ervla.serve.cli import ServeArgs
from ervla.sim.generate import GenerateArgs
from ervla.train.cli import TrainArgs

log = logging.getLogger("ervla")


@dataclass(frozen=True)
class StatsArgs:
    """Compute normalization statistics (mean/std/min/max/quantiles) in one streaming pass and save them."""

    dataset: tyro.conf.Positional[Path]  # LeRobot folder or HDF5 demo file
    spec: str | None = None  # embodiment spec: built-in name or YAML/JSON path (ervla datasets need none)
    out: Path | None = (
        None  # where to write the JSON; default: <dataset>/meta/ervla_norm_stats.json or <file>.stats.json
    )
    skip_invalid: bool = False  # skip (and count) invalid episodes instead of stopping at the first one


@dataclass(frozen=True)
class DemoArgs:
    """End to end on the embedded default: simulate -> LeRobot v3 -> read back -> inspect -> stats."""

    out: Path = Path("runs/demo")  # output folder (dataset, stats, overlay picture)
    source: Literal["sim", "synthetic"] = (
        "sim"  # MuJoCo tabletop experts, or pinhole-drawn synthetic episodes
    )
    family: str = "drawer"  # sim task family ("drawer", "clearing", "all")
    tier: str = "basic"  # sim tier ("basic", "distractors", "semantic", "long_horizon", "all")
    episodes: int = 4  # number of episodes to generate
    workers: int = 2  # parallel simulator processes
    length: int = 40  # steps per synthetic episode (the simulator's experts decide their own length)
    seed: int = 0  # seed of the first episode; episode i uses seed + i
    overwrite: bool = True  # replace an earlier demo output
    train_steps: int = 20  # steps of the tiny debug-cpu model on the demo corpus (0 = stop after annotation)
    rollout_steps: int = 60  # simulator steps of the closed-loop rollout of the trained policy


@dataclass(frozen=True)
class SimTasksArgs:
    """List the benchmark's tasks (id, tier, instruction)."""

    tasks: str = "all"  # a task id, "<family>/<tier>", a family, or "all"


@dataclass(frozen=True)
class SimArgs:
    """The embedded MuJoCo tabletop benchmark: generate demonstrations, list tasks."""

    command: tyro.conf.OmitArgPrefixes[  # what to do with the simulator
        Annotated[GenerateArgs, tyro.conf.subcommand("generate")]
        | Annotated[SimTasksArgs, tyro.conf.subcommand("tasks")]
    ]


Command = (
    Annotated[InspectArgs, tyro.conf.subcommand("inspect")]
    | Annotated[StatsArgs, tyro.conf.subcommand("stats")]
    | Annotated[DemoArgs, tyro.conf.subcommand("demo")]
    | Annotated[SimArgs, tyro.conf.subcommand("sim")]
    | Annotated[AnnotateArgs, tyro.conf.subcommand("annotate")]
    | Annotated[TrainArgs, tyro.conf.subcommand("train")]
    | Annotated[EvalArgs, tyro.conf.subcommand("eval")]
    | Annotated[ServeArgs, tyro.conf.subcommand("serve")]
)


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the process exit code."""
    from rich.logging import RichHandler

    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(show_path=False)])
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["annotate", "viz"]:
        # `ervla annotate DATASET` takes a positional dataset, so `viz` cannot be a sibling subcommand in
        # tyro's grammar; it is dispatched here instead.
        args: object = tyro.cli(AnnotateVizArgs, args=argv[2:], prog="ervla annotate viz")
    else:
        args = tyro.cli(Command, args=argv, prog="ervla", description="ERVLA: data, training, evaluation.")
    try:
        if isinstance(args, AnnotateArgs | AnnotateVizArgs):
            from ervla.annotate.cli import run_annotate, run_viz

            return run_annotate(args) if isinstance(args, AnnotateArgs) else run_viz(args)
        if isinstance(args, InspectArgs):
            from ervla.data.report import inspect_dataset

            return inspect_dataset(args)
        if isinstance(args, StatsArgs):
            from ervla.data.report import stats_dataset

            return stats_dataset(args)
        if isinstance(args, SimArgs) and isinstance(args.command, SimTasksArgs):
            _print_tasks(args.command.tasks)
            return 0
        if isinstance(args, SimArgs):
            from ervla.sim.generate import generate

            log.info("wrote %s", generate(args.command))
            return 0
        if isinstance(args, ServeArgs):
            from ervla.serve.cli import run_serve

            return run_serve(args)
        if isinstance(args, EvalArgs):
            from ervla.eval.cli import run_eval

            return run_eval(args)
        if isinstance(args, TrainArgs):
            from ervla.train.cli import run_train

            run_train(args)
            return 0
        if isinstance(args, DemoArgs):
            from ervla.demo import run_demo

            run_demo(args)
            return 0
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        # User-facing errors already name the field and the fix; a traceback would only bury that.
        log.error("%s", e)
        return 2
    raise AssertionError(f"unhandled command {type(args).__name__}")


def _print_tasks(name: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from ervla.sim.tasks import resolve_tasks

    table = Table(title="embedded tabletop tasks")
    for col in ("task id", "tier", "instruction"):
        table.add_column(col)
    for t in resolve_tasks(name):
        table.add_row(t.task_id, t.task_id.split("/")[1], t.instruction)
    Console().print(table)
