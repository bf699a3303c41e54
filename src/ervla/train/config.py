"""TrainConfig: the whole training run as one frozen, nested, typed config; presets mirror appendix C.

Presets (`get_train_preset`): `debug-cpu` (tiny model, minutes on 2 cores), `libero-post`, `vlabench-post`,
`pretrain-mixture`. Every ablation of the paper is one override of one field (`ABLATIONS`), e.g.
`apply_overrides(cfg, ["model.choice=false"])` (CLI: `--set model.choice=false`). The resolved config is
saved in every checkpoint (`train_config.json`) and read back by `TrainConfig.from_dict`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal, get_type_hints

from ervla.data.corpus import PRETRAIN_MIXTURE_WEIGHTS
from ervla.data.samples import DeltaConfig, SampleConfig
from ervla.model.config import ERVLAConfig, ProcessorConfig, get_preset
from ervla.model.vlm.packing import PackingConfig
from ervla.overrides import OverrideError, apply_overrides  # typed dotted overrides (--set); re-exported

TRAIN_CONFIG_FORMAT = "ervla.train_config/1"  # version tag of train_config.json
Distributed = Literal["auto", "ddp", "fsdp", "deepspeed-zero2", "deepspeed-zero3"]


@dataclass(frozen=True)
class CorpusEntry:
    """One corpus of the mixture."""

    name: str  # label in logs and metrics
    # shard folder (`ervla.data.corpus.write_corpus`) or action-free VQA data (`ervla.data.vqa`: a LLaVA
    # JSON or a folder with vqa.json, trained with the VLM loss only): local path or fsspec URL
    path: str
    weight: float = 1.0  # nominal sampling weight (normalized over the mixture)
    # normalization group: corpora of one embodiment share stats and layout; None = `name` (a validation
    # corpus names its training corpus's embodiment here)
    embodiment: str | None = None


@dataclass(frozen=True)
class PackConfig:
    """Token packing of each drawn micro-batch (`ervla.model.vlm.packing.pack_batch`, first-fit-decreasing).

    FFD runs on the samples of one draw, which is a pure function of (seed, step, rank): packing adds no
    loader state and resume stays exact. There is no row cap (`max_rows`), hence no deferral: a sample
    longer than max_tokens is skipped (counted as `pack/skipped` in the step record)."""

    enabled: bool = False  # pack the training micro-batches (validation stays unpacked)
    max_tokens: int = 17_600  # token budget per packed row (paper: 17,600)
    pad_to_budget: bool = False  # rows exactly max_tokens wide (static shapes) instead of the longest row

    def __post_init__(self) -> None:
        if self.max_tokens < 1:
            raise ValueError(f"data.packing.max_tokens={self.max_tokens}; it must be a positive token count")

    def packing(self) -> PackingConfig | None:
        """The model-side `PackingConfig`, or None when packing is off."""
        if not self.enabled:
            return None
        return PackingConfig(max_tokens=self.max_tokens, pad_to_budget=self.pad_to_budget)


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how they are built."""

    corpora: tuple[CorpusEntry, ...] = ()  # the training mixture
    val_corpora: tuple[CorpusEntry, ...] = ()  # held-out mixture for validation; empty = the training one
    sample: SampleConfig = field(default_factory=SampleConfig)  # chunk, deltas, padding, augmentation
    num_workers: int = 0  # data-loader worker processes per rank (0 = in the training process)
    packing: PackConfig = field(default_factory=PackConfig)  # token packing (off = right-padded batches)
    # decoded parquet row groups kept per loader process (LRU), split evenly over the corpora: a random-
    # access sampler re-reads a group it evicted (learn-cpu's 150 MB corpus: 1.6x faster batches at 512)
    row_group_cache_mib: float = 512.0
    # the rotation format of the corpus state that this recipe's deltas read (vlabench-post: "euler_xyz",
    # Euler targets minus the state's Euler dims); a corpus that records another is refused at train start
    # (`ervla.train.corpus_checks`); None = any
    state_rotation: Literal["axis_angle", "euler_xyz", "quat_xyzw", "rot6d"] | None = None

    def __post_init__(self) -> None:
        if not self.row_group_cache_mib >= 0:
            raise ValueError(
                f"data.row_group_cache_mib={self.row_group_cache_mib}; use MiB >= 0 (0 = keep one group)"
            )


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + linear warmup + cosine decay to min_lr (appendix C)."""

    lr: float = 5e-5  # peak learning rate (paper: 5e-5)
    min_lr: float = 5e-6  # cosine floor at the last step (not given in the paper: 0.1 x peak)
    betas: tuple[float, float] = (0.9, 0.95)  # Adam betas (paper)
    weight_decay: float = 0.1  # decoupled weight decay on matrices (paper); biases / norms / tokens get 0
    eps: float = 1e-8  # Adam epsilon
    warmup_steps: int = 2000  # linear warmup from 0 (paper: 2,000)
    grad_clip: float = 1.0  # global gradient-norm clip (paper: 1.0)
    # EMA of the weights that checkpoints deploy (train/ema.py); 0 = off (the paper does not say)
    ema_decay: float = 0.0
    # the VLM backbone's peak LR as a fraction of `lr` (same schedule), the heads keep `lr`: < 1 moves a
    # pre-trained VLM less while fresh heads learn at full speed (1 = one LR for all, the paper)
    vlm_lr_scale: float = 1.0

    def __post_init__(self) -> None:
        if not self.vlm_lr_scale > 0:
            raise ValueError(
                f"optim.vlm_lr_scale={self.vlm_lr_scale}: use a fraction > 0 of optim.lr (to keep the VLM "
                "fixed, set model.knowledge_insulation=true with model.choice=false, or train LoRA adapters)"
            )


@dataclass(frozen=True)
class CheckpointConfig:
    every: int = 20_000  # steps between checkpoints (paper: 20k pre-training, 10k post-training)
    keep_last: int = 3  # older checkpoints are deleted after a new one is complete


@dataclass(frozen=True)
class ValConfig:
    every: int = 10_000  # steps between validations (paper: 10k); 0 = never
    batches: int = 4  # validation micro-batches per rank (fixed slots: the same samples every time)
    num_steps: int | None = None  # Euler steps of the sampled chunk; None = model.flow.num_steps


@dataclass(frozen=True)
class LogConfig:
    every: int = 10  # steps between scalar logs
    tensorboard: bool = True  # TensorBoard event files under output_dir/logs (rank 0)
    wandb: bool = False  # also log to Weights & Biases (needs `wandb` installed and a login)
    wandb_project: str = "ervla"  # W&B project name
    progress: bool = True  # tqdm bar on rank 0 (the paper disables it in distributed runs)


@dataclass(frozen=True)
class DeployConfig:
    """What the checkpoint's policy does to every chunk by default (written to policy.json; `ervla eval
    --snap-binary/--clip-actions` and `ervla serve` override it). The paper does neither, nor does openpi;
    the CPU recipes (debug-cpu, learn-cpu) keep both, and every report records which was in force."""

    # snap dims the training data only ever held at two values (a gripper's open / close) to the nearer one
    snap_binary: bool = False
    clip_actions: bool = False  # clip chunks to the action limits derived from the training stats
    # the action head the checkpoint acts with by default (policy.json's head; `ervla eval --head`
    # overrides it): "choice" only takes effect where the model has a choice head (model.choice)
    head: Literal["flow", "choice"] = "flow"


CPU_DEPLOY = DeployConfig(snap_binary=True, clip_actions=True)  # the CPU recipes' own (measured with it)
# learn-cpu measured its closed-loop successes with the choice head (docs/results/learning.md)
LEARN_DEPLOY = DeployConfig(snap_binary=True, clip_actions=True, head="choice")


@dataclass(frozen=True)
class TrainConfig:
    """A training run."""

    model: ERVLAConfig = field(default_factory=ERVLAConfig)  # the model and every ablation switch
    data: DataConfig = field(default_factory=DataConfig)  # corpora, mixture, sample construction
    optim: OptimConfig = field(default_factory=OptimConfig)  # AdamW + schedule + clip
    steps: int = 120_000  # optimizer steps (paper pre-training: 120k)
    batch_size: int = 64  # global batch per optimizer step = world_size x micro_batch x grad_accum
    grad_accum: int = 1  # micro-batches accumulated per optimizer step
    mixed_precision: Literal["no", "bf16"] = "bf16"  # autocast precision (paper: bf16)
    distributed: Distributed = "auto"  # "auto" = as launched (accelerate / torchrun); else a shipped config
    cpu: bool = False  # force CPU (gloo) even when an accelerator is present
    seed: int = 0  # fixes init, the sampler, augmentation, CoT dropout and flow noise
    nonfinite: Literal["skip", "raise"] = "skip"  # a NaN/Inf loss or grad norm: skip the update or stop
    output_dir: str = "runs/train"  # checkpoints/, logs/, metrics.jsonl
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)  # interval, keep-last-k
    val: ValConfig = field(default_factory=ValConfig)  # interval and size of validation
    log: LogConfig = field(default_factory=LogConfig)  # TensorBoard, W&B, progress bar
    deploy: DeployConfig = field(default_factory=DeployConfig)  # the policy's chunk post-processing default
    # a pre-trained ERVLA checkpoint (or its run folder) whose weights this run starts from, across a
    # horizon change (`ervla.train.init_from`; optimizer and step start fresh); None = base VLM, fresh heads
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum < 1:
            raise ValueError(
                f"steps={self.steps}, batch_size={self.batch_size}, grad_accum={self.grad_accum}; all >= 1"
            )
        if self.batch_size % self.grad_accum:
            raise ValueError(
                f"batch_size={self.batch_size} is not divisible by grad_accum={self.grad_accum}; "
                "the global batch is world_size x micro_batch x grad_accum"
            )
        # the sample's horizon and width are the model's (`sample_config` fills them): a value given anyway
        # (a train_config.json written before they were derived holds both) must be the model's
        for name, value, where in (
            ("horizon", self.model.horizon, "model.backbone.action_horizon"),
            ("width", self.model.action_dim, "model.action_dim"),
        ):
            given = getattr(self.data.sample, name)
            if given is not None and given != value:
                raise ValueError(
                    f"data.sample.{name}={given} != {where}={value}; set only {where} "
                    f"(data.sample.{name}=None follows it)"
                )

    def sample_config(self) -> SampleConfig:
        """The data pipeline's SampleConfig, created from the model config (as openpi's data config is):
        horizon, width and views are the model's, so the loader and the deployed policy read one value each;
        data.sample holds only what is the data's own (truncation, deltas, augmentation). The image size is
        not the data's at all: the processor resizes each image once, to its adapter's size under
        model.processor.max_image_pixels."""
        # the grasp goal is two switches, the targets (data) and the head (model): one alone does nothing.
        # Checked here, where the data pipeline is derived, not in __post_init__: overrides set one at a time
        goal_data, goal_loss = self.data.sample.goal.enabled, self.model.loss_weights.goal > 0
        if goal_data != goal_loss:
            raise ValueError(
                f"data.sample.goal.gripper_dim={self.data.sample.goal.gripper_dim} but "
                f"model.loss_weights.goal={self.model.loss_weights.goal}: the grasp goal needs both (the "
                "gripper command's action dim, and a weight > 0) or neither"
            )
        s, m = self.data.sample, self.model
        views = s.views if s.views is not None else m.processor.views
        return replace(s, horizon=m.horizon, width=m.action_dim, views=views)

    def micro_batch(self, world_size: int) -> int:
        """Per-rank micro-batch; the global batch must split evenly."""
        per = self.batch_size // self.grad_accum
        if per % world_size:
            raise ValueError(
                f"batch_size={self.batch_size} / grad_accum={self.grad_accum} = {per} does not split over "
                f"{world_size} ranks; choose batch_size divisible by world_size x grad_accum"
            )
        return per // world_size

    def to_dict(self) -> dict[str, Any]:
        return {"format": TRAIN_CONFIG_FORMAT, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        d = dict(d)
        fmt = d.pop("format", TRAIN_CONFIG_FORMAT)
        if fmt != TRAIN_CONFIG_FORMAT:
            raise ValueError(f"train config format {fmt!r} is not {TRAIN_CONFIG_FORMAT!r}")
        _drop_legacy_image_cap(d)
        return _build(cls, d, "train")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _drop_legacy_image_cap(d: dict[str, Any]) -> None:
    """A train_config.json written before the processor owned the image size holds a copy of the cap,
    `data.sample.augment.max_pixels` (None or the model's): drop it, refusing one that contradicts the model
    (such a run trained at another resolution than its processor serves)."""
    augment = ((d.get("data") or {}).get("sample") or {}).get("augment")
    if not isinstance(augment, Mapping) or "max_pixels" not in augment:
        return
    proc = (d.get("model") or {}).get("processor") or {}
    cap = proc.get("max_image_pixels", ProcessorConfig.max_image_pixels)
    old = augment["max_pixels"]
    if old is not None and old != cap:
        raise ValueError(
            f"data.sample.augment.max_pixels={old} != model.processor.max_image_pixels={cap}; the image cap "
            "is model.processor.max_image_pixels alone: remove data.sample.augment.max_pixels"
        )
    sample = dict(d["data"]["sample"])
    sample["augment"] = {k: v for k, v in augment.items() if k != "max_pixels"}
    d["data"] = {**d["data"], "sample": sample}


def _build(tp: type, d: Any, where: str) -> Any:
    """Nested dict -> dataclass `tp` (tuples of dataclasses included); unknown keys are an error."""
    if tp is ERVLAConfig:
        return ERVLAConfig.from_dict(d)
    hints = get_type_hints(tp)
    fields = {f.name for f in dataclasses.fields(tp)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown} for {tp.__name__}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in d.items():
        hint = hints[name]
        args = getattr(hint, "__args__", ())
        if dataclasses.is_dataclass(hint) and isinstance(value, Mapping):
            kwargs[name] = _build(hint, value, f"{where}.{name}")
        elif args and dataclasses.is_dataclass(args[0]) and isinstance(value, list | tuple):
            kwargs[name] = tuple(_build(args[0], v, f"{where}.{name}[{i}]") for i, v in enumerate(value))
        else:
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return tp(**kwargs)


# ---------------------------------------------------------------------------------------------------------
# presets

# the paper's ablations (appendix C) as overrides of the full ERVLA (each one flag)
ABLATIONS: dict[str, tuple[str, ...]] = {
    "full": (),
    "no-choice": ("model.choice=false",),  # "No Choice (End-to-End)"
    "no-choice-insulation": ("model.choice=false", "model.knowledge_insulation=true"),  # + Knowl. Insul.
    "no-truncation": ("model.knowledge_truncation=false",),  # "Choice + No Knowledge Truncation"
    "no-cot": ("model.cot=false",),  # no CoT supervision at all
}


def debug_cpu() -> TrainConfig:
    """Tiny model on a small local corpus: minutes on 2 CPU cores (CI, smoke tests, resume checks)."""
    model = get_preset("tiny")
    return TrainConfig(
        model=model,
        data=DataConfig(
            corpora=(CorpusEntry("demo", "runs/demo/corpus", 1.0),),  # what `make demo` writes
        ),
        optim=OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=5),
        steps=20,
        batch_size=2,
        mixed_precision="no",
        cpu=True,
        output_dir="runs/debug-train",
        checkpoint=CheckpointConfig(every=10, keep_last=2),
        val=ValConfig(every=10, batches=1),
        log=LogConfig(every=1),
        deploy=CPU_DEPLOY,
    )


def learn_cpu() -> TrainConfig:
    """The smallest recipe that measurably learns closed-loop skills on a CPU (benchmarks/learning.py): on
    one fixed-layout task (8 demonstrations of one style) the choice head places the can from step 750 on,
    at every later checkpoint measured (docs/results/learning.md).

    What differs from debug-cpu, and why:
    - the simulator's native 128 x 128 frames at 16 tokens per view (debug-cpu: 4): at 4 tokens one token
      covers half the image and the policy cannot tell where an object is; no resize in the loader either;
    - two views (front + wrist), one ambient and one for the grasp, instead of three (a third of the cost);
    - a chunk of 8 steps (0.8 s at 10 Hz), Euler 10 steps;
    - AdamW at 1e-3 (warmup 100, cosine to 1e-4), batch 16: a randomly initialized tiny VLM is trained from
      scratch, not fine-tuned, so the paper's 5e-5 would take hours to move it;
    - no CoT text by default (CPU time: a CoT sample is ~10x the tokens of a /no_cot one); the grounding
      fields are one `--set model.cot=true` away;
    - three measured levers (each alone was not enough; together: success at every checkpoint from 750
      steps, where none of them had placed the can at a fresh run's 2500): EMA weights (decay 0.995:
      grasp + lift by step 500 instead of 1250), a normalization scale floor (0.25 x the median scale:
      the roll / pitch tracking jitter no longer dominates the losses, choice loss halved) and a two-layer
      choice head (hidden 256: the linear head could not express the sharp gripper / phase switches).
    One data-loader worker: on 2 cores, 1 training thread + 1 loader process beats 2 training threads
    without one (0.43 vs 0.58 s/step; 2 threads + 1 worker: 0.51, the three contend).
    Steps are a budget knob: the benchmark sets them from minutes of training."""
    base = get_preset("tiny")
    model = replace(
        base,
        backbone=replace(base.backbone, action_horizon=8),
        processor=replace(base.processor, max_image_pixels=128 * 128, views=("front", "wrist"), p_cot=0.0),
        choice_head=replace(base.choice_head, mlp_hidden=256),
        cot=False,
    )
    return TrainConfig(
        model=model,
        data=DataConfig(
            corpora=(CorpusEntry("learn", "runs/learn/corpus", 1.0),),
            # target_clip 5: one demonstration of the randomized 120 turns the wrist at the action limit,
            # 32 std out; its batches spiked the flow loss 40x at seed-dependent steps. Clipped, no run
            # spiked and the flow ODE held > 0.7 on 3 of 3 seeds (0.73 / 0.77 / 0.92; unclipped 0.70 /
            # 0.63 / 0.95)
            sample=SampleConfig(truncation="repeat", scale_floor=0.25, target_clip=5.0),
            # JPEG decode + augmentation are ~40% of a step in-process; one worker overlaps them with the
            # model on a second core (measured: 0.58 -> 0.43 s/step on this 2-core machine)
            num_workers=1,
        ),
        optim=OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=100, ema_decay=0.995),
        steps=3000,
        batch_size=16,
        mixed_precision="no",
        cpu=True,
        output_dir="runs/learn/train",
        checkpoint=CheckpointConfig(every=1000, keep_last=2),
        val=ValConfig(every=500, batches=2),
        log=LogConfig(every=50),
        deploy=LEARN_DEPLOY,
    )


def _paper_model(horizon: int) -> ERVLAConfig:
    base = get_preset("pretrain-mixture")
    return replace(base, backbone=replace(base.backbone, action_horizon=horizon))


def libero_post() -> TrainConfig:
    """Post-training on LIBERO-10 / -Spatial / -Object / -Goal: horizon 10, the dataset's delta actions in
    the 60-d padded space, Gaussian normalization, p_cot 0.5, checkpoints every 10k (appendix C). Steps and
    batch are not given in the paper (the pre-training batch of 64 is reused)."""
    suites = ("libero_10", "libero_spatial", "libero_object", "libero_goal")
    return TrainConfig(
        model=_paper_model(10),
        data=DataConfig(
            # one embodiment (the paper normalizes LIBERO as one robot): per-suite groups would give each
            # suite its own stats, and evaluation would act with one suite's on all four (the scenes mount
            # the Panda at different heights, so another suite's states land standard deviations off)
            corpora=tuple(CorpusEntry(s, f"data/corpus/{s}", 1.0, embodiment="libero") for s in suites),
        ),
        optim=OptimConfig(warmup_steps=1000),
        steps=30_000,
        checkpoint=CheckpointConfig(every=10_000),
        log=LogConfig(progress=False),
    )


def vlabench_post() -> TrainConfig:
    """Post-training on VLABench CoT data: horizon 10, delta EE actions from absolute EE targets (pos + Euler
    dims minus the current state, Euler wrapped), `use_ideal_length` (appendix C). The shards must be
    written with state_rotation="euler_xyz" (`ervla corpus build --state-rotation euler_xyz`) so state dims
    3..5 are Euler angles like the actions'; data.state_rotation refuses any other at train start."""
    delta = DeltaConfig(action_dims=(0, 1, 2, 3, 4, 5), state_dims=(0, 1, 2, 3, 4, 5), wrap_dims=(3, 4, 5))
    return TrainConfig(
        model=_paper_model(10),
        data=DataConfig(
            corpora=(CorpusEntry("vlabench", "data/corpus/vlabench", 1.0),),
            state_rotation="euler_xyz",  # the deltas' state dims 3..5 (`ervla corpus build --state-rotation`)
            sample=SampleConfig(use_ideal_length=True, delta=delta),
        ),
        optim=OptimConfig(warmup_steps=1000),
        steps=30_000,
        checkpoint=CheckpointConfig(every=10_000),
        log=LogConfig(progress=False),
    )


# The auxiliary vision-language data of pre-training: the paper mixes "a small amount of general VLM
# instruction data" "at a small ratio" (appendix, pre-training data table) and states no number; 0.05 beside
# the robot weights' total of 1.0 is ours. The entry is the embodied VQA `ervla corpus vqa` builds from the
# robot corpora (`ervla.data.vqa`); change or drop it with --set data.corpora='[...]' (docs/training.md)
PRETRAIN_VQA = CorpusEntry("ecot-vqa", "data/corpus/ecot-vqa", 0.05)


def pretrain_mixture() -> TrainConfig:
    """Appendix C table: Qwen3-VL-4B, T = 30, 60-d, N = 5, 36 DiT layers, p_cot 0.5, 90k pixels, 120k steps,
    batch 64, LR 5e-5, warmup 2000, clip 1.0, bf16, DeepSpeed, checkpoint 20k / validation 10k, the
    five-corpus mixture co-trained with auxiliary VQA (`PRETRAIN_VQA`), packed rows of 17,600 tokens.
    Validation measures the robot corpora (a VQA sample has no action to measure)."""
    robots = tuple(CorpusEntry(n, f"data/corpus/{n}", w) for n, w in PRETRAIN_MIXTURE_WEIGHTS.items())
    return TrainConfig(
        model=get_preset("pretrain-mixture"),
        data=DataConfig(
            corpora=(*robots, PRETRAIN_VQA),
            val_corpora=robots,
            num_workers=4,
            packing=PackConfig(enabled=True, max_tokens=17_600),
        ),
        distributed="deepspeed-zero2",
        log=LogConfig(progress=False),
    )


def _transfer(base: TrainConfig, steps: int) -> TrainConfig:
    """The VLM-to-VLA transfer recipe (appendix "VLM-to-VLA Transfer Study", training-protocol table) on a
    post-training preset's data: the autoregressive CoT+FAST model (FAST tokens, horizon 10, the whole VLM
    trained), reasoning dropout p = 0.5, AdamW betas (0.9, 0.95), weight decay 0.1, peak LR 1e-4 cosine to
    5e-7 after 2,000 warmup steps, clip 1.0, bf16, a checkpoint every 2,000 steps. The w/o-CoT arm is the
    `no-cot` ablation; another backbone is an override of model.backbone.* (the paper's default here:
    Qwen3-VL-4B). The batch size is not given in the table: the presets keep 64."""
    model = replace(base.model, model_type="ar_fast", processor=replace(base.model.processor, p_cot=0.5))
    return replace(
        base,
        model=model,
        optim=OptimConfig(lr=1e-4, min_lr=5e-7, betas=(0.9, 0.95), weight_decay=0.1, warmup_steps=2000),
        steps=steps,
        checkpoint=CheckpointConfig(every=2000),
    )


def transfer_libero() -> TrainConfig:
    """VLM-to-VLA transfer study on LIBERO: the transfer recipe (`_transfer`) for 10,000 steps."""
    return _transfer(libero_post(), 10_000)


def transfer_vlabench() -> TrainConfig:
    """VLM-to-VLA transfer study on VLABench: the transfer recipe (`_transfer`) for 20,000 steps, with the
    vlabench-post data (delta EE actions, use_ideal_length)."""
    return _transfer(vlabench_post(), 20_000)


def ar_fast() -> TrainConfig:
    """The autoregressive CoT+FAST baseline as the paper runs it, on the libero-post data and schedule: the
    same backbone and processor as ERVLA, actions as FAST tokens of the real action dims (the tokenizer is
    fitted on the corpora at the first step, `ervla.train.fast_fit.fit_fast_for_run`, or given by
    model.fast.tokenizer_path from `ervla fast fit`), reasoning dropout p = 0.5."""
    base = libero_post()
    model = replace(base.model, model_type="ar_fast", processor=replace(base.model.processor, p_cot=0.5))
    return replace(base, model=model, output_dir="runs/ar-fast")


TRAIN_PRESETS: dict[str, Callable[[], TrainConfig]] = {
    "debug-cpu": debug_cpu,
    "learn-cpu": learn_cpu,
    "libero-post": libero_post,
    "vlabench-post": vlabench_post,
    "pretrain-mixture": pretrain_mixture,
    "transfer-libero": transfer_libero,
    "transfer-vlabench": transfer_vlabench,
    "ar-fast": ar_fast,
}


# overrides of fields that moved, with where their value lives now (an unknown-field error would not say)
MOVED_FIELDS = {
    "data.sample.augment.max_pixels": "model.processor.max_image_pixels (the one image cap; the data config "
    "derives it from the model's)",
}


def refuse_moved(overrides: Sequence[str]) -> None:
    """An OverrideError naming the new home of a moved field that an override still sets."""
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if key in MOVED_FIELDS:
            raise OverrideError(f"--set {key}: the field moved; set {MOVED_FIELDS[key]} instead")


def get_train_preset(name: str, overrides: Sequence[str] = (), ablation: str | None = None) -> TrainConfig:
    """A named preset, then an ablation of `ABLATIONS`, then dotted overrides."""
    refuse_moved(overrides)
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown train preset {name!r}; choose from {sorted(TRAIN_PRESETS)}")
    cfg = TRAIN_PRESETS[name]()
    if ablation is not None:
        if ablation not in ABLATIONS:
            raise ValueError(f"unknown ablation {ablation!r}; choose from {sorted(ABLATIONS)}")
        cfg = apply_overrides(cfg, ABLATIONS[ablation])
    return apply_overrides(cfg, overrides)
