"""One prepared check of the paper's scale on one GPU, in under 8 minutes (issue 31 items 1 and 4).

The model is a random-initialized ERVLA of the real architecture: the Qwen3-VL-4B VLM built from the
config shipped in `src/ervla/model/vlm/configs/qwen3_vl_4b.json` (the published config.json of
Qwen/Qwen3-VL-4B-Instruct; no weights, nothing downloaded), created directly on the device in its dtype,
with the DiT, choice head and horizon of the train preset (`--preset`, default `libero-post`: T = 10, a
36-block DiT of width 1024, N = 5 candidates, 90,000-pixel images). The tokenizer and image processor are
the tiny checkpoint's (`ervla.model.vlm.tiny`, a 512-token BPE): the hub tokenizer cannot be downloaded, and
the VLM's 151,936-row embedding table and LM head keep their real size (the config's token ids are
pointed at the stand-in's; the LM-head rows no stand-in token uses are zeroed in the inference model, so
greedy decoding writes CoT text the stand-in can re-tokenize, at the real head's cost).

Checks, in order, each isolated (a failing one is reported as FAILED with its error; the others still run,
then the script exits 1) and each under a hard time limit (`CHECKS`; their sum keeps the run under 8
minutes on an H100 by construction):

  build       the bf16 inference model on the device: build time, parameter count vs `ervla plan`'s
  no_cot      `ErvlaPolicy.infer` latency (median, p95) in `no_cot` mode: one backbone pass over a /no_cot
              prompt with two views at the preset's image size, the Euler steps of the DiT on its cache
              (bf16 backbone, heads as `ERVLA.from_pretrained` builds them); prompt tokens/s
  cot         the same in `cot` mode with the CoT forced to `--cot-tokens` tokens (greedy generation, then
              the act pass on the /cot prompt holding it); CoT decode tokens/s
  flash_attn  `no_cot` again with the VLM on flash_attention_2 instead of sdpa, where flash-attn is
              installed and a GPU is present (else skipped with the reason)
  train       one training step (forward with the full loss + backward [+ AdamW]) of the trainer's
              set-up: fp32 master weights under bf16 autocast, a micro-batch of equal-length /cot
              samples; step time, peak CUDA memory, `ervla plan`'s per-GPU estimate for the same batch,
              tokens and labelled tokens (strategy ddp, 1 GPU) and the ratio; tokens/s
  train_ckpt  the same with `model.backbone.gradient_checkpointing` on, against the planner's checkpointed
              figure
  fsdp        the checkpointed step under torch FSDP2 `fully_shard` on one rank (world size 1: nccl on the
              GPU, gloo on CPU), as the trainer shards a model
  lora        one post-training step with `model.backbone.lora` (bf16 base frozen, adapters and heads in
              fp32 with AdamW, checkpointing): peak memory against `ervla plan`'s LoRA figure (the 24 GB
              one-card claim of docs/lora.md, at this micro-batch)

AdamW's 8 bytes a parameter of a 5.1B model do not fit beside fp32 weights and gradients on an 80 GB card
(`ervla plan`: 16 bytes a parameter under ddp): the train checks take the optimizer step only when the
planner's checkpointed total fits the card (else forward + backward only, the planner's figure then
without the optimizer state, as the table's note says).

`--tiny` runs the same code on the tiny config (`ervla.model.config.tiny`, the `debug-cpu` preset) on CPU in
well under a minute on one core: the inference model in bf16 weights, the training steps under
`torch.autocast("cpu", dtype=torch.bfloat16)`, so a dtype mismatch of the bf16 paths fails here first;
peak CUDA memory and flash-attention report "skipped (no CUDA)", FSDP runs over gloo.

    .venv/bin/python benchmarks/gpu_check.py [--preset libero-post] [--batch 2] [--cot-tokens 256]
    .venv/bin/python benchmarks/gpu_check.py --tiny [--checks no_cot,train] [--fail train]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # --tiny runs on one core; the GPU run does not need CPU threads

import argparse  # noqa: E402
import contextlib  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import random  # noqa: E402
import signal  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from dataclasses import dataclass, field, replace  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _common import synthetic_stats  # noqa: E402
from ervla.model.config import ERVLAConfig  # noqa: E402
from ervla.model.ervla.model import ERVLA  # noqa: E402
from ervla.model.vlm.backbone import (  # noqa: E402
    VLMBackbone,
    add_special_tokens,
    init_new_token_rows,
    patch_convs_as_linear,
)
from ervla.model.vlm.kv_checkpoint import text_decoder_layers  # noqa: E402
from ervla.model.vlm.processor import ErvlaProcessor  # noqa: E402
from ervla.model.vlm.tiny import build_tiny_checkpoint  # noqa: E402
from ervla.policy import ErvlaPolicy, PolicyConfig  # noqa: E402
from ervla.train.config import TrainConfig, get_train_preset  # noqa: E402
from ervla.train.plan import FIT_MARGIN, GIB, Plan, PlanArgs, count_parameters, plan_for  # noqa: E402

logger = logging.getLogger("benchmarks.gpu_check")

QWEN3_VL_4B_CONFIG = Path(__file__).resolve().parents[1] / "src/ervla/model/vlm/configs/qwen3_vl_4b.json"
TOTAL_LIMIT_S = 480.0  # the whole run on an H100 (issue 31: at most 8 minutes)
STARTUP_S = 45.0  # imports, CUDA context, the stand-in tokenizer (outside every check's limit)
ACTION_DIM, STATE_DIM = 7, 8  # a single-arm embodiment inside the 60-wide padding (inference)
VIEWS = ("agentview", "wrist")  # two cameras, as `ervla plan` assumes (PlanArgs.views)
INSTRUCTION = "put the black bowl on the plate"
COT_SEED = (  # repeated and cut to the CoT length; the words the stand-in BPE was trained on
    "goal: put the black bowl on the plate; plan: 1. approach the black bowl; 2. grasp the bowl; "
    "3. carry it over the plate; 4. release and retreat; subtask: grasp the black bowl; movement: move "
    "left 4 cm, move forward 3 cm, move down 2 cm, keep gripper open, close gripper; "
)


@dataclass(frozen=True)
class CheckSpec:
    """One row of the table: what runs and for how long at most."""

    name: str  # row name (and the --checks / --fail key)
    limit_s: float  # hard wall-clock limit (SIGALRM); the timed rounds stop at half of it
    expected_s: float  # what it should take on one H100 (documentation; printed in the log)
    run: Callable[[Context, float], Row]  # the measurement, given its limit in seconds


@dataclass(frozen=True)
class Scale:
    """Sizes of one run: the paper's (default) or the tiny CPU config (--tiny)."""

    tiny: bool  # the tiny config on CPU (True) or the 4B architecture on the GPU
    preset: str  # train preset whose model, horizon and image size are measured and planned
    batch: int  # training micro-batch (equal-length /cot samples)
    cot_tokens: int  # forced CoT length of `cot` inference and of the training samples' CoT span
    no_cot_rounds: int  # most timed no_cot calls (after one warm-up)
    cot_rounds: int  # most timed cot calls (after one warm-up)
    train_steps: int  # timed steps per training mode (after one warm-up step)
    # the checks' limits x this: 1 on the GPU (8 minutes in all); --tiny 10, as a loaded CI core may be slow
    # and its limits guard nothing
    limit_factor: float = 1.0
    # cap on the VLM's text and vision depth and the DiT's (None = the real ones): a dry run of the 4B
    # widths on a CPU (--depth 2 --device cpu), not a measurement of the paper's scale
    depth: int | None = None


