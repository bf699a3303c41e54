"""How the model and its optimizer are placed over the ranks: one `Strategy` object per placement, with one
interface, so that the trainer's loop never asks which one it runs under (torchtitan's `parallelize_fn`).

    DDP         one process, or DDP over the ranks (accelerate): whole weights and optimizer on every rank;
                the optimizer goes to train_state/optimizer.safetensors
    FSDP        accelerate's FSDP on accelerator devices: each rank's optimizer shard through torch DCP
                (train_state/dcp/)
    CpuFSDP     FSDP over CPU ranks (gloo): accelerate would silently run DDP there, so torch FSDP2
                `fully_shard` is applied to the whole model (one group); `full_params()` gathers it
    DeepSpeed   ZeRO-0..3 (accelerate's DeepSpeed plugin): the engine steps inside backward(), checkpoints
                through its own engine checkpoint (train_state/deepspeed/); ZeRO-3 also partitions the
                weights, so the model is built whole (`building()`) and gathered by `full_params()`

`select_strategy(cfg, acc)` picks the one accelerate actually set up, and fails instead of silently
training with another than cfg.distributed asks for. The hooks run in this order: `building()` around the
model's construction, `check_fits` before it is moved, `shard` before the optimizer is built, `prepare`;
each micro-step `accumulate` (gradient sync on its last micro-batch only) and `backward`, then
`clip_grad_norm`; `full_params()` around whatever needs the whole weights; `whole_optimizer` /
`save_sharded` / `load_sharded` for the checkpoint (checkpoint.py and checkpoint_sharded.py write them).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import torch

from ervla.train.checkpoint import STATE_DIR
from ervla.train.checkpoint_sharded import (
    DCP_DIR,
    DEEPSPEED_DIR,
    begin_staging,
    load_deepspeed_state,
    load_fsdp_state,
    save_deepspeed_state,
    save_fsdp_state,
)
from ervla.train.config import TrainConfig
from ervla.train.memory import check_strategy_fits

logger = logging.getLogger(__name__)


def build_accelerator(cfg: TrainConfig):
    """An Accelerator for cfg.distributed ("auto" = whatever the launcher configured)."""
    from accelerate import Accelerator
    from accelerate.utils import DeepSpeedPlugin, FullyShardedDataParallelPlugin, InitProcessGroupKwargs

    kwargs: dict[str, Any] = {
        "mixed_precision": cfg.mixed_precision,
        "gradient_accumulation_steps": cfg.grad_accum,
    }
    if cfg.distributed.startswith("deepspeed"):
        stage = 3 if cfg.distributed.endswith("3") else 2
        kwargs["deepspeed_plugin"] = DeepSpeedPlugin(
            zero_stage=stage,
            gradient_accumulation_steps=cfg.grad_accum,
            gradient_clipping=cfg.optim.grad_clip,
            zero3_init_flag=False,
        )
        if not torch.cuda.is_available():
            # accelerate finds no accelerator backend on CPU, lets deepspeed.init_distributed create the
            # gloo group and then still reports world_size 1 (backend None). Naming gloo keeps the 2 ranks.
            kwargs["kwargs_handlers"] = [InitProcessGroupKwargs(backend="gloo")]
    else:
        kwargs["cpu"] = cfg.cpu
        if cfg.distributed == "fsdp":
            kwargs["fsdp_plugin"] = FullyShardedDataParallelPlugin()
    return Accelerator(**kwargs)


def strategy_of(acc: Any, cpu_fsdp: bool) -> str:
    """The placement accelerate actually set up: "ddp" (also one process), "fsdp", "deepspeed-zero<k>"."""
    from accelerate.utils import DistributedType

    plugin = acc.state.deepspeed_plugin
    if plugin is not None:
        return f"deepspeed-zero{int(plugin.zero_stage)}"
    if cpu_fsdp or acc.distributed_type == DistributedType.FSDP:
        return "fsdp"
    return "ddp"


def check_distributed(cfg: TrainConfig, acc: Any) -> bool:
    """Fail instead of silently training with another strategy than cfg.distributed asks for. Returns True
    for FSDP over CPU ranks: accelerate 1.16 enables FSDP only on accelerator devices (MULTI_GPU/XPU/...)
    and would silently run DDP on MULTI_CPU (gloo), so the trainer applies torch FSDP2 `fully_shard`."""
    from accelerate.utils import DistributedType

    want = {"fsdp": DistributedType.FSDP, "deepspeed-zero2": DistributedType.DEEPSPEED}
    want["deepspeed-zero3"] = DistributedType.DEEPSPEED
    if cfg.distributed not in want or acc.distributed_type == want[cfg.distributed]:
        return False
    if cfg.distributed == "fsdp" and acc.num_processes == 1:
        logger.warning("distributed='fsdp' in a single process: nothing to shard, training unsharded")
        return False
    if cfg.distributed == "fsdp" and acc.distributed_type == DistributedType.MULTI_CPU:
        return True
    raise RuntimeError(
        f"distributed={cfg.distributed!r} but accelerate set up {acc.distributed_type} with "
        f"{acc.num_processes} process(es)"
    )


def inner_optimizer(optimizer: Any) -> torch.optim.Optimizer:
    """The AdamW under accelerate's wrapper (what torch.distributed.checkpoint reads and writes)."""
    return getattr(optimizer, "optimizer", optimizer)


