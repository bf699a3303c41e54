"""Sharded training state: the optimizer (under ZeRO with the fp32 master weights) of DeepSpeed / FSDP runs.

DDP keeps one whole optimizer on every rank and `checkpoint.py` writes it to `optimizer.safetensors`. Under
ZeRO-2/3 and FSDP every rank owns a shard, so each rank writes its own part with the backend's own checkpoint
code, into a staging folder next to the checkpoints; rank 0 then moves that folder into the atomic
checkpoint folder as `train_state/<format>/` (`save_checkpoint(sharded_state=...)`), so the checkpoint stays
one complete folder or nothing, and the deployable part (the policy's safetensors) is unchanged. The run
folder must be one file system seen by every rank (as DeepSpeed's own checkpoints assume).

    train_state/deepspeed/  `DeepSpeedEngine.save_checkpoint(tag="engine")`: engine/mp_rank_00_model_states.pt
                            (module weights, engine step counters) and one
                            engine/zero_pp_rank_<r>_mp_rank_00_optim_states.pt per rank (that rank's fp32
                            master partition and its Adam moments); `load_checkpoint` restores all of it.
                            ZeRO-3 partitions the weights too: no whole-module file, one
                            engine/zero_pp_rank_<r>_mp_rank_00_model_states.pt per rank (its module state:
                            counters, buffers; the weights come back from the fp32 master partitions). The
                            deployable safetensors beside train_state/ are written from the gathered
                            weights (`Trainer.full_params()`), so `ErvlaPolicy.load` never reads these.
    train_state/dcp/        torch.distributed.checkpoint of the FSDP2 optimizer (`get_optimizer_state_dict`,
                            flattened by parameter name, so it reshards to another world size): the tensors
                            through DCP's safetensors storage (one shard file per rank, DCP's sharding
                            metadata inside), the param-group hyper-parameters (lr, betas, ...) in
                            param_groups.json. FSDP2 keeps fp32 parameters, so the deployable safetensors
                            already hold the fp32 master weights.

Trust: DeepSpeed writes its files with torch.save and reads them with `torch.load(weights_only=False)`, i.e.
they are pickles. They are read only by `--resume` of a DeepSpeed run, never by `ErvlaPolicy.load`: resume
only from checkpoints your own runs wrote. The DCP folder holds safetensors and JSON only.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import torch

from ervla.io_utils import hold_directory_lock, remove_stale_directories

logger = logging.getLogger(__name__)

DEEPSPEED_DIR, DCP_DIR = "deepspeed", "dcp"  # under train_state/
DEEPSPEED_TAG = "engine"  # DeepSpeed's checkpoint tag (its sub-folder)
PARAM_GROUPS_FILE = "param_groups.json"
STAGING_PREFIX = ".shards-"  # <run>/checkpoints/.shards-step-XXXXXXXX.tmp while the ranks write


def staging_dir(checkpoints_root: Path, step: int) -> Path:
    return Path(checkpoints_root) / f"{STAGING_PREFIX}step-{step:08d}.tmp"


def begin_staging(checkpoints_root: Path, step: int, is_main: bool) -> tuple[Path, int | None]:
    """Rank 0: remove the staging folders a killed run left (unlocked), create this step's empty one and
    flock it (so a concurrent cleanup leaves it alone). Returns (folder, lock fd or None). Every rank then
    waits at a barrier before writing into it (the caller's)."""
    path = staging_dir(checkpoints_root, step)
    lock = None
    if is_main:
        root = Path(checkpoints_root)
        root.mkdir(parents=True, exist_ok=True)
        remove_stale_directories(root, STAGING_PREFIX)
        if path.exists():
            shutil.rmtree(path)
        path.mkdir()
        lock = hold_directory_lock(path)
    return path, lock


# ---------------------------------------------------------------------------------------------------------
# DeepSpeed (ZeRO-2 / ZeRO-3): the engine's own checkpoint


def save_deepspeed_state(engine: Any, folder: Path) -> None:
    """Collective: every rank writes its ZeRO partition (fp32 master + Adam moments) under folder/engine/."""
    engine.save_checkpoint(str(folder), tag=DEEPSPEED_TAG, save_latest=False)


def load_deepspeed_state(engine: Any, folder: Path) -> None:
    """Collective: restore module weights, fp32 master partitions, Adam moments and the engine's counters.
    Our LR scheduler is not the engine's (it lives in scheduler.json)."""
    if not (folder / DEEPSPEED_TAG).is_dir():
        raise FileNotFoundError(
            f"{folder / DEEPSPEED_TAG} is missing: the DeepSpeed checkpoint is incomplete"
        )
    path, _ = engine.load_checkpoint(
        str(folder),
        tag=DEEPSPEED_TAG,
        load_module_strict=True,
        load_optimizer_states=True,
        load_lr_scheduler_states=False,
    )
    if path is None:
        raise RuntimeError(f"DeepSpeed could not load its checkpoint from {folder} (tag {DEEPSPEED_TAG!r})")


# ---------------------------------------------------------------------------------------------------------
# FSDP2: torch.distributed.checkpoint of the sharded optimizer


def _options():
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    # keys "state.<param fqn>.<name>" / "param_groups.<param fqn>.<name>": independent of parameter order
    return StateDictOptions(flatten_optimizer_state_dict=True)


def _json_value(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def save_fsdp_state(
    model: torch.nn.Module, optimizer: torch.optim.Optimizer, folder: Path, rank: int
) -> None:
    """Collective: each rank writes its shard of every Adam moment (DTensors) through DCP's safetensors
    storage into folder/; rank 0 writes the param-group hyper-parameters to param_groups.json."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint import HuggingFaceStorageWriter
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    osd = get_optimizer_state_dict(model, optimizer, options=_options())
    tensors = {k: v for k, v in osd.items() if isinstance(v, torch.Tensor)}
    groups = {k: _json_value(v) for k, v in osd.items() if not isinstance(v, torch.Tensor)}
    dcp.save(tensors, storage_writer=HuggingFaceStorageWriter(str(folder), save_distributed=True))
    if rank == 0:
        (folder / PARAM_GROUPS_FILE).write_text(json.dumps(groups, indent=1))


def load_fsdp_state(model: torch.nn.Module, optimizer: torch.optim.Optimizer, folder: Path) -> None:
    """Collective: read every rank's shard of the saved optimizer state (DCP reshards when the world size
    differs) and the param-group hyper-parameters into `optimizer`."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint import HuggingFaceStorageReader
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict, set_optimizer_state_dict

    groups_file = folder / PARAM_GROUPS_FILE
    if not groups_file.is_file():
        raise FileNotFoundError(f"{groups_file} is missing: the FSDP optimizer checkpoint is incomplete")
    osd = get_optimizer_state_dict(model, optimizer, options=_options())  # fresh state, the target layout
    tensors = {k: v for k, v in osd.items() if isinstance(v, torch.Tensor)}
    dcp.load(tensors, storage_reader=HuggingFaceStorageReader(str(folder)))
    groups = json.loads(groups_file.read_text())
    unknown = sorted(set(groups) - set(osd))
    if unknown:
        raise ValueError(
            f"{groups_file} names parameters this model does not have ({unknown[:3]} ...): the checkpoint "
            "belongs to another model; resume with the model config it was trained with"
        )
    for k, v in groups.items():
        osd[k] = tuple(v) if k.endswith(".betas") else v
    osd.update(tensors)
    set_optimizer_state_dict(model, optimizer, osd, options=_options())
