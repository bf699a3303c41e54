"""The ERVLA trainer (accelerate): DDP / FSDP / DeepSpeed, bf16 autocast, AdamW + warmup-cosine, clip,
gradient accumulation, validation, TensorBoard / JSONL / W&B logs, non-finite guard, exact resume.

Composed as torchtitan composes its trainer: the build steps are functions of the config
(`ervla.train.build`: build_model, build_data, build_optim), the placement over the ranks is one strategy
object (`ervla.train.strategies`: DDP, FSDP, CpuFSDP, DeepSpeed), the data the loop reads is
`ervla.train.loader`, validation `ervla.train.validate`, the scalar logs `ervla.train.metrics`. The loop
here never asks which strategy it runs under.

Determinism: micro-step k = step * grad_accum + m of rank r draws the global slots
`MixtureSampler.slots(k, r, world, micro_batch)`; every random draw of that micro-step (augmentation and CoT
dropout per sample, flow noise and time, any dropout in the model) is seeded from (seed, k, r). So the run
is a pure function of (config, step): resume restores weights, optimizer, scheduler and the step, and the
rest follows -- on CPU the resumed loss curve is bitwise the uninterrupted one (tests/train), under DDP,
DeepSpeed ZeRO-2 / ZeRO-3 and FSDP alike: sharded runs checkpoint each rank's optimizer shard (ZeRO: with the
fp32 master partition) through DeepSpeed's engine checkpoint / torch DCP (checkpoint_sharded.py). ZeRO-3
also partitions the weights: the model is built whole and partitioned by prepare() (`DeepSpeed.building`),
and `full_params()` gathers it for the deployable checkpoint.

Packing (`data.packing.enabled`): each drawn micro-batch is FFD-packed by `pack_batch` inside the loader
(state / actions / action_mask / slots follow their sample), so packing is also a pure function of k.

Launch: `ervla train ...` in one process, or `torchrun --nproc_per_node N -m ervla train ...` /
`accelerate launch --config_file src/ervla/train/accelerate_configs/<ddp|fsdp|deepspeed_zero2>.yaml ...`.
DeepSpeed on CPU: torchrun with distributed="deepspeed-zero2" or "deepspeed-zero3" (gloo + DeepSpeed's
shared-memory all-reduce, which compiles once into $TORCH_EXTENSIONS_DIR). Under DeepSpeed the engine
steps inside backward(), so the non-finite guard reports a bad step but cannot undo it. FSDP on CPU ranks:
accelerate does not shard on MULTI_CPU (it would silently run DDP), so `CpuFSDP` applies torch FSDP2
`fully_shard` to the whole model itself (one group; `Trainer.full_params()` gathers the weights for
validation and checkpoints).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ervla.io_utils import atomic_write_text
from ervla.model.ervla.flow import sample_time
from ervla.model.vlm.processor import ErvlaProcessor
from ervla.train.build import (
    build_data,
    build_model,
    build_optim,
    freeze_untrained,
)
from ervla.train.checkpoint import (
    CHECKPOINTS_DIR,
    STATE_DIR,
    load_train_state,
    resolve_checkpoint,
    rng_state,
    save_checkpoint,
)
from ervla.train.config import TrainConfig
from ervla.train.ema import EMA, LIVE_FILE, restore_live
from ervla.train.loader import (
    GOAL_KEYS,
    MODEL_KEYS,
    MicroBatches,
    cpu_threads_beside_loader,
    make_loader,
    seed_of,
    to_device,
)
from ervla.train.metrics import RunLogs, truncate_metrics
from ervla.train.provenance import check_resume_corpora, corpus_records
from ervla.train.strategies import build_accelerator, select_strategy
from ervla.train.validate import Validator

logger = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).parent / "accelerate_configs"  # shipped accelerate / DeepSpeed configs
BatchHook = Callable[[int, int, dict[str, Any]], dict[str, Any]]  # (step, micro, batch) -> batch (tests)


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
        self.per = cfg.micro_batch(self.world)
        torch.manual_seed(cfg.seed)  # the same initial heads on every rank (DDP also broadcasts them)
        built = build_model(cfg, self.strategy, self.ckpt, self.out)
        self.init_record = built.init_record  # what cfg.init_from loaded (None: not used)
        self.processor = ErvlaProcessor.for_backbone(built.model.backbone, cfg.model.processor_config())
        data = build_data(cfg, built.stats, self.acc.is_main_process)
        self.data, self.val_data = data.train, data.val
        freeze_untrained(built.model, data)  # before the optimizer: a frozen VLM is not decayed
        model = self.strategy.shard(built.model)
        optimizer, self.scheduler = build_optim(cfg, model)
        self.model, self.optimizer = self.strategy.prepare(model, optimizer, self.per)
        self.ema = self._build_ema()
        self.start_step = 0
        if self.ckpt is not None:
            self._resume(self.ckpt)
        self.validator = Validator(cfg, self.acc, self.processor, self.val_data, self.per)
        self.logs = RunLogs(cfg, self.out)
        self.history: list[dict[str, Any]] = []
        self.skipped: list[int] = []  # steps whose update was skipped (non-finite loss / grad norm)

    def _build_ema(self) -> EMA | None:
        """A fresh run's EMA (a resume restores it in `_resume`); refused where parameters are sharded."""
        decay = self.cfg.optim.ema_decay
        if decay and not self.strategy.whole_params:
            raise ValueError(
                f"optim.ema_decay={decay} with distributed={self.cfg.distributed!r}: the EMA needs whole "
                "parameters on every rank; use DDP (or one process), or set optim.ema_decay=0"
            )
        return EMA(self.unwrapped, decay) if decay and self.ckpt is None else None

    def _resume(self, ckpt: Path) -> None:
        """Optimizer (whole, or each rank's shard through the strategy), scheduler and step from `ckpt`,
        after checking that the corpora are the ones the run started on."""
        opt = self.strategy.whole_optimizer(self.optimizer)  # None: sharded, read by load_sharded
        state = load_train_state(ckpt, opt, self.scheduler, self.rank)
        # the saved stats and the sampler's size belong to the corpora the run started on
        now = corpus_records(self.data.corpora, self.cfg.data.corpora)
        check_resume_corpora(state.get("corpora"), now, ckpt)
        self.strategy.load_sharded(self.model, self.optimizer, ckpt)
        self.start_step = int(state["step"])
        self.init_record = state.get("init_from")  # kept in every later checkpoint of the run
        decay = self.cfg.optim.ema_decay
        if decay:  # the loaded weights are the EMA; the live ones come from train_state/
            self.ema = restore_live(
                self.unwrapped, ckpt / STATE_DIR, decay, int(state.get("ema_updates") or 0)
            )
        logger.info("resumed from %s at step %d", ckpt, self.start_step)
        if self.acc.is_main_process:  # drop the lines a crashed run logged after this checkpoint
            truncate_metrics(self.out / "metrics.jsonl", self.start_step)

    @property
    def unwrapped(self) -> torch.nn.Module:
        return self.strategy.unwrap(self.model)

    def full_params(self):
        """Whole (unsharded) parameters inside the block on every rank (CPU FSDP2, ZeRO-3); a no-op
        otherwise. Collective where sharded: every rank must enter it (`Strategy.full_params`)."""
        return self.strategy.full_params(self.model)

    # ------------------------------------------------------------------------------------------------

    def _forward(self, batch: dict[str, Any], micro: int) -> dict[str, torch.Tensor]:
        """Flow noise and time are drawn per sample from its global slot, so a sample's loss does not depend
        on how the global batch is split over ranks and micro-batches (DDP == single process)."""
        inputs = {k: v for k, v in batch.items() if k not in MODEL_KEYS}
        noise, t = [], []
        mcfg = self.unwrapped.cfg
        for g in batch["slots"].tolist():
            gen = torch.Generator().manual_seed(seed_of(self.cfg.seed, int(g), 0xF1))
            noise.append(torch.randn(mcfg.horizon, mcfg.action_dim, generator=gen))
            t.append(sample_time(1, mcfg.flow, gen))
        dev = self.acc.device
        noise_t, t_t = torch.stack(noise).to(dev), torch.cat(t).to(dev)
        goal = {k: batch[k] for k in GOAL_KEYS if k in batch}  # data.sample.goal's targets
        with self.acc.autocast():
            return self.model(
                inputs, batch["state"], batch["actions"], batch["action_mask"], noise=noise_t, t=t_t, **goal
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
            self.logs.open()
        batches = MicroBatches(
            self.data, self.processor, self.rank, self.world, self.per, packing=cfg.data.packing.packing()
        )
        loader = make_loader(batches, self.start_step * A, cfg.steps * A, cfg.data.num_workers)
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
                self.logs.log(record, done)
            if cfg.val.every and done % cfg.val.every == 0:
                self.logs.log(self.validate(), done)
            if done % cfg.checkpoint.every == 0 or done == cfg.steps:
                self.save(done)
        bar.close()
        self.logs.close()
        acc.wait_for_everyone()
        return self.history

    def _train_step(self, step: int, it: Any) -> dict[str, Any]:
        """One optimizer step: grad_accum micro-batches, the agreed non-finite guard, the update."""
        sums, bad_loss, slots, sources, pack = self._micro_steps(step, it)
        acc = self.acc
        # every rank must agree to skip, or DDP ranks would diverge
        flag = acc.reduce(torch.tensor([float(bad_loss)], device=acc.device), reduction="sum")
        grad_norm = self.strategy.clip_grad_norm(self.model, self.cfg.optim.grad_clip)
        gn = float(grad_norm) if grad_norm is not None else float("nan")
        nonfinite = bool(flag.item() > 0) or (grad_norm is not None and not math.isfinite(gn))
        if nonfinite:
            self._skip_update(step, "loss" if flag.item() > 0 else "gradient norm", sums, gn, slots, sources)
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
        lr = self.scheduler.get_last_lr()[0]
        return {"step": step + 1, **means, "grad_norm": gn, "lr": lr, "skipped": nonfinite, **pack}

    def _micro_steps(self, step: int, it: Any):
        """Forward and backward of this step's grad_accum micro-batches. Returns (mean losses, any
        non-finite loss, the global slots and sources drawn, this rank's packing counts)."""
        cfg = self.cfg
        sums: dict[str, float] = {}
        bad_loss = False
        slots, sources = [], []
        pack: dict[str, float] = {}  # packing counts of this rank's micro-batches (packing on)
        for m in range(cfg.grad_accum):
            micro = step * cfg.grad_accum + m
            torch.manual_seed(seed_of(cfg.seed, micro, self.rank, 0xD0))  # dropout inside the model
            batch = next(it)
            if self.batch_hook is not None:
                batch = self.batch_hook(step, m, batch)
            batch = to_device(batch, self.acc.device)
            slots += batch["slots"].tolist()
            sources += batch["sources"]
            for k, v in (batch.get("pack_stats") or {}).items():
                pack[k] = pack.get(k, 0.0) + float(v) / (cfg.grad_accum if k == "pack/efficiency" else 1)
            with self.strategy.accumulate(self.model, m == cfg.grad_accum - 1):  # sync on the last one
                losses = self._forward(batch, micro)
                bad_loss |= not bool(torch.isfinite(losses["loss"]).item())
                self.strategy.backward(losses["loss"])
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach()) / cfg.grad_accum
        return sums, bad_loss, slots, sources, pack

    def _skip_update(
        self, step: int, what: str, sums: dict[str, float], gn: float, slots: list[int], sources: list[str]
    ) -> None:
        """Drop this step's gradients (where the strategy has not stepped already) and report the batch."""
        self.optimizer.zero_grad(set_to_none=True)
        self.skipped.append(step)
        msg = (
            f"step {step}: non-finite {what} (loss={sums['loss']}, "
            f"grad_norm={gn}) in the batch of global slots {slots} ({', '.join(sources)}); "
            + (
                "the optimizer update was skipped, weights and optimizer state are unchanged"
                if not self.strategy.steps_in_backward
                else "DeepSpeed steps inside backward(): this update was NOT prevented"
            )
        )
        if self.cfg.nonfinite == "raise":
            raise FloatingPointError(msg + "; set nonfinite='skip' to continue past such batches")
        logger.error(msg)

    # ------------------------------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Fixed held-out slots: action MAE of the sampled chunk, choice MAE, score error, CoT token acc."""
        # predict() / backbone() bypass the FSDP root forward (ZeRO-3's hooks gather by themselves)
        with self.strategy.validation_params(self.model), self._deployed_weights():
            return self.validator(self.unwrapped)

    def save(self, step: int) -> Path | None:
        from accelerate.utils import gather_object

        states = gather_object([rng_state()]) if self.world > 1 else [rng_state()]
        opt = self.strategy.whole_optimizer(self.optimizer)
        # collective: every rank writes its optimizer shard (sharded strategies)
        staged = self.strategy.save_sharded(self.model, self.optimizer, self.out / CHECKPOINTS_DIR, step)
        path = None
        with self.full_params(), self._deployed_weights() as live:
            if self.acc.is_main_process:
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

    def _save(self, step: int, states: list[Any], opt: Any, live: dict[str, Any] | None, staged: Any) -> Path:
        """Rank 0: the checkpoint folder (policy, stats, config, train_state/, the staged shards)."""
        return save_checkpoint(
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
