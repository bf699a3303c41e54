"""The trainer's build steps, each a function of the config (torchtitan's `build_model_fn`,
`build_dataloader_fn`, `build_optimizers_fn`): the model (fresh, from --init-from, or the checkpoint a
resume reads), the training and validation mixtures, and AdamW with its warmup-cosine schedule. The
strategy places what they build (`ervla.train.strategies`); the trainer composes both."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ervla.data.corpus import MixtureDataset, open_corpus
from ervla.data.embodiments import EmbodimentStats
from ervla.data.vqa import KIND as VQA_KIND
from ervla.integrity import verify_manifest
from ervla.model.ervla.model import ERVLA
from ervla.model.registry import model_class
from ervla.train.config import TrainConfig
from ervla.train.corpus_checks import check_state_rotation, flag_rule_plans
from ervla.train.fast_fit import fit_fast_for_run
from ervla.train.init_from import init_from_checkpoint
from ervla.train.memory import check_lora_strategy
from ervla.train.strategies import Strategy

logger = logging.getLogger(__name__)


# --- the model --------------------------------------------------------------------------------------------


@dataclass
class BuiltModel:
    model: torch.nn.Module  # an ActionModel in train mode, not yet placed by the strategy
    stats: EmbodimentStats | None  # the resumed checkpoint's normalization (None: from this run's corpora)
    init_record: dict[str, Any] | None  # what cfg.init_from loaded (None: not used, or a resume)


def trained_in_fp32(model: torch.nn.Module) -> int:
    """Cast every trained parameter to fp32 (master weights under bf16 autocast) and leave the frozen ones
    in their dtype: a LoRA run's bf16 base is never stepped, so it needs no fp32 copy. Returns the count."""
    n = 0
    for p in model.parameters():
        if p.requires_grad and p.dtype != torch.float32:
            p.data = p.data.float()
            n += 1
    return n


def build_model(cfg: TrainConfig, strategy: Strategy, ckpt: Path | None, out: Path) -> BuiltModel:
    """The run's model: the checkpoint's weights on a resume (its manifest verified first), else
    cfg.init_from's pre-trained weights, else a fresh one (the AR baseline gets FAST fitted first)."""
    mcfg = cfg.model
    lora_on = mcfg.backbone.lora.enabled
    if lora_on:
        check_lora_strategy(cfg, strategy.name)
    # fp32 master weights under bf16 autocast; LoRA keeps its frozen base in the configured dtype and
    # only the trained parameters in fp32 (`trained_in_fp32` below)
    if cfg.mixed_precision != "no" and not lora_on:
        mcfg = replace(mcfg, backbone=replace(mcfg.backbone, torch_dtype="float32"))
    model_cls = model_class(mcfg)  # ERVLA, or the AR CoT+FAST baseline for model_type="ar_fast"
    stats, init_record = None, None
    with strategy.building():
        if ckpt is not None:
            if cfg.init_from is not None:
                logger.info("resuming: init_from=%s is not read again (the run's weights)", cfg.init_from)
            verify_manifest(ckpt)  # its files match its manifest (a CheckpointError names one)
            model = model_cls.from_pretrained(ckpt, torch_dtype=mcfg.backbone.torch_dtype)
            stats = EmbodimentStats.load(ckpt)  # every embodiment's
        elif cfg.init_from is not None:  # pre-trained weights, a fresh run (not a resume)
            model, init_record = init_from_checkpoint(cfg.init_from, mcfg, out)
        else:  # the AR baseline without a tokenizer gets FAST fitted on the corpora's real action dims
            model = model_cls.from_config(fit_fast_for_run(cfg, mcfg, out))
    model.train()
    if lora_on and cfg.mixed_precision != "no":
        trained_in_fp32(model)
    strategy.check_fits(model, cfg.mixed_precision == "bf16", lora_on)
    return BuiltModel(model, stats, init_record)


# --- the data ---------------------------------------------------------------------------------------------


@dataclass
class TrainData:
    train: MixtureDataset  # the training mixture (seed cfg.seed)
    val: MixtureDataset  # the held-out mixture (data.val_corpora, else the training corpora; seed + 1)
    has_vqa: bool  # an action-free VQA corpus is in the mixture (the VLM then gets a loss of its own)


