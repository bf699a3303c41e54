"""Offscreen rendering of the scene's cameras: RGB, per-entity segmentation, depth, and GT boxes.

`MUJOCO_GL` must name a headless backend before `mujoco` is first imported; `ervla.envs.tabletop` defaults it
to "egl" (OSMesa also works: `MUJOCO_GL=osmesa`). Shadows and reflections are off by default: on a CPU
renderer they cost ~5x the rest of the frame and the policy does not need them.
"""

from __future__ import annotations

import mujoco
import numpy as np


class CameraRig:
    """One offscreen renderer for all cameras of a `World` at one image size (H, W)."""

    def __init__(self, world, height: int, width: int, shadows: bool = False):
        if height <= 0 or width <= 0:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        m = world.model
        if height > m.vis.global_.offheight or width > m.vis.global_.offwidth:
            raise ValueError(
                f"image size {height}x{width} exceeds the scene's offscreen buffer "
                f"{m.vis.global_.offheight}x{m.vis.global_.offwidth}; raise <global offwidth/offheight>"
            )
        self.world, self.height, self.width = world, height, width
        self._r = mujoco.Renderer(m, height, width)
        self._r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        self._r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows
        self._mode = "rgb"

    def _set_mode(self, mode: str) -> None:
        if mode == self._mode:
            return
        self._r.disable_segmentation_rendering()
        self._r.disable_depth_rendering()
        if mode == "seg":
            self._r.enable_segmentation_rendering()
        elif mode == "depth":
            self._r.enable_depth_rendering()
        self._mode = mode

    def rgb(self, camera: str) -> np.ndarray:
        """(H, W, 3) uint8 image from `camera` (a fresh array)."""
        self._set_mode("rgb")
        self._r.update_scene(self.world.data, camera)
        return self._r.render().copy()

    def segmentation(self, camera: str) -> np.ndarray:
        """(H, W) int16 entity ids (0 = background; `World.mask_labels` names the others)."""
        self._set_mode("seg")
        self._r.update_scene(self.world.data, camera)
        seg = self._r.render()
        geom = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        return self.world.geom_entity_lut[geom + 1]

    def depth(self, camera: str) -> np.ndarray:
        """(H, W) float32 depth in metres along the camera's viewing axis."""
        self._set_mode("depth")
        self._r.update_scene(self.world.data, camera)
        return self._r.render().astype(np.float32)

    def close(self) -> None:
        if self._r is not None:
            self._r.close()
            self._r = None


def boxes_from_mask(mask: np.ndarray, n_entities: int) -> np.ndarray:
    """(H, W) entity ids -> (n_entities, 4) float32 xyxy pixel boxes of entities 1..n; NaN where absent.

    Boxes enclose whole pixels: pixel (row v, col u) covers [u, u + 1) x [v, v + 1), so x2 = max col + 1.
    """
    H, W = mask.shape
    rows = np.zeros((n_entities + 1, H), dtype=bool)
    cols = np.zeros((n_entities + 1, W), dtype=bool)
    m = mask.astype(np.intp)
    rows[m, np.arange(H)[:, None]] = True
    cols[m, np.arange(W)[None, :]] = True
    out = np.full((n_entities, 4), np.nan, dtype=np.float32)
    for e in range(1, n_entities + 1):
        ys, xs = np.flatnonzero(rows[e]), np.flatnonzero(cols[e])
        if len(ys):
            out[e - 1] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return out
