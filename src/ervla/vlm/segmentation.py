"""Which scene object owns each pixel and each image token: the simulator's segmentation as labels.

Shared by the vision probe (`ervla.vlm.probe`, which reads features at these labels) and the dense
auxiliary token loss of `vlm pretrain` (`ervla.vlm.token_labels`, which trains on them).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class LabelledScene:
    """A knowledge scene with a per-pixel owner map per view (which scene object each pixel shows)."""

    scene: Any  # ervla.vlm.scenes.Scene
    owners: dict[str, np.ndarray] = field(default_factory=dict)  # view -> (H, W) int16, -1 = no object


def render_labelled(split: str, index: int, seed: int, cfg: Any) -> LabelledScene:
    """Scene `index` of `split` as `ervla vlm pretrain` renders it, plus its segmentation per view mapped to
    the scene's objects (the labels the probe targets are read from)."""
    from ervla.envs.tabletop.render import CameraRig
    from ervla.vlm.scenes import build_world, observe

    world = build_world(split, index, seed, cfg)
    scene = observe(world, split, index, cfg)
    H, W = cfg.image_size
    names = list(world.entity_names)
    lut = np.full(len(names) + 1, -1, np.int16)  # entity id (0 = background) -> object index
    for i, o in enumerate(scene.objects):
        lut[names.index(o.name) + 1] = i
    rig = CameraRig(world, H, W)
    try:
        owners = {v: lut[np.clip(rig.segmentation(v), 0, None)] for v in cfg.views}
    finally:
        rig.close()
    return LabelledScene(scene, owners)


def cell_owners(owner: np.ndarray, grid: tuple[int, int], min_pixels: int) -> np.ndarray:
    """(gh * gw,) raster-order owner of every cell of an (H, W) owner map: the object with most pixels in
    the cell if it has at least `min_pixels`, else -1."""
    H, W = owner.shape
    gh, gw = grid
    out = np.full(gh * gw, -1, np.int64)
    for r in range(gh):
        for c in range(gw):
            cell = owner[r * H // gh : (r + 1) * H // gh, c * W // gw : (c + 1) * W // gw].ravel()
            cell = cell[cell >= 0]
            if cell.size:
                counts = np.bincount(cell)
                if counts.max() >= min_pixels:
                    out[r * gw + c] = int(counts.argmax())
    return out
