"""Knowledge in the policy's own prompt: held-out VQA asked the way VQA co-training asks it.

`ervla.vlm.retention.knowledge` asks a backbone its held-out questions in the pre-training's chat format
(images, the question, the answer as the assistant's turn). Action training that mixes VQA in
(`ervla.data.vqa.build_vqa_sample`) teaches the answers in another format: ERVLA's prompt, with the
question where the instruction goes, `/cot`, and the answer in the `<cot>...</cot>` span. A backbone can
lose the first format while it keeps (or learns) the second, and the chat-format metric would read that as
forgetting. `prompt_knowledge` asks the same questions (the same deterministic subset, so results pair
with `knowledge`'s question for question) in the ERVLA format and scores them the same way: a short answer
counts when every token of its `<cot>` span (the closing `</cot>` included) is the teacher-forced argmax,
which is what greedy decoding of the span would write. The state is zeros and no action is read: a VQA
sample carries none in training either.

`checkpoint_knowledge` probes a saved ERVLA checkpoint; `initial_knowledge` probes the model that
checkpoint started from (its config with the pre-trained backbone it names, fresh heads and fresh
special-token embeddings), the "before" of the comparison.
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

logger = logging.getLogger(__name__)


@torch.no_grad()
def prompt_knowledge(
    model: Any, processor: Any, corpus: Any, questions: int, majority: dict[str, str], seed: int = 0,
    batch_size: int = 16,
) -> dict[str, Any]:  # fmt: skip
    """ERVLA model + its processor + a `VqaCorpus` split -> the short-answer part of
    `ervla.vlm.pretrain.evaluate`'s dict ("types", "short_accuracy", "short_n", "answer_nll", "correct",
    "questions"), every question single-turn in the ERVLA /cot prompt. questions: how many short
    questions (the subset `evaluate` draws with the same count and seed)."""
    from ervla.vlm.corpus import typed_record
    from ervla.vlm.pretrain import question_subset, short_report

    was_training = model.training
    device = next(model.parameters()).device
    model.eval()
    short, _ = question_subset(corpus, questions, 0, seed)
    correct: list[int] = []
    answers: list[str] = []
    nll_sum, nll_tokens = 0.0, 0
    records: dict[int, dict] = {}
    for i in range(0, len(short), batch_size):
        chunk = short[i : i + batch_size]
        samples = []
        for r, k, _, _ in chunk:
            if r not in records:
                if len(records) > 256:  # questions come record by record: a small cache bounds the memory
                    records.clear()
                records[r] = typed_record(corpus, r)
            rec = records[r]
            q, a = rec["qa"][k]
            answers.append(a)
            samples.append({
                "images": rec["images"], "views": tuple(rec["views"]), "instruction": q, "cot_text": a,
                "force_cot": True,
            })  # fmt: skip
        batch = {k: v.to(device) for k, v in processor(samples, train=False).items()}
        state = torch.zeros(len(samples), model.cfg.backbone.state_dim, device=device)
        out = model.backbone(batch, state, compute_lm_loss=False)
        target = batch["labels"][:, 1:]  # token t+1 is predicted at position t
        sel = target != -100
        logits = model.backbone.logits(out.hidden[:, :-1][sel])  # (M, V): the LM head on the span only
        ce = F.cross_entropy(logits, target[sel], reduction="none")
        hit = logits.argmax(-1) == target[sel]
        owner = torch.arange(len(samples), device=device)[:, None].expand_as(target)[sel]
        wrong = torch.zeros(len(samples), dtype=torch.long, device=device).index_add(0, owner, (~hit).long())
        nll_sum, nll_tokens = nll_sum + float(ce.sum()), nll_tokens + int(sel.sum())
        correct += [int(w == 0) for w in wrong.tolist()]
    model.train(was_training)
    # answer_nll: per token of the <cot> span, </cot> included
    return short_report(corpus, short, correct, answers, majority, nll_sum, nll_tokens) | {
        "format": "ervla /cot prompt"
    }


def _probe_splits(model: Any, processor: Any, vlm_dir: Path, questions: int, cache: Path | None) -> dict:
    from ervla.data.vqa import VqaCorpus
    from ervla.io_utils import atomic_write_json
    from ervla.vlm.pretrain import majority_answers
    from ervla.vlm.retention import SPLITS

    majority = majority_answers(VqaCorpus(vlm_dir / "corpora" / "train"))
    out = {s: prompt_knowledge(model, processor, VqaCorpus(vlm_dir / "corpora" / s), questions, majority)
           for s in SPLITS}  # fmt: skip
    if cache is not None:
        atomic_write_json(cache, out, indent=None)
    return out


def load_checkpoint(checkpoint: Path) -> tuple[Any, Any]:
    """An ERVLA checkpoint folder (ervla_config.json, backbone/) -> (model in float32, its processor)."""
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.processor import ErvlaProcessor

    checkpoint = Path(checkpoint)
    if not (checkpoint / "ervla_config.json").is_file():
        raise FileNotFoundError(
            f"{checkpoint} has no ervla_config.json; give an ERVLA checkpoint folder (train/checkpoints/"
            "step-N); the AR CoT+FAST baseline is asked in the chat format only (ervla.vlm.retention)"
        )
    model = ERVLA.from_pretrained(checkpoint, torch_dtype="float32")
    return model, ErvlaProcessor.from_pretrained(checkpoint / "backbone", action_horizon=model.cfg.horizon)


def checkpoint_knowledge(checkpoint: Path, vlm_dir: Path, questions: int, cache: Path | None = None) -> dict:
    """A saved ERVLA checkpoint (a folder with ervla_config.json and backbone/) -> {split: prompt_knowledge
    dict} on `vlm_dir`'s held-out splits; read from / written to `cache` (JSON) when given."""
    from ervla.vlm.retention import check_vlm_dir

    if cache is not None and cache.is_file():
        return json.loads(cache.read_text())
    check_vlm_dir(Path(vlm_dir))
    model, processor = load_checkpoint(checkpoint)
    return _probe_splits(model, processor, Path(vlm_dir), questions, cache)


