"""A tiny random Qwen3-VL checkpoint built offline, for tests and `debug-cpu` runs.

`build_tiny_checkpoint(folder)` trains a byte-level BPE tokenizer on a small built-in corpus, builds a
random-initialized `Qwen3VLForConditionalGeneration` whose special-token ids match that tokenizer, and saves
model (safetensors), tokenizer (with a Qwen-VL chat template) and a PIL-backend image processor with
`save_pretrained`. The folder is then a drop-in for a hub id: `VLMBackbone.from_pretrained(
BackboneConfig(model_id=folder))` and `ErvlaProcessor.from_pretrained(folder)` take the same path as for
`Qwen/Qwen3-VL-4B-Instruct` (ERVLA's special tokens are added at load time, exactly as for the hub model).

Sizes are chosen for speed on 2 CPU cores: a 512-token vocabulary keeps the embedding and LM head from
dominating (with the real 151k vocabulary a tiny model is 10x slower per step).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from ervla.io_utils import honour_umask
from ervla.model.backbone import BackboneConfig

logger = logging.getLogger(__name__)

# The Qwen tokens the prompt format and Qwen3VLConfig refer to (ids 0..6 of the tiny vocabulary)
QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

# A small Qwen-VL chat template (the format of Qwen2-VL .. Qwen3-VL Instruct without tools / thinking), so the
# saved tokenizer renders image+text messages like the hub ones: `apply_chat_template(messages)`.
QWEN_VL_CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}{{- message['content'] -}}"
    "{%- else -%}{%- for part in message['content'] -%}"
    "{%- if part['type'] == 'image' -%}{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif part['type'] == 'text' -%}{{- part['text'] -}}{%- endif -%}"
    "{%- endfor -%}{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}{{- '<|im_start|>assistant\\n' -}}{%- endif -%}"
)

# Enough text for BPE merges on the words ERVLA prompts and CoT use; any other text still encodes (bytes).
_CORPUS = (
    "user assistant system",
    "pick up the red block and put it in the bowl",
    "put the black bowl on the plate; open the top drawer of the cabinet",
    "turn on the stove and put the moka pot on it",
    "goal: plan: subtask: reasoning: movement: gripper: trajectory: objects:",
    "1. approach stove knob; 2. grasp stove knob; 3. turn stove knob; 4. release and retreat",
    "move left 4 cm, move forward 3 cm, move down 2 cm, keep gripper open, close gripper",
    "The robot is positioned above the counter with the stove knob, moka pot, and pan visible below.",
    "cam0 [508, 234]; cam1 [[504, 234], [500, 234], [496, 234]] cam0 {moka_pot_1: [395, 527, 688, 789]}",
    "agentview wrist front base view camera image frame",
)


@dataclass(frozen=True)
class TinyVLMConfig:
    vocab_size: int = 512  # BPE vocabulary trained offline (bytes + merges + Qwen specials)
    hidden_size: int = 128  # text width; also the vision tower's output width
    intermediate_size: int = 256  # text MLP width
    num_layers: int = 2  # text decoder layers (= KV-cache layers the DiT can read)
    num_heads: int = 4  # query heads
    num_kv_heads: int = 2  # key/value heads (GQA, as in the real Qwen3-VL)
    head_dim: int = 32  # per-head width; M-RoPE sections are scaled from Qwen3-VL's [24, 20, 20] of 128
    vision_depth: int = 2  # vision blocks (each one feeds a deepstack level)
    vision_hidden: int = 64  # vision width
    vision_heads: int = 2  # vision attention heads
    patch_size: int = 16  # Qwen3-VL patch size; with merge 2 one token covers 32 x 32 pixels
    min_image_pixels: int = (
        32 * 32
    )  # image processor floor (the hub model's 65,536 would upscale tiny frames)
    tie_word_embeddings: bool = True  # as Qwen3-VL-4B
    seed: int = 0  # weight init


def _train_tokenizer(cfg: TinyVLMConfig) -> Any:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=cfg.vocab_size,
        special_tokens=list(QWEN_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    bpe.train_from_iterator(list(_CORPUS) * 4, trainer)
    tok = Qwen2Tokenizer(
        tokenizer_object=bpe,
        pad_token="<|endoftext|>",
        eos_token="<|im_end|>",
        unk_token=None,
        bos_token=None,
    )
    tok.chat_template = QWEN_VL_CHAT_TEMPLATE
    return tok


def _mrope_section(head_dim: int) -> list[int]:
    """Qwen3-VL's [24, 20, 20] (sums to head_dim / 2 = 64) scaled to another head_dim."""
    half = head_dim // 2
    hw = round(half * 20 / 64)
    return [half - 2 * hw, hw, hw]


def build_tiny_checkpoint(path: str | Path, cfg: TinyVLMConfig = TinyVLMConfig()) -> Path:
    """Write a tiny random Qwen3-VL checkpoint (model + tokenizer + image processor) to `path`."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    path = Path(path)
    tok = _train_tokenizer(cfg)
    ids = {t: tok.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    config = Qwen3VLConfig(
        text_config={
            "vocab_size": len(tok),
            "hidden_size": cfg.hidden_size,
            "intermediate_size": cfg.intermediate_size,
            "num_hidden_layers": cfg.num_layers,
            "num_attention_heads": cfg.num_heads,
            "num_key_value_heads": cfg.num_kv_heads,
            "head_dim": cfg.head_dim,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 5e5,
                "mrope_section": _mrope_section(cfg.head_dim),
                "mrope_interleaved": True,
            },
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": cfg.vision_depth,
            "hidden_size": cfg.vision_hidden,
            "intermediate_size": 2 * cfg.vision_hidden,
            "num_heads": cfg.vision_heads,
            "patch_size": cfg.patch_size,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "out_hidden_size": cfg.hidden_size,
            "deepstack_visual_indexes": list(range(min(cfg.vision_depth, cfg.num_layers))),
            "num_position_embeddings": 256,  # a 16 x 16 learned grid, interpolated to any image size
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=cfg.tie_word_embeddings,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = Qwen3VLForConditionalGeneration(config)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=cfg.patch_size,
        merge_size=2,
        temporal_patch_size=2,
        size={"shortest_edge": cfg.min_image_pixels, "longest_edge": 90_000},
    )
    model.save_pretrained(path)
    tok.save_pretrained(path)
    image_processor.save_pretrained(path)
    honour_umask(path)  # safetensors' save_file writes 0600 files
    n_params = sum(p.numel() for p in model.parameters())
    logger.info("tiny Qwen3-VL (%d params, vocab %d) written to %s", n_params, len(tok), path)
    return path


def tiny_backbone_cfg(path: str | Path, **overrides: Any) -> BackboneConfig:
    """BackboneConfig for a tiny checkpoint on CPU (float32, SDPA); overrides e.g. action_horizon=4."""
    base = BackboneConfig(model_id=str(path), torch_dtype="float32", attn_implementation="sdpa")
    return replace(base, **overrides)
