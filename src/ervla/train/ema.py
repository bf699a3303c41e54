"""Exponential moving average of the trainable weights: what evaluation and deployment load.

A behaviour-cloned policy is judged closed loop, where a checkpoint one noisy update away from a good one can
drift off the demonstrations; averaging the last ~1/(1-decay) updates removes most of that checkpoint-to-
checkpoint variance (diffusion policy, openpi and GR00T all deploy EMA weights). The shadow is fp32 and
lives beside the live weights; the decay warms up as min(decay, (1 + n) / (10 + n)) after n updates so the
first steps are not dominated by the random initialization.

Checkpoints: the policy folder (model + heads) holds the *EMA* weights, so `ErvlaPolicy.load`, `ervla eval`
and `ervla serve` use them unchanged; the live weights go to `state/live_weights.safetensors` for an exact
resume. Sharded runs (FSDP / DeepSpeed) are refused: each rank only holds a shard of every parameter.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch
from safetensors.torch import load_file

from ervla.integrity import check_safetensors, check_state_dict

LIVE_FILE = "live_weights.safetensors"  # under the checkpoint's state/ folder


class EMA:
    """fp32 shadow of `model`'s trainable parameters (names as in `model.named_parameters()`)."""

    def __init__(self, model: torch.nn.Module, decay: float, updates: int = 0):
        if not 0.0 < decay < 1.0:
            raise ValueError(
                f"optim.ema_decay is {decay!r}; give a decay in (0, 1), e.g. 0.995, or 0 for off"
            )
        self.decay = decay  # target decay per update
        self.updates = updates  # updates applied so far (the warmup position)
        self.shadow = {
            n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad
        }  # name -> fp32 tensor on the parameter's device

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """shadow <- d * shadow + (1 - d) * live, after an optimizer step."""
        w = 1.0 - self.current_decay()
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].lerp_(p.detach().float(), w)
        self.updates += 1

    @contextlib.contextmanager
    def swapped(self, model: torch.nn.Module) -> Iterator[dict[str, torch.Tensor]]:
        """Inside the block the model carries the EMA weights; yields the live weights (detached copies),
        which are put back on exit."""
        live: dict[str, torch.Tensor] = {}
        params = dict(model.named_parameters())
        with torch.no_grad():
            for n, s in self.shadow.items():
                live[n] = params[n].detach().clone()
                params[n].copy_(s.to(params[n].dtype))
        try:
            yield live
        finally:
            with torch.no_grad():
                for n, v in live.items():
                    params[n].copy_(v)


@torch.no_grad()
def restore_live(model: torch.nn.Module, state_dir: Path, decay: float, updates: int) -> EMA:
    """On resume: the loaded model holds the EMA weights; they become the shadow, and the live weights of
    `state/live_weights.safetensors` go back into the model."""
    path = Path(state_dir) / LIVE_FILE
    ema = EMA(model, decay, updates)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} is missing: this checkpoint was written without optim.ema_decay (or by an older "
            "version); resume it with optim.ema_decay=0, or start the EMA run from scratch"
        )
    check_safetensors(path)  # a truncated file is one line naming it
    live = load_file(path)
    params = dict(model.named_parameters())
    check_state_dict(  # every trained parameter, of its shape (copy_ would raise through torch otherwise)
        path,
        {k: tuple(v.shape) for k, v in live.items() if k in ema.shadow},
        {n: tuple(params[n].shape) for n in ema.shadow},
        "the run's trainable parameters",
    )
    for n in ema.shadow:
        params[n].copy_(live[n].to(params[n].device, params[n].dtype))
    return ema