def initial_knowledge(
    checkpoint: Path, vlm_dir: Path, questions: int, cache: Path | None = None, seed: int = 0
) -> dict:
    """The model `checkpoint` started from: its config with the backbone it names (model_id, the
    pre-trained VLM), fresh heads, and the special-token embeddings drawn under `seed` -> {split:
    prompt_knowledge dict}; cached like `checkpoint_knowledge`."""
    from ervla.model.config import ERVLAConfig
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.processor import ErvlaProcessor
    from ervla.vlm.retention import check_vlm_dir

    if cache is not None and cache.is_file():
        return json.loads(cache.read_text())
    checkpoint, vlm_dir = Path(checkpoint), Path(vlm_dir)
    check_vlm_dir(vlm_dir)
    cfg = ERVLAConfig.load(checkpoint / "ervla_config.json")
    cfg = replace(cfg, backbone=replace(cfg.backbone, torch_dtype="float32"))
    if not Path(cfg.backbone.model_id).is_dir():
        raise FileNotFoundError(
            f"{checkpoint}'s backbone.model_id {cfg.backbone.model_id} is not a folder here; the starting "
            "model is rebuilt from it (pre-train it again, or probe the checkpoint alone)"
        )
    with torch.random.fork_rng():  # the caller's global generator is left as it was
        torch.manual_seed(seed)  # the special-token embeddings and the fresh heads
        model = ERVLA.from_config(cfg)
    processor = ErvlaProcessor.for_backbone(model.backbone, cfg.processor)
    logger.info("probing the starting model of %s (backbone %s)", checkpoint, cfg.backbone.model_id)
    return _probe_splits(model, processor, vlm_dir, questions, cache)


def policy_eval(args: Any) -> dict[str, Any]:
    """`ervla vlm eval --prompt policy`: a `VlmEvalArgs` -> {split name: prompt_knowledge dict} of the
    ERVLA checkpoint `args.backbone` on its held-out corpora (checked by `args.inputs()`)."""
    from ervla.data.vqa import VqaCorpus
    from ervla.vlm.pretrain import majority_answers

    _, corpora, train = args.inputs()
    majority = majority_answers(train)
    model, processor = load_checkpoint(args.backbone)
    n, seed = args.eval_questions, args.seed
    probe = {c: prompt_knowledge(model, processor, VqaCorpus(c), n, majority, seed) for c in corpora}
    return {Path(c).name: r for c, r in probe.items()}
