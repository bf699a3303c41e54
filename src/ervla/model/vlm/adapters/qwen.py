"""Qwen-VL family (Qwen2-VL, Qwen2.5-VL, Qwen3-VL): ChatML turns, dynamic-resolution patches, M-RoPE."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ervla.data.images import fit_max_pixels
from ervla.model.vlm.adapters.base import (
    BackboneAdapter,
    ImageBatch,
    processor_resample,
    single_token,
    size_entry,
)

IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END, IMAGE_PAD = "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"


def grid_size(height: int, width: int, factor: int, min_pixels: int, max_pixels: int) -> tuple[int, int]:
    """(H, W) -> the nearest (H', W') on a `factor` grid with min_pixels <= H' W' <= max_pixels, aspect kept
    as closely as the grid allows: the rule of transformers' Qwen2-VL `smart_resize` (the image processor's
    own, written out because its module moves between transformers versions; tests pin the two equal)."""
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"a {height}x{width} image: Qwen-VL takes aspect ratios below 200")
    h, w = round(height / factor) * factor, round(width / factor) * factor
    if h * w > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h = max(factor, math.floor(height / beta / factor) * factor)
        w = max(factor, math.floor(width / beta / factor) * factor)
    elif h * w < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h, w = math.ceil(height * beta / factor) * factor, math.ceil(width * beta / factor) * factor
    return h, w


class QwenVLAdapter(BackboneAdapter):
    """Sequence: `<|im_start|>user\\n{view}: <|vision_start|><|image_pad|> x n<|vision_end|>\\n ...
    {instruction} /cot<|im_end|>\\n<|im_start|>assistant\\n`; n = prod(grid_thw) / merge^2 per image;
    positions from the model's `get_rope_index` (3 M-RoPE rows; packed: 4 rows, text row first)."""

    family = "Qwen-VL"
    model_types = ("qwen3_vl", "qwen2_5_vl", "qwen2_vl")

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        super().bind(tokenizer, image_processor)
        self._ids = {
            t: single_token(tokenizer, t, self.family)
            for t in (IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD)
        }
        self._merge = int(getattr(image_processor, "merge_size", 2))

    @property
    def image_token_id(self) -> int:
        return self._ids[IMAGE_PAD]

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        ids = [self._ids[IM_START], *self.tok("user\n")]
        for name, image in views:
            ids += [*name, self._ids[VISION_START], *image, self._ids[VISION_END], *self.tok("\n")]
        return [*ids, *text, self._ids[IM_END], *self.tok("\n")]

    def assistant_open(self) -> list[int]:
        return [self._ids[IM_START], *self.tok("assistant\n")]

    def turn_close(self) -> list[int]:
        return [self._ids[IM_END], *self.tok("\n")]

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        # the cap (aspect kept), then the image processor's own grid rule on the capped size: the sizes, and
        # so the image-token counts, every checkpoint was trained with; the frame is resampled once to it
        h, w = fit_max_pixels(height, width, max_pixels)
        factor = int(self.image_processor.patch_size) * self._merge
        shortest = min(size_entry(self.image_processor, "shortest_edge") or 0, max_pixels)
        return grid_size(h, w, factor, shortest, max_pixels)

    def image_resample(self) -> int:
        return processor_resample(self.image_processor)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        for f in frames:
            if tuple(f.shape[:2]) != self.image_size(f.shape[0], f.shape[1], max_pixels):
                raise ValueError(
                    f"a frame of {f.shape[0]}x{f.shape[1]} is off the Qwen-VL patch grid; resize it to "
                    "adapter.image_size(H, W, max_pixels) first (the processor does)"
                )
        out = self.image_processor(
            frames,
            do_resize=False,  # each frame is at its image_size: the one resize happened before
            input_data_format="channels_last",
            return_tensors="pt",
        )
        grid = out["image_grid_thw"]  # (N_img, 3)
        rows = [int(np.prod(thw)) for thw in grid.tolist()]
        holders = [[self.image_token_id] * (r // self._merge**2) for r in rows]
        return ImageBatch({"pixel_values": out["pixel_values"], "image_grid_thw": grid}, holders, rows)

    def token_inputs(self, input_ids: Tensor, attention_mask: Tensor, user_len: Tensor) -> dict[str, Tensor]:
        return {"mm_token_type_ids": (input_ids == self.image_token_id).int()}  # 1 = image token (M-RoPE)

    # ------------------------------------------------------------------------------------------------

    def position_ids(self, inner: Any, batch: Mapping[str, Tensor]) -> Tensor | None:
        # M-RoPE positions need input_ids, which the model does not see when given inputs_embeds
        position_ids, _ = inner.get_rope_index(
            batch["input_ids"],
            mm_token_type_ids=batch["mm_token_type_ids"],
            image_grid_thw=batch.get("image_grid_thw"),
            attention_mask=batch["attention_mask"],
        )
        return position_ids  # (3, B, S)

    def packed_position_ids(self, inner: Any, batch: Mapping[str, Tensor]) -> Tensor:
        from ervla.model.vlm.packing import packed_position_ids

        return packed_position_ids(inner.get_rope_index, batch)  # (4, R, S)

    def packed_mask(self, batch: Mapping[str, Tensor], impl: str, dtype: torch.dtype) -> Any:
        from ervla.model.vlm.packing import packed_attention_mask

        return packed_attention_mask(batch["segment_ids"], impl, dtype)
