"""`ervla train`: frozen `TrainArgs` (tyro-friendly) and `run_train(args)`.

ervla train --preset debug-cpu --corpus runs/demo/corpus --steps 20      # after `make demo`
ervla train --preset debug-cpu --set data.corpora='[{"name":"d","path":"runs/c","weight":1}]'
ervla train --preset libero-post --ablation no-choice --output-dir runs/libero-nochoice
ervla train --preset debug-cpu --resume latest --steps 40     # continue runs/debug-train from its own config
ervla train --preset libero-post --init-from runs/pretrain    # post-train a pre-trained ERVLA (T 30 -> 10)
.venv/bin/torchrun --nproc_per_node 2 -m ervla train --preset debug-cpu ...   # DDP (gloo on CPU)
accelerate launch --config_file src/ervla/train/accelerate_configs/deepspeed_zero2.yaml -m ervla train ...

Before any model is built, `check_inputs` proves that every corpus folder holds shards and that the
backbone is a local folder or a Hub id that can be fetched, so a typo costs a second, not a download.
"""

from __future__ import annotations

import json
import logging
import os
from contextlib import nullcontext
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import tyro

from ervla.locks import output_lock

if TYPE_CHECKING:
    from ervla.train.config import TrainConfig

logger = logging.getLogger(__name__)

DEMO_CORPUS = "runs/demo/corpus"  # what `make demo` writes and the debug-cpu preset trains on


@dataclass(frozen=True)
class TrainArgs:
    """Train ERVLA (or the AR CoT+FAST baseline) from a preset or a saved config, with typed --set
    overrides; --resume continues a run exactly, from the run's own train_config.json."""

    # debug-cpu | learn-cpu | libero-post | vlabench-post | pretrain-mixture | transfer-libero |
    # transfer-vlabench | ar-fast (ervla.train.config.TRAIN_PRESETS)
    preset: str = "debug-cpu"
    ablation: str | None = None  # full | no-choice | no-choice-insulation | no-truncation | no-cot
    # dotted overrides, parsed by the field's type: --set model.choice=false optim.lr=1e-4
    set: Annotated[tuple[tuple[str, ...], ...], tyro.conf.UseAppendAction] = ()
    config: str | None = None  # a saved train_config.json instead of a preset (overrides still apply)
    corpus: tuple[str, ...] = ()  # shorthand: shard folders with equal weights, replacing data.corpora
    output_dir: str | None = None  # replaces output_dir
    steps: int | None = None  # replaces steps (with --resume: the new total)
    resume: str | None = None  # "latest" (of output_dir), a run folder or a checkpoint folder
    # start from a pre-trained ERVLA's weights (a checkpoint or its run folder; the horizon may differ):
    # a new run, the optimizer and step start fresh (replaces init_from; docs/training.md)
    init_from: str | None = None
    push_to_hub: str | None = None  # after training, upload the last checkpoint to this Hub repo (org/name)

    @property
    def overrides(self) -> tuple[str, ...]:
        """Every --set value in command-line order (all repeated --set flags apply; later ones win).
        Python callers may pass a flat tuple of strings."""
        return tuple(o for g in self.set for o in ((g,) if isinstance(g, str) else g))


def resolve_config(args: TrainArgs) -> TrainConfig:
    """Saved config (--config, or the run's own with --resume) or preset, then ablation, --set and the
    shorthand flags, in that order."""
    # imported here: the training config pulls in the model (transformers), and `ervla --help` or any
    # other subcommand must not pay for that at import time
    from ervla.train.config import TrainConfig, apply_overrides, get_train_preset, refuse_moved

    if args.init_from is not None and args.resume is not None:
        raise ValueError(
            f"--init-from {args.init_from} with --resume {args.resume}: --resume continues a run (its "
            "weights, optimizer and step), --init-from starts a new one from pre-trained weights; give one"
        )
    saved = Path(args.config) if args.config is not None else _saved_config_of_resume(args)
    if saved is not None:
        if not saved.is_file():
            raise FileNotFoundError(f"--config {saved}: no such file; give a run's train_config.json")
        try:
            base = TrainConfig.from_dict(json.loads(saved.read_text()))
        except json.JSONDecodeError as e:
            raise ValueError(f"--config {saved}: not JSON ({e.msg}, line {e.lineno})") from None
        if args.ablation is not None:
            from ervla.train.config import ABLATIONS

            if args.ablation not in ABLATIONS:
                raise ValueError(f"unknown ablation {args.ablation!r}; choose from {sorted(ABLATIONS)}")
            base = apply_overrides(base, ABLATIONS[args.ablation])
        refuse_moved(args.overrides)
        cfg = apply_overrides(base, args.overrides)
    else:
        cfg = get_train_preset(args.preset, args.overrides, args.ablation)
    if args.corpus:
        from ervla.train.config import CorpusEntry

        entries = tuple(CorpusEntry(Path(p).name, p, 1.0) for p in args.corpus)
        cfg = replace(cfg, data=replace(cfg.data, corpora=entries))
    if args.output_dir is not None:
        cfg = replace(cfg, output_dir=args.output_dir)
    if args.steps is not None:
        cfg = replace(cfg, steps=args.steps)
    if args.init_from is not None:
        cfg = replace(cfg, init_from=args.init_from)
    return cfg


