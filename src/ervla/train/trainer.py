"""The ERVLA trainer (accelerate): DDP / FSDP / DeepSpeed, bf16 autocast, AdamW + warmup-cosine, clip,
gradient accumulation, validation, TensorBoard / JSONL / W&B logs, non-finite guard, exact resume.

Determinism: micro-step k = step * grad_accum + m of rank r draws the global slots
`MixtureSampler.slots(k, r, world, micro_batch)`; every random draw of that micro-step (augmentation and CoT
dropout per sample, flow noise and time, any dropout in the model) is seeded from (seed, k, r). So the run
is a pure function of (config, step): resume restores weights, optimizer, scheduler and the step, and the
rest follows -- on CPU the resumed loss curve is bitwise the uninterrupted one (tests/train), under DDP,
DeepSpeed ZeRO-2 / ZeRO-3 and FSDP alike: sharded runs checkpoint each rank's optimizer shard (ZeRO: with the
fp32 master partition) through DeepSpeed's engine checkpoint / torch DCP (checkpoint_sharded.py). ZeRO-3
also partitions the weights: the model is built whole and partitioned by prepare() (`_built_whole`), and
`full_params()` gathers it for the deployable checkpoint.

Packing (`data.packing.enabled`): each drawn micro-batch is FFD-packed by `pack_batch` inside the loader
(state / actions / action_mask / slots follow their sample), so packing is also a pure function of k.

Launch: `ervla train ...` in one process, or `torchrun --nproc_per_node N -m ervla train ...` /
`accelerate launch --config_file src/ervla/train/accelerate_configs/<ddp|fsdp|deepspeed_zero2>.yaml ...`.
DeepSpeed on CPU: torchrun with distributed="deepspeed-zero2" or "deepspeed-zero3" (gloo + DeepSpeed's
shared-memory all-reduce, which compiles once into $TORCH_EXTENSIONS_DIR). Under DeepSpeed the engine
steps inside backward(), so the non-finite guard reports a bad step but cannot undo it. FSDP on CPU ranks:
accelerate does not shard on MULTI_CPU (it would silently run DDP), so the trainer applies torch FSDP2
`fully_shard` to the whole model itself (one group; `Trainer.full_params()` gathers the weights for
validation and checkpoints).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ervla.data.corpus import MixtureDataset, hash_key, open_corpus
from ervla.data.embodiments import EmbodimentStats
from ervla.data.vqa import KIND as VQA_KIND
from ervla.integrity import verify_manifest
from ervla.io_utils import atomic_write_text
from ervla.model.ervla.choice import candidate_errors
from ervla.model.ervla.flow import sample_time
from ervla.model.ervla.model import ERVLA
from ervla.model.registry import model_class
from ervla.model.vlm.packing import PackingConfig, pack_batch
from ervla.model.vlm.processor import ErvlaProcessor
from ervla.train.checkpoint import (
    CHECKPOINTS_DIR,
    STATE_DIR,
    load_train_state,
    resolve_checkpoint,
    rng_state,
    save_checkpoint,
    write_metrics_line,
)
from ervla.train.config import TrainConfig
from ervla.train.corpus_checks import check_state_rotation, flag_rule_plans
from ervla.train.ema import EMA, LIVE_FILE, restore_live
from ervla.train.fast_fit import fit_fast_for_run
from ervla.train.init_from import init_from_checkpoint
from ervla.train.memory import check_lora_strategy, check_strategy_fits, model_state_bytes
from ervla.train.provenance import check_resume_corpora, corpus_records
from ervla.train.strategies import build_accelerator, select_strategy, strategy_of

# names importers read from here before the strategies and the build steps had modules of their own
__all__ = [
    "Trainer",
    "build_accelerator",
    "check_lora_strategy",
    "check_strategy_fits",
    "model_state_bytes",
    "strategy_of",
]

logger = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).parent / "accelerate_configs"  # shipped accelerate / DeepSpeed configs
BatchHook = Callable[[int, int, dict[str, Any]], dict[str, Any]]  # (step, micro, batch) -> batch (tests)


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


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Weight decay on matrices only; biases, norms and 1-d token vectors are not decayed."""
    decay, no_decay = [], []
    for _, p in model.named_parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def trained_in_fp32(model: torch.nn.Module) -> int:
    """Cast every trained parameter to fp32 (master weights under bf16 autocast) and leave the frozen ones
    in their dtype: a LoRA run's bf16 base is never stepped, so it needs no fp32 copy. Returns the count."""
    n = 0
    for p in model.parameters():
        if p.requires_grad and p.dtype != torch.float32:
            p.data = p.data.float()
            n += 1
    return n


