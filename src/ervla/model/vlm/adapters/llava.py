"""LLaVA (1.5 / llava-hf): `USER: <image>\\n... ASSISTANT:` over a CLIP-style tower with a fixed image size.

One image = `(image_size / patch)^2` `<image>` tokens (`vision_feature_select_strategy="default"` drops
the CLS feature; "full" keeps it, one more). 1-D positions, causal attention (a Llama / Mistral / Qwen2
text model). LLaVA-NeXT / OneVision (anyres tiling with unpadding) are other model_types, not served.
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
    size_entry,
)


class LlavaAdapter(BackboneAdapter):
    """Sequence: `<s>USER: {view}: <image> x n\\n ... {instruction} /cot ASSISTANT:<cot>...</cot></s>`."""

    family = "LLaVA"
    model_types = ("llava",)

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        super().bind(tokenizer, image_processor)
        self._image = single_token(tokenizer, "<image>", self.family)
        if tokenizer.eos_token_id is None:
            raise ValueError("the LLaVA tokenizer has no eos token; set tokenizer.eos_token ('</s>')")
        self._eos = int(tokenizer.eos_token_id)
        self._bos = [int(tokenizer.bos_token_id)] if tokenizer.bos_token_id is not None else []
        vc = self.config.vision_config
        full = getattr(self.config, "vision_feature_select_strategy", "default") == "full"
        self._n = (int(vc.image_size) // int(vc.patch_size)) ** 2 + int(full)

    @property
    def image_token_id(self) -> int:
        return self._image

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        ids = [*self._bos, *self.tok("USER: ")]
        for name, image in views:
            ids += [*name, *image, *self.tok("\n")]
        return ids + text

    def assistant_open(self) -> list[int]:
        return self.tok(" ASSISTANT:")

    def turn_close(self) -> list[int]:
        return [self._eos]

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        # CLIP's resize, the cap having no say (a fixed tower input): the shortest edge to `shortest_edge`,
        # aspect kept, as transformers' get_resize_output_image_size; the processor then centre-crops
        short = size_entry(self.image_processor, "shortest_edge")
        if short is None:
            return fixed_size(self.image_processor, self.family)
        longer = int(short * max(height, width) / min(height, width))
        return (longer, short) if width <= height else (short, longer)

    def image_resample(self) -> int:
        return processor_resample(self.image_processor)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        for f in frames:
            check_sizes([f], self.image_size(f.shape[0], f.shape[1], max_pixels), self.family)
        pv = self.image_processor(pil_frames(frames), do_resize=False, return_tensors="pt")["pixel_values"]
        return ImageBatch({"pixel_values": pv}, [[self._image] * self._n for _ in frames], [1] * len(frames))