def _saved_config_of_resume(args: TrainArgs) -> Path | None:
    """With --resume and no --config, the checkpoint's own train_config.json (the run it continues), not
    the preset: a resumed run must see the data and model it was trained with."""
    if args.resume is None:
        return None
    from ervla.train.checkpoint import TRAIN_CONFIG_FILE, resolve_checkpoint

    run_dir = args.output_dir
    if run_dir is None:
        from ervla.train.config import get_train_preset

        run_dir = get_train_preset(args.preset).output_dir
    ckpt = resolve_checkpoint(args.resume, run_dir)
    for candidate in (ckpt / TRAIN_CONFIG_FILE, ckpt.parent.parent / TRAIN_CONFIG_FILE):
        if candidate.is_file():
            logger.info("--resume %s: configuration from %s", args.resume, candidate)
            return candidate
    raise FileNotFoundError(
        f"--resume {args.resume}: {ckpt} has no {TRAIN_CONFIG_FILE}; pass the run's config with --config"
    )


def check_inputs(cfg: TrainConfig, resuming: bool = False) -> None:
    """Fail in a second, before any model loads: every corpus has shards; the backbone can be found."""
    from ervla.data.corpus import META_FILE
    from ervla.data.vqa import is_vqa_corpus

    d = cfg.data
    if not d.corpora:
        raise ValueError("data.corpora is empty; give shard folders with --corpus DIR (ervla corpus build)")
    for field, entries in (("data.corpora", d.corpora), ("data.val_corpora", d.val_corpora)):
        for i, e in enumerate(entries):
            if "://" in e.path:  # fsspec URL: checked when opened
                continue
            p = Path(e.path)
            if not (p / META_FILE).is_file() and not is_vqa_corpus(p):  # shards, or action-free VQA data
                why = "does not exist" if not p.exists() else f"has no {META_FILE} (no finished shards)"
                demo = "run `make demo` first (it writes this corpus), or " if p == Path(DEMO_CORPUS) else ""
                # the VQA builder is named only for a VQA entry (pretrain-mixture's `ecot-vqa`): an action
                # corpus cannot be replaced by one
                build = (
                    f"build it with `ervla corpus vqa SHARDS... --out {p}`"
                    if "vqa" in e.name.lower()
                    else f"build shards with `ervla corpus build DATASET --out {p}`"
                )
                raise FileNotFoundError(
                    f"{field}[{i}] ({e.name!r}): {p} {why}; {demo}{build} or pass --corpus DIR"
                )
    from ervla.train.corpus_checks import check_state_rotation, local_corpus_meta

    entries = (*d.corpora, *d.val_corpora)
    check_state_rotation(
        d.state_rotation, ((e.name, e.path, local_corpus_meta(e.path, META_FILE)) for e in entries)
    )
    if resuming:  # weights come from the checkpoint
        return
    if cfg.init_from is not None:  # the weights come from a pre-trained checkpoint: check it, not the base
        from ervla.train.init_from import check_init_from, resolve_init_folder

        check_init_from(resolve_init_folder(cfg.init_from), cfg.model)
        return
    model_id = cfg.model.backbone.model_id
    from ervla.hub import is_repo_id, resolve

    if Path(model_id).expanduser().is_dir():
        if not (Path(model_id).expanduser() / "config.json").is_file():
            raise FileNotFoundError(
                f"model.backbone.model_id={model_id}: the folder has no config.json (not a transformers "
                "checkpoint); give a checkpoint folder or a Hub id"
            )
        return
    from ervla.model.config import TINY_BACKBONE_DIR

    if str(Path(model_id)) == str(Path(TINY_BACKBONE_DIR)):
        raise FileNotFoundError(
            f"model.backbone.model_id={model_id} does not exist: `make demo` builds this tiny random "
            "backbone (or --set model.backbone.model_id=FOLDER_OR_HUB_ID)"
        )
    if not is_repo_id(model_id):
        raise FileNotFoundError(
            f"model.backbone.model_id={model_id} does not exist locally and is not a Hub id; "
            "--set model.backbone.model_id=FOLDER_OR_HUB_ID"
        )
    resolve(model_id, "model", "backbone", "model.backbone.model_id=")  # downloads once, then cached


def run_train(args: TrainArgs) -> list[dict]:
    """Resolve the config, check its inputs, train; returns the per-step records of this process."""
    cfg = resolve_config(args)
    main = int(os.environ.get("RANK", "0")) == 0  # the launcher's other ranks write through rank 0
    # one writer per run folder: two trainers there would interleave metrics.jsonl and checkpoints
    lock = output_lock(cfg.output_dir, "ervla train", flag="--output-dir") if main else nullcontext()
    with lock:
        check_inputs(cfg, resuming=args.resume is not None)
        from ervla.train.trainer import Trainer

        source = args.config or ("resumed run" if args.resume else f"preset {args.preset}")
        logger.info("training (%s) for %d steps -> %s", source, cfg.steps, cfg.output_dir)
        records = Trainer(cfg, resume=args.resume).fit()
        if args.push_to_hub and main:
            from ervla.hub import push
            from ervla.train.checkpoint import resolve_checkpoint

            push(resolve_checkpoint("latest", cfg.output_dir), args.push_to_hub, "model")
    return records