def training_threads(workers: int) -> int:
    """Intra-op threads for a one-process CPU run beside `workers` loader processes: the cores this process
    may use minus one per worker (at least 1). A worker decodes and augments on a core of its own, and
    threads beyond the rest contend with it: learn-cpu on 2 cores, 1 thread + 1 worker 0.43 s/step against
    0.51 for 2 threads + 1 worker (and 0.58 for 2 threads in-process)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores - workers)


@contextlib.contextmanager
def cpu_threads_beside_loader(device: torch.device, workers: int, world: int):
    """Lower torch's intra-op threads to `training_threads(workers)` for a one-process CPU run with loader
    workers, and restore them after. Never raises the count (a caller's lower setting stands); multi-process
    runs are left to their launcher (torchrun sets OMP_NUM_THREADS per rank)."""
    before = torch.get_num_threads()
    n = training_threads(workers)
    lower = device.type == "cpu" and workers > 0 and world == 1 and n < before
    if lower:
        torch.set_num_threads(n)
        logger.info(
            "training on %d torch thread(s) instead of %d, leaving cores to %d data loader worker(s)",
            n, before, workers,
        )  # fmt: skip
    try:
        yield
    finally:
        if lower:
            torch.set_num_threads(before)


class _MicroBatches(torch.utils.data.Dataset):
    """Map-style: micro-step k -> this rank's collated batch (a pure function of k; safe in workers)."""

    def __init__(
        self,
        data: MixtureDataset,
        processor: ErvlaProcessor,
        rank: int,
        world: int,
        per: int,
        train: bool = True,
        packing: PackingConfig | None = None,
        force_cot: bool | None = None,
    ):
        self.data, self.processor, self.train = data, processor, train
        # validation: False = every sample /no_cot (what a deployed policy runs), True = /cot with the
        # ground-truth CoT wherever one exists (teacher forcing); None = the processor's reasoning dropout
        self.force_cot = force_cot
        self.rank, self.world, self.per = rank, world, per
        self.packing = packing if train else None  # validation batches stay right padded

    def __len__(self) -> int:
        return 2**62

    def __getitem__(self, k: int) -> dict[str, Any]:
        slots = self.data.sampler.slots(int(k), self.rank, self.world, self.per)
        samples = [self.data.sample(int(g), train=self.train) for g in slots]
        if self.force_cot is not None:
            for s in samples:
                s["force_cot"] = self.force_cot and bool(self.processor.serialize(s["cot"]))
        # the processor draws once per sample, in order: hand it each sample's own draw (reasoning dropout
        # then depends on the slot only, not on how the batch is split over ranks)
        draws = _Draws([random.Random(s["rng_seed"]).random() for s in samples])
        batch = dict(self.processor(samples, train=self.train, rng=draws))
        batch["state"] = torch.as_tensor(np.stack([s["state"] for s in samples]))
        batch["actions"] = torch.as_tensor(np.stack([s["actions"] for s in samples]))
        batch["action_mask"] = torch.as_tensor(np.stack([s["action_mask"] for s in samples]))
        batch["slots"] = torch.as_tensor(np.asarray(slots, dtype=np.int64))
        batch["sources"] = [s["source"] for s in samples]
        if self.packing is not None:
            batch = self._pack(batch)
        return batch

    def _pack(self, batch: dict[str, Any]) -> dict[str, Any]:
        """FFD-pack this draw: per-sample tensors (and the slots that seed each sample's flow noise) follow
        their sample into the packed order; samples over the budget are dropped and counted."""
        extras = {k: batch[k] for k in PACK_EXTRAS}
        inputs = {k: v for k, v in batch.items() if k not in MODEL_KEYS}
        merge = int(getattr(self.processor.image_processor, "merge_size", 2))  # image tokens per patch grid
        packed, stats = pack_batch(inputs, self.packing, extras=extras, merge_size=merge)
        packed["sources"] = [batch["sources"][i] for i in packed["sample_index"].tolist()]
        packed["pack_stats"] = {
            "pack/rows": stats.n_rows,
            "pack/samples": stats.n_packed,
            "pack/skipped": len(stats.skipped),
            "pack/tokens": stats.tokens,
            "pack/efficiency": stats.efficiency,
        }
        return packed


class _Draws:
    """A `random()` source replaying given values (one per sample) for `ErvlaProcessor.__call__`."""

    def __init__(self, values: list[float]):
        self._it = iter(values)

    def random(self) -> float:
        return next(self._it)


def _identity(batch: Any) -> Any:
    return batch


def _seed_of(*parts: int) -> int:
    return int(hash_key(*parts) >> np.uint64(2))


MODEL_KEYS = ("state", "actions", "action_mask", "slots", "sources", "pack_stats")  # not model inputs
PACK_EXTRAS = ("state", "actions", "action_mask", "slots")  # per-sample tensors reordered by packing


class Trainer:
    """`Trainer(cfg, resume=None).fit()` -> per-step records {"step", "loss", "vlm", "flow", ...}."""

    def __init__(
        self, cfg: TrainConfig, resume: str | Path | None = None, batch_hook: BatchHook | None = None
    ):
        self.cfg = cfg  # the resolved run configuration
        self.batch_hook = batch_hook  # test hook: poison / inspect a micro-batch before the forward
        self.acc = build_accelerator(cfg)
        self.rank, self.world = self.acc.process_index, self.acc.num_processes
        self.strategy = select_strategy(cfg, self.acc)  # DDP, FSDP (CPU: FSDP2), DeepSpeed ZeRO-k
        self.out = Path(cfg.output_dir)
        self.ckpt = resolve_checkpoint(resume, self.out) if resume is not None else None
        self.init_record: dict[str, Any] | None = None  # what cfg.init_from loaded (None: not used)
        self.per = cfg.micro_batch(self.world)
        torch.manual_seed(cfg.seed)  # the same initial heads on every rank (DDP also broadcasts them)
        mcfg = cfg.model
        lora_on = mcfg.backbone.lora.enabled
        if lora_on:
            check_lora_strategy(cfg, self.strategy.name)
        # fp32 master weights under bf16 autocast; LoRA keeps its frozen base in the configured dtype and
        # only the trained parameters in fp32 (`trained_in_fp32` below)
        if cfg.mixed_precision != "no" and not lora_on:
            mcfg = replace(mcfg, backbone=replace(mcfg.backbone, torch_dtype="float32"))
        model_cls = model_class(mcfg)  # ERVLA, or the AR CoT+FAST baseline for model_type="ar_fast"
        with self.strategy.building():
            if self.ckpt is not None:
                if cfg.init_from is not None:
                    logger.info("resuming: init_from=%s is not read again (the run's weights)", cfg.init_from)
                verify_manifest(self.ckpt)  # its files match its manifest (a CheckpointError names one)
                self.model = model_cls.from_pretrained(self.ckpt, torch_dtype=mcfg.backbone.torch_dtype)
                stats: EmbodimentStats | None = EmbodimentStats.load(self.ckpt)  # every embodiment's
            elif cfg.init_from is not None:  # pre-trained weights, a fresh run (not a resume)
                self.model, self.init_record = init_from_checkpoint(cfg.init_from, mcfg, self.out)
                stats = None  # normalization comes from this run's corpora
            else:  # the AR baseline without a tokenizer gets FAST fitted on the corpora's real action dims
                mcfg = fit_fast_for_run(cfg, mcfg, self.out)
                self.model = model_cls.from_config(mcfg)
                stats = None
        self.model.train()
        if lora_on and cfg.mixed_precision != "no":
            trained_in_fp32(self.model)
        self.strategy.check_fits(self.model, cfg.mixed_precision == "bf16", lora_on)
        self.processor = ErvlaProcessor.for_backbone(self.model.backbone, cfg.model.processor_config())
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
        if self.acc.is_main_process:
            flag_rule_plans((name, meta) for name, _, meta in metas)  # plans a rule, not a VLM, wrote
        if isinstance(self.model, ERVLA):  # before the optimizer is built: a frozen VLM is not decayed
            self.model.freeze_untrained_vlm(any(c.kind == VQA_KIND for c in corpora))
        sample_cfg = cfg.sample_config()  # the image cap resolved to the processor's
        names = [e.embodiment or e.name for e in d.corpora]  # per-embodiment normalization groups
        self.data = MixtureDataset(corpora, [e.weight for e in d.corpora], sample_cfg, cfg.seed, stats, names)
        val_entries = d.val_corpora or d.corpora
        self.val_data = MixtureDataset(
            [open_corpus(e.path, cache) for e in val_entries],
            [e.weight for e in val_entries],
            sample_cfg,
            cfg.seed + 1,
            self.data.embodiment_stats,
            [e.embodiment or e.name for e in val_entries],
        )
        self.model = self.strategy.shard(self.model)
        self.optimizer = torch.optim.AdamW(
            param_groups(self.model, cfg.optim.weight_decay),
            lr=cfg.optim.lr,
            betas=cfg.optim.betas,
            eps=cfg.optim.eps,
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(cfg))
        self.model, self.optimizer = self.strategy.prepare(self.model, self.optimizer, self.per)
        self.start_step = 0
        self.ema: EMA | None = None
        decay = cfg.optim.ema_decay
        if decay and not self.strategy.whole_params:
            raise ValueError(
                f"optim.ema_decay={decay} with distributed={cfg.distributed!r}: the EMA needs whole "
                "parameters on every rank; use DDP (or one process), or set optim.ema_decay=0"
            )
        if decay and self.ckpt is None:
            self.ema = EMA(self.unwrapped, decay)
        if self.ckpt is not None:
            opt = self.strategy.whole_optimizer(self.optimizer)  # None: sharded, read by load_sharded
            state = load_train_state(self.ckpt, opt, self.scheduler, self.rank)
            # the saved stats and the sampler's size belong to the corpora the run started on
            now = corpus_records(self.data.corpora, d.corpora)
            check_resume_corpora(state.get("corpora"), now, self.ckpt)
            self.strategy.load_sharded(self.model, self.optimizer, self.ckpt)
            self.start_step = int(state["step"])
            self.init_record = state.get("init_from")  # kept in every later checkpoint of the run
            if decay:  # the loaded weights are the EMA; the live ones come from train_state/
                self.ema = restore_live(
                    self.unwrapped, self.ckpt / STATE_DIR, decay, int(state.get("ema_updates") or 0)
                )
            logger.info("resumed from %s at step %d", self.ckpt, self.start_step)
            if self.acc.is_main_process:  # drop the lines a crashed run logged after this checkpoint
                truncate_metrics(self.out / "metrics.jsonl", self.start_step)
        self.history: list[dict[str, Any]] = []
        self.skipped: list[int] = []  # steps whose update was skipped (non-finite loss / grad norm)
        self._tb = self._wandb = None

    @property
    def unwrapped(self) -> ERVLA:
        return self.acc.unwrap_model(self.model)

    def full_params(self):
        """Whole (unsharded) parameters inside the block on every rank (CPU FSDP2, ZeRO-3); a no-op
        otherwise. Collective where sharded: every rank must enter it (`Strategy.full_params`)."""
        return self.strategy.full_params(self.model)

    # ------------------------------------------------------------------------------------------------

    def _loader(self, dataset: _MicroBatches, start: int, stop: int):
        return torch.utils.data.DataLoader(
            dataset,
            batch_size=None,
            sampler=range(start, stop),
            num_workers=self.cfg.data.num_workers,
            collate_fn=_identity,
        )

    def _to_device(self, batch: dict[str, Any]) -> dict[str, Any]:
        return {k: v.to(self.acc.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}

    def _forward(self, batch: dict[str, Any], micro: int) -> dict[str, torch.Tensor]:
        """Flow noise and time are drawn per sample from its global slot, so a sample's loss does not depend
        on how the global batch is split over ranks and micro-batches (DDP == single process)."""
        inputs = {k: v for k, v in batch.items() if k not in MODEL_KEYS}
        noise, t = [], []
        mcfg = self.unwrapped.cfg
        for g in batch["slots"].tolist():
            gen = torch.Generator().manual_seed(_seed_of(self.cfg.seed, int(g), 0xF1))
            noise.append(torch.randn(mcfg.horizon, mcfg.action_dim, generator=gen))
            t.append(sample_time(1, mcfg.flow, gen))
        dev = self.acc.device
        noise_t, t_t = torch.stack(noise).to(dev), torch.cat(t).to(dev)
        with self.acc.autocast():
            return self.model(
                inputs, batch["state"], batch["actions"], batch["action_mask"], noise=noise_t, t=t_t
            )

    def fit(self) -> list[dict[str, Any]]:
        with cpu_threads_beside_loader(self.acc.device, self.cfg.data.num_workers, self.world):
            return self._fit()

    def _fit(self) -> list[dict[str, Any]]:
        cfg, acc = self.cfg, self.acc
        A = cfg.grad_accum
        if acc.is_main_process:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out / "train_config.json", cfg.to_json())
            self._open_loggers()
        loader = self._loader(
            _MicroBatches(
                self.data, self.processor, self.rank, self.world, self.per, packing=cfg.data.packing.packing()
            ),
            self.start_step * A,
            cfg.steps * A,
        )
        from ervla.progress import progress_bar

        bar = progress_bar(
            total=cfg.steps,
            initial=self.start_step,
            desc="train",
            unit="step",
            enabled=acc.is_main_process and cfg.log.progress,
        )
        it = iter(loader)
        for step in range(self.start_step, cfg.steps):
            record = self._train_step(step, it)
            self.history.append(record)
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4f}")
            done = step + 1
            if cfg.log.every and done % cfg.log.every == 0:
                self._log(record, done)
            if cfg.val.every and done % cfg.val.every == 0:
                self._log(self.validate(), done)
            if done % cfg.checkpoint.every == 0 or done == cfg.steps:
                self.save(done)
        bar.close()
        if acc.is_main_process and self._tb is not None:
            self._tb.close()
        acc.wait_for_everyone()
        return self.history

    def _train_step(self, step: int, it: Any) -> dict[str, Any]:
        cfg, acc = self.cfg, self.acc
        sums: dict[str, float] = {}
        bad_loss = False
        slots, sources = [], []
        pack: dict[str, float] = {}  # packing counts of this rank's micro-batches (packing on)
        for m in range(cfg.grad_accum):
            micro = step * cfg.grad_accum + m
            torch.manual_seed(_seed_of(cfg.seed, micro, self.rank, 0xD0))  # dropout inside the model
            batch = next(it)
            if self.batch_hook is not None:
                batch = self.batch_hook(step, m, batch)
            batch = self._to_device(batch)
            slots += batch["slots"].tolist()
            sources += batch["sources"]
            for k, v in (batch.get("pack_stats") or {}).items():
                pack[k] = pack.get(k, 0.0) + float(v) / (cfg.grad_accum if k == "pack/efficiency" else 1)
            last = m == cfg.grad_accum - 1
            with self.strategy.accumulate(self.model, last):  # gradients sync on the last one only
                losses = self._forward(batch, micro)
                bad_loss |= not bool(torch.isfinite(losses["loss"]).item())
                self.strategy.backward(losses["loss"])
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
        # every rank must agree to skip, or DDP ranks would diverge
        flag = acc.reduce(torch.tensor([float(bad_loss)], device=acc.device), reduction="sum")
        grad_norm = self.strategy.clip_grad_norm(self.model, cfg.optim.grad_clip)
        gn = float(grad_norm) if grad_norm is not None else float("nan")
        nonfinite = bool(flag.item() > 0) or (grad_norm is not None and not math.isfinite(gn))
        if nonfinite:
            self.optimizer.zero_grad(set_to_none=True)
            self.skipped.append(step)
            msg = (
                f"step {step}: non-finite {'loss' if flag.item() > 0 else 'gradient norm'} "
                f"(loss={sums['loss']}, "
                f"grad_norm={gn}) in the batch of global slots {slots} ({', '.join(sources)}); "
                + (
                    "the optimizer update was skipped, weights and optimizer state are unchanged"
                    if not self.strategy.steps_in_backward
                    else "DeepSpeed steps inside backward(): this update was NOT prevented"
                )
            )
            if cfg.nonfinite == "raise":
                raise FloatingPointError(msg + "; set nonfinite='skip' to continue past such batches")
            logger.error(msg)
        else:
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            if self.ema is not None:
                self.ema.update(self.unwrapped)
        self.scheduler.step()  # the LR follows the step count, skipped or not (a pure function of step)
        means = {
            k: v.item()
            for k, v in zip(
                sums, acc.reduce(torch.tensor(list(sums.values()), device=acc.device), "mean"), strict=True
            )
        }
        if pack:  # counts summed over ranks, efficiency averaged
            red = acc.reduce(torch.tensor(list(pack.values()), dtype=torch.float64, device=acc.device), "sum")
            pack = {
                k: v / (self.world if k == "pack/efficiency" else 1)
                for k, v in zip(pack, red.tolist(), strict=True)
            }
        return {
            "step": step + 1,
            **means,
            "grad_norm": gn,
            "lr": self.scheduler.get_last_lr()[0],
            "skipped": nonfinite,
            **pack,
        }

    # ------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Fixed held-out slots: action MAE of the sampled chunk, choice MAE, score error, CoT token acc."""
        # predict() / backbone() bypass the FSDP root forward (ZeRO-3's hooks gather by themselves)
        with self.strategy.validation_params(self.model), self._deployed_weights():
            return self._validate()

    def _validate(self) -> dict[str, float]:
        """The deployed /no_cot pass ("val/..."), then, when the model learns CoT, the teacher-forced /cot
        pass ("val/cot/...": the ground-truth CoT in the prompt, and its token accuracy). Generated /cot is
        not run here (it costs a full generation per sample): `ervla eval --mode cot` measures it."""
        model = self.unwrapped
        model.eval()
        result = self._validate_pass(force_cot=False, prefix="val/")
        if model.cfg.cot and model.cfg.processor.p_cot > 0:
            result |= self._validate_pass(force_cot=True, prefix="val/cot/")
            result["val/cot_token_acc"] = result.pop("val/cot/token_acc")
        result.pop("val/token_acc", None)  # /no_cot has no CoT labels
        model.train()
        return result

    def _validate_pass(self, force_cot: bool, prefix: str) -> dict[str, float]:
        """Fixed held-out slots: action MAE of the sampled chunk, choice MAE, score error, loss, CoT acc."""
        model = self.unwrapped
        ds = _MicroBatches(
            self.val_data, self.processor, self.rank, self.world, self.per, train=False, force_cot=force_cot
        )
        names = ("action_mae", "choice_mae", "score_err", "loss")
        tot = dict.fromkeys(names, 0.0)
        correct = total = 0
        for k in range(self.cfg.val.batches):
            batch = self._to_device(ds[k])
            inputs = {n: v for n, v in batch.items() if n not in MODEL_KEYS}
            target, mask = batch["actions"], batch["action_mask"]
            gen = torch.Generator().manual_seed(_seed_of(self.cfg.seed, k, self.rank, 0xA1))
            with self.acc.autocast():
                out = model.predict(
                    inputs,
                    batch["state"],
                    dim_mask=mask.any(1),
                    generator=gen,
                    num_steps=self.cfg.val.num_steps,
                )
                losses = model(inputs, batch["state"], target, mask, generator=gen)
                hidden = model.backbone(inputs, batch["state"], compute_lm_loss=False).hidden
            w = mask.float()
            denom = w.sum().clamp_min(1)
            tot["action_mae"] += float(((out["actions"].float() - target).abs() * w).sum() / denom)
            tot["loss"] += float(losses["loss"])
            if "choice_actions" in out:
                tot["choice_mae"] += float(((out["choice_actions"].float() - target).abs() * w).sum() / denom)
                errs = candidate_errors(out["candidates"].float(), target, mask)
                tot["score_err"] += float((out["scores"].float() - errs).abs().mean())
            labels = inputs["labels"][:, 1:]
            sel = labels != -100
            if sel.any():
                logits = model.backbone.vlm.get_output_embeddings()(hidden[:, :-1][sel])
                correct += int((logits.argmax(-1) == labels[sel]).sum())
                total += int(sel.sum())
        n = max(1, self.cfg.val.batches)
        vals = [v / n for v in tot.values()] + [correct, total]
        red = self.acc.reduce(torch.tensor(vals, dtype=torch.float64, device=self.acc.device), "sum")
        red = red.tolist()
        result = {prefix + k: red[i] / self.world for i, k in enumerate(names)}
        result[prefix + "token_acc"] = red[-2] / red[-1] if red[-1] > 0 else float("nan")
        return result

    def save(self, step: int) -> Path | None:
        from accelerate.utils import gather_object

        states = gather_object([rng_state()]) if self.world > 1 else [rng_state()]
        path = None
        opt = self.strategy.whole_optimizer(self.optimizer)
        # collective: every rank writes its optimizer shard (sharded strategies)
        staged = self.strategy.save_sharded(self.model, self.optimizer, self.out / CHECKPOINTS_DIR, step)
        with self.full_params(), self._deployed_weights() as live:
            path = self._save(step, states, opt, live, staged)
        self.acc.wait_for_everyone()
        return path

    @contextlib.contextmanager
    def _deployed_weights(self):
        """The weights a checkpoint deploys (and validation measures): the EMA when there is one; yields the
        live weights to store for resume (None without an EMA)."""
        if self.ema is None:
            yield None
            return
        with self.ema.swapped(self.unwrapped) as live:
            yield live

    def _save(
        self,
        step: int,
        states: list[Any],
        opt: Any,
        live: dict[str, Any] | None = None,
        staged: tuple[str, Path] | None = None,
    ) -> Path | None:
        path = None
        if self.acc.is_main_process:
            path = save_checkpoint(
                self.out,
                step,
                model=self.unwrapped,
                processor=self.processor,
                stats=self.data.embodiment_stats,
                train_config_json=self.cfg.to_json(),
                optimizer=opt,
                scheduler=self.scheduler,
                rng_states=states,
                trainer_state={
                    "step": step,
                    "next_slot": step * self.cfg.batch_size,
                    "world_size": self.world,
                    "skipped_steps": self.skipped,
                    "last": self.history[-1] if self.history else None,
                    "ema_updates": self.ema.updates if self.ema is not None else None,
                    "corpora": corpus_records(self.data.corpora, self.cfg.data.corpora),  # checked on resume
                    "init_from": self.init_record,  # the pre-trained weights this run started from
                },
                keep_last=self.cfg.checkpoint.keep_last,
                extra_state={LIVE_FILE: live} if live is not None else None,
                sharded_state=staged,
            )
        return path

    # ------------------------------------------------------------------------------------------------

    def _open_loggers(self) -> None:
        if self.cfg.log.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.out / "logs"))
            except ImportError:
                logger.warning("tensorboard is not installed: scalars go to metrics.jsonl only")
        if self.cfg.log.wandb:
            try:
                import wandb

                self._wandb = wandb.init(project=self.cfg.log.wandb_project, config=self.cfg.to_dict())
            except ImportError:
                logger.warning("log.wandb=True but wandb is not installed (pip install wandb); skipping W&B")

    def _log(self, record: dict[str, Any], step: int) -> None:
        if not self.acc.is_main_process:
            return
        scalars = {
            k: float(v) for k, v in record.items() if k != "step" and isinstance(v, int | float | bool)
        }
        write_metrics_line(self.out / "metrics.jsonl", {"step": step, **scalars})
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(k if "/" in k else f"train/{k}", v, step)
        if self._wandb is not None:
            self._wandb.log(scalars, step=step)


def truncate_metrics(path: Path, step: int) -> int:
    """Keep only the metrics.jsonl lines with "step" <= step (and drop torn ones); returns lines dropped.

    A resumed run logs the steps after its checkpoint again; without this, the log holds them twice.
    """
    import json

    if not path.exists():
        return 0
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, TypeError, AttributeError):
            continue  # a line torn by the crash
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(f"{line}\n" for line in keep))
    return len(lines) - len(keep)
