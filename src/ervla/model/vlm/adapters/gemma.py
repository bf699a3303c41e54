"""Gemma-based VLMs: PaliGemma / PaliGemma 2 (prefix-LM) and Gemma 3 (chat, bidirectional image blocks).

Both have fixed-size SigLIP images (one image = a fixed number of soft tokens) and 1-D positions. Their
text models may mix sliding-window and full layers (Gemma 2 / Gemma 3 `layer_types`); a packed batch then
gets one mask per layer type (`BackboneAdapter.mask_for`), and every layer's K/V covers the whole sequence
(the unbounded cache), so the DiT reads a sliding layer's keys at their true positions.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ervla.model.vlm.adapters.base import (
    BackboneAdapter,
    ImageBatch,
    check_sizes,
    fixed_size,
    pil_frames,
    processor_resample,
    run_blocks,
    single_token,
)

logger = logging.getLogger(__name__)


def _vision_tokens(config: Any) -> int:
    vc = config.vision_config
    return (int(vc.image_size) // int(vc.patch_size)) ** 2


def _bos(tokenizer: Any, family: str) -> int:
    if tokenizer.bos_token_id is not None:
        return int(tokenizer.bos_token_id)
    return single_token(tokenizer, "<bos>", family)


class PaliGemmaAdapter(BackboneAdapter):
    """PaliGemma's prefix-LM format: `<image> x n (every view) <bos>{instruction} /cot\\n` is the prefix
    (token_type_ids 0, attended bidirectionally), the answer `<cot>...</cot><eos>` and the control-query
    turn the suffix (1, causal). The prefix ends before m_cond, so knowledge truncation still holds: no
    prefix position sees the CoT or the control tokens. Positions count from 1, as in HF PaliGemma."""

    family = "PaliGemma"
    model_types = ("paligemma",)
    position_offset = 1
    window_bounds_blocks = False  # HF PaliGemma 2: OR(sliding causal, prefix block)

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        super().bind(tokenizer, image_processor)
        self._image = single_token(tokenizer, "<image>", self.family)
        self._bos = _bos(tokenizer, self.family)
        if tokenizer.eos_token_id is None:
            raise ValueError("the PaliGemma tokenizer has no eos token; set tokenizer.eos_token ('<eos>')")
        self._eos = int(tokenizer.eos_token_id)
        self._n = _vision_tokens(self.config)

    @property
    def image_token_id(self) -> int:
        return self._image

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        # the images lead (views in order), then <bos> and the prompt, as PaliGemmaProcessor writes it
        images = [t for _, image in views for t in image]
        return [*images, self._bos, *text, *self.tok("\n")]

    def assistant_open(self) -> list[int]:
        return []

    def turn_close(self) -> list[int]:
        return [self._eos]

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        return fixed_size(self.image_processor, self.family)  # SigLIP's fixed input: the cap has no say

    def image_resample(self) -> int:
        return processor_resample(self.image_processor)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        check_sizes(frames, fixed_size(self.image_processor, self.family), self.family)
        out = self.image_processor(pil_frames(frames), do_resize=False, return_tensors="pt")
        pv = out["pixel_values"]  # (N_img, 3, H, W), fixed size
        return ImageBatch({"pixel_values": pv}, [[self._image] * self._n for _ in frames], [1] * len(frames))

    def token_inputs(self, input_ids: Tensor, attention_mask: Tensor, user_len: Tensor) -> dict[str, Tensor]:
        pos = torch.arange(input_ids.shape[1])[None]
        suffix = (pos >= user_len[:, None]) | (attention_mask == 0)  # padding: never in the prefix block
        return {"token_type_ids": suffix.long()}

    # ------------------------------------------------------------------------------------------------

    def bidirectional_blocks(self, batch: Mapping[str, Tensor]) -> Tensor | None:
        return run_blocks((batch["token_type_ids"] == 0) & (batch["segment_ids"] >= 0))

    def attn_implementation(self, requested: str | None) -> str | None:
        # Gemma 2 (PaliGemma 2) soft-caps attention logits, which transformers runs eagerly only
        if requested not in (None, "eager") and self.config.get_text_config().model_type == "gemma2":
            logger.warning(
                "PaliGemma 2 (Gemma 2 text model) runs attention eagerly only (logit soft-capping); "
                "attn_implementation=%r -> 'eager'",
                requested,
            )
            return "eager"
        return requested

    def run(self, inner, batch, inputs_embeds, attention_mask, position_ids, cache):
        if not isinstance(attention_mask, dict):
            return super().run(inner, batch, inputs_embeds, attention_mask, position_ids, cache)
        # packed with sliding layers: PaliGemmaModel would hand one 4-D mask to every layer, so merge the
        # image features here (as its forward does) and give the text model one mask per layer type
        feats = inner.get_image_features(batch["pixel_values"]).pooler_output
        where = (batch["input_ids"] == self.config.image_token_id)[..., None].to(inputs_embeds.device)
        embeds = inputs_embeds.masked_scatter(where, feats.to(inputs_embeds.device, inputs_embeds.dtype))
        return inner.language_model(
            inputs_embeds=embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            use_cache=True,
        )


class Gemma3Adapter(BackboneAdapter):
    """Gemma 3 chat: `<bos><start_of_turn>user\\n{view}: \\n\\n<start_of_image><image_soft_token> x n
    <end_of_image>\\n\\n ... {instruction} /cot<end_of_turn>\\n<start_of_turn>model\\n`; image tokens carry
    token_type_ids 1 and attend to each other bidirectionally (one block per image), the rest is causal.
    Pan-and-scan crops are off (one fixed-size image per view)."""

    family = "Gemma3"
    model_types = ("gemma3",)

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        super().bind(tokenizer, image_processor)
        names = (
            "<start_of_turn>",
            "<end_of_turn>",
            "<start_of_image>",
            "<end_of_image>",
            "<image_soft_token>",
        )
        self._ids = {t: single_token(tokenizer, t, self.family) for t in names}
        self._bos = _bos(tokenizer, self.family)
        self._n = int(getattr(self.config, "mm_tokens_per_image", 256))

    @property
    def image_token_id(self) -> int:
        return self._ids["<image_soft_token>"]

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        ids = [self._bos, self._ids["<start_of_turn>"], *self.tok("user\n")]
        for name, image in views:
            ids += [
                *name,
                *self.tok("\n\n"),
                self._ids["<start_of_image>"],
                *image,
                self._ids["<end_of_image>"],
            ]
            ids += self.tok("\n\n")
        return [*ids, *text, self._ids["<end_of_turn>"], *self.tok("\n")]

    def assistant_open(self) -> list[int]:
        return [self._ids["<start_of_turn>"], *self.tok("model\n")]

    def turn_close(self) -> list[int]:
        return [self._ids["<end_of_turn>"], *self.tok("\n")]

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        return fixed_size(self.image_processor, self.family)  # SigLIP's fixed input: the cap has no say

    def image_resample(self) -> int:
        return processor_resample(self.image_processor)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        check_sizes(frames, fixed_size(self.image_processor, self.family), self.family)
        out = self.image_processor(
            pil_frames(frames), do_pan_and_scan=False, do_resize=False, return_tensors="pt"
        )
        pv = out["pixel_values"]  # (N_img, 3, H, W)
        holder = [self.image_token_id] * self._n
        return ImageBatch({"pixel_values": pv}, [list(holder) for _ in frames], [1] * len(frames))

    def token_inputs(self, input_ids: Tensor, attention_mask: Tensor, user_len: Tensor) -> dict[str, Tensor]:
        return {"token_type_ids": (input_ids == self.image_token_id).long()}

    def bidirectional_blocks(self, batch: Mapping[str, Tensor]) -> Tensor | None:
        return run_blocks((batch["token_type_ids"] == 1) & (batch["segment_ids"] >= 0))
