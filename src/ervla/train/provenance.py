"""What a training run records of its corpora, and the check `--resume` makes against it.

A checkpoint's train_state/trainer.json lists every training corpus with its content fingerprint
(`ervla.data.corpus.Corpus.fingerprint`: corpus.json, which records the corpus's own source, plus the bytes
of episodes.parquet). Resuming onto a corpus whose fingerprint differs is refused: the checkpoint's
normalization stats were computed on the old content and the sampler's size and permutation follow the old
frame count, so the run would continue on other data than it reports. Checkpoints written before
fingerprints were recorded carry none and resume unchecked. Each entry also records who wrote the corpus's
plans (`ervla.train.corpus_checks.plan_sources`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ervla.train.corpus_checks import plan_sources

logger = logging.getLogger(__name__)


def corpus_records(corpora: Sequence[Any], entries: Sequence[Any]) -> list[dict[str, Any]]:
    """[{name, path, fingerprint, plan_sources}] of the training corpora (fingerprint None for corpora
    without one; plan_sources: episodes per plan provenance, None where the corpus records none)."""
    return [
        {
            "name": e.name,
            "path": str(e.path),
            "fingerprint": getattr(c, "fingerprint", None),
            "plan_sources": plan_sources(getattr(c, "meta", None)),
        }
        for c, e in zip(corpora, entries, strict=True)
    ]


def check_resume_corpora(
    recorded: list[dict[str, Any]] | None, current: list[dict[str, Any]], ckpt: Path
) -> None:
    """Raise ValueError naming the first corpus whose content changed since checkpoint `ckpt` was written."""
    if recorded is None:
        logger.warning(
            "checkpoint %s records no corpus fingerprints (written by an older ervla): whether the corpora "
            "changed since cannot be checked",
            ckpt,
        )
        return
    before = {r["name"]: r for r in recorded}
    for now in current:
        old = before.get(now["name"])
        if old is None or old.get("fingerprint") is None or now["fingerprint"] is None:
            continue  # a corpus added by --config, or one (VQA) without a fingerprint: nothing to compare
        if old["fingerprint"] != now["fingerprint"]:
            raise ValueError(
                f"--resume {ckpt}: corpus {now['name']!r} ({now['path']}) changed since the run started on "
                f"it (fingerprint {old['fingerprint'][:12]} -> {now['fingerprint'][:12]}: rebuilt, edited); "
                "the checkpoint's normalization stats and sampler size belong to the old content. Start a "
                "new run on it (another output_dir), or restore the corpus as it was"
            )