class Strategy:
    """The interface, with DDP's behaviour (whole weights and optimizer on every rank) as its default; each
    placement refines it. `acc` is the run's Accelerator, `distributed` cfg.distributed (named in errors)."""

    name: str = "ddp"  # the placement, as strategy_of() names it (the memory table's key)
    # train_state/<state_dir>/ holds each rank's optimizer shard; None: one whole optimizer on every rank,
    # written to train_state/optimizer.safetensors
    state_dir: ClassVar[str | None] = None
    whole_params: ClassVar[bool] = True  # every rank holds every parameter whole (what an EMA needs)
    steps_in_backward: ClassVar[bool] = False  # the update happens inside backward(): a guard cannot undo it

    def __init__(self, acc: Any, distributed: str):
        self.acc = acc
        self.distributed = distributed

    # --- building -------------------------------------------------------------------------------------

    @contextlib.contextmanager
    def building(self) -> Iterator[None]:
        """Around the model's construction (and its weights' loading)."""
        yield

    def check_fits(self, model: torch.nn.Module, bf16: bool, lora: bool) -> None:
        """On a GPU, before prepare() moves (and replicates) the model: refuse a placement whose model state
        alone cannot fit the card (`check_strategy_fits`). LoRA counts the weights' real bytes."""
        if self.acc.device.type != "cuda":
            return
        dev = self.acc.device
        params = list(model.parameters())
        check_strategy_fits(
            sum(p.numel() for p in params),
            sum(p.numel() for p in params if p.requires_grad),
            self.name,
            self.acc.num_processes,
            bf16,
            torch.cuda.get_device_properties(dev).total_memory,
            torch.cuda.get_device_name(dev),
            sum(p.numel() * p.element_size() for p in params) if lora else None,
        )

    def shard(self, model: torch.nn.Module) -> torch.nn.Module:
        """Before the optimizer is built (it must see the parameters it will step)."""
        return model

    def prepare(self, model: torch.nn.Module, optimizer: Any, micro_batch: int) -> tuple[Any, Any]:
        """Hand model and optimizer to accelerate (DDP wraps the model). micro_batch: samples per rank."""
        return self.acc.prepare(model, optimizer)

    def unwrap(self, model: Any) -> torch.nn.Module:
        return self.acc.unwrap_model(model)

    # --- one step -------------------------------------------------------------------------------------

    def accumulate(self, model: Any, last: bool) -> contextlib.AbstractContextManager:
        """Around one micro-batch's forward and backward: gradients sync on the last one only."""
        return contextlib.nullcontext() if last else self.acc.no_sync(model)

    def backward(self, loss: torch.Tensor) -> None:
        self.acc.backward(loss)

    def clip_grad_norm(self, model: Any, max_norm: float) -> torch.Tensor | None:
        """Clip the gradients to max_norm; the norm before clipping, whole (None where none is known)."""
        grad_norm = self.acc.clip_grad_norm_(model.parameters(), max_norm)
        if hasattr(grad_norm, "full_tensor"):  # FSDP2: a DTensor norm
            grad_norm = grad_norm.full_tensor()
        return grad_norm

    # --- whole weights --------------------------------------------------------------------------------

    @contextlib.contextmanager
    def full_params(self, model: Any) -> Iterator[None]:
        """Whole (unsharded) parameters inside the block on every rank; collective where they are sharded
        (every rank must enter it). A no-op here."""
        yield

    def validation_params(self, model: Any) -> contextlib.AbstractContextManager:
        """Around validation, which calls predict() and submodules directly (bypassing a sharded root)."""
        return self.full_params(model)

    # --- checkpoint -----------------------------------------------------------------------------------

    def whole_optimizer(self, optimizer: Any) -> Any:
        """The optimizer train_state/optimizer.safetensors holds: this one, or None when it is sharded."""
        return optimizer if self.state_dir is None else None

    def save_sharded(self, model: Any, optimizer: Any, checkpoints_root: Path, step: int):
        """Collective: every rank writes its part of the optimizer state into a staging folder that rank 0
        then moves into the atomic checkpoint folder. Returns (train_state/ name, staging folder) or None
        (a whole optimizer: nothing to stage)."""
        if self.state_dir is None:
            return None
        folder, lock = begin_staging(checkpoints_root, step, self.acc.is_main_process)
        try:
            self.acc.wait_for_everyone()  # the empty folder exists before any rank writes
            self._write_shards(model, optimizer, folder)
            self.acc.wait_for_everyone()  # every shard is on disk before rank 0 moves the folder
        finally:
            if lock is not None:
                os.close(lock)
        return self.state_dir, folder

    def load_sharded(self, model: Any, optimizer: Any, ckpt: Path) -> None:
        """Collective: restore the sharded optimizer state (and ZeRO's fp32 master weights) from
        train_state/<state_dir>/; a checkpoint without one (written before sharded states existed) warns and
        starts the optimizer fresh, one of another strategy is refused. A no-op for a whole optimizer
        (`load_train_state` reads optimizer.safetensors)."""
        if self.state_dir is None:
            return
        sd = ckpt / STATE_DIR
        folder = sd / self.state_dir
        if not folder.is_dir():
            other = [n for n in (DEEPSPEED_DIR, DCP_DIR, "optimizer.safetensors") if (sd / n).exists()]
            if other:
                raise ValueError(
                    f"checkpoint {ckpt} holds its optimizer state as {STATE_DIR}/{other[0]}, not the "
                    f"{STATE_DIR}/{self.state_dir}/ that distributed={self.distributed!r} reads; resume "
                    "with the strategy that wrote it"
                )
            logger.warning("checkpoint %s has no optimizer state; the optimizer starts fresh", ckpt)
            return
        self._read_shards(model, optimizer, folder)

    def _write_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        raise NotImplementedError(f"{type(self).__name__} keeps no sharded optimizer state")

    def _read_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        raise NotImplementedError(f"{type(self).__name__} keeps no sharded optimizer state")


