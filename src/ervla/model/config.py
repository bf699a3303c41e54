"""ERVLAConfig: the whole model's typed configuration, and named presets that mirror the paper.

Every ablation of the paper's tables is one field of `ERVLAConfig`, read in one place:
  choice                -> `ERVLA.__init__` (no choice head, no L_choice / L_score)     "No Choice"
  knowledge_truncation  -> `ERVLA.dit_context` (DiT sees [0, m_cond) or the whole cache) "No Knowl. Trunc."
  knowledge_insulation  -> `ERVLA.dit_context` (cache detached before the DiT)          "+ Knowl. Insul."
  cot                   -> `ERVLAConfig.processor_config` (p_cot forced to 0: no CoT text, no CoT labels)
  p_cot                 -> `processor.p_cot` (reasoning dropout, read by the processor)
  cot field ablation    -> `processor.cot_fields`
Not in the paper: `readout` (a position-keeping image readout for the heads, a CPU-scale lever) and
`loss_weights.goal` / `goal_head` (an auxiliary grasp-goal regression, `ervla.model.ervla.goal_head`).
The component configs live beside their modules (`DiTConfig` in dit.py, ...) and are re-exported here.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from ervla.data.normalize import PAD_WIDTH
from ervla.io_utils import atomic_write_text
from ervla.model.ervla.choice import ChoiceConfig
from ervla.model.ervla.dit import DiTConfig
from ervla.model.ervla.flow import FlowConfig
from ervla.model.ervla.goal_head import GoalHeadConfig
from ervla.model.ervla.readout import ReadoutConfig
from ervla.model.vlm.backbone import BackboneConfig
from ervla.model.vlm.processor import ProcessorConfig

__all__ = [
    "PRESETS",
    "BackboneConfig",
    "ChoiceConfig",
    "DiTConfig",
    "ERVLAConfig",
    "FastConfig",
    "FlowConfig",
    "LossWeights",
    "ProcessorConfig",
    "ReadoutConfig",
    "get_preset",
]

CONFIG_FORMAT = "ervla.model_config/1"  # version tag of the saved config JSON


@dataclass(frozen=True)
class LossWeights:
    """L = vlm * L_vlm + flow * L_flow + choice * L_choice + score * L_score (Sec. 2.3; values not given),
    + goal * L_goal where the optional grasp-goal head is on (`ervla.model.ervla.goal_head`)."""

    vlm: float = 1.0  # CoT token cross-entropy
    flow: float = 1.0  # rectified-flow velocity MSE of the DiT
    choice: float = 1.0  # best-of-N masked MAE of the choice branch
    score: float = 1.0  # MSE of the scores to the detached candidate errors
    goal: float = 0.0  # grasp-goal MSE of the goal head (not in the paper; 0 = no goal head at all)

    def __post_init__(self) -> None:
        for name, value in dataclasses.asdict(self).items():
            if value < 0:
                raise ValueError(f"loss_weights.{name}={value}; loss weights must be >= 0")


@dataclass(frozen=True)
class FastConfig:
    """FAST action tokens of the autoregressive CoT+FAST baseline (`model_type="ar_fast"`,
    ervla.model.ar_fast.model)."""

    scale: float = 10.0  # DCT coefficients x scale, then rounded (FAST default 10)
    vocab_size: int = 1024  # BPE vocabulary = number of <fast_i> tokens added to the VLM (FAST: 1024)
    tokenizer_path: str | None = None  # a fitted FastTokenizer JSON; None = fit on generic smooth chunks
    fit_chunks: int = 1024  # size of that generic fitting corpus (ervla.model.ar_fast.fast.smooth_chunks)
    max_action_tokens: int = 256  # generation cap for the action tokens (then decode pads / truncates)

    def __post_init__(self) -> None:
        if self.scale <= 0 or self.vocab_size < 2 or self.max_action_tokens < 1 or self.fit_chunks < 1:
            raise ValueError(f"invalid FastConfig {self}: scale > 0, vocab_size >= 2, counts >= 1")


@dataclass(frozen=True)
class ERVLAConfig:
    """The ERVLA model: backbone + processor + DiT + choice branch, losses and ablation switches."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)  # VLM, horizon T, state width
    processor: ProcessorConfig = field(default_factory=ProcessorConfig)  # prompt, CoT fields, p_cot
    dit: DiTConfig = field(default_factory=DiTConfig)  # DiT action expert sizes
    choice_head: ChoiceConfig = field(default_factory=ChoiceConfig)  # N candidates, head widths
    flow: FlowConfig = field(default_factory=FlowConfig)  # time distribution, Euler steps
    loss_weights: LossWeights = field(default_factory=LossWeights)  # lambda_* of the total loss
    action_dim: int = PAD_WIDTH  # padded action width D (paper: 60, shared across embodiments)
    choice: bool = True  # the choice branch (ablation "No Choice": False)
    knowledge_truncation: bool = True  # DiT reads only the semantic-prefix cache [0, m_cond)
    knowledge_insulation: bool = False  # detach the cache before the DiT (paper: off, end-to-end)
    cot: bool = True  # any CoT supervision at all; False = every sample /no_cot, no CoT labels
    # "ervla" = this model; "ar_fast" = the autoregressive CoT+FAST baseline
    # (ervla.model.ar_fast.model.ARFast), which uses backbone / processor / action_dim / cot / fast and
    # ignores the DiT / choice / flow / loss weights
    model_type: Literal["ervla", "ar_fast"] = "ervla"
    fast: FastConfig = field(default_factory=FastConfig)  # FAST tokenizer of model_type="ar_fast"
    # an image readout for the heads besides the VLM (ervla.model.ervla.readout; the paper's model: kind
    # "none")
    readout: ReadoutConfig = field(default_factory=ReadoutConfig)
    # the grasp-goal head's size (ervla.model.ervla.goal_head; not in the paper): built only when
    # loss_weights.goal > 0, and trained on data.sample.goal's targets
    goal_head: GoalHeadConfig = field(default_factory=GoalHeadConfig)

    def __post_init__(self) -> None:
        if self.model_type not in ("ervla", "ar_fast"):
            raise ValueError(f"model_type={self.model_type!r}; use 'ervla' or 'ar_fast'")
        if self.readout.kind != "none" and not self.processor.views:
            raise ValueError(
                f"readout.kind={self.readout.kind!r} needs a fixed camera order: set processor.views"
            )
        if self.action_dim < 1:
            raise ValueError(f"action_dim={self.action_dim}; it must be >= 1 (paper: 60)")
        if self.model_type == "ar_fast" and self.loss_weights.goal > 0:
            raise ValueError(
                f"loss_weights.goal={self.loss_weights.goal} with model_type='ar_fast': the AR baseline has "
                "no goal head; set it to 0"
            )
        if self.model_type == "ar_fast" and self.backbone.lora.enabled:
            # its 1024 <fast_i> tokens are rows added to the embedding table after the backbone is built:
            # LoRA's frozen table would keep them at their initial mean row (only ERVLA's own tokens have
            # a trainable delta, ervla.model.vlm.lora)
            raise ValueError(
                "model.backbone.lora.enabled with model_type='ar_fast': its FAST action tokens would stay "
                "frozen at their initial rows; fine-tune the AR baseline without LoRA"
            )

    @property
    def horizon(self) -> int:
        """T, the action chunk length (one <a_i> query per step)."""
        return self.backbone.action_horizon

    def processor_config(self) -> ProcessorConfig:
        """The ProcessorConfig the data pipeline must use: `cot=False` forces p_cot = 0."""
        return self.processor if self.cot else replace(self.processor, p_cot=0.0)

    # ---- persistence: a plain, versioned JSON of every field (the resolved config of a checkpoint) ----

    def to_dict(self) -> dict[str, Any]:
        return {"format": CONFIG_FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ERVLAConfig:
        d = dict(d)
        fmt = d.pop("format", CONFIG_FORMAT)
        if fmt != CONFIG_FORMAT:
            raise ValueError(f"config format {fmt!r} is not {CONFIG_FORMAT!r}; this ervla cannot read it")
        return _build(cls, d, "config")

    def save(self, path: str | os.PathLike) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | os.PathLike) -> ERVLAConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))