@dataclass
class Row:
    """A measured row; None = not applicable ("-") unless `skipped` names why for that column."""

    check: str  # CheckSpec.name
    status: str = "ok"  # "ok", "FAILED", "skipped (<why>)"
    median_s: float | None = None  # median wall time of one call / step
    p95_s: float | None = None  # 95th percentile of the same
    peak: float | str | None = None  # peak CUDA bytes allocated during the timed calls, or why not
    plan: float | None = None  # `ervla plan`'s figure for the same setting (bytes, or parameters: build)
    ratio: float | str | None = None  # measured / plan, or why not
    tokens_s: float | None = None  # tokens per second (what tokens: the note)
    note: str = ""  # what was measured, in words


@dataclass
class Context:
    """What the checks share: the device, the stand-in files, the models (built lazily, once)."""

    scale: Scale  # sizes of this run
    device: torch.device  # cuda:0 or cpu
    root: Path  # temporary folder of the stand-in checkpoint files
    fail: frozenset[str] = frozenset()  # checks that raise on purpose (--fail; the suite tests exit 1)
    folder: Path | None = None  # the VLM folder: config.json + stand-in tokenizer + image processor
    tcfg: TrainConfig | None = None  # the train preset with its model pointed at `folder`
    infer_model: ERVLA | None = None  # bf16 backbone, heads in fp32 (the policy's load path)
    train_model: ERVLA | None = None  # fp32 master weights (the trainer's bf16 autocast set-up)
    optimizer: torch.optim.Optimizer | None = None  # AdamW over train_model (None: the step is skipped)
    sdpa_no_cot_s: float | None = None  # the no_cot median with sdpa (the flash_attn row's reference)
    errors: dict[str, str] = field(default_factory=dict)  # build errors, re-raised by dependent checks

    @property
    def cuda(self) -> bool:
        return self.device.type == "cuda"


class CheckTimeout(Exception):
    """A check ran past its hard limit."""


# ---------------------------------------------------------------------------------------------------------
# building the model (random init on the device, no weights)