class DDP(Strategy):
    """One process, or DDP over the ranks: the interface's defaults."""


class FSDP(Strategy):
    """accelerate's FSDP on accelerator devices: each rank's optimizer shard through torch DCP."""

    name = "fsdp"
    state_dir = DCP_DIR
    whole_params = False

    def _write_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        save_fsdp_state(model, inner_optimizer(optimizer), folder, self.acc.process_index)

    def _read_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        load_fsdp_state(model, inner_optimizer(optimizer), folder)


class CpuFSDP(FSDP):
    """FSDP over CPU ranks: torch FSDP2 `fully_shard` on the whole model (one group: parameters, gradients
    and Adam moments sharded), outside accelerate (whose prepare() would wrap it in DDP on MULTI_CPU)."""

    def shard(self, model: torch.nn.Module) -> torch.nn.Module:
        from torch.distributed.fsdp import fully_shard

        fully_shard(model)
        return model

    def prepare(self, model: torch.nn.Module, optimizer: Any, micro_batch: int) -> tuple[Any, Any]:
        return model, self.acc.prepare(optimizer)

    @contextlib.contextmanager
    def full_params(self, model: Any) -> Iterator[None]:
        """The module attributes are swapped for gathered plain tensors (tied weights stay tied), so
        `state_dict()`, `save_pretrained`, `predict()` and direct submodule calls see the whole model; root
        forwards inside do not reshard. Collective."""
        model.set_reshard_after_forward(False)
        saved, full = [], {}
        with torch.no_grad():
            for mod in model.modules():
                for name, p in list(mod._parameters.items()):
                    if p is None or not hasattr(p, "full_tensor"):
                        continue
                    if id(p) not in full:
                        full[id(p)] = torch.nn.Parameter(p.full_tensor(), requires_grad=p.requires_grad)
                    saved.append((mod, name, p))
                    mod._parameters[name] = full[id(p)]
        try:
            yield
        finally:
            model.reshard()
            for mod, name, p in saved:
                mod._parameters[name] = p
            model.set_reshard_after_forward(True)


