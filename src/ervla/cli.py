"""`ervla <command>`: one console script, typed subcommands (tyro), each a frozen dataclass config.

The commands only parse and dispatch; the work lives in library modules so that it can be called from
Python and tested without a shell. A user's mistake (a missing folder, a typo'd task, a badly typed
--set) is one line on stderr that names the fix, and a non-zero exit code; never a traceback.
Global flags, before the command: `-v` / `--verbose` (more log detail, third-party libraries included),
`--version`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from ervla.annotate.cli import AnnotateArgs, AnnotateVizArgs
from ervla.corpus_cli import CorpusArgs
from ervla.data.report import InspectArgs, StatsArgs  # an argument dataclass lives with its code
from ervla.demo import DemoArgs
from ervla.eval.cli import EvalArgs
from ervla.fast_cli import FastArgs
from ervla.serve.cli import ServeArgs
from ervla.sim.generate import GenerateArgs
from ervla.sim.vqa import SceneVqaArgs
from ervla.study import StudyArgs
from ervla.train.cli import TrainArgs
from ervla.train.plan import PlanArgs
from ervla.view import ViewArgs
from ervla.vlm.pretrain import VlmEvalArgs, VlmPretrainArgs

log = logging.getLogger("ervla")

EXIT_USAGE = 2  # a user mistake: bad argument, missing file, unknown name (tyro also exits 2)

# third-party loggers that are quiet (WARNING) unless -v: import-time chatter, HTTP requests, JIT builds
THIRD_PARTY = (
    "OpenGL",
    "DeepSpeed",
    "accelerate",
    "httpx",
    "httpcore",
    "urllib3",
    "huggingface_hub",
    "filelock",
    "fsspec",
    "PIL",
    "matplotlib",
    "numba",
    "ray",
    "torch",
    "transformers",
    "absl",
)
# messages that say nothing actionable on our CPU machines; shown with -v
NOISE = (
    "No OpenGL_accelerate module loaded",
    "Setting accelerator to CPU",  # DeepSpeed's auto-detection on a machine without a GPU
)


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


VLM_PRETRAIN_HELP = (
    "Pre-train a (small) HF VLM on simulator knowledge questions (identity, colour, category, attributes, "
    "relations, counting, gripper, boxes; exact labels) or on your own LLaVA-layout VQA data, and report "
    "held-out accuracy per question type beside chance and the majority answer; writes a HF folder that "
    "--set model.backbone.model_id=... trains ERVLA on. The default run takes ~1 h on one CPU core."
)


@dataclass(frozen=True)
class VlmArgs:
    """The VLM backbone on its own: vision-language pre-training and what it knows."""

    command: tyro.conf.OmitArgPrefixes[  # what to do with the VLM
        Annotated[VlmPretrainArgs, tyro.conf.subcommand("pretrain", description=VLM_PRETRAIN_HELP)]
        | Annotated[VlmEvalArgs, tyro.conf.subcommand("eval")]
    ]


ANNOTATE_HELP = (
    "Annotate a dataset with Embodied-CoT frame JSON (paper appendix B); resumable, local or Ray. "
    "Presets: default, vllm-qwen, detector. Pictures of the result: `ervla annotate viz DATASET` "
    "(contact sheets and MP4s), `ervla view DATASET` (an HTML page)."
)

Command = (
    Annotated[InspectArgs, tyro.conf.subcommand("inspect")]
    | Annotated[StatsArgs, tyro.conf.subcommand("stats")]
    | Annotated[DemoArgs, tyro.conf.subcommand("demo")]
    | Annotated[SimArgs, tyro.conf.subcommand("sim")]
    | Annotated[AnnotateArgs, tyro.conf.subcommand("annotate", description=ANNOTATE_HELP)]
    | Annotated[CorpusArgs, tyro.conf.subcommand("corpus")]
    | Annotated[TrainArgs, tyro.conf.subcommand("train")]
    | Annotated[PlanArgs, tyro.conf.subcommand("plan")]
    | Annotated[FastArgs, tyro.conf.subcommand("fast")]
    | Annotated[EvalArgs, tyro.conf.subcommand("eval")]
    | Annotated[ServeArgs, tyro.conf.subcommand("serve")]
    | Annotated[ViewArgs, tyro.conf.subcommand("view")]
    | Annotated[StudyArgs, tyro.conf.subcommand("study")]
    | Annotated[VlmArgs, tyro.conf.subcommand("vlm")]
)


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not any(n in msg for n in NOISE)


def setup_logging(verbose: int = 0) -> None:
    """ervla at INFO (-v: DEBUG), third-party libraries at WARNING (-v: INFO); errors are one plain line."""
    from rich.console import Console
    from rich.logging import RichHandler

    class _BelowError(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return record.levelno < logging.ERROR

    root = logging.getLogger()
    for h in [h for h in root.handlers if getattr(h, "_ervla", False)]:  # a second main() in-process
        root.removeHandler(h)
    rich = RichHandler(show_path=False, console=Console(stderr=True))
    rich.addFilter(_BelowError())
    plain = logging.StreamHandler(sys.stderr)  # one unwrapped line per error: grep-able, copy-able
    plain.setLevel(logging.ERROR)
    plain.setFormatter(logging.Formatter("error: %(message)s"))
    for h in (rich, plain):
        h._ervla = True  # type: ignore[attr-defined]
        root.addHandler(h)
    root.setLevel(logging.INFO)
    logging.getLogger("ervla").setLevel(logging.DEBUG if verbose else logging.INFO)
    for name in THIRD_PARTY:
        lg = logging.getLogger(name)
        lg.setLevel(logging.INFO if verbose else logging.WARNING)
        for f in [f for f in lg.filters if isinstance(f, _DropNoise)]:
            lg.removeFilter(f)
        if not verbose:
            lg.addFilter(_DropNoise())  # DeepSpeed resets its logger's level on import, not its filters
    if not verbose:
        os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    import ervla

    try:
        return version("ervla")
    except PackageNotFoundError:
        return ervla.__version__


def _global_flags(argv: list[str]) -> tuple[list[str], int, bool]:
    """Strip -v/-vv/--verbose and --version that come before the command."""
    verbose, show_version, rest = 0, False, list(argv)
    while rest and rest[0].startswith("-") and rest[0] not in ("-h", "--help"):
        flag = rest[0]
        if flag in ("-v", "--verbose"):
            verbose += 1
        elif flag.startswith("-v") and set(flag[1:]) == {"v"}:
            verbose += len(flag) - 1
        elif flag == "--version":
            show_version = True
        else:
            break
        rest.pop(0)
    return rest, verbose, show_version


def _from_hub(args: object) -> object:
    """A `dataset` / `checkpoint` argument given as a Hub repo id -> its local snapshot (cache-aware)."""
    from ervla.hub import is_repo_id, resolve

    if not dataclasses.is_dataclass(args):
        return args
    changes = {}
    for name, repo_type, flag in (("dataset", "dataset", "DATASET"), ("checkpoint", "model", "--checkpoint")):
        value = getattr(args, name, None)
        if value is not None and not Path(value).exists() and is_repo_id(value):
            changes[name] = resolve(value, repo_type, name, flag)
    if hasattr(args, "command"):  # `ervla sim ...`, `ervla corpus build ...`
        sub = _from_hub(args.command)
        if sub is not args.command:
            changes["command"] = sub
    return dataclasses.replace(args, **changes) if changes else args  # type: ignore[arg-type]


def parse(argv: list[str]) -> object:
    """The command's argument dataclass (tyro prints usage and exits 2 on a bad flag)."""
    if argv[:2] == ["annotate", "viz"]:
        # `ervla annotate DATASET` takes a positional dataset, so `viz` cannot be a sibling subcommand in
        # tyro's grammar; it is dispatched here instead.
        return tyro.cli(AnnotateVizArgs, args=argv[2:], prog="ervla annotate viz")
    description = f"ERVLA {_version()}: data, annotation, training, evaluation, serving. -v: more logs."
    return tyro.cli(Command, args=argv, prog="ervla", description=description)


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the process exit code."""
    argv, verbose, show_version = _global_flags(list(sys.argv[1:] if argv is None else argv))
    if show_version:
        print(f"ervla {_version()}")
        return 0
    setup_logging(verbose)
    args = parse(argv)
    try:
        return _dispatch(_from_hub(args))
    except (ValueError, KeyError, OSError) as e:
        if isinstance(e, OSError) and not isinstance(e, _USER_OS_ERRORS):
            raise  # a failing disk or socket is not a typo: keep the traceback
        if isinstance(e, KeyError) and not str(e.args[0] if e.args else "").startswith("unknown"):
            raise  # a lookup bug, not a user's unknown name (those say "unknown ...")
        # User-facing errors already name the field and the fix; a traceback would only bury that.
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        log.error("%s", " ".join(str(msg).split()))
        if verbose:
            log.debug("traceback", exc_info=True)
        return EXIT_USAGE
    except KeyboardInterrupt:
        log.warning("interrupted")
        return 130


_USER_OS_ERRORS = (FileNotFoundError, FileExistsError, PermissionError, IsADirectoryError, NotADirectoryError)


def _dispatch(args: object) -> int:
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
    if isinstance(args, SimArgs) and isinstance(args.command, SceneVqaArgs):
        from ervla.sim.vqa import build_scene_vqa

        build_scene_vqa(args.command)
        return 0
    if isinstance(args, VlmArgs):
        from ervla.vlm.pretrain import run as run_vlm_pretrain
        from ervla.vlm.pretrain import run_eval as run_vlm_eval

        if isinstance(args.command, VlmEvalArgs):
            return run_vlm_eval(args.command)
        return run_vlm_pretrain(args.command)
    if isinstance(args, SimArgs):
        from ervla.sim.generate import generate

        log.info("wrote %s", generate(args.command))
        return 0
    if isinstance(args, CorpusArgs):
        from ervla.corpus_cli import run_corpus

        return run_corpus(args)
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
    if isinstance(args, PlanArgs):
        from ervla.train.plan import run_plan

        return run_plan(args)
    if isinstance(args, FastArgs):
        from ervla.fast_cli import run_fast

        return run_fast(args)
    if isinstance(args, ViewArgs):
        from ervla.view import run_view

        return run_view(args)
    if isinstance(args, StudyArgs):
        from ervla.study import run_study

        run_study(args)
        return 0
    if isinstance(args, DemoArgs):
        from ervla.demo import run_demo

        run_demo(args)
        return 0
    raise AssertionError(f"unhandled command {type(args).__name__}")


def _print_tasks(name: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from ervla.sim.tasks import resolve_tasks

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