def _build(tp: type, d: Mapping[str, Any], where: str) -> Any:
    """Nested dict -> frozen dataclass `tp` (all of ours have defaults); lists become tuples; unknown keys
    are an error, missing keys take the default (a config saved before a field was added still loads)."""
    fields = {f.name for f in dataclasses.fields(tp)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown} for {tp.__name__}; known: {sorted(fields)}")
    defaults = tp()
    kwargs = {}
    for name, value in d.items():
        default = getattr(defaults, name)
        if dataclasses.is_dataclass(default) and isinstance(value, Mapping):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        else:
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return tp(**kwargs)


# ---------------------------------------------------------------------------------------------------------
# presets


def pretrain_mixture(**overrides: Any) -> ERVLAConfig:
    """Appendix C, large-scale pre-training: Qwen3-VL-4B, T = 30, 60-d actions/states, N = 5, 36-layer DiT,
    p_cot = 0.5, all four CoT groups; full ERVLA (choice + truncation, end-to-end)."""
    base = ERVLAConfig(
        backbone=BackboneConfig(model_id="Qwen/Qwen3-VL-4B-Instruct", action_horizon=30, state_dim=PAD_WIDTH),
        processor=ProcessorConfig(p_cot=0.5, max_image_pixels=90_000),
        dit=DiTConfig(num_layers=36),  # one block per Qwen3-VL-4B layer; width 1024, 8 x 128 heads
        choice_head=ChoiceConfig(num_choices=5),
        action_dim=PAD_WIDTH,
    )
    return replace(base, **overrides)


