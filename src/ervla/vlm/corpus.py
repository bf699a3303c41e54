"""Knowledge corpora on disk: rendered scenes + typed questions in the LLaVA layout of `ervla.data.vqa`.

A split is one folder (`vqa.json`, `images/`, `vqa_meta.json`) that `ervla.data.vqa.VqaCorpus` reads as any
VQA corpus (so it also mixes into ERVLA training); each record carries two extra lists beside its
conversation, `types` and `options` (one per answer: the question type and how many answers were
plausible), which the evaluation reads for per-type accuracy and chance. Records of other VQA corpora have
no types: their questions count as type "other" (a user's own annotated data pre-trains the same way).

Scenes render in worker processes (spawned, killed with their parent, at most two scenes in flight per
worker); the folder is written whole and atomically, so a killed build leaves nothing half-written.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
from collections import Counter, deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ervla.data.vqa import VQA_FILE, VQA_META_FILE, write_record
from ervla.io_utils import atomic_directory
from ervla.vlm.scenes import SPLITS, SceneConfig, render_scene, scene_questions, select_questions

log = logging.getLogger(__name__)

KNOWLEDGE_FORMAT = "ervla.knowledge/1"  # vqa_meta.json "format" of a knowledge split


@dataclass(frozen=True)
class KnowledgeDataConfig:
    """Which scenes each split renders."""

    train_scenes: int = 2000  # scenes of the training split (~0.33 s each on one core)
    eval_scenes: int = 150  # scenes of each held-out split (`scenes`, `compositions`)
    seed: int = 300_000  # seed of scene 0 (away from demonstration, evaluation and `sim vqa` seeds)
    scene: SceneConfig = field(default_factory=SceneConfig)  # sampling and rendering of a scene
    jpeg_quality: int = 95  # stored frames (colour questions need faithful colours)


def _scene_record(split: str, index: int, seed: int, cfg: SceneConfig, keep_all: bool):
    """Render one scene -> (images, views, [QA]) (runs in a worker)."""
    scene = render_scene(split, index, seed, cfg)
    rng = np.random.default_rng([seed, index, SPLITS.index(split)])
    qas = scene_questions(scene, rng)
    if not keep_all:
        qas = select_questions(qas, rng, cfg.max_questions, cfg.max_boxes)
    return scene.images, tuple(cfg.views), qas


def _init_worker() -> None:
    from ervla.annotate.executors import die_with_parent

    os.environ.setdefault("LP_NUM_THREADS", "1")  # one rasteriser thread per worker
    die_with_parent()  # a killed build leaves no simulator processes behind


def _records(split: str, n: int, data: KnowledgeDataConfig, workers: int, keep_all: bool) -> Iterator[Any]:
    seed, cfg = data.seed, data.scene
    if workers <= 1:
        for i in range(n):
            yield _scene_record(split, i, seed, cfg, keep_all)
        return
    ctx = mp.get_context("spawn")  # GL contexts and MuJoCo state must not be forked
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool:
        pending: deque = deque()
        nxt = 0
        while nxt < n or pending:
            while nxt < n and len(pending) < 2 * workers:
                pending.append(pool.submit(_scene_record, split, nxt, seed, cfg, keep_all))
                nxt += 1
            yield pending.popleft().result()


def build_split(
    out: str | Path, split: str, data: KnowledgeDataConfig, workers: int = 1, overwrite: bool = False
) -> dict[str, Any]:
    """Render the scenes of `split` into folder `out` (LLaVA layout + types); returns the meta written.
    Held-out splits keep every question a scene supports (the evaluation set); train keeps
    `scene.max_questions` per scene, types balanced."""
    from ervla.progress import progress_bar

    if split not in SPLITS:
        raise ValueError(f"split={split!r}; use one of {SPLITS}")
    n = data.train_scenes if split == "train" else data.eval_scenes
    if n < 1:
        raise ValueError(f"{split} scenes = {n}; use >= 1")
    records, types = [], Counter()
    with atomic_directory(out, overwrite=overwrite) as tmp:
        (tmp / "images").mkdir()
        bar = progress_bar(total=n, desc=f"knowledge scenes ({split})", unit="scene")
        for i, (images, views, qas) in enumerate(_records(split, n, data, workers, split != "train")):
            bar.update(1)
            if not qas:
                continue
            rec = write_record(
                tmp,
                f"{split}{i:06d}",
                images,
                views,
                [(x.question, x.answer) for x in qas],
                data.jpeg_quality,
            )
            rec["types"] = [x.type for x in qas]
            rec["options"] = [x.options for x in qas]
            records.append(rec)
            types.update(x.type for x in qas)
        bar.close()
        if not records:
            raise ValueError(f"no scene of split {split!r} produced a question; check the scene config")
        (tmp / VQA_FILE).write_text(json.dumps(records))
        meta = {
            "format": KNOWLEDGE_FORMAT,
            "name": f"knowledge-{split}",
            "source": "ervla vlm pretrain",
            "split": split,
            "scenes": n,
            "records": len(records),
            "questions": sum(types.values()),
            "types": dict(sorted(types.items())),
            "data": asdict(data),
        }
        (tmp / VQA_META_FILE).write_text(json.dumps(meta, indent=2))
    log.info("knowledge split %s: %d scenes, %d questions -> %s", split, n, meta["questions"], out)
    return meta


def typed_record(corpus: Any, r: int, images: bool = True) -> dict[str, Any]:
    """Record r of a `VqaCorpus` with `types` / `options` lists (type "other" and 0 options where the corpus
    does not say); a length mismatch is a named error."""
    rec = corpus.record(r, images=images)
    n = len(rec["qa"])
    rec.setdefault("types", ["other"] * n)
    rec.setdefault("options", [0] * n)
    if len(rec["types"]) != n or len(rec["options"]) != n:
        raise ValueError(
            f"VQA corpus {corpus.name!r} record {rec['id']!r}: 'types' / 'options' must have one entry per "
            f"answer ({n}), got {len(rec['types'])} / {len(rec['options'])}"
        )
    rec["options"] = [int(o) for o in rec["options"]]
    return rec
