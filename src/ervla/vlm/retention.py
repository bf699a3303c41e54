"""Knowledge retention: a VLM's held-out VQA accuracy before and after action training, paired per question.

The paper's knowledge truncation and insulation exist to keep what the VLM knew while the action expert
trains; this is the metric that judges them on it. `knowledge` evaluates one VLM folder (a `vlm pretrain`
backbone, or an ERVLA checkpoint's `backbone/`) on the pre-training's held-out splits and caches the result;
`retention` pairs an "after" with its "before" over the same questions (several seeds pool their paired
differences) and gives the change with a 95% percentile-bootstrap interval.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

SPLITS = ("scenes", "compositions")  # the held-out splits of a `vlm pretrain` folder (corpora/<split>)


def paired_ci(
    before: Sequence[int], after: Sequence[int], n_boot: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(after) - mean(before) over paired questions -> (difference, 95% low, 95% high), bootstrapped."""
    x = np.asarray(after, float) - np.asarray(before, float)
    if x.size == 0:
        raise ValueError("paired_ci needs at least one paired question")
    rng = np.random.default_rng(seed)
    boots = x[rng.integers(0, len(x), (n_boot, len(x)))].mean(1)
    return float(x.mean()), float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def paired_scene_ci(
    before: Sequence[int], after: Sequence[int], questions: Sequence[str], n_boot: int = 4000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(after) - mean(before) over paired questions, with a 95% interval that resamples held-out scenes
    (question ids "<scene>/<n>"), each with all its questions: the questions of one scene share an image, so
    they are not independent draws. -> (difference, 95% low, 95% high)."""
    if not len(after) == len(before) == len(questions) or not questions:
        raise ValueError(
            f"paired_scene_ci: {len(before)} / {len(after)} paired answers for {len(questions)} question "
            "ids; give one answer before and one after per question"
        )
    x = np.asarray(after, float) - np.asarray(before, float)
    _, scene = np.unique([str(q).split("/", 1)[0] for q in questions], return_inverse=True)
    sums = np.bincount(scene, weights=x)
    counts = np.bincount(scene).astype(float)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(sums), (n_boot, len(sums)))
    boots = sums[pick].sum(1) / counts[pick].sum(1)
    return float(x.mean()), float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def check_vlm_dir(vlm_dir: Path) -> None:
    """Refuse a folder without the corpora a retention probe reads (train for the majority answers, and
    the held-out splits), naming the one missing."""
    for split in ("train", *SPLITS):
        if not (Path(vlm_dir) / "corpora" / split).is_dir():
            raise FileNotFoundError(
                f"{vlm_dir} has no corpora/{split}; give the folder `ervla vlm pretrain --out` wrote"
            )


def knowledge(backbone: Path, vlm_dir: Path, questions: int, cache: Path | None = None) -> dict[str, Any]:
    """Held-out knowledge of the VLM in `backbone` on `vlm_dir`'s held-out splits -> {split: evaluate()'s
    dict, with per-question `correct` and `questions`}; read from / written to `cache` (JSON) when given.
    The question subset is drawn from a fixed seed, so before and after see the same questions."""
    from ervla.data.vqa import VqaCorpus
    from ervla.io_utils import atomic_write_json
    from ervla.vlm.pretrain import PretrainConfig, Vlm, evaluate, majority_answers

    if cache is not None and cache.is_file():
        return json.loads(cache.read_text())
    vlm_dir = Path(vlm_dir)
    check_vlm_dir(vlm_dir)
    majority = majority_answers(VqaCorpus(vlm_dir / "corpora" / "train"))
    cfg = PretrainConfig(eval_questions=questions, eval_boxes=0, seed=0)
    vlm = Vlm.load(backbone)
    out = {s: evaluate(vlm, VqaCorpus(vlm_dir / "corpora" / s), cfg, majority) for s in SPLITS}
    if cache is not None:
        atomic_write_json(cache, out, indent=None)
    return out


def retention(before: Mapping[str, Any], afters: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per split: accuracy before, mean accuracy after (over `afters`, e.g. one per seed), the paired change
    with its 95% interval (every after's per-question differences pooled), and the answer-NLL change."""
    out: dict[str, dict[str, Any]] = {}
    for s in SPLITS:
        b = before[s]
        xs_b: list[int] = []
        xs_a: list[int] = []
        for a in afters:
            if a[s]["questions"] != b["questions"]:
                raise ValueError(f"split {s}: the after-evaluation asked other questions than the before")
            xs_b += list(b["correct"])
            xs_a += list(a[s]["correct"])
        d, lo, hi = paired_ci(xs_b, xs_a)
        out[s] = {
            "before": float(b["short_accuracy"]),
            "after": float(np.mean([a[s]["short_accuracy"] for a in afters])),
            "delta": d,
            "delta_ci95": [lo, hi],
            "nll_delta": float(np.mean([a[s]["answer_nll"] for a in afters]) - b["answer_nll"]),
            "questions": len(b["correct"]),
            "runs": len(afters),
        }
    return out
