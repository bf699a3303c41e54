"""InternVL (the transformers-native `internvl` checkpoints, e.g. InternVL3-*-hf): ChatML turns, tiles.

An image becomes `num_patches` 448-px tiles (GotOcr2 image processor, `crop_to_patches`) and
`<img><IMG_CONTEXT> x (image_seq_length * num_patches)</img>` in the prompt, as InternVLProcessor writes
it; `image_seq_length = (image_size / patch)^2 * downsample_ratio^2`. 1-D positions, causal attention.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ervla.model.vlm.adapters.base import (
    BackboneAdapter,
    ImageBatch,
    check_sizes,
    fixed_size,
    pil_frames,
    processor_resample,
    single_token,
)


class InternVLAdapter(BackboneAdapter):
    """Sequence: `<|im_start|>user\\n{view}: <img><IMG_CONTEXT> x n</img>\\n ... {instruction} /cot
    <|im_end|>\\n<|im_start|>assistant\\n`."""

    family = "InternVL"
    model_types = ("internvl",)

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        super().bind(tokenizer, image_processor)
        names = ("<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>")
        self._ids = {t: single_token(tokenizer, t, self.family) for t in names}
        vc = self.config.vision_config
        size, patch = vc.image_size, vc.patch_size
        size = size[0] if isinstance(size, list | tuple) else size
        patch = patch[0] if isinstance(patch, list | tuple) else patch
        self._n = round((int(size) // int(patch)) ** 2 * float(self.config.downsample_ratio) ** 2)

    @property
    def image_token_id(self) -> int:
        return self._ids["<IMG_CONTEXT>"]

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        ids = [self._ids["<|im_start|>"], *self.tok("user\n")]
        for name, image in views:
            ids += [*name, self._ids["<img>"], *image, self._ids["</img>"], *self.tok("\n")]
        return [*ids, *text, self._ids["<|im_end|>"], *self.tok("\n")]

    def assistant_open(self) -> list[int]:
        return [self._ids["<|im_start|>"], *self.tok("assistant\n")]

    def turn_close(self) -> list[int]:
        return [self._ids["<|im_end|>"], *self.tok("\n")]

    def _tiles(self) -> bool:
        return bool(getattr(self.image_processor, "crop_to_patches", False))

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        # one image = one tile at the processor's fixed size, the cap having no say; with crop_to_patches the
        # processor resamples its tiles and thumbnail itself, from the capped frame
        if self._tiles():
            return super().image_size(height, width, max_pixels)
        return fixed_size(self.image_processor, self.family)

    def image_resample(self) -> int:
        return super().image_resample() if self._tiles() else processor_resample(self.image_processor)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        if not self._tiles():
            check_sizes(frames, fixed_size(self.image_processor, self.family), self.family)
        out = self.image_processor(pil_frames(frames), do_resize=self._tiles(), return_tensors="pt")
        patches = [int(n) for n in out["num_patches"]]
        holders = [[self.image_token_id] * (self._n * n) for n in patches]
        return ImageBatch({"pixel_values": out["pixel_values"]}, holders, patches)
