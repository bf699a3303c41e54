"""Position-keeping image readout for the action heads (an option; the paper's ERVLA has none).

In the paper the heads see the images only through the VLM: the DiT attends to the cached keys / values of
the semantic prefix and the choice branch reads the control-query states. Attention returns a weighted
mean of values, and a value says *what* a token holds, not *where* it lies, unless the vision tower wrote
its position into it. A pretrained Qwen3-VL does; a tiny tower trained from scratch on a CPU does not (the
learn-cpu vision probe: a linear readout of the flattened image tokens located the can to 13 / 1000 of the
image, a mean pool to 66, predicting the mean to 74), and the policy then closes its gripper near the
centre of the object region, wherever the object is.

`GridReadout` keeps position by construction. The last-layer hidden states at each view's image tokens
are layer-normed and mapped to `channels` features per token, each view's token grid is average-pooled to
`grid x grid` cells, and the cells of all views, flattened in a fixed order, go through an MLP to one
vector per sample. The DiT adds its projection to the timestep conditioning (AdaLN: every block, every
Euler step); the choice branch adds its own to the action-query and score states. Samples whose image
count is not the configured number of views (auxiliary VQA) get a zero readout and no gradient from it.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReadoutConfig:
    """Which image readout the action heads get besides the VLM (the paper: none)."""

    kind: Literal["none", "grid"] = "none"  # "grid": GridReadout into the DiT and the choice branch
    grid: int = 4  # each view's token grid is average-pooled to grid x grid cells
    channels: int = 16  # per-token features (a linear map of the hidden state) kept per cell
    hidden: int = 256  # width of the MLP from the flattened cells to the heads' conditioning

    def __post_init__(self) -> None:
        if self.kind not in ("none", "grid"):
            raise ValueError(f"readout.kind={self.kind!r}; use 'none' (the paper) or 'grid'")
        if min(self.grid, self.channels, self.hidden) < 1:
            raise ValueError(f"readout sizes must be positive, got {self}")


def config_image_token_id(config: object) -> int:
    """The image placeholder id of an HF VLM config (families name it image_token_id or image_token_index)."""
    for name in ("image_token_id", "image_token_index"):
        value = getattr(config, name, None)
        if isinstance(value, int):
            return value
    raise ValueError(f"{type(config).__name__} names no image_token_id / image_token_index")


def image_grids(batch: Mapping[str, Tensor], counts: Tensor, merge: int) -> list[tuple[int, int]]:
    """(rows, cols) of every image's token grid, in token order.

    counts (n_images,) image tokens per image. Qwen-VL batches carry `image_grid_thw` (n_images, 3) in
    patches, `merge` x `merge` patches per token; the fixed-size families have square grids."""
    thw = batch.get("image_grid_thw")
    if thw is not None:
        rows = (thw[:, 0] * thw[:, 1] // merge).tolist()
        cols = (thw[:, 2] // merge).tolist()
        return list(zip(rows, cols, strict=True))
    sides = counts.double().sqrt().round().long()
    if bool((sides * sides != counts).any()):
        raise ValueError(
            f"image token counts {counts.tolist()} are not square grids and the batch has no image_grid_thw; "
            "readout.kind='grid' supports Qwen-VL and square-image families"
        )
    return [(int(s), int(s)) for s in sides]


class GridReadout(nn.Module):
    """hidden (B, S, H) at the image tokens -> (B, hidden) position-keeping features (+ which are valid)."""

    def __init__(self, cfg: ReadoutConfig, hidden_size: int, num_views: int):
        super().__init__()
        self.cfg, self.num_views = cfg, num_views
        self.norm = nn.LayerNorm(hidden_size)
        self.cell = nn.Linear(hidden_size, cfg.channels)
        self.mlp = nn.Sequential(nn.Linear(num_views * cfg.grid**2 * cfg.channels, cfg.hidden), nn.GELU())
        self._warned_coarse = False

    def forward(
        self, hidden: Tensor, image_mask: Tensor, owner: Tensor, grids: list[tuple[int, int]], n: int
    ) -> Tensor:
        """hidden (R, S, H), image_mask (R, S) bool, owner (R, S) long sample of each position (-1 none),
        grids (rows, cols) per image in token order, n samples -> (n, cfg.hidden); zero where a sample
        does not hold exactly `num_views` images."""
        tokens = hidden[image_mask]  # (M, H), row-major: each image's tokens are consecutive
        who = owner[image_mask]
        feats = self.cell(self.norm(tokens.to(self.cell.weight.dtype)))  # (M, C)
        sizes = [r * c for r, c in grids]
        if sum(sizes) != feats.shape[0]:
            raise ValueError(
                f"the batch has {feats.shape[0]} image tokens but its image grids {grids} hold {sum(sizes)}"
            )
        g = self.cfg.grid
        coarse = [] if self._warned_coarse else [rc for rc in grids if min(rc) < g]
        if coarse:
            # adaptive pooling to more cells than tokens repeats tokens: the finer grid adds parameters and
            # no detail (the learn-cpu tiny VLM has 4 x 4 tokens per 128-pixel view, so readout.grid=8 there
            # reads what grid=4 reads)
            logger.warning(
                "readout.grid=%d is finer than the image token grid %s: cells repeat tokens, add no detail; "
                "use readout.grid <= %d, or more tokens per view (larger images, a smaller patch size)",
                g, coarse[0], min(coarse[0]),
            )  # fmt: skip
            self._warned_coarse = True
        per_sample: list[list[Tensor]] = [[] for _ in range(n)]
        starts = [0, *itertools.accumulate(sizes)][:-1]
        owners = who[torch.tensor(starts, dtype=torch.long, device=who.device)].tolist()  # one host sync
        for (r, c), start, size, b in zip(grids, starts, sizes, owners, strict=True):
            cells = feats[start : start + size].T.reshape(1, -1, r, c)  # (1, C, r, c) row-major tokens
            per_sample[b].append(F.adaptive_avg_pool2d(cells, (g, g)).flatten())  # (C * g * g,)
        width = self.num_views * g * g * self.cfg.channels
        rows = [torch.cat(v) if len(v) == self.num_views else feats.new_zeros(width) for v in per_sample]
        valid = torch.tensor([len(v) == self.num_views for v in per_sample], device=feats.device)
        return self.mlp(torch.stack(rows)) * valid.view(-1, 1).to(feats.dtype)
