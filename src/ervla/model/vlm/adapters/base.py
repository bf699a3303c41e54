"""The backbone adapter interface: everything that differs between Hugging Face VLM families.

An adapter is built from the HF model config (`adapter_for(config)` in `ervla.model.vlm.adapters`, keyed on
`config.model_type`) and owns:

* the prompt: chat-turn tokens, how a user turn lays out its camera views and image placeholders
  (`user_turn`, `assistant_open`, `turn_close`, `stop_tokens`);
* image processing: the one size each frame is resized to (`image_size`: the cap, then the family's
  grid or fixed input; the processor resizes once, to it), frames at that size -> the model's pixel tensors
  + the placeholder ids of each image (`images`, which resamples nothing more, tiling families excepted),
  with the number of `pixel_values` rows each image owns, so packing can move images between rows without
  knowing the family;
* per-token inputs besides `input_ids` (`token_inputs`: Qwen's `mm_token_type_ids`, Gemma's
  `token_type_ids`, PaliGemma's prefix-LM split);
* position ids (M-RoPE or 1-D, with each family's offset) unpacked and packed;
* the attention masks of a packed batch (causal block-diagonal, bidirectional image / prefix blocks,
  sliding-window layers) and the call of the HF model (`run`).

Code above the adapter (`ErvlaProcessor`, `pack_batch`, `VLMBackbone`, the DiT, the trainer) never asks
which family it has. K/V: every family runs with an unbounded `DynamicCache()` (full layers only), so the
cache of a sliding-window layer holds every position and `keys[:, :, :S]` lines up with the sequence from
position 0 (the HF default cache of a sliding layer keeps only its last W positions).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from ervla.data.images import BICUBIC, fit_max_pixels
from ervla.model.vlm.packing import IMAGE_KEYS, PIXEL_KEYS, TOKEN_KEYS, block_attention_mask


@dataclass
class ImageBatch:
    tensors: dict[str, Tensor]  # PIXEL_KEYS / IMAGE_KEYS tensors of all frames, frame order
    placeholders: list[list[int]]  # per frame: the token ids that stand for it in the prompt
    rows: list[int]  # per frame: its number of rows in the PIXEL_KEYS tensors


TOK_CACHE_SIZE = 4096  # distinct cached prompt pieces (view names, instructions) per tokenizer


class UnsupportedBackbone(ValueError):
    """A VLM family ERVLA refuses, with the reason (raised at load time, before any weights are read)."""


def single_token(tokenizer: Any, text: str, family: str) -> int:
    ids = tokenizer(text, add_special_tokens=False)["input_ids"]
    if len(ids) != 1:
        raise ValueError(
            f"the tokenizer has no single token {text!r} ({len(ids)} ids {ids}); the {family} prompt format "
            f"needs it: load the tokenizer of a {family} checkpoint (or build one with ervla.model.vlm.tiny)"
        )
    return ids[0]


class BackboneAdapter:
    """Base adapter: 1-D positions, causal attention, HF forward with an unbounded cache. See module doc."""

    family: ClassVar[str] = "?"  # human name used in messages and the study table
    model_types: ClassVar[tuple[str, ...]] = ()  # HF config.model_type values this adapter serves
    position_offset: ClassVar[int] = 0  # first position id of a sequence (PaliGemma counts from 1)
    window_bounds_blocks: ClassVar[bool] = True  # a sliding window also bounds bidirectional blocks

    def __init__(self, config: Any | None):
        self.config = config  # the HF model config (None: processor-only use, where the adapter allows)

    # ------------------------------------------------------------------------------------------------
    # prompt

    def bind(self, tokenizer: Any, image_processor: Any) -> None:
        """Resolve the structural token ids on `tokenizer`; raises naming a missing token."""
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self._tok_cache: dict[str, tuple[int, ...]] = {}  # `tok` of this tokenizer (prompt pieces: a few)

    @property
    def image_token_id(self) -> int:
        """The id of the image placeholder the VLM replaces with image features."""
        raise NotImplementedError

    def user_turn(self, views: Sequence[tuple[list[int], list[int]]], text: list[int]) -> list[int]:
        """[(view-name ids, image placeholder ids)] + instruction ids (ending in /cot or /no_cot) -> ids."""
        raise NotImplementedError

    def assistant_open(self) -> list[int]:
        """Ids that open the assistant's answer (after the user turn)."""
        raise NotImplementedError

    def turn_close(self) -> list[int]:
        """Ids that close the assistant's answer (after `</cot>`), before the control-query turn."""
        raise NotImplementedError

    def stop_tokens(self) -> list[int]:
        """Ids that end a generated answer besides `</cot>` (the end of turn)."""
        return [i for i in self.turn_close()[:1]]

    def tok(self, text: str) -> list[int]:
        """Ids of a prompt piece (a role line, a view name, an instruction), cached: a sample needs ~10 of
        them and the tokenizer calls were ~8% of a CPU loader's batch (profiled on learn-cpu)."""
        ids = self._tok_cache.get(text)
        if ids is None:
            ids = tuple(self.tokenizer(text, add_special_tokens=False)["input_ids"])
            if len(self._tok_cache) < TOK_CACHE_SIZE:
                self._tok_cache[text] = ids
        return list(ids)

    # ------------------------------------------------------------------------------------------------
    # images and per-token inputs

    def image_size(self, height: int, width: int, max_pixels: int) -> tuple[int, int]:
        """(H, W) of a decoded frame -> the (H', W') the processor resizes it to, once. Here the cap, aspect
        kept (never larger): families whose image processor tiles (InternVL, Idefics3) resample the tiles
        themselves; a family with a grid or a fixed input size returns that size, so `images` resamples
        nothing."""
        return fit_max_pixels(height, width, max_pixels)

    def image_resample(self) -> int:
        """The PIL filter of that one resize: bicubic here (the cap's); a family whose image processor
        resized to its grid or input size returns the processor's own filter, so a frame that needed no cap
        is resampled exactly as the processor did it."""
        return int(BICUBIC)

    def images(self, frames: list[np.ndarray], max_pixels: int) -> ImageBatch:
        """(H, W, 3) uint8 frames, each at its `image_size` -> pixel tensors + placeholders per frame."""
        raise NotImplementedError

    def token_inputs(self, input_ids: Tensor, attention_mask: Tensor, user_len: Tensor) -> dict[str, Tensor]:
        """ids / mask (B, S) + end of each user turn (B,) -> extra per-token model inputs (TOKEN_KEYS)."""
        return {}

    # ------------------------------------------------------------------------------------------------
    # model side

    def attn_implementation(self, requested: str | None) -> str | None:
        """The attention implementation to load with: `requested` unless the family cannot run it."""
        return requested

    def model_inputs(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The batch entries handed to the HF model besides embeddings, mask and positions."""
        keys = (*PIXEL_KEYS, *IMAGE_KEYS, *TOKEN_KEYS, "pixel_values_videos", "video_grid_thw")
        return {k: batch[k] for k in keys if k in batch}

    def generate_inputs(self, prompt: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """The generation prompt's entries for HF `generate` (input_ids, attention_mask, images, ...)."""
        return {
            "input_ids": prompt["input_ids"],
            "attention_mask": prompt["attention_mask"],
        } | self.model_inputs(prompt)

    def position_ids(self, inner: Any, batch: Mapping[str, Tensor]) -> Tensor | None:
        """Unpacked, right padded batch -> position ids, or None (the model's own arange)."""
        return None

    def packed_position_ids(self, inner: Any, batch: Mapping[str, Tensor]) -> Tensor:
        """Packed batch -> positions (R, S) restarting at `position_offset` per sample (padding too)."""
        return restarting_positions(batch) + self.position_offset

    def packed_mask(self, batch: Mapping[str, Tensor], impl: str, dtype: torch.dtype) -> Any:
        """Packed batch -> the attention mask(s) the HF model takes (see `mask_for`)."""
        return self.mask_for(batch["segment_ids"], impl, dtype, self.bidirectional_blocks(batch))

    def bidirectional_blocks(self, batch: Mapping[str, Tensor]) -> Tensor | None:
        """Packed batch -> block ids (R, S): tokens of one block >= 0 attend to each other both ways."""
        return None

    def mask_for(self, segment_ids: Tensor, impl: str, dtype: torch.dtype, blocks: Tensor | None) -> Any:
        """segment ids (R, S) -> one mask, or {layer type: mask} when the text model mixes sliding-window
        and full layers (both kinds are read from the text config, as HF does)."""
        text = self.config.get_text_config()
        window = getattr(text, "sliding_window", None)
        types = set(getattr(text, "layer_types", None) or ())
        if window is None or "sliding_attention" not in types:
            return block_attention_mask(segment_ids, impl, dtype, blocks)
        sliding = block_attention_mask(
            segment_ids,
            impl,
            dtype,
            blocks,
            sliding_window=window,
            window_bounds_blocks=self.window_bounds_blocks,
        )
        if types == {"sliding_attention"}:
            return sliding
        return {
            "full_attention": block_attention_mask(segment_ids, impl, dtype, blocks),
            "sliding_attention": sliding,
        }

    def run(
        self,
        inner: Any,
        batch: Mapping[str, Tensor],
        inputs_embeds: Tensor,
        attention_mask: Any,
        position_ids: Tensor | None,
        cache: Any,
    ) -> Any:
        """One HF forward of the multimodal model -> its output (last_hidden_state, cache)."""
        return inner(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            use_cache=True,
            **self.model_inputs(batch),
        )


def restarting_positions(batch: Mapping[str, Tensor]) -> Tensor:
    """Packed batch -> text positions (R, S) from 0 per sample; padding counts from 0 as one sequence."""
    seg = batch["segment_ids"]
    R, S = seg.shape
    text = torch.zeros(R, S, dtype=torch.long, device=seg.device)
    rows, starts, lens = (
        batch["sample_row"].tolist(),
        batch["sample_start"].tolist(),
        batch["sample_len"].tolist(),
    )
    for r, s0, n in zip(rows, starts, lens, strict=True):
        text[r, s0 : s0 + n] = torch.arange(n, device=seg.device)
    pad = seg < 0
    text[pad] = (pad.long().cumsum(1) - 1)[pad]
    return text


def run_blocks(is_member: Tensor) -> Tensor:
    """(R, S) bool -> block ids (R, S): every run of consecutive True positions gets its own id, else -1."""
    prev = torch.nn.functional.pad(is_member, (1, 0), value=False)[:, :-1]
    starts = is_member & ~prev
    ids = starts.long().flatten().cumsum(0).view_as(is_member) - 1
    return torch.where(is_member, ids, torch.full_like(ids, -1))


def size_entry(image_processor: Any, key: str) -> int | None:
    """One entry of an HF image processor's `size` (a dict or a SizeDict), None where it has none."""
    size = image_processor.size
    value = size.get(key) if isinstance(size, Mapping) else getattr(size, key, None)
    return None if value is None else int(value)


def fixed_size(image_processor: Any, family: str) -> tuple[int, int]:
    """The (H, W) a fixed-input family's image processor resizes every frame to (PaliGemma, Gemma 3)."""
    h, w = size_entry(image_processor, "height"), size_entry(image_processor, "width")
    if not h or not w:
        raise ValueError(
            f"the {family} image processor's size {image_processor.size} has no height/width; load the "
            f"image processor of a {family} checkpoint"
        )
    return h, w


def processor_resample(image_processor: Any) -> int:
    """An HF image processor's PIL resampling filter (bicubic where it names none)."""
    r = getattr(image_processor, "resample", None)
    return int(BICUBIC) if r is None else int(r)


def check_sizes(frames: list[np.ndarray], size: tuple[int, int], family: str) -> None:
    """Every frame at the family's input size (H, W): its image processor is told not to resize."""
    for f in frames:
        if tuple(f.shape[:2]) != tuple(size):
            raise ValueError(
                f"a {f.shape[0]}x{f.shape[1]} frame for {family}, whose input is {size[0]}x{size[1]}; "
                "resize it to adapter.image_size(H, W, max_pixels) first (the processor does)"
            )


def pil_frames(frames: list[np.ndarray]) -> list[Any]:
    from PIL import Image

    return [Image.fromarray(f) for f in frames]


FrameFn = Callable[[list[np.ndarray]], Any]
