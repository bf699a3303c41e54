"""Memory and throughput planner: `ervla plan --preset NAME --gpus N --strategy ...` (issue 11 item 5).

Per GPU: parameters, gradients, optimizer state, activations (with and without per-layer gradient
checkpointing), whether it fits an 80 GB card, and tokens per optimizer step. Nothing is downloaded:

- parameters are counted exactly by building the model on torch's meta device: the HF VLM from its config
  (`QWEN3_VL_4B`, the published config.json values of Qwen/Qwen3-VL-4B-Instruct, for that model id; the
  local config.json for a local folder) and ERVLA's own DiT and choice head from the preset;
- bytes per parameter follow what each strategy keeps (mixed precision with fp32 master weights):
      ddp               fp32 weights 4 + fp32 grads 4 + Adam m, v 8          all replicated
      fsdp (full shard) the same 16 bytes, all sharded over the N ranks
      deepspeed-zero2   bf16 weights 2 (replicated) + bf16 grads 2, fp32 master 4 and Adam 8 sharded
      deepspeed-zero3   bf16 weights, grads, fp32 master and Adam, all sharded
- activations of the VLM's decoder layers are estimated from the tensors autograd saves per token and
  layer in bf16 (norm inputs, q/k/v before and after q/k-norm + RoPE, the attention output, the MLP's
  gate, up, activation and product), with a fused attention kernel (no S x S scores); per-layer
  checkpointing keeps only each layer's input, the per-layer K/V the DiT reads and one layer's activations
  during its recomputation.
  The vision encoder and the DiT are estimated the same way; the LM-head logits (bf16 + the fp32 loss
  copy) over the labelled positions (`PlanArgs.label_tokens`) are listed separately; benchmarks/
  plan_memory.py sets these figures beside measured small CPU configs. Workspace, allocator fragmentation and
  the NCCL buffers are not modelled: `fits_80gb` keeps a 10% margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

Strategy = Literal["ddp", "fsdp", "deepspeed-zero2", "deepspeed-zero3"]
STRATEGIES: tuple[str, ...] = ("ddp", "fsdp", "deepspeed-zero2", "deepspeed-zero3")
GPU_BYTES = 80e9  # an 80 GB card (H100 / A100 80GB)
FIT_MARGIN = 0.9  # usable fraction of the card (workspace, fragmentation, communication buffers)
GIB = 2**30

# Qwen/Qwen3-VL-4B-Instruct config.json (text and vision towers), so the paper's preset plans offline
QWEN3_VL_4B: dict[str, Any] = {
    "text_config": {
        "hidden_size": 2560,
        "intermediate_size": 9728,
        "num_hidden_layers": 36,
        "num_attention_heads": 32,
        "num_key_value_heads": 8,
        "head_dim": 128,
        "vocab_size": 151936,
        "tie_word_embeddings": True,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 5_000_000,
            "mrope_section": [24, 20, 20],
            "mrope_interleaved": True,
        },
    },
    "vision_config": {
        "depth": 24,
        "hidden_size": 1024,
        "intermediate_size": 4096,
        "num_heads": 16,
        "patch_size": 16,
        "spatial_merge_size": 2,
        "temporal_patch_size": 2,
        "out_hidden_size": 2560,
        "num_position_embeddings": 2304,
        "deepstack_visual_indexes": [5, 11, 17],
    },
    "tie_word_embeddings": True,
}
KNOWN_CONFIGS = {"Qwen/Qwen3-VL-4B-Instruct": QWEN3_VL_4B}

# bytes per parameter: (replicated, sharded over the ranks)
_BYTES: dict[str, dict[str, tuple[float, float]]] = {
    "ddp": {"params": (4, 0), "grads": (4, 0), "optim": (8, 0)},
    "fsdp": {"params": (0, 4), "grads": (0, 4), "optim": (0, 8)},
    "deepspeed-zero2": {"params": (2, 0), "grads": (0, 2), "optim": (0, 12)},  # optim: fp32 master + m + v
    "deepspeed-zero3": {"params": (0, 2), "grads": (0, 2), "optim": (0, 12)},
}


@dataclass(frozen=True)
class PlanArgs:
    """Print the per-GPU memory and tokens/step of a training preset under a distributed strategy."""

    preset: str = "pretrain-mixture"  # a train preset (`ervla.train.config.TRAIN_PRESETS`)
    gpus: int = 8  # data-parallel ranks
    strategy: Strategy = "deepspeed-zero2"  # how weights / grads / optimizer state are placed
    views: int = 2  # camera images per sample (image tokens follow model.processor.max_image_pixels)
    text_tokens: int = 400  # prompt + CoT + control tokens per sample (CoT samples are the long ones)
    # labelled tokens per sample (the CoT span + </cot>; the LM head runs only on them, see
    # VLMBackbone._lm_loss); None = model.processor.p_cot x text_tokens (/no_cot samples have none)
    label_tokens: int | None = None


@dataclass(frozen=True)
class Plan:
    """The planner's figures (bytes per GPU unless named otherwise)."""

    preset: str  # train preset planned
    strategy: str  # distributed strategy
    gpus: int  # ranks
    params_backbone: int  # VLM parameters (exact count)
    params_heads: int  # DiT + choice head parameters (exact count)
    params: float  # weight bytes per GPU
    grads: float  # gradient bytes per GPU
    optim: float  # optimizer state bytes per GPU (fp32 master where the strategy keeps one + Adam m, v)
    activations: float  # activation bytes per GPU without checkpointing
    activations_ckpt: float  # activation bytes per GPU with per-layer checkpointing
    logits: float  # LM-head logits bytes per GPU (bf16 + fp32 loss copy) over text positions
    tokens_per_gpu: int  # VLM tokens per GPU per micro-step
    tokens_per_step: int  # VLM tokens per optimizer step over all ranks

    @property
    def total(self) -> float:
        """Per-GPU bytes without checkpointing."""
        return self.params + self.grads + self.optim + self.activations + self.logits

    @property
    def total_ckpt(self) -> float:
        """Per-GPU bytes with per-layer checkpointing."""
        return self.params + self.grads + self.optim + self.activations_ckpt + self.logits

    def fits(self, checkpointing: bool) -> bool:
        """Whether the per-GPU total fits an 80 GB card with the margin."""
        return (self.total_ckpt if checkpointing else self.total) <= FIT_MARGIN * GPU_BYTES

    def lines(self) -> list[str]:
        """The report `ervla plan` prints."""
        g = lambda b: f"{b / GIB:8.2f} GiB"  # noqa: E731
        n = self.params_backbone + self.params_heads
        return [
            f"preset {self.preset}, strategy {self.strategy}, {self.gpus} GPU(s)",
            f"parameters        {n / 1e9:.3f} B (VLM {self.params_backbone / 1e9:.3f} B, "
            f"DiT + choice {self.params_heads / 1e9:.3f} B)",
            f"weights / GPU     {g(self.params)}",
            f"gradients / GPU   {g(self.grads)}",
            f"optimizer / GPU   {g(self.optim)}",
            f"activations / GPU {g(self.activations)} (per-layer checkpointing: {g(self.activations_ckpt)})",
            f"logits / GPU      {g(self.logits)}",
            f"total / GPU       {g(self.total)} -> fits 80 GB: {self.fits(False)}; with checkpointing "
            f"{g(self.total_ckpt)} -> fits 80 GB: {self.fits(True)}",
            f"tokens / step     {self.tokens_per_step:,} ({self.tokens_per_gpu:,} per GPU per micro-step)",
        ]