# where `make demo` (ervla.experiments.demo, out=runs/demo) builds the tiny random backbone the debug-cpu
# preset uses
TINY_BACKBONE_DIR = "runs/demo/tiny-backbone"


def tiny(**overrides: Any) -> ERVLAConfig:
    """CPU tests / debug runs on the tiny random Qwen3-VL of `ervla.model.vlm.tiny` (2 layers, 2 x 32 KV
    heads): T = 4, 60-d, N = 5, a 2-block DiT of width 64 whose 2 x 32 heads read the cache as is, float32."""
    base = ERVLAConfig(
        backbone=BackboneConfig(
            model_id=TINY_BACKBONE_DIR,
            action_horizon=4,
            state_dim=PAD_WIDTH,
            torch_dtype="float32",
            attn_implementation="sdpa",
        ),
        # 64 x 64 = 4 image tokens per view (patch 16, merge 2): enough to see where objects are on a CPU
        processor=ProcessorConfig(p_cot=0.5, max_image_pixels=64 * 64),
        dit=DiTConfig(hidden_size=64, num_layers=2, num_heads=2, num_kv_heads=2, head_dim=32),
        choice_head=ChoiceConfig(num_choices=5),
        flow=FlowConfig(num_steps=10),
        action_dim=PAD_WIDTH,
        fast=FastConfig(vocab_size=256, fit_chunks=256, max_action_tokens=64),
    )
    return replace(base, **overrides)


PRESETS: dict[str, Callable[..., ERVLAConfig]] = {"tiny": tiny, "pretrain-mixture": pretrain_mixture}


def get_preset(name: str, **overrides: Any) -> ERVLAConfig:
    """Named preset with top-level field overrides, e.g. get_preset("tiny", choice=False)."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name](**overrides)