def vlm_folder(ctx: Context) -> Path:
    """A folder loadable like a hub id: the VLM's config.json, the stand-in tokenizer, an image processor.

    tiny: the tiny checkpoint itself. 4B: the shipped Qwen3-VL-4B config with its token ids pointed at the
    stand-in tokenizer's (sizes unchanged), beside that tokenizer and image processor; no weights."""
    if ctx.folder is not None:
        return ctx.folder
    from transformers import AutoImageProcessor, AutoTokenizer, Qwen3VLConfig

    tiny_dir = build_tiny_checkpoint(ctx.root / "tiny")
    if ctx.scale.tiny:
        ctx.folder = tiny_dir
        return tiny_dir
    tok = AutoTokenizer.from_pretrained(tiny_dir)
    names = (
        "<|image_pad|>",
        "<|video_pad|>",
        "<|vision_start|>",
        "<|vision_end|>",
        "<|endoftext|>",
        "<|im_end|>",
    )
    ids = {t: tok.convert_tokens_to_ids(t) for t in names}
    raw = json.loads(QWEN3_VL_4B_CONFIG.read_text())
    if ctx.scale.depth is not None:
        n = ctx.scale.depth
        raw["text_config"]["num_hidden_layers"] = n
        raw["vision_config"] |= {"depth": n, "deepstack_visual_indexes": list(range(min(3, n)))}
    raw |= {
        "image_token_id": ids["<|image_pad|>"],
        "video_token_id": ids["<|video_pad|>"],
        "vision_start_token_id": ids["<|vision_start|>"],
        "vision_end_token_id": ids["<|vision_end|>"],
    }
    raw["text_config"] |= {
        "bos_token_id": ids["<|endoftext|>"],
        "eos_token_id": ids["<|im_end|>"],
        "pad_token_id": ids["<|endoftext|>"],
    }
    folder = ctx.root / "qwen3-vl-4b-random"
    Qwen3VLConfig(**raw).save_pretrained(folder)
    tok.save_pretrained(folder)
    AutoImageProcessor.from_pretrained(tiny_dir).save_pretrained(folder)
    ctx.folder = folder
    return folder


def lora_config(ctx: Context) -> TrainConfig:
    """`train_config` with `model.backbone.lora` on and gradient checkpointing: one-card post-training."""
    tcfg = train_config(ctx)
    bb = tcfg.model.backbone
    lora = replace(bb.lora, enabled=True)
    model = replace(tcfg.model, backbone=replace(bb, lora=lora, gradient_checkpointing=True))
    return replace(tcfg, model=model)


def train_config(ctx: Context) -> TrainConfig:
    """The preset with its backbone at `vlm_folder` (sdpa), micro-batch = --batch on one rank."""
    if ctx.tcfg is None:
        base = get_train_preset(ctx.scale.preset)
        bb = replace(base.model.backbone, model_id=str(vlm_folder(ctx)), attn_implementation="sdpa")
        model = replace(base.model, backbone=bb)
        if ctx.scale.depth is not None:
            model = replace(
                model, dit=replace(model.dit, num_layers=min(ctx.scale.depth, model.dit.num_layers))
            )
        ctx.tcfg = replace(base, model=model, batch_size=ctx.scale.batch, grad_accum=1)
    return ctx.tcfg


def build_ervla(ctx: Context, dtype: str, tcfg: TrainConfig | None = None) -> ERVLA:
    """ERVLA on the device: the VLM random-initialized from its config directly there (in `dtype`), then
    what `VLMBackbone.from_pretrained` does after loading weights (ERVLA's tokens, their embedding rows,
    patch convs as matmuls), the heads built as `ERVLA.from_pretrained` builds them (default dtype).
    tcfg: the train config whose model is built (default `train_config`)."""
    from transformers import AutoModelForImageTextToText, AutoTokenizer

    from ervla.model.vlm.adapters import load_config

    mcfg = (tcfg or train_config(ctx)).model
    bb_cfg = replace(mcfg.backbone, torch_dtype=dtype)
    folder = vlm_folder(ctx)
    tok = AutoTokenizer.from_pretrained(folder)
    torch.manual_seed(0)
    with torch.device(ctx.device):
        vlm = AutoModelForImageTextToText.from_config(
            load_config(str(folder)), dtype=getattr(torch, dtype), attn_implementation="sdpa"
        )
        n_base = len(tok)
        init_new_token_rows(vlm, tok, add_special_tokens(tok, bb_cfg.action_horizon), n_base)
        patch_convs_as_linear(vlm)
        backbone = VLMBackbone(vlm, tok, bb_cfg).eval()
        model = ERVLA(replace(mcfg, backbone=bb_cfg), backbone)
    return model


def inference_model(ctx: Context) -> ERVLA:
    """The bf16 model of the inference rows (built by the `build` check)."""
    if "build" in ctx.errors:
        raise RuntimeError(f"the inference model was not built: {ctx.errors['build']}")
    if ctx.infer_model is None:
        ctx.infer_model = build_ervla(ctx, "bfloat16")
        # greedy decoding of a random model picks among all 151,936 head rows; zero those no stand-in token
        # uses (tied: the embedding rows too, never looked up) so the CoT it writes decodes and re-tokenizes
        emb = ctx.infer_model.backbone.vlm.get_input_embeddings().weight
        with torch.no_grad():
            emb[len(ctx.infer_model.backbone.tokenizer) :] = 0
    return ctx.infer_model