def hf_config(model_id: str) -> Any:
    """The Qwen3-VL config of a known model id or of a local folder's config.json (no download)."""
    from transformers import Qwen3VLConfig

    if model_id in KNOWN_CONFIGS:
        return Qwen3VLConfig(**KNOWN_CONFIGS[model_id])
    path = Path(model_id) / "config.json"
    if not path.is_file():
        raise ValueError(
            f"model.backbone.model_id={model_id!r} is neither a known config ({sorted(KNOWN_CONFIGS)}) nor a "
            "local folder with config.json; download it once or add its config to ervla.train.plan"
        )
    return Qwen3VLConfig.from_json_file(str(path))


def count_parameters(cfg: Any) -> tuple[int, int]:
    """(VLM parameters, DiT + choice head parameters) of an ERVLAConfig, built on the meta device (the HF
    model and ERVLA's modules themselves, so the count follows the code)."""
    import torch
    from transformers import Qwen3VLForConditionalGeneration

    from ervla.model.choice import ChoiceHead
    from ervla.model.dit import ActionDiT

    hc = hf_config(cfg.backbone.model_id)
    tc = hc.text_config
    with torch.device("meta"):
        vlm = Qwen3VLForConditionalGeneration(hc)
        n_vlm = sum(p.numel() for p in vlm.parameters())
        dit = ActionDiT(
            cfg.dit,
            action_dim=cfg.action_dim,
            state_dim=cfg.backbone.state_dim,
            horizon=cfg.horizon,
            vlm_num_layers=tc.num_hidden_layers,
            vlm_num_kv_heads=tc.num_key_value_heads,
            vlm_head_dim=tc.head_dim,
        )
        heads = sum(p.numel() for p in dit.parameters())
        if cfg.choice:
            heads += sum(
                p.numel() for p in ChoiceHead(cfg.choice_head, tc.hidden_size, cfg.action_dim).parameters()
            )
    h, sd = tc.hidden_size, cfg.backbone.state_dim
    # VLMBackbone's own: state MLP (state_dim -> H -> H), T action queries, the score query; the rows
    # `resize_token_embeddings` adds or drops for the tokenizer's length are not counted (< 0.01%)
    n_vlm += sd * h + h + h * h + h + cfg.horizon * h + h
    return int(n_vlm), int(heads)


