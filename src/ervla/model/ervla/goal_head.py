"""The grasp-goal head: an auxiliary regression of where the gripper will be when it next closes (an option;
not in the paper). Its target is `ervla.data.goal`'s (the normalized state change to the episode's next
close onset); its loss is `model.loss_weights.goal` x the masked MSE.

It reads what the action heads read about the scene: the image readout's features when there is one (so
the loss shapes the position-keeping readout that conditions the DiT and the choice branch), otherwise the
choice branch's score state, one vector per sample from the VLM. Its prediction is never used to act: the
head exists so that the representation the actions are read from must hold the grasp pose (the object's
place and heading) from every frame before the grasp, not only from the few steps that turn the jaws.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn


@dataclass(frozen=True)
class GoalHeadConfig:
    """The goal head's size (built only when model.loss_weights.goal > 0)."""

    hidden: int = 256  # width of its two-layer MLP

    def __post_init__(self) -> None:
        if self.hidden < 1:
            raise ValueError(f"goal_head.hidden={self.hidden}; it must be >= 1")


class GoalHead(nn.Module):
    """features (B, F) -> predicted goal (B, D): the padded, normalized state change to the next grasp."""

    def __init__(self, cfg: GoalHeadConfig, in_features: int, width: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(in_features),
            nn.Linear(in_features, cfg.hidden),
            nn.GELU(),
            nn.Linear(cfg.hidden, width),
        )

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features.float())


def goal_loss(pred: Tensor, goal: Tensor, mask: Tensor) -> Tensor:
    """Masked MSE: pred, goal (B, D), mask (B, D) bool -> scalar over the real (sample, dim) entries; zero
    (with a gradient path) where a batch has none (every sample past its last grasp, or action-free)."""
    m = mask.to(pred.dtype)
    return ((pred - goal.to(pred.dtype)).pow(2) * m).sum() / m.sum().clamp_min(1.0)
