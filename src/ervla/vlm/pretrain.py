"""`ervla vlm pretrain`: vision-language pre-training of a (small) HF VLM on VQA data, and what it knows.

The CPU-scale ERVLA needs a backbone that knows something before actions are trained on it, or knowledge
truncation and insulation have nothing to protect. This command
1. renders knowledge corpora from the simulator (`ervla.vlm.corpus`; skipped with `--train-corpus`),
2. trains the VLM's language-model loss on the answers (every answer of a record in one multi-turn
   sequence, so the images are encoded once for ~10 supervised answers),
3. evaluates held-out accuracy per question type against chance and the majority answer, and box-centre
   error on the 0-1000 grid, and
4. saves the VLM as a Hugging Face folder (`save_pretrained`: safetensors, tokenizer, image processor), a
   drop-in `model.backbone.model_id` for ERVLA training.

The same command pre-trains any small VLM of a family ERVLA supports (`--base org/name` or a folder) on a
user's LLaVA-layout VQA data (`--train-corpus DIR --eval-corpus DIR ...`); the prompt is the family
adapter's (`ervla.model.vlm.adapters`), with each image preceded by its view name as ERVLA's prompt does, so
what the VLM learns here is read by the policy in the same layout.

Evaluation is exact: a short answer counts when the greedy decode of the single-turn prompt (images + one
question) equals the answer followed by the end of turn, which under teacher forcing is "the argmax at every
answer position is the answer's token" (one forward per batch, no sampling); boxes are decoded greedily
(`generate`) and their centres compared. Chance is the mean of 1 / options over the questions (how many
answers were plausible for each, recorded at generation); majority answers every question of a type with
the type's most frequent answer in the training split.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ervla.io_utils import atomic_directory, atomic_write_json
from ervla.progress import progress_bar
from ervla.vlm.corpus import KnowledgeDataConfig, build_split, typed_record
from ervla.vlm.scenes import SceneConfig

log = logging.getLogger(__name__)

TINY_BASE = "tiny-knowledge"  # `base` value that builds a random-init tiny Qwen3-VL sized for the corpus
REPORT_FILE = "pretrain_report.json"
BOX_RE = re.compile(r"^\[\s*(-?\d+)\s*,\s*(-?\d+)\s*,\s*(-?\d+)\s*,\s*(-?\d+)\s*\]$")


def tiny_knowledge_vlm() -> Any:
    """The tiny Qwen3-VL the knowledge corpus is sized for: 3 text layers of width 192 (the default tiny VLM
    has 2 of 128), a 2-block vision tower of width 96 with a sin-cos position table (boxes need absolute
    position in the image tokens). Sized by CPU time: 4 layers of 256 (5M parameters) took ~4.7 s per step
    of 16 records on one core, this one ~2.5x less."""
    from ervla.model.vlm.tiny import TinyVLMConfig

    return TinyVLMConfig(
        vocab_size=1024,
        hidden_size=192,
        intermediate_size=512,
        num_layers=3,
        num_heads=4,
        num_kv_heads=2,
        head_dim=48,
        vision_depth=2,
        vision_hidden=96,
        vision_heads=2,
        vision_pos_sincos=1.0,
    )


@dataclass(frozen=True)
class PretrainConfig:
    """A VLM pre-training run."""

    out: str = "runs/vlm"  # output folder: corpora/, backbone/ (the trained VLM), pretrain_report.json
    base: str = TINY_BASE  # VLM to start from: hub id, folder, or "tiny-knowledge" (random tiny Qwen3-VL)
    data: KnowledgeDataConfig = field(default_factory=KnowledgeDataConfig)  # the rendered corpora
    train_corpus: str | None = None  # a VQA folder to train on instead of rendering (LLaVA layout)
    eval_corpora: tuple[str, ...] = ()  # VQA folders to evaluate on instead of the rendered held-out splits
    steps: int = 1500  # optimizer steps
    batch_size: int = 16  # records (multi-turn sequences) per step
    lr: float = 1e-3  # peak AdamW learning rate (a random-init tiny VLM trains from scratch)
    min_lr: float = 1e-4  # cosine floor at the last step
    # peak learning rate of the vision tower and merger (`model.visual`; None = lr); the same schedule and
    # floor ratio (min_lr / lr) as the rest
    vision_lr: float | None = None
    # weight of the dense auxiliary loss on the LM-input image tokens (`ervla.vlm.token_labels`: each token's
    # owner colour and identity from the simulator's segmentation, through a training-only linear head;
    # needs a rendered knowledge training corpus); 0 = off, the LM loss alone
    aux_weight: float = 0.0
    aux_min_pixels: int = 6  # pixels an object needs in a token's window to own the token (else background)
    # the token loss weighs object and background tokens half each (False: every token alike; ~4 of 5
    # tokens are background)
    aux_balanced: bool = True
    warmup_steps: int = 100  # linear warmup
    weight_decay: float = 0.01  # decoupled weight decay on matrices
    grad_clip: float = 1.0  # global gradient-norm clip
    max_pixels: int = 128 * 128  # image cap per view (the learn-cpu policy's 16 tokens per 128 x 128 view)
    # patch size of a "tiny-knowledge" base: 16 gives 16 tokens per 128 x 128 view, 8 gives 64 (each token
    # then covers 16 x 16 pixels, about one object in the front view); ignored for any other base
    tiny_patch_size: int = 16
    max_questions: int = 8  # answers trained per record (the rest of a record's turns are dropped)
    eval_every: int = 500  # steps between held-out evaluations (0 = only at the end)
    eval_questions: int = 400  # short-answer questions per held-out split per evaluation (0 = all)
    eval_boxes: int = 100  # box questions decoded per held-out split per evaluation (0 = none)
    eval_batch: int = 32  # sequences per evaluation forward
    seed: int = 0  # init of a tiny base, the record order and the evaluation subsets
    threads: int | None = None  # torch intra-op threads (None = torch's default)
    workers: int = 1  # scene-rendering worker processes
    overwrite: bool = False  # replace an existing output folder's corpora and backbone

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "max_questions", "eval_batch", "max_pixels", "tiny_patch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}; use >= 1")
        if self.eval_every < 0 or self.eval_questions < 0 or self.eval_boxes < 0:
            raise ValueError("eval_every, eval_questions and eval_boxes must be >= 0 (0 = off / all)")
        if not (self.lr > 0 and 0 <= self.min_lr <= self.lr):
            raise ValueError(f"lr={self.lr}, min_lr={self.min_lr}; use 0 <= min_lr <= lr, lr > 0")
        if self.vision_lr is not None and not self.vision_lr > 0:
            raise ValueError(f"vision_lr={self.vision_lr}; use a learning rate > 0, or None for lr")
        if not (self.aux_weight >= 0 and math.isfinite(self.aux_weight)):
            raise ValueError(f"aux_weight={self.aux_weight}; use >= 0 (0 = no auxiliary token loss)")
        if self.aux_min_pixels < 1:
            raise ValueError(f"aux_min_pixels={self.aux_min_pixels}; use >= 1")


# ---------------------------------------------------------------------------------------------------------
# the VLM and its prompt


@dataclass
class Vlm:
    """A HF VLM with its tokenizer, image processor and family adapter (the prompt format)."""

    model: Any  # AutoModelForImageTextToText
    tokenizer: Any
    image_processor: Any
    adapter: Any  # ervla.model.vlm.adapters.BackboneAdapter bound to tokenizer + image processor

    @classmethod
    def load(cls, path: str | Path) -> Vlm:
        from transformers import AutoImageProcessor, AutoModelForImageTextToText, AutoTokenizer

        from ervla.model.vlm.adapters import adapter_for, load_config, resolve_model_id
        from ervla.model.vlm.backbone import patch_convs_as_linear

        model_id = resolve_model_id(str(path))
        config = load_config(model_id)  # refuses an unsupported family by name before weights are read
        adapter = adapter_for(config)
        kwargs: dict[str, Any] = {"dtype": torch.float32, "use_safetensors": True}
        impl = adapter.attn_implementation("sdpa")
        if impl is not None:
            kwargs["attn_implementation"] = impl
        model = AutoModelForImageTextToText.from_pretrained(model_id, **kwargs)
        patch_convs_as_linear(model)  # CPU Conv3d backward dominated a tiny model's step
        tokenizer = AutoTokenizer.from_pretrained(model_id)
        image_processor = AutoImageProcessor.from_pretrained(model_id)
        adapter.bind(tokenizer, image_processor)
        return cls(model, tokenizer, image_processor, adapter)

    def save(self, path: str | Path, overwrite: bool = False) -> None:
        """The HF folder (model safetensors + tokenizer + image processor), written whole and atomically."""
        from ervla.io_utils import honour_umask

        with atomic_directory(path, overwrite=overwrite) as tmp:
            self.model.save_pretrained(tmp)
            self.tokenizer.save_pretrained(tmp)
            self.image_processor.save_pretrained(tmp)
            honour_umask(tmp)

    @classmethod
    def from_backbone(cls, backbone: Any, image_processor: Any) -> Vlm:
        """The VLM inside an ERVLA `VLMBackbone` (shared, not copied): what its knowledge-retention
        evaluation reads after action training. The tokenizer carries ERVLA's special tokens, which the
        VQA prompts never use."""
        from ervla.model.vlm.adapters import adapter_for

        adapter = adapter_for(backbone.vlm.config)
        adapter.bind(backbone.tokenizer, image_processor)
        return cls(backbone.vlm, backbone.tokenizer, image_processor, adapter)

    @property
    def end_id(self) -> int:
        """The token that ends an answer (the end of the assistant turn)."""
        return int(self.adapter.turn_close()[0])


@dataclass
class Encoded:
    ids: list[int]  # the sequence
    labels: list[int]  # -100 outside the answers
    frames: list[np.ndarray]  # the record's images, view order
    rows: int  # number of pixel rows its frames own


def encode_record(
    vlm: Vlm,
    images: dict[str, np.ndarray],
    views: Sequence[str],
    qa: Sequence[tuple[str, str]],
    holders: list[list[int]],
    prompt_only: bool = False,
) -> tuple[list[int], list[int]]:
    """One record -> (ids, labels): the images with their view names in the first user turn, then the
    turns; labels on every answer and its end-of-turn token. prompt_only: stop after the last assistant
    opening (a generation prompt; the last answer is not included)."""
    a = vlm.adapter
    ids: list[int] = []
    labels: list[int] = []
    for k, (question, answer) in enumerate(qa):
        view_ids = [(a.tok(f"{v}: "), h) for v, h in zip(views, holders, strict=True)] if k == 0 else []
        turn = [*a.user_turn(view_ids, a.tok(question)), *a.assistant_open()]
        ids += turn
        labels += [-100] * len(turn)
        if prompt_only and k == len(qa) - 1:
            break
        ans = [*a.tok(answer), *a.turn_close()]
        ids += ans
        labels += [*ans[: len(ans) - len(a.turn_close()) + 1], *([-100] * (len(a.turn_close()) - 1))]
    return ids, labels


def collate(
    vlm: Vlm, recs: list[dict[str, Any]], max_pixels: int, left_pad: bool = False, prompt_only: bool = False
) -> dict[str, Tensor]:
    """Records {"images", "views", "qa"} -> a batch (input_ids, attention_mask, labels, image tensors and
    the family's per-token inputs). Right padded for training, left padded for generation."""
    from ervla.data.images import resize_image

    frames, owners = [], []
    for i, r in enumerate(recs):
        for v in r["views"]:
            img = np.asarray(r["images"][v])  # resized once, to the family's size under the cap
            size = vlm.adapter.image_size(img.shape[0], img.shape[1], max_pixels)
            frames.append(resize_image(img, size, vlm.adapter.image_resample()))
            owners.append(i)
    out = vlm.adapter.images(frames, max_pixels)
    holders: list[list[list[int]]] = [[] for _ in recs]
    for o, h in zip(owners, out.placeholders, strict=True):
        holders[o].append(h)
    enc = [
        encode_record(vlm, r["images"], r["views"], r["qa"], holders[i], prompt_only)
        for i, r in enumerate(recs)
    ]
    B, S = len(enc), max(len(e[0]) for e in enc)
    pad = vlm.tokenizer.pad_token_id if vlm.tokenizer.pad_token_id is not None else 0
    input_ids = torch.full((B, S), pad, dtype=torch.long)
    labels = torch.full((B, S), -100, dtype=torch.long)
    mask = torch.zeros((B, S), dtype=torch.long)
    for b, (ids, lab) in enumerate(enc):
        span = slice(S - len(ids), S) if left_pad else slice(0, len(ids))
        input_ids[b, span] = torch.tensor(ids)
        labels[b, span] = torch.tensor(lab)
        mask[b, span] = 1
    user_len = torch.zeros(B, dtype=torch.long)
    batch = {"input_ids": input_ids, "attention_mask": mask, "labels": labels, **out.tensors}
    batch |= vlm.adapter.token_inputs(input_ids, mask, user_len)
    return batch


def forward_logits(vlm: Vlm, batch: dict[str, Tensor]) -> Tensor:
    """(B, S, V) next-token logits of a collated batch."""
    out = vlm.model(
        input_ids=batch["input_ids"],
        attention_mask=batch["attention_mask"],
        **vlm.adapter.model_inputs(batch),
        use_cache=False,
    )
    return out.logits


def lm_loss(logits: Tensor, labels: Tensor) -> Tensor:
    """Mean cross-entropy of the answer tokens (labels != -100), next-token shifted."""
    return F.cross_entropy(logits[:, :-1].flatten(0, 1).float(), labels[:, 1:].flatten(), ignore_index=-100)


@dataclass
class TokenAux:
    """The dense auxiliary loss of a run (`ervla.vlm.token_labels`): its head, weight and the training
    scenes' owner maps."""

    head: Any  # token_labels.TokenHead (training only: never saved with the VLM)
    weight: float  # PretrainConfig.aux_weight
    owners: dict[int, Any]  # scene index -> token_labels.SceneOwners
    split: str  # the training corpus's split (record ids are <split><scene index>)
    merge: int  # patches per token side (the merger's window)
    min_pixels: int  # PretrainConfig.aux_min_pixels

    def labels(self, recs: Sequence[dict[str, Any]], batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        from ervla.vlm.token_labels import batch_grids, scene_index, token_labels

        scenes = [self.owners[scene_index(r["id"], self.split)] for r in recs]
        grids = batch_grids(batch, self.merge)
        return token_labels(scenes, [r["views"] for r in recs], grids, self.min_pixels)


def training_loss(
    vlm: Vlm, batch: dict[str, Tensor], aux: TokenAux | None = None, recs: Sequence[dict] = ()
) -> tuple[Tensor, dict[str, float]]:
    """The step's loss: the answers' LM loss, plus aux.weight x the auxiliary token loss on the LM-input
    image tokens of `recs` (the records `batch` was collated from) when `aux` is given; with stats."""
    if aux is None:
        return lm_loss(forward_logits(vlm, batch), batch["labels"]), {}
    from ervla.vlm.token_labels import lm_image_tokens

    out = vlm.model(
        input_ids=batch["input_ids"],
        attention_mask=batch["attention_mask"],
        **vlm.adapter.model_inputs(batch),
        use_cache=False,
        output_hidden_states=True,
    )
    lm = lm_loss(out.logits, batch["labels"])
    tokens = lm_image_tokens(out.hidden_states, batch["input_ids"], int(vlm.adapter.image_token_id))
    aux_loss, stats = aux.head.loss(tokens, *aux.labels(recs, batch))
    return lm + aux.weight * aux_loss, {"lm": float(lm.detach()), "aux": float(aux_loss.detach()), **stats}


def token_aux(vlm: Vlm, cfg: PretrainConfig, train: Any) -> TokenAux | None:
    """The run's auxiliary token loss (None at aux_weight 0): owner maps of the training scenes (rendered
    once, cached in <out>/corpora/) and a fresh head on the LM's width."""
    if cfg.aux_weight == 0:
        return None
    from ervla.vlm.token_labels import OWNERS_FILE, TokenHead, corpus_owners

    vision = getattr(vlm.model.config, "vision_config", None)
    merge = getattr(vision, "spatial_merge_size", None)
    if merge is None:
        raise ValueError(
            f"aux_weight={cfg.aux_weight}: the base's config has no vision_config.spatial_merge_size (the "
            "Qwen-VL merger the token labels follow); use --aux-weight 0 with this base"
        )
    owners = corpus_owners(train, Path(cfg.out) / "corpora" / OWNERS_FILE)
    head = TokenHead(int(vlm.model.config.get_text_config().hidden_size), cfg.aux_balanced)
    return TokenAux(head, cfg.aux_weight, owners, train.meta["split"], int(merge), cfg.aux_min_pixels)


# ---------------------------------------------------------------------------------------------------------
# evaluation


def normalise(text: str) -> str:
    return " ".join(text.strip().lower().rstrip(".").split())


def box_centre_error(pred: str, truth: str) -> float | None:
    """Euclidean distance (0-1000 grid units) between the centres of two "[x1, y1, x2, y2]" boxes; None when
    the prediction does not parse."""
    m, t = BOX_RE.match(pred.strip()), BOX_RE.match(truth.strip())
    if m is None or t is None:
        return None
    p, g = np.array(m.groups(), float), np.array(t.groups(), float)
    return float(np.hypot((p[0] + p[2] - g[0] - g[2]) / 2, (p[1] + p[3] - g[1] - g[3]) / 2))


def question_subset(corpus: Any, limit: int, boxes: int, seed: int) -> tuple[list[tuple], list[tuple]]:
    """Flatten a corpus into single-turn questions (record, qa index, type, options), split into short and
    box questions, each subsampled deterministically to its limit (0 = all / none)."""
    short, box = [], []
    for r in range(corpus.num_records):
        rec = typed_record(corpus, r, images=False)
        for k, (t, o) in enumerate(zip(rec["types"], rec["options"], strict=True)):
            (box if t == "box" else short).append((r, k, t, o))
    rng = np.random.default_rng(seed)
    if limit and len(short) > limit:
        short = [short[i] for i in sorted(rng.choice(len(short), limit, replace=False))]
    if len(box) > boxes:
        box = [box[i] for i in sorted(rng.choice(len(box), boxes, replace=False))] if boxes else []
    return short, box


def short_report(
    corpus: Any, short: list[tuple], correct: list[int], answers: list[str], majority: dict[str, str],
    nll_sum: float, nll_tokens: int,
) -> dict[str, Any]:  # fmt: skip
    """Per short question (`question_subset`'s (record, qa index, type, options), in its order): right or
    not and its true answer -> accuracy per type beside chance and the majority answer, the overall
    accuracy, the mean answer NLL per token, and the per-question record for paired comparisons."""
    per: dict[str, dict[str, float]] = defaultdict(
        lambda: {"n": 0, "correct": 0, "chance": 0.0, "majority": 0}
    )
    for (_, _, t, o), good, answer in zip(short, correct, answers, strict=True):
        s = per[t]
        s["n"] += 1
        s["correct"] += bool(good)
        s["chance"] += 1.0 / o if o > 0 else 0.0
        s["majority"] += normalise(answer) == majority.get(t)
    types = {t: {"n": s["n"], "accuracy": s["correct"] / s["n"], "chance": s["chance"] / s["n"],
                 "majority": s["majority"] / s["n"]} for t, s in sorted(per.items())}  # fmt: skip
    n_short = sum(int(s["n"]) for s in per.values())
    return {
        "types": types,
        "short_accuracy": sum(s["correct"] for s in per.values()) / max(1, n_short),
        "short_n": n_short,
        # mean negative log-likelihood per answer token: a continuous retention signal (accuracy moves in
        # steps of one question; this moves with any change of the answers' probabilities)
        "answer_nll": nll_sum / max(1, nll_tokens),
        "correct": list(correct),
        "questions": [f"{corpus.record(r, images=False)['id']}/{k}" for r, k, _, _ in short],
    }


@torch.no_grad()
def evaluate(
    vlm: Vlm,
    corpus: Any,
    cfg: PretrainConfig,
    majority: dict[str, str],
    prior: dict[str, tuple[float, float]] | None = None,
) -> dict[str, Any]:
    """Held-out accuracy per question type (with chance and majority), box-centre error (beside the error
    of `prior`, the training boxes' mean centre per view, when given); see the module docstring."""
    was_training = vlm.model.training
    vlm.model.eval()
    short, box = question_subset(corpus, cfg.eval_questions, cfg.eval_boxes, cfg.seed)
    cache: dict[int, dict] = {}

    def rec(r: int) -> dict:
        if r not in cache:
            if len(cache) > 256:  # questions come record by record: a small cache bounds the memory
                cache.clear()
            cache[r] = typed_record(corpus, r)
        return cache[r]

    nll_sum, nll_tokens = 0.0, 0
    correct: list[
        int
    ] = []  # per short question, in `question_subset` order: paired comparisons across models
    answers: list[str] = []  # its true answer (the majority baseline)
    for i in range(0, len(short), cfg.eval_batch):
        chunk = short[i : i + cfg.eval_batch]
        recs = []
        for r, k, _, _ in chunk:
            full = rec(r)
            recs.append({"images": full["images"], "views": full["views"], "qa": [full["qa"][k]]})
        batch = collate(vlm, recs, cfg.max_pixels)
        logits = forward_logits(vlm, batch)[:, :-1].float()
        pred = logits.argmax(-1)
        target = batch["labels"][:, 1:]
        ok = ((pred == target) | (target == -100)).all(-1)
        nll = F.cross_entropy(logits.flatten(0, 1), target.flatten(), ignore_index=-100, reduction="sum")
        nll_sum, nll_tokens = nll_sum + float(nll), nll_tokens + int((target != -100).sum())
        correct += [int(good) for good in ok.tolist()]
        answers += [rec(r)["qa"][k][1] for r, k, _, _ in chunk]
    errors, unparsed, baseline = [], 0, []
    for i in range(0, len(box), cfg.eval_batch):
        chunk = box[i : i + cfg.eval_batch]
        recs, truths = [], []
        for r, k, _, _ in chunk:
            full = rec(r)
            recs.append({"images": full["images"], "views": full["views"], "qa": [full["qa"][k]]})
            truths.append(full["qa"][k][1])
            view = VIEW_RE.search(full["qa"][k][0])
            if prior and view and view.group(1) in prior:
                cx, cy = (round(c) for c in prior[view.group(1)])
                baseline.append(box_centre_error(f"[{cx}, {cy}, {cx}, {cy}]", full["qa"][k][1]))
        for text, truth in zip(generate(vlm, recs, cfg.max_pixels, max_new_tokens=32), truths, strict=True):
            e = box_centre_error(text, truth)
            unparsed += e is None
            errors.append(1000.0 * math.sqrt(2) if e is None else e)  # an unparsed box is the worst error
    out = {
        **short_report(corpus, short, correct, answers, majority, nll_sum, nll_tokens),
        "box": {
            "n": len(errors),
            "unparsed": unparsed,
            "centre_error_mean": float(np.mean(errors)) if errors else None,
            "centre_error_median": float(np.median(errors)) if errors else None,
            "baseline_error_mean": float(np.mean(baseline)) if baseline else None,
        },
    }
    vlm.model.train(was_training)
    return out


@torch.no_grad()
def generate(vlm: Vlm, recs: list[dict[str, Any]], max_pixels: int, max_new_tokens: int) -> list[str]:
    """Greedy answers to the last question of each record (left-padded batch through HF `generate`)."""
    batch = collate(vlm, recs, max_pixels, left_pad=True, prompt_only=True)
    inputs = vlm.adapter.generate_inputs(batch)
    out = vlm.model.generate(
        **inputs,
        max_new_tokens=max_new_tokens,
        do_sample=False,
        eos_token_id=vlm.end_id,
        pad_token_id=vlm.tokenizer.pad_token_id,
    )
    new = out[:, batch["input_ids"].shape[1] :]
    texts = []
    for row in new.tolist():
        if vlm.end_id in row:
            row = row[: row.index(vlm.end_id)]
        texts.append(vlm.tokenizer.decode(row, skip_special_tokens=True))
    return texts


VIEW_RE = re.compile(r" in the (\S+) view")


def box_prior(corpus: Any) -> dict[str, tuple[float, float]]:
    """Per view, the mean centre of a (training) corpus's box answers: the constant a box answer must
    beat (the boxes' counterpart of the majority answer)."""
    centres: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for r in range(corpus.num_records):
        rec = typed_record(corpus, r, images=False)
        for (q_, a), t in zip(rec["qa"], rec["types"], strict=True):
            m, v = BOX_RE.match(a.strip()), VIEW_RE.search(q_)
            if t == "box" and m and v:
                x1, y1, x2, y2 = (float(g) for g in m.groups())
                centres[v.group(1)].append(((x1 + x2) / 2, (y1 + y2) / 2))
    return {v: tuple(np.mean(c, 0).tolist()) for v, c in centres.items()}


def majority_answers(corpus: Any) -> dict[str, str]:
    """Per question type, the most frequent (normalised) answer of a (training) corpus."""
    counts: dict[str, Counter] = defaultdict(Counter)
    for r in range(corpus.num_records):
        rec = typed_record(corpus, r, images=False)
        for (_, a), t in zip(rec["qa"], rec["types"], strict=True):
            counts[t][normalise(a)] += 1
    return {t: c.most_common(1)[0][0] for t, c in counts.items()}


# ---------------------------------------------------------------------------------------------------------
# the run


def optimizer_groups(model: Any, cfg: PretrainConfig, head: Any = None) -> list[dict[str, Any]]:
    """AdamW parameter groups, each with its peak learning rate ("peak_lr", which the schedule scales):
    the trainer's decay / no-decay split at `lr`; with `vision_lr`, the vision tower and merger
    (`model.visual`) split off at that rate; the auxiliary head's parameters (when given) at `lr`."""
    from ervla.train.build import param_groups

    if cfg.vision_lr is None:
        groups = [g | {"peak_lr": cfg.lr} for g in param_groups(model, cfg.weight_decay)]
    else:
        vision = torch.nn.ModuleDict({"v": model.model.visual})  # its parameters, nothing else
        vids = {id(p) for p in vision.parameters()}
        rest = [
            g | {"params": [p for p in g["params"] if id(p) not in vids], "peak_lr": cfg.lr}
            for g in param_groups(model, cfg.weight_decay)
        ]
        groups = rest + [g | {"peak_lr": cfg.vision_lr} for g in param_groups(vision, cfg.weight_decay)]
    if head is not None:
        groups += [g | {"peak_lr": cfg.lr} for g in param_groups(head, cfg.weight_decay)]
    return [g for g in groups if g["params"]]


def _optimizer(model: Any, cfg: PretrainConfig, head: Any = None) -> torch.optim.Optimizer:
    return torch.optim.AdamW(optimizer_groups(model, cfg, head), lr=cfg.lr, betas=(0.9, 0.95))


def _base_folder(cfg: PretrainConfig, out: Path, train: Any) -> str:
    """The VLM to start from; a tiny base is built once per output folder, its BPE vocabulary trained on the
    training corpus's own questions and answers (a 512-token vocabulary from the prompt corpus alone spent
    ~45 tokens per question; the step time is proportional to tokens)."""
    if cfg.base != TINY_BASE:
        return cfg.base
    from ervla.model.vlm.tiny import build_tiny_checkpoint

    folder = out / "base"
    if (folder / "config.json").is_file():
        built = json.loads((folder / "config.json").read_text())["vision_config"]["patch_size"]
        if built != cfg.tiny_patch_size:
            raise ValueError(
                f"{folder} holds a tiny base with patch size {built}, not tiny_patch_size="
                f"{cfg.tiny_patch_size}; use another --out or --tiny-patch-size {built}"
            )
    else:
        texts = tuple(
            f"{q_} {a}"
            for r in range(min(2000, train.num_records))
            for q_, a in train.record(r, images=False)["qa"]
        )
        tcfg = replace(
            tiny_knowledge_vlm(), seed=cfg.seed, tokenizer_corpus=texts, patch_size=cfg.tiny_patch_size
        )
        with atomic_directory(folder, overwrite=True) as tmp:
            build_tiny_checkpoint(tmp, tcfg, final=folder)  # the log names the folder, not the temporary
    return str(folder)


def corpora(cfg: PretrainConfig) -> tuple[str, dict[str, str]]:
    """The training corpus and the held-out corpora {name: folder}, rendering what is not given (a split
    already rendered with the same data config is reused; another config is a named error)."""
    out = Path(cfg.out)
    want = asdict(cfg.data)

    def split(name: str) -> str:
        folder = out / "corpora" / name
        meta_file = folder / "vqa_meta.json"
        if meta_file.is_file():
            have = json.loads(meta_file.read_text()).get("data")
            if have == json.loads(json.dumps(want)):
                return str(folder)
            if not cfg.overwrite:
                raise ValueError(
                    f"{folder} was rendered with another data config; pass --overwrite to re-render it, or "
                    "choose another --out"
                )
        build_split(folder, name, cfg.data, workers=cfg.workers, overwrite=True)
        return str(folder)

    train = cfg.train_corpus or split("train")
    evals = {Path(p).name: p for p in cfg.eval_corpora} or {s: split(s) for s in ("scenes", "compositions")}
    return train, evals


def pretrain(cfg: PretrainConfig) -> dict[str, Any]:
    """Render (or read) the corpora, train, evaluate, save; returns the report (also written to
    <out>/pretrain_report.json). See the module docstring."""
    from ervla.data.vqa import VqaCorpus
    from ervla.train.build import warmup_cosine

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "backbone").exists() and not cfg.overwrite:
        raise FileExistsError(
            f"{out / 'backbone'} exists; pass --overwrite to train it again, or another --out"
        )
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    train_path, eval_paths = corpora(cfg)
    t_data = time.perf_counter() - t0
    train = VqaCorpus(train_path)
    evals = {name: VqaCorpus(p) for name, p in eval_paths.items()}
    majority, prior = majority_answers(train), box_prior(train)
    torch.manual_seed(cfg.seed)
    vlm = Vlm.load(_base_folder(cfg, out, train))
    n_params = sum(p.numel() for p in vlm.model.parameters())
    log.info(
        "pre-training %s (%.2fM parameters) on %s (%d records)",
        cfg.base,
        n_params / 1e6,
        train_path,
        train.num_records,
    )
    report: dict[str, Any] = {
        "config": asdict(cfg),
        "parameters": n_params,
        "train_records": train.num_records,
        "data_seconds": round(t_data, 1),
        "curve": [],
    }

    def run_eval(step: int) -> dict[str, Any]:
        res = {name: evaluate(vlm, c, cfg, majority, prior) for name, c in evals.items()}
        report["curve"].append(
            {
                "step": step,
                **{
                    n: {
                        "short_accuracy": r["short_accuracy"],
                        "box_centre_error_mean": r["box"]["centre_error_mean"],
                    }
                    for n, r in res.items()
                },
            }
        )
        for name, r in res.items():
            log.info(
                "step %d %s: short-answer accuracy %.3f, box-centre error %s",
                step,
                name,
                r["short_accuracy"],
                r["box"]["centre_error_mean"],
            )
        return res

    report["before"] = run_eval(0)
    aux = token_aux(vlm, cfg, train)
    opt = _optimizer(vlm.model, cfg, aux.head if aux else None)
    params = [p for g in opt.param_groups for p in g["params"]] if aux else list(vlm.model.parameters())
    vlm.model.train()
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(train.num_records)
    pos, losses, aux_stats, t_train = 0, [], [], time.perf_counter()
    bar = progress_bar(range(cfg.steps), desc="vlm pretrain", unit="step")
    for step in bar:
        recs = []
        for _ in range(cfg.batch_size):
            if pos == len(order):
                order, pos = rng.permutation(train.num_records), 0
            rec = train.record(int(order[pos]))
            pos += 1
            keep = rng.permutation(len(rec["qa"]))[: cfg.max_questions]
            recs.append(
                {
                    "id": rec["id"],
                    "images": rec["images"],
                    "views": rec["views"],
                    "qa": [rec["qa"][i] for i in keep],
                }
            )
        batch = collate(vlm, recs, cfg.max_pixels)
        for g in opt.param_groups:  # the trainer's schedule: linear warmup, cosine to min_lr
            g["lr"] = g["peak_lr"] * warmup_cosine(step, cfg.steps, cfg.warmup_steps, cfg.min_lr / cfg.lr)
        loss, stats = training_loss(vlm, batch, aux, recs)
        opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            log.warning("step %d: non-finite loss skipped", step)
            continue
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        losses.append(float(loss.detach()))
        if stats:
            aux_stats.append(stats)
        if step % 50 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
        if bar.disable and (step + 1) % 100 == 0:  # no terminal, no bar: a line per 100 steps instead
            rate = (time.perf_counter() - t_train) / (step + 1)
            log.info("step %d/%d: loss %.3f, %.2f s/step", step + 1, cfg.steps, np.mean(losses[-100:]), rate)
        if cfg.eval_every and (step + 1) % cfg.eval_every == 0 and step + 1 < cfg.steps:
            run_eval(step + 1)
            report["loss_curve"] = [float(np.mean(losses[i : i + 50])) for i in range(0, len(losses), 50)]
            atomic_write_json(out / REPORT_FILE, report)
    bar.close()
    report["train_seconds"] = round(time.perf_counter() - t_train, 1)
    report["seconds_per_step"] = report["train_seconds"] / cfg.steps
    report["loss_curve"] = [float(np.mean(losses[i : i + 50])) for i in range(0, len(losses), 50)]
    if aux_stats:  # per 50 steps: LM loss, token loss, the head's accuracy on occupied training tokens
        report["aux_curve"] = [
            {k: float(np.nanmean([s[k] for s in aux_stats[i : i + 50]])) for k in aux_stats[0]}
            for i in range(0, len(aux_stats), 50)
        ]
    report["after"] = run_eval(cfg.steps)
    vlm.model.eval()
    vlm.save(out / "backbone", overwrite=True)
    report["backbone"] = str(out / "backbone")
    atomic_write_json(out / REPORT_FILE, report)
    return report


def format_report(report: dict[str, Any]) -> str:
    """The held-out table: accuracy per question type beside chance and majority, per split."""
    lines = []
    after = report.get("after") or {}
    before = report.get("before") or {}
    for split, res in after.items():
        prior = before.get(split, {}).get("types")
        title = f"held-out split {split!r}"
        if "steps" in report.get("config", {}):
            title += f" (after {report['config']['steps']} steps; before training in ())"
        lines.append(title + ":")
        head = f"  {'type':<10} {'n':>5} {'accuracy':>9} " + (f"{'(before)':>9} " if prior else "")
        lines.append(head + f"{'chance':>7} {'majority':>9}")
        for t, s in res["types"].items():
            row = f"  {t:<10} {s['n']:>5} {s['accuracy']:>9.3f} "
            if prior:
                b = prior.get(t, {}).get("accuracy", float("nan"))
                row += f"{f'({b:.3f})':>9} "
            lines.append(row + f"{s['chance']:>7.3f} {s['majority']:>9.3f}")
        bx = res.get("box") or {}  # a probe that asks no boxes (`ervla.vlm.prompt_probe`) has none
        if bx.get("n"):
            lines.append(
                f"  {'box':<10} {bx['n']:>5} centre error mean {bx['centre_error_mean']:.1f} / median "
                f"{bx['centre_error_median']:.1f} (0-1000 grid), {bx['unparsed']} unparsed"
                + (
                    f"; the training mean centre: {bx['baseline_error_mean']:.1f}"
                    if bx.get("baseline_error_mean") is not None
                    else ""
                )
            )
        lines.append(f"  short answers overall: {res['short_accuracy']:.3f} on {res['short_n']}")
    if "train_seconds" in report:
        lines.append(
            f"{report['parameters'] / 1e6:.2f}M parameters, {report['config']['steps']} steps in "
            f"{report['train_seconds'] / 60:.1f} min ({report['seconds_per_step']:.2f} s/step), data "
            f"{report['data_seconds'] / 60:.1f} min"
        )
    return "\n".join(lines)


@dataclass(frozen=True)
class VlmPretrainArgs:
    """Pre-train a VLM on simulator knowledge (or your own VQA data) and report held-out accuracy per
    question type against chance and the majority answer; saves a HF folder ERVLA trains on."""

    out: Path = Path("runs/vlm")  # output folder (corpora/, backbone/, pretrain_report.json)
    base: str = TINY_BASE  # hub id / folder of the VLM, or "tiny-knowledge" (random tiny Qwen3-VL)
    train_corpus: str | None = None  # your VQA folder (LLaVA layout) instead of rendered simulator scenes
    eval_corpus: tuple[str, ...] = ()  # your held-out VQA folders (repeatable) instead of the rendered ones
    train_scenes: int = 2000  # simulator scenes of the training split
    eval_scenes: int = 150  # simulator scenes of each held-out split
    steps: int = 1500  # optimizer steps (the measured run: ~38 min on one core, docs/results/knowledge.md)
    batch_size: int = 16  # records per step
    lr: float = 1e-3  # peak learning rate
    vision_lr: float | None = None  # peak learning rate of the vision tower and merger (default: --lr)
    # weight of the dense auxiliary loss on the LM-input image tokens (each token's object colour and
    # identity from the simulator's segmentation, a training-only linear head; 0 = off)
    aux_weight: float = 0.0
    aux_balanced: bool = True  # the token loss weighs object and background tokens half each
    tiny_patch_size: int = 16  # patch size of a tiny-knowledge base (8 = 64 tokens per 128-px view)
    # (H, W) the scenes are rendered at and the VLM sees (its image cap is H * W): objects are ~8 px wide in
    # a 128-px front view; a policy trained on this backbone must use the same size
    image_size: tuple[int, int] = (128, 128)
    eval_every: int = 500  # steps between held-out evaluations (0 = only before and after)
    eval_questions: int = 400  # short-answer questions per split and evaluation (0 = all)
    seed: int = 0  # init, data order and evaluation subsets
    threads: int | None = None  # torch threads (1 when another job shares the machine)
    workers: int = 1  # scene-rendering processes
    overwrite: bool = False  # replace an earlier run's corpora / backbone in --out

    def config(self) -> PretrainConfig:
        data = KnowledgeDataConfig(
            train_scenes=self.train_scenes,
            eval_scenes=self.eval_scenes,
            scene=SceneConfig(image_size=tuple(self.image_size)),
        )
        return PretrainConfig(
            out=str(self.out),
            base=self.base,
            data=data,
            train_corpus=self.train_corpus,
            eval_corpora=tuple(self.eval_corpus),
            steps=self.steps,
            batch_size=self.batch_size,
            lr=self.lr,
            vision_lr=self.vision_lr,
            aux_weight=self.aux_weight,
            aux_balanced=self.aux_balanced,
            tiny_patch_size=self.tiny_patch_size,
            max_pixels=int(self.image_size[0] * self.image_size[1]),
            eval_every=self.eval_every,
            eval_questions=self.eval_questions,
            seed=self.seed,
            threads=self.threads,
            workers=self.workers,
            overwrite=self.overwrite,
        )


def run(args: VlmPretrainArgs) -> int:
    report = pretrain(args.config())
    print(format_report(report))
    return 0


@dataclass(frozen=True)
class VlmEvalArgs:
    """Evaluate a VLM folder (a `vlm pretrain` backbone, or any HF VLM of a supported family) on held-out
    VQA corpora: accuracy per question type beside chance and the majority answer, box-centre error."""

    backbone: Path  # the VLM folder (e.g. runs/vlm/backbone) or an ERVLA checkpoint (its backbone/)
    corpus: tuple[str, ...] = ()  # held-out VQA folders (default: <out>/corpora/{scenes,compositions})
    train_corpus: str | None = None  # where the majority answers come from (default: <out>/corpora/train)
    out: Path = Path("runs/vlm")  # the pre-training folder the defaults refer to
    eval_questions: int = 0  # short-answer questions per corpus (0 = all)
    eval_boxes: int = 100  # box questions decoded per corpus
    seed: int = 0  # evaluation subsets
    threads: int | None = None  # torch threads
    # "chat": the pre-training's format; "policy": an ERVLA checkpoint's own /cot prompt, the answer in the
    # CoT span (the format VQA co-training teaches: `ervla.vlm.prompt_probe`; short answers only)
    prompt: Literal["chat", "policy"] = "chat"

    def inputs(self) -> tuple[Path, tuple[str, ...], Any]:
        """The checked inputs of either prompt: (the VLM folder, the held-out corpora, the training corpus
        the majority answers come from); sets the torch threads."""
        from ervla.data.vqa import VqaCorpus

        if self.prompt == "policy" and not (self.backbone / "ervla_config.json").is_file():
            raise FileNotFoundError(
                f"--prompt policy asks an ERVLA checkpoint in its own prompt, but {self.backbone} has no "
                "ervla_config.json; give a checkpoint folder (train/checkpoints/step-N) or use --prompt chat"
            )
        folder = self.backbone
        if (folder / "backbone" / "config.json").is_file():  # an ERVLA checkpoint: the VLM it trained
            folder = folder / "backbone"
        if not (folder / "config.json").is_file():
            raise FileNotFoundError(
                f"{self.backbone} has no config.json; give a VLM folder such as runs/vlm/backbone, or an "
                "ERVLA checkpoint folder (its backbone/ is evaluated: knowledge retention)"
            )
        if self.threads:
            torch.set_num_threads(self.threads)
        corpora_ = self.corpus or tuple(str(self.out / "corpora" / s) for s in ("scenes", "compositions"))
        return folder, corpora_, VqaCorpus(self.train_corpus or self.out / "corpora" / "train")

    def run(self) -> dict[str, Any]:
        """{split name: `evaluate`'s dict} in the chat format; the policy prompt is asked by
        `ervla.vlm.prompt_probe.policy_eval` (it reads ERVLA checkpoints, a layer above this module)."""
        from ervla.data.vqa import VqaCorpus

        if self.prompt == "policy":
            raise ValueError("VlmEvalArgs.run asks the chat format; use ervla.vlm.prompt_probe.policy_eval")
        folder, corpora_, train = self.inputs()
        cfg = PretrainConfig(
            out=str(self.out), eval_questions=self.eval_questions, eval_boxes=self.eval_boxes, seed=self.seed
        )
        majority, prior = majority_answers(train), box_prior(train)
        vlm = Vlm.load(folder)
        return {Path(c).name: evaluate(vlm, VqaCorpus(c), cfg, majority, prior) for c in corpora_}


def run_eval(args: VlmEvalArgs) -> int:
    res = args.run()
    print(format_report({"after": res}))
    return 0