def release(ctx: Context, what: str) -> None:
    """Drop a model (and its optimizer) so the next one fits on the card."""
    if what == "infer":
        ctx.infer_model = None
    else:
        ctx.train_model = ctx.optimizer = None
    gc.collect()
    if ctx.cuda:
        torch.cuda.empty_cache()


def _sync(ctx: Context) -> None:
    if ctx.cuda:
        torch.cuda.synchronize()


def _reset_peak(ctx: Context) -> None:
    if ctx.cuda:
        torch.cuda.reset_peak_memory_stats()


def _peak(ctx: Context) -> float | str:
    return float(torch.cuda.max_memory_allocated()) if ctx.cuda else "skipped (no CUDA)"


def timed(ctx: Context, fn: Callable[[], Any], rounds: int, soft_s: float) -> tuple[list[float], list[Any]]:
    """One untimed warm-up call, then up to `rounds` timed calls while under `soft_s` seconds."""
    fn()
    _sync(ctx)
    _reset_peak(ctx)
    times, outs = [], []
    start = time.perf_counter()
    while len(times) < rounds and (not times or time.perf_counter() - start < soft_s):
        t0 = time.perf_counter()
        outs.append(fn())
        _sync(ctx)
        times.append(time.perf_counter() - t0)
    return times, outs


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95))


# ---------------------------------------------------------------------------------------------------------
# inference rows


def image_side(cfg: ERVLAConfig) -> int:
    """The largest square at the preset's pixel cap that fills whole merged patches (32 px on Qwen3-VL),
    so the image-token count is the one `ervla plan` computes (90,000 pixels -> 288 px, 81 tokens)."""
    return int(cfg.processor.max_image_pixels**0.5) // 32 * 32


def observation(cfg: ERVLAConfig) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    side = image_side(cfg)
    images = {v: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for v in VIEWS}
    return {"images": images, "instruction": INSTRUCTION, "state": rng.normal(size=STATE_DIM)}


def policy(ctx: Context, mode: str) -> ErvlaPolicy:
    model = inference_model(ctx)
    processor = ErvlaProcessor.for_backbone(model.backbone, model.cfg.processor_config())
    n = ctx.scale.cot_tokens
    cfg = PolicyConfig(mode=mode, seed=0, max_cot_tokens=max(n, 1), min_cot_tokens=n if mode == "cot" else 0)
    return ErvlaPolicy(model, processor, synthetic_stats(ACTION_DIM, STATE_DIM), cfg=cfg, device=ctx.device)


def check_build(ctx: Context) -> Row:
    t0 = time.perf_counter()
    try:
        model = inference_model(ctx)
    except Exception as e:
        ctx.errors["build"] = f"{type(e).__name__}: {e}"
        raise
    _sync(ctx)
    dt = time.perf_counter() - t0
    n = sum(p.numel() for p in model.parameters())
    n_vlm, n_heads = count_parameters(train_config(ctx).model)
    bb, dit = model.backbone, model.cfg.dit
    note = (
        f"{n / 1e9:.3f} B params vs plan {(n_vlm + n_heads) / 1e9:.3f} B (ratio = measured/plan); VLM "
        f"{bb.num_layers} x {bb.hidden_size}, DiT {dit.num_layers} x {dit.hidden_size}, "
        f"T={model.cfg.horizon}, bf16 backbone on {ctx.device.type}"
    )
    peak = float(torch.cuda.memory_allocated()) if ctx.cuda else "skipped (no CUDA)"
    return Row("build", median_s=dt, peak=peak, plan=float(n_vlm + n_heads), ratio=n / (n_vlm + n_heads),
               note=note)  # fmt: skip


def _latency_row(ctx: Context, name: str, pol: ErvlaPolicy, rounds: int, soft_s: float) -> Row:
    obs = observation(pol.model.cfg)
    times, outs = timed(ctx, lambda: pol.infer(obs), rounds, soft_s)
    row = Row(name, median_s=statistics.median(times), p95_s=p95(times), peak=_peak(ctx))
    sample = {"images": obs["images"], "instruction": obs["instruction"]}
    if pol.cfg.mode == "no_cot":
        n_prompt = int(pol.processor([sample], train=False)["input_ids"].shape[1])
        row.tokens_s = n_prompt / row.median_s
        row.note = f"{len(times)} calls; tok/s: /no_cot prompt of {n_prompt} tokens (prefill + Euler steps)"
    else:
        gen = statistics.median(o["timing"]["cot"] for o in outs)
        cot = outs[-1]["cot"] or ""
        n_tok = len(pol.processor.tokenizer(cot, add_special_tokens=False)["input_ids"])
        row.tokens_s = ctx.scale.cot_tokens / gen
        act = statistics.median(o["timing"]["act"] for o in outs)
        row.note = (
            f"{len(times)} calls; {ctx.scale.cot_tokens} CoT tokens forced (re-tokenized {n_tok}), "
            f"generation {gen * 1e3:.0f} ms + act {act * 1e3:.0f} ms; tok/s: CoT decoding"
        )
    return row