def decoder_layer_bytes(
    hidden: int, heads: int, kv_heads: int, head_dim: int, inter: int, gated: bool
) -> int:
    """bf16 bytes autograd keeps per token for one pre-norm attention + MLP layer (fused attention)."""
    q, kv = heads * head_dim, kv_heads * head_dim
    attn = (
        hidden + hidden + 2 * (q + 2 * kv) + q + q
    )  # norm in, qkv in, q/k/v pre+post norm/RoPE, out, o_proj in
    mlp = hidden + hidden + (4 * inter if gated else 2 * inter)  # norm in, mlp in, gate/up/act/product
    return 2 * (attn + mlp)


def image_tokens(max_pixels: int, patch: int, merge: int) -> tuple[int, int]:
    """(vision-encoder patches, LLM image tokens) of one image resized to <= max_pixels (square)."""
    side = int(math.sqrt(max_pixels)) // (patch * merge) * merge
    patches = side * side
    return patches, patches // (merge * merge)


def plan(args: PlanArgs) -> Plan:
    """The figures of `args` (see the module docstring for what is modelled)."""
    from ervla.train.config import get_train_preset

    return plan_for(get_train_preset(args.preset), args)


def plan_for(tcfg: Any, args: PlanArgs) -> Plan:
    """The figures of a resolved TrainConfig (`args.preset` only labels the report)."""
    if args.strategy not in _BYTES:
        raise ValueError(f"strategy={args.strategy!r}; choose from {list(STRATEGIES)}")
    if args.gpus < 1 or args.views < 0 or args.text_tokens < 1:
        raise ValueError(
            f"gpus={args.gpus}, views={args.views}, text_tokens={args.text_tokens}; need >= 1, >= 0, >= 1"
        )
    cfg = tcfg.model
    n_vlm, n_heads = count_parameters(cfg)
    n = n_vlm + n_heads
    per = {k: (rep * n + sh * n / args.gpus) for k, (rep, sh) in _BYTES[args.strategy].items()}

    hc = hf_config(cfg.backbone.model_id)
    tc, vc = hc.text_config, hc.vision_config
    patches, img_tok = image_tokens(cfg.processor.max_image_pixels, vc.patch_size, vc.spatial_merge_size)
    micro = tcfg.micro_batch(args.gpus)
    sample_tokens = args.text_tokens + args.views * img_tok + cfg.horizon  # + the <a_i> control queries
    tokens_gpu = micro * sample_tokens
    llm_layer = decoder_layer_bytes(
        tc.hidden_size,
        tc.num_attention_heads,
        tc.num_key_value_heads,
        tc.head_dim,
        tc.intermediate_size,
        True,
    )
    vis_layer = decoder_layer_bytes(
        vc.hidden_size,
        vc.num_heads,
        vc.num_heads,
        vc.hidden_size // vc.num_heads,
        vc.intermediate_size,
        False,
    )
    d = cfg.dit
    dit_layer = decoder_layer_bytes(
        d.hidden_size, d.num_heads, d.num_kv_heads, d.head_dim, int(d.mlp_ratio * d.hidden_size), False
    )
    dit_tokens = (
        micro * (cfg.horizon + d.num_state_tokens) * (cfg.choice_head.num_choices if cfg.choice else 1)
    )
    vis_tokens = micro * args.views * patches
    L, Lv = tc.num_hidden_layers, vc.depth
    full = tokens_gpu * L * llm_layer + vis_tokens * Lv * vis_layer + dit_tokens * d.num_layers * dit_layer
    ckpt = (  # layer inputs (bf16) kept, plus the largest single layer recomputed at a time
        2
        * (
            tokens_gpu * L * tc.hidden_size
            + vis_tokens * Lv * vc.hidden_size
            + dit_tokens * d.num_layers * d.hidden_size
            # the per-layer K/V the DiT reads stay alive across the step (model/kv_checkpoint.py); counted
            # over all tokens, an upper bound when knowledge truncation slices them to the prefix
            + tokens_gpu * L * 2 * tc.num_key_value_heads * tc.head_dim
        )
        + max(tokens_gpu * llm_layer, vis_tokens * vis_layer, dit_tokens * dit_layer)
    )
    labelled = args.label_tokens if args.label_tokens is not None else cfg.processor.p_cot * args.text_tokens
    if not 0 <= labelled <= args.text_tokens:
        raise ValueError(
            f"label_tokens={args.label_tokens}; labelled tokens are part of the text: use 0..text_tokens"
        )
    logits = micro * labelled * tc.vocab_size * (2 + 4)
    return Plan(
        preset=args.preset,
        strategy=args.strategy,
        gpus=args.gpus,
        params_backbone=n_vlm,
        params_heads=n_heads,
        params=per["params"],
        grads=per["grads"],
        optim=per["optim"],
        activations=float(full),
        activations_ckpt=float(ckpt),
        logits=float(logits),
        tokens_per_gpu=int(tokens_gpu),
        tokens_per_step=int(tokens_gpu * args.gpus * tcfg.grad_accum),
    )


def run_plan(args: PlanArgs) -> int:
    """`ervla plan`: print the plan; exit 0 (a plan that does not fit is an answer, not an error)."""
    for line in plan(args).lines():
        print(line)
    return 0