class DeepSpeed(Strategy):
    """DeepSpeed ZeRO (accelerate's plugin): the engine steps inside backward() on the last micro-batch and
    checkpoints through its own engine checkpoint, with the fp32 master partitions."""

    state_dir = DEEPSPEED_DIR
    whole_params = False
    steps_in_backward = True

    def __init__(self, acc: Any, distributed: str):
        super().__init__(acc, distributed)
        self.plugin = acc.state.deepspeed_plugin
        self.zero_stage = int(self.plugin.zero_stage)
        self.name = f"deepspeed-zero{self.zero_stage}"

    @property
    def partitions_weights(self) -> bool:
        """ZeRO-3: the weights are partitioned too (a parameter outside a gather is empty)."""
        return self.zero_stage == 3

    @contextlib.contextmanager
    def building(self) -> Iterator[None]:
        """Build the model whole on every rank under ZeRO-3, as under ZeRO-2 (prepare() then partitions it).
        accelerate registers its DeepSpeed config with transformers whatever zero3_init_flag says, so
        `from_pretrained` would build the VLM already partitioned under deepspeed.zero.Init, in the DeepSpeed
        config's dtype, beside heads built whole in fp32: DeepSpeed's ZeRO-3 optimizer then refuses the
        mixed dtypes under bf16, the backbone's init statistics read empty partitions, and a resume
        checkpoint would be loaded into them. The registration is restored afterwards."""
        if not self.partitions_weights:
            yield
            return
        from transformers.integrations.deepspeed import unset_hf_deepspeed_config

        unset_hf_deepspeed_config()
        try:
            yield
        finally:
            self.plugin.set_deepspeed_weakref()

    def prepare(self, model: torch.nn.Module, optimizer: Any, micro_batch: int) -> tuple[Any, Any]:
        # no DataLoader goes through prepare(): DeepSpeed needs the batch sizes here
        self.plugin.deepspeed_config["train_micro_batch_size_per_gpu"] = micro_batch
        self.plugin.deepspeed_config.pop("train_batch_size", None)  # derived: micro x accum x world
        return self.acc.prepare(model, optimizer)

    def accumulate(self, model: Any, last: bool) -> contextlib.AbstractContextManager:
        self.acc.gradient_state._set_sync_gradients(last)  # acc.backward runs engine.step(): on the last only
        return super().accumulate(model, last)

    @contextlib.contextmanager
    def full_params(self, model: Any) -> Iterator[None]:
        """ZeRO-3 (collective): every parameter is gathered whole on every rank for the block
        (`deepspeed.zero.GatheredParameters`, read-only: changes made inside are dropped) and partitioned
        again after it; `state_dict()` / `save_pretrained` then see the whole model. ZeRO-0..2: a no-op."""
        if not self.partitions_weights:
            yield
            return
        from deepspeed.runtime.zero import GatheredParameters

        with GatheredParameters(list(self.unwrap(model).parameters()), modifier_rank=None):
            yield

    def validation_params(self, model: Any) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()  # forwards need no gather: ZeRO-3's hooks gather each module's

    def _write_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        save_deepspeed_state(model, folder)  # the engine: its ZeRO partition, fp32 master + Adam moments

    def _read_shards(self, model: Any, optimizer: Any, folder: Path) -> None:
        load_deepspeed_state(model, folder)


def select_strategy(cfg: TrainConfig, acc: Any) -> Strategy:
    """The strategy object for what accelerate set up (refusing a mismatch with cfg.distributed). A new
    placement is a Strategy subclass and one line here."""
    cpu_fsdp = check_distributed(cfg, acc)
    name = strategy_of(acc, cpu_fsdp)
    if name.startswith("deepspeed"):
        return DeepSpeed(acc, cfg.distributed)
    if cpu_fsdp:
        return CpuFSDP(acc, cfg.distributed)
    if name == "fsdp":
        return FSDP(acc, cfg.distributed)
    return DDP(acc, cfg.distributed)