def check_no_cot(ctx: Context, limit_s: float) -> Row:
    row = _latency_row(ctx, "no_cot", policy(ctx, "no_cot"), ctx.scale.no_cot_rounds, limit_s / 2)
    ctx.sdpa_no_cot_s = row.median_s
    return row


def check_cot(ctx: Context, limit_s: float) -> Row:
    return _latency_row(ctx, "cot", policy(ctx, "cot"), ctx.scale.cot_rounds, limit_s / 2)


def check_flash(ctx: Context, limit_s: float) -> Row:
    if not ctx.cuda:
        return Row("flash_attn", status="skipped (no CUDA)")
    from transformers.utils import is_flash_attn_2_available

    if not is_flash_attn_2_available():
        return Row("flash_attn", status="skipped (flash_attn not installed)")
    pol = policy(ctx, "no_cot")
    vlm = pol.model.backbone.vlm
    vlm.set_attn_implementation("flash_attention_2")
    try:
        row = _latency_row(ctx, "flash_attn", pol, ctx.scale.no_cot_rounds, limit_s / 2)
    finally:
        vlm.set_attn_implementation("sdpa")
    if ctx.sdpa_no_cot_s:
        row.note = (
            f"no_cot with flash_attention_2: x{ctx.sdpa_no_cot_s / row.median_s:.2f} the sdpa speed; "
            + (row.note)
        )
    return row


# ---------------------------------------------------------------------------------------------------------
# training rows


@dataclass
class TrainBatch:
    """One micro-batch as the trainer feeds the model."""

    inputs: dict[str, torch.Tensor]  # ErvlaProcessor output on the device
    state: torch.Tensor  # (B, state_dim) normalized, padded
    actions: torch.Tensor  # (B, T, action_dim)
    mask: torch.Tensor  # (B, T, action_dim) bool, the first ACTION_DIM dims real
    tokens: int  # B x S VLM tokens
    labelled: float  # labelled (CoT) tokens per sample, as `_lm_loss` counts them


