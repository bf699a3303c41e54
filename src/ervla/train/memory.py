"""Per-GPU bytes of a strategy's model state (weights, gradients, AdamW state; no activations) and the
refusal of a strategy that cannot fit the card before the first step (`Strategy.check_fits` asks it)."""

from __future__ import annotations

import math

from ervla.train.config import TrainConfig
from ervla.train.plan import FIT_MARGIN, GIB

# Bytes per parameter of weights and of gradients + AdamW state (m, v, and the fp32 master where the
# strategy keeps one), as (replicated on every rank, sharded over the ranks); key (strategy, bf16 autocast).
# Under bf16 the trainer keeps fp32 weights (DDP / FSDP) and DeepSpeed bf16 weights + an fp32 master copy;
# the bf16 rows are ervla.train.plan's table.
_STATE_BYTES: dict[tuple[str, bool], tuple[tuple[int, int], tuple[int, int]]] = {
    ("ddp", True): ((4, 0), (12, 0)),
    ("ddp", False): ((4, 0), (12, 0)),
    ("fsdp", True): ((0, 4), (0, 12)),
    ("fsdp", False): ((0, 4), (0, 12)),
    ("deepspeed-zero0", True): ((2, 0), (14, 0)),
    ("deepspeed-zero0", False): ((4, 0), (12, 0)),
    ("deepspeed-zero1", True): ((2, 0), (2, 12)),
    ("deepspeed-zero1", False): ((4, 0), (4, 8)),
    ("deepspeed-zero2", True): ((2, 0), (0, 14)),
    ("deepspeed-zero2", False): ((4, 0), (0, 12)),
    ("deepspeed-zero3", True): ((0, 2), (0, 14)),
    ("deepspeed-zero3", False): ((0, 4), (0, 12)),
}


def model_state_bytes(
    n_params: int, n_trainable: int, strategy: str, world: int, bf16: bool, weight_bytes: float | None = None
) -> float:
    """Per-GPU bytes of weights + gradients + AdamW state (no activations) of `strategy` on `world` ranks.
    weight_bytes: the weights' real bytes instead of the table's (a LoRA run keeps its frozen base in bf16
    beside fp32 trainable weights; unsharded strategies only)."""
    (w_rep, w_sh), (t_rep, t_sh) = _STATE_BYTES[(strategy, bf16)]
    weights = n_params * (w_rep + w_sh / world) if weight_bytes is None else weight_bytes
    return weights + n_trainable * (t_rep + t_sh / world)


def check_strategy_fits(
    n_params: int,
    n_trainable: int,
    strategy: str,
    world: int,
    bf16: bool,
    card_bytes: float,
    card: str,
    weight_bytes: float | None = None,
) -> None:
    """Refuse a strategy whose weights + gradients + AdamW state alone exceed FIT_MARGIN of the card (it
    would run out of memory at the first step, before activations), naming the bytes, the card and which
    strategies fit instead."""
    need = model_state_bytes(n_params, n_trainable, strategy, world, bf16, weight_bytes)
    usable = FIT_MARGIN * card_bytes
    if need <= usable:
        return
    if weight_bytes is not None:  # LoRA: unsharded by design, so a strategy is no way out
        raise ValueError(
            f"model.backbone.lora on {card}: the frozen base ({weight_bytes / GIB:.1f} GiB with the fp32 "
            f"trained weights) + gradients + AdamW state of {n_trainable / 1e9:.2f} B trained need "
            f"{need / GIB:.1f} GiB before activations, more than {FIT_MARGIN:.0%} of its "
            f"{card_bytes / GIB:.1f} GiB; `ervla plan --gpus 1 --gpu-mem {card_bytes / 1e9:.0f} --set "
            "model.backbone.lora.enabled=true` names what fits (a smaller DiT: model.dit.num_layers)"
        )
    fixes = []
    for alt in ("fsdp", "deepspeed-zero2", "deepspeed-zero3"):
        b = model_state_bytes(n_params, n_trainable, alt, world, bf16)
        if b <= usable:
            fixes.append(f"distributed={alt!r} ({b / GIB:.1f} GiB per GPU)")
            continue
        rep = model_state_bytes(n_params, n_trainable, alt, 10**15, bf16)  # its replicated part
        if usable > rep:  # the number of ranks from which its sharded part fits beside it
            fixes.append(f"distributed={alt!r} on >= {math.ceil((b - rep) * world / (usable - rep))} GPUs")
    raise ValueError(
        f"distributed={strategy!r} on {world} GPU(s): weights + gradients + AdamW state of "
        f"{n_params / 1e9:.2f} B parameters ({n_trainable / 1e9:.2f} B trainable, "
        f"{'bf16 autocast, fp32 master' if bf16 else 'fp32'}) need {need / GIB:.1f} GiB per GPU before "
        f"activations, more than {FIT_MARGIN:.0%} of the {card_bytes / GIB:.1f} GiB of {card}; use "
        + " or ".join(fixes)  # FSDP shards everything: some GPU count always fits
    )


def check_lora_strategy(cfg: TrainConfig, strategy: str) -> None:
    """LoRA runs in one process or under DDP: the frozen base is replicated in its own dtype beside fp32
    trained weights, a mix the sharded strategies' flat parameter groups do not take (and no test covers)."""
    if strategy != "ddp":
        raise ValueError(
            f"model.backbone.lora.enabled with distributed={cfg.distributed!r} ({strategy}): LoRA trains in "
            "one process or under DDP; set distributed='ddp' (or 'auto' in one process), or turn LoRA off"
        )