def build_data(cfg: TrainConfig, stats: EmbodimentStats | None, is_main: bool) -> TrainData:
    """Open the corpora, check their conventions and build the training and validation mixtures. stats:
    a resumed run's normalization (None: computed from the corpora)."""
    d = cfg.data
    cache = d.row_group_cache_mib / max(1, len(d.corpora))  # one budget per process, not per corpus
    corpora = [open_corpus(e.path, cache) for e in d.corpora]  # shard folders and action-free VQA corpora
    if not corpora:
        raise ValueError("data.corpora is empty; give at least one CorpusEntry(name, path, weight)")
    metas = [
        (e.name, e.path, getattr(c, "meta", None) if c.kind != VQA_KIND else None)
        for e, c in zip(d.corpora, corpora, strict=True)
    ]
    check_state_rotation(d.state_rotation, metas)  # the convention the recipe's deltas read
    if is_main:
        flag_rule_plans((name, meta) for name, _, meta in metas)  # plans a rule, not a VLM, wrote
    has_vqa = any(c.kind == VQA_KIND for c in corpora)
    sample_cfg = cfg.sample_config()  # horizon, width and views are the model's
    names = [e.embodiment or e.name for e in d.corpora]  # per-embodiment normalization groups
    train = MixtureDataset(corpora, [e.weight for e in d.corpora], sample_cfg, cfg.seed, stats, names)
    val_entries = d.val_corpora or d.corpora
    val = MixtureDataset(
        [open_corpus(e.path, cache) for e in val_entries],
        [e.weight for e in val_entries],
        sample_cfg,
        cfg.seed + 1,
        train.embodiment_stats,
        [e.embodiment or e.name for e in val_entries],
    )
    return TrainData(train, val, has_vqa)


def freeze_untrained(model: torch.nn.Module, data: TrainData) -> None:
    """Before the optimizer is built: ERVLA freezes a VLM no loss reaches (a frozen VLM is not decayed)."""
    if isinstance(model, ERVLA):
        model.freeze_untrained_vlm(data.has_vqa)


# --- the optimizer ----------------------------------------------------------------------------------------


def warmup_cosine(s: int, steps: int, warmup: int, floor: float) -> float:
    """Multiplier of the peak LR at step s: linear warmup over `warmup` steps, then cosine down to `floor`
    (min_lr / lr) at `steps` (also `ervla vlm pretrain`'s schedule)."""
    if s < warmup:
        return (s + 1) / warmup
    progress = min(1.0, (s - warmup) / max(1, steps - warmup))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    """Multiplier of the peak LR at scheduler step s: linear warmup, then cosine to min_lr at cfg.steps."""
    o = cfg.optim
    floor = o.min_lr / o.lr if o.lr > 0 else 0.0
    return lambda s: warmup_cosine(s, cfg.steps, o.warmup_steps, floor)


# wrapper modules that prefix parameter names (DDP / DeepSpeed, torch.compile, FSDP1, activation checkpoints)
_WRAPPERS = frozenset({"module", "_orig_mod", "_fsdp_wrapped_module", "_checkpoint_wrapped_module"})
VLM_PREFIX = "backbone.vlm."  # ERVLA / the AR baseline: the Hugging Face VLM inside `VLMBackbone`


def is_vlm_parameter(name: str) -> bool:
    """Whether `name` (from `named_parameters()` of the model, wrapped or not) is a VLM weight."""
    return ".".join(part for part in name.split(".") if part not in _WRAPPERS).startswith(VLM_PREFIX)


def param_groups(
    model: torch.nn.Module, weight_decay: float, lr: float | None = None, vlm_lr_scale: float = 1.0
) -> list[dict[str, Any]]:
    """Weight decay on matrices only; biases, norms and 1-d token vectors are not decayed. With
    vlm_lr_scale != 1 the VLM's weights get groups of their own at lr * vlm_lr_scale, after the heads'
    (the logged LR is the heads'); at 1 the two groups of every earlier checkpoint, so resume still fits.
    lr None: the groups carry no LR of their own (the optimizer's default applies)."""
    groups: dict[tuple[bool, bool], list] = {(v, d): [] for v in (False, True) for d in (True, False)}
    for name, p in model.named_parameters():
        if p.requires_grad:
            groups[(vlm_lr_scale != 1.0 and is_vlm_parameter(name), p.ndim >= 2)].append(p)
    out = []
    for (vlm, decay), params in groups.items():
        if vlm and vlm_lr_scale == 1.0:
            continue  # nothing is sorted there at one LR
        group = {"params": params, "weight_decay": weight_decay if decay else 0.0}
        if lr is not None:
            group["lr"] = lr * (vlm_lr_scale if vlm else 1.0)
        out.append(group)
    return out


def build_optim(cfg: TrainConfig, model: torch.nn.Module):
    """AdamW over the trained parameters (as the strategy has sharded them) and its LR schedule (each
    group's peak times the same warmup-cosine multiplier)."""
    o = cfg.optim
    groups = param_groups(model, o.weight_decay, o.lr, o.vlm_lr_scale)
    optimizer = torch.optim.AdamW(groups, lr=o.lr, betas=o.betas, eps=o.eps)
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