def train_batch(ctx: Context, model: ERVLA) -> TrainBatch:
    cfg = model.cfg
    proc = ErvlaProcessor.for_backbone(model.backbone, cfg.processor_config())
    tok = proc.tokenizer
    ids = tok(COT_SEED * (1 + ctx.scale.cot_tokens // 8), add_special_tokens=False)["input_ids"]
    cot = tok.decode(ids[: ctx.scale.cot_tokens]).strip()
    obs = observation(cfg)
    samples = [
        {"images": obs["images"], "instruction": INSTRUCTION, "cot_text": cot, "force_cot": True}
        for _ in range(ctx.scale.batch)
    ]
    inputs = proc(samples, train=True, rng=random.Random(0))
    B, S = inputs["input_ids"].shape
    gen = torch.Generator().manual_seed(0)
    T, D = cfg.horizon, cfg.action_dim
    mask = torch.zeros(B, T, D, dtype=torch.bool)
    mask[:, :, :ACTION_DIM] = True
    labelled = float((inputs["labels"][:, 1:] != -100).sum()) / B
    dev = ctx.device
    return TrainBatch(
        {k: v.to(dev) for k, v in inputs.items()},
        torch.randn(B, cfg.backbone.state_dim, generator=gen).to(dev),
        torch.randn(B, T, D, generator=gen).to(dev),
        mask.to(dev),
        B * S,
        labelled,
    )


def plan_of(ctx: Context, batch: TrainBatch, tcfg: TrainConfig | None = None) -> Plan:
    """`ervla plan` for this batch: ddp on 1 GPU, its token count split as the planner splits it."""
    tcfg = tcfg or train_config(ctx)
    cfg = tcfg.model
    img_tok = (image_side(cfg) // 32) ** 2  # per view (patch 16, merge 2)
    sample_tokens = batch.tokens // ctx.scale.batch
    text = sample_tokens - len(VIEWS) * img_tok - cfg.horizon
    args = PlanArgs(preset=ctx.scale.preset, gpus=1, strategy="ddp", views=len(VIEWS), text_tokens=text,
                    label_tokens=round(batch.labelled))  # fmt: skip
    return plan_for(tcfg, args)


def training_model(ctx: Context) -> ERVLA:
    """fp32 master weights (the trainer under mixed_precision bf16) + AdamW when the planner says it fits."""
    if ctx.train_model is None:
        release(ctx, "infer")
        ctx.train_model = build_ervla(ctx, "float32").train()
        ctx.optimizer = None
        if use_optimizer(ctx, plan_of(ctx, train_batch(ctx, ctx.train_model))):
            ctx.optimizer = torch.optim.AdamW(ctx.train_model.parameters(), lr=1e-5)
    return ctx.train_model


def use_optimizer(ctx: Context, plan: Plan) -> bool:
    """AdamW steps on CPU always; on the GPU when the planner's checkpointed total fits the card."""
    if not ctx.cuda:
        return True
    return plan.total_ckpt <= FIT_MARGIN * torch.cuda.get_device_properties(ctx.device).total_memory


def step(ctx: Context, model: torch.nn.Module, batch: TrainBatch) -> float:
    """The trainer's micro-step: bf16 autocast forward (full loss), backward, AdamW step when held."""
    with torch.autocast(ctx.device.type, dtype=torch.bfloat16):
        losses = model(batch.inputs, batch.state, batch.actions, batch.mask,
                       generator=torch.Generator().manual_seed(0))  # fmt: skip
    loss = losses["loss"]
    if not torch.isfinite(loss):
        terms = {k: float(v.detach()) for k, v in losses.items()}
        raise FloatingPointError(f"non-finite loss: {terms}")
    loss.backward()
    if ctx.optimizer is not None:
        ctx.optimizer.step()
    if ctx.optimizer is not None:
        ctx.optimizer.zero_grad(set_to_none=True)
    else:
        model.zero_grad(set_to_none=True)
    return float(loss.detach())


def _train_row(
    ctx: Context, name: str, model: torch.nn.Module, ckpt: bool, soft_s: float, note: str,
    tcfg: TrainConfig | None = None,
) -> Row:  # fmt: skip
    batch = train_batch(ctx, ctx.train_model)
    plan = plan_of(ctx, batch, tcfg)
    times, losses = timed(ctx, lambda: step(ctx, model, batch), ctx.scale.train_steps, soft_s)
    planned = plan.total_ckpt if ckpt else plan.total
    if ctx.optimizer is None:
        planned -= plan.optim
    peak = _peak(ctx)
    med = statistics.median(times)
    opt = (
        "AdamW step"
        if ctx.optimizer is not None
        else "no optimizer step (AdamW state does not fit: plan w/o optim)"
    )
    return Row(
        name,
        median_s=med,
        p95_s=p95(times),
        peak=peak,
        plan=planned,
        ratio=peak / planned if isinstance(peak, float) else "skipped (no CUDA)",
        tokens_s=batch.tokens / med,
        note=f"{note}; B={ctx.scale.batch}, {batch.tokens} tokens ({batch.labelled:.0f} labelled/sample), "
        f"{len(times)} steps, loss {losses[-1]:.3f}; {opt}; plan: ddp, 1 GPU",
    )


def check_train(ctx: Context, limit_s: float) -> Row:
    model = training_model(ctx)
    model.backbone.set_gradient_checkpointing(False)
    return _train_row(ctx, "train", model, False, limit_s / 2, "fp32 master weights, bf16 autocast")


def check_train_ckpt(ctx: Context, limit_s: float) -> Row:
    model = training_model(ctx)
    model.backbone.set_gradient_checkpointing(True)
    return _train_row(ctx, "train_ckpt", model, True, limit_s / 2, "per-layer gradient checkpointing")


def check_fsdp(ctx: Context, limit_s: float) -> Row:
    import torch.distributed as dist
    from torch.distributed.fsdp import fully_shard

    model = training_model(ctx)
    model.backbone.set_gradient_checkpointing(True)
    had_optimizer = ctx.optimizer is not None
    ctx.optimizer = None  # its state belongs to the unsharded parameters
    gc.collect()
    store = dist.FileStore(str(ctx.root / "fsdp_store"), 1)
    kwargs = {"device_id": ctx.device} if ctx.cuda else {}
    dist.init_process_group("nccl" if ctx.cuda else "gloo", store=store, rank=0, world_size=1, **kwargs)
    try:
        # one group per VLM decoder layer, vision block and DiT block, then the rest: the FSDP2 recipe. One
        # group over the whole model (the trainer's CPU path) would hold a second, unsharded copy of every
        # weight during the step on a single rank (20 GB in fp32 at 5.1B)
        vlm = model.backbone.vlm
        visual = getattr(getattr(vlm, "model", vlm), "visual", None)
        groups = [*text_decoder_layers(vlm), *getattr(visual, "blocks", []), *model.dit.blocks]
        for module in groups:
            fully_shard(module)
        fully_shard(model)
        if had_optimizer:
            ctx.optimizer = torch.optim.AdamW(model.parameters(), lr=1e-5)
        backend = dist.get_backend()
        what = f"FSDP2 fully_shard ({len(groups)} layer groups + root), world size 1 ({backend})"
        row = _train_row(ctx, "fsdp", model, True, limit_s / 2, what)
    finally:
        dist.destroy_process_group()
        release(ctx, "train")  # sharded parameters: no later check may reuse them
    return row


def check_lora(ctx: Context, limit_s: float) -> Row:
    """One post-training step with `model.backbone.lora` (issue 31: the 4B model on one 24 GB card): the
    bf16 base frozen, adapters + token rows + control params + DiT + choice head in fp32 with AdamW, per-layer
    checkpointing; peak memory against `ervla plan`'s LoRA figure for the same batch."""
    from ervla.train.build import trained_in_fp32

    release(ctx, "train")
    tcfg = lora_config(ctx)
    model = build_ervla(ctx, "bfloat16", tcfg)
    model.backbone.apply_freeze()  # injects the adapters and freezes the base
    trained_in_fp32(model)
    model.backbone.set_gradient_checkpointing(True)
    ctx.train_model = model.train()
    ctx.optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)
    n = sum(p.numel() for p in model.parameters() if p.requires_grad)
    what = f"LoRA: bf16 base frozen, {n / 1e6:.1f}M trained in fp32, checkpointing"
    try:
        return _train_row(ctx, "lora", model, True, limit_s / 2, what, tcfg)
    finally:
        release(ctx, "train")


# the rows in order; limits on an H100 (their sum + STARTUP_S <= TOTAL_LIMIT_S, asserted below):
CHECKS = (
    # 5.1B random init on the device in bf16 + the stand-in tokenizer: ~20 s expected
    CheckSpec("build", 75.0, 20.0, lambda ctx, lim: check_build(ctx)),
    # one 4B backbone pass (~150 tokens) + 10 DiT Euler steps: ~50 ms a call, 20 calls: ~5 s
    CheckSpec("no_cot", 30.0, 5.0, check_no_cot),
    # 256 greedy tokens at ~25 ms each + the act pass: ~7 s a call, warm-up + 4 calls: ~40 s
    CheckSpec("cot", 70.0, 40.0, check_cot),
    # as no_cot with flash_attention_2: ~5 s (skipped without flash-attn)
    CheckSpec("flash_attn", 25.0, 5.0, check_flash),
    # fp32 build (~20 s) + warm-up + 3 steps of ~1 s: ~30 s
    CheckSpec("train", 75.0, 30.0, check_train),
    # warm-up + 3 checkpointed steps of ~1.3 s: ~10 s
    CheckSpec("train_ckpt", 50.0, 10.0, check_train_ckpt),
    # fully_shard + warm-up + 3 steps: ~20 s
    CheckSpec("fsdp", 55.0, 20.0, check_fsdp),
    # bf16 build (~20 s) + adapters + warm-up + 3 checkpointed steps: ~30 s
    CheckSpec("lora", 55.0, 30.0, check_lora),
)
assert sum(c.limit_s for c in CHECKS) + STARTUP_S <= TOTAL_LIMIT_S, "the checks' limits exceed 8 minutes"
CHECK_NAMES = tuple(c.name for c in CHECKS)


# ---------------------------------------------------------------------------------------------------------
# running and the table


@contextlib.contextmanager
def hard_limit(seconds: float) -> Iterator[None]:
    """Raise CheckTimeout in the main thread after `seconds` (SIGALRM; a no-op where it does not exist)."""
    if not hasattr(signal, "SIGALRM"):
        yield
        return

    def fire(signum: int, frame: Any) -> None:
        raise CheckTimeout(f"ran past its limit of {seconds:.0f} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_check(ctx: Context, spec: CheckSpec, limit_s: float) -> Row:
    """One isolated check: an exception (or the limit) becomes a FAILED row with its error."""
    logger.info("check %s (limit %.0f s, ~%.0f s on an H100)", spec.name, limit_s, spec.expected_s)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")  # every occurrence, so the note can count them
        try:
            with hard_limit(limit_s):
                if spec.name in ctx.fail:
                    raise RuntimeError(f"injected failure (--fail {spec.name})")
                row = spec.run(ctx, limit_s)
        except Exception as e:  # every check is isolated: report it, clean up, go on
            logger.error("check %s failed:\n%s", spec.name, traceback.format_exc())
            if ctx.cuda:
                torch.cuda.empty_cache()
            row = Row(spec.name, status="FAILED", note=f"{type(e).__name__}: {e}".splitlines()[0][:300])
    row.note = "; ".join(filter(None, [row.note, dtype_warnings(caught)]))
    logger.info("check %s: %s in %.1f s", spec.name, row.status, time.perf_counter() - t0)
    return row


def dtype_warnings(caught: list[warnings.WarningMessage]) -> str:
    """Dtype-mismatch warnings of a check (a bf16 path that silently falls back to a slow kernel), counted
    per distinct message and place, for the row's note; the others go to the log."""
    found: dict[str, int] = {}
    for w in caught:
        text = str(w.message)
        if "dtype" in text.lower():
            key = f"{text.split('(Triggered')[0].strip()[:90]} [{Path(w.filename).name}:{w.lineno}]"
            found[key] = found.get(key, 0) + 1
        else:
            logger.debug("warning: %s (%s:%d)", text, w.filename, w.lineno)
    for key, n in found.items():
        logger.warning("%d x %s", n, key)
    return "; ".join(f"{n} x warning {key}" for key, n in found.items())


def _ms(s: float | None) -> str:
    return "-" if s is None else f"{s * 1e3:.1f} ms"


def _mem(b: float | str | None, build: bool = False) -> str:
    if b is None or isinstance(b, str):
        return b or "-"
    return f"{b / 1e9:.3f} B" if build else f"{b / GIB:.2f} GiB"


def table(rows: list[Row]) -> str:
    head = ("check", "status", "median", "p95", "peak mem", "plan", "peak/plan", "tokens/s", "note")
    cells = []
    for r in rows:
        ratio = r.ratio if isinstance(r.ratio, str) or r.ratio is None else f"{r.ratio:.2f}"
        cells.append((
            r.check, r.status, _ms(r.median_s), _ms(r.p95_s), _mem(r.peak), _mem(r.plan, r.check == "build"),
            ratio or "-", "-" if r.tokens_s is None else f"{r.tokens_s:,.0f}", r.note,
        ))  # fmt: skip
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(head[:-1])]
    line = lambda c: "  ".join(x.ljust(w) for x, w in zip(c, widths, strict=False)) + "  " + c[-1]  # noqa: E731
    return "\n".join([line(head), line((*("-" * w for w in widths), "-" * 4)), *map(line, cells)])


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--tiny", action="store_true", help="the tiny config on CPU (seconds; what the suite runs)"
    )
    ap.add_argument("--preset", default=None, help="train preset (default libero-post; --tiny: debug-cpu)")
    ap.add_argument("--batch", type=int, default=None, help="training micro-batch (default 2)")
    ap.add_argument("--cot-tokens", type=int, default=None, help="forced CoT length (default 256; tiny 16)")
    ap.add_argument("--checks", default=",".join(CHECK_NAMES), help=f"comma list of {', '.join(CHECK_NAMES)}")
    ap.add_argument("--fail", default="", help="comma list of checks that raise on purpose (tests exit 1)")
    ap.add_argument("--device", default=None, help="default cuda when available (--tiny: cpu)")
    depth_help = "cap VLM and DiT depth (a CPU dry run of the 4B widths: --depth 2 --device cpu)"
    ap.add_argument("--depth", type=int, default=None, help=depth_help)
    args = ap.parse_args(argv)
    for opt in ("checks", "fail"):
        unknown = sorted(set(filter(None, getattr(args, opt).split(","))) - set(CHECK_NAMES))
        if unknown:
            ap.error(f"--{opt}: unknown checks {unknown}; choose from {list(CHECK_NAMES)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)  # fmt: skip
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    hf_logging.set_verbosity_error()
    if args.tiny:
        torch.set_num_threads(1)
        scale = Scale(True, args.preset or "debug-cpu", args.batch or 2, args.cot_tokens or 16, 5, 2, 2, 10.0)
        device = torch.device(args.device or "cpu")
    else:
        scale = Scale(False, args.preset or "libero-post", args.batch or 2, args.cot_tokens or 256, 20, 4, 3,
                      10.0 if args.depth else 1.0, args.depth)  # fmt: skip
        device = torch.device(args.device or ("cuda:0" if torch.cuda.is_available() else "cpu"))
        if device.type != "cuda" and args.device is None:
            logger.error("no CUDA device: the 4B check needs a GPU; run with --tiny on a CPU")
            return 2
    if device.type == "cuda":
        torch.cuda.set_device(device)
    selected = set(args.checks.split(","))
    rows: list[Row] = []
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        ctx = Context(scale, device, Path(tmp), frozenset(filter(None, args.fail.split(","))))
        for spec in CHECKS:
            left = scale.limit_factor * (TOTAL_LIMIT_S - STARTUP_S) - (time.perf_counter() - start)
            if spec.name not in selected:
                rows.append(Row(spec.name, status="skipped (not selected)"))
            elif left < 5:
                rows.append(Row(spec.name, status="skipped (time budget)", note=f"{left:.0f} s left"))
            else:
                rows.append(run_check(ctx, spec, min(spec.limit_s * scale.limit_factor, left)))
    gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    model = "tiny config" if scale.tiny else "Qwen3-VL-4B architecture (random init)"
    if scale.depth is not None:
        model += f", depth capped at {scale.depth} (a dry run, not the paper's scale)"
    print(
        f"gpu_check: {model}, preset {scale.preset}, device {gpu}, torch {torch.__version__}, "
        f"{time.perf_counter() - start:.0f} s"
    )
    print(table(rows))
    failed = [r.check for r in rows if r.status == "FAILED"]
    if failed:
        print(f"FAILED: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
