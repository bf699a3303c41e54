"""The one table of `ervla` commands: name -> argument dataclass -> runner, in the order `ervla --help`
lists them. Parsing (`Command`, the union tyro builds) and dispatch (`RUNNERS`) both read `COMMANDS`, so a
new command is one row here; its argument dataclass and its runner live with the code that runs them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Union

import tyro

from ervla.annotate.cli import AnnotateArgs, AnnotateVizArgs
from ervla.data.cli import CorpusArgs
from ervla.data.report import InspectArgs, StatsArgs  # an argument dataclass lives with its code
from ervla.envs.tabletop.cli import SimArgs
from ervla.eval.cli import EvalArgs
from ervla.experiments.ablations import StudyArgs
from ervla.experiments.demo import DemoArgs
from ervla.serve.cli import ServeArgs
from ervla.train.cli import TrainArgs
from ervla.train.fast_cli import FastArgs
from ervla.train.lora_cli import MergeLoraArgs
from ervla.train.plan import PlanArgs
from ervla.viz.view import ViewArgs
from ervla.vlm.pretrain import VlmEvalArgs, VlmPretrainArgs

VLM_PRETRAIN_HELP = (
    "Pre-train a (small) HF VLM on simulator knowledge questions (identity, colour, category, attributes, "
    "relations, counting, gripper, boxes; exact labels) or on your own LLaVA-layout VQA data, and report "
    "held-out accuracy per question type beside chance and the majority answer; writes a HF folder that "
    "--set model.backbone.model_id=... trains ERVLA on. The default run takes ~50 min on one CPU core."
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


@dataclass(frozen=True)
class CommandSpec:
    """One `ervla` command: its word, its argument dataclass, what runs it, the help tyro prints."""

    name: str  # the word after `ervla`
    args: type  # the argument dataclass tyro builds; it lives with the code that runs it
    # "module:function" (imported on first use, so `ervla --help` does not import the model stack) or a
    # function; it takes the arguments and returns the exit code (None = 0)
    run: str | Callable[[Any], Any]
    description: str | None = None  # help text instead of the dataclass docstring


def _run_vlm(args: VlmArgs) -> int:
    from ervla.vlm.pretrain import run as run_vlm_pretrain
    from ervla.vlm.pretrain import run_eval as run_vlm_eval

    if isinstance(args.command, VlmEvalArgs):
        if args.command.prompt == "policy":  # an ERVLA checkpoint asked in its own /cot prompt
            from ervla.vlm.pretrain import format_report
            from ervla.vlm.prompt_probe import policy_eval

            print(format_report({"after": policy_eval(args.command)}))
            return 0
        return run_vlm_eval(args.command)
    return run_vlm_pretrain(args.command)


# the commands, in the order `ervla --help` lists them: the one table both parsing and dispatch read
COMMANDS: tuple[CommandSpec, ...] = (
    CommandSpec("inspect", InspectArgs, "ervla.data.report:inspect_dataset"),
    CommandSpec("stats", StatsArgs, "ervla.data.report:stats_dataset"),
    CommandSpec("demo", DemoArgs, "ervla.experiments.demo:run_demo"),
    CommandSpec("sim", SimArgs, "ervla.envs.tabletop.cli:run_sim"),
    CommandSpec("annotate", AnnotateArgs, "ervla.annotate.cli:run_annotate", ANNOTATE_HELP),
    CommandSpec("corpus", CorpusArgs, "ervla.data.cli:run_corpus"),
    CommandSpec("train", TrainArgs, "ervla.train.cli:run_train"),
    CommandSpec("plan", PlanArgs, "ervla.train.plan:run_plan"),
    CommandSpec("merge-lora", MergeLoraArgs, "ervla.train.lora_cli:run_merge_lora"),
    CommandSpec("fast", FastArgs, "ervla.train.fast_cli:run_fast"),
    CommandSpec("eval", EvalArgs, "ervla.eval.cli:run_eval"),
    CommandSpec("serve", ServeArgs, "ervla.serve.cli:run_serve"),
    CommandSpec("view", ViewArgs, "ervla.viz.view:run_view"),
    CommandSpec("study", StudyArgs, "ervla.experiments.ablations:run_study"),
    CommandSpec("vlm", VlmArgs, _run_vlm),
)
# `ervla annotate viz` is parsed on its own (see `parse`); dispatched like the others
RUNNERS: dict[type, str | Callable[[Any], Any]] = {c.args: c.run for c in COMMANDS} | {
    AnnotateVizArgs: "ervla.annotate.cli:run_viz"
}
Command = Union[  # noqa: UP007 -- built from the table; `|` cannot fold a generated tuple
    tuple(Annotated[c.args, tyro.conf.subcommand(c.name, description=c.description)] for c in COMMANDS)
]
