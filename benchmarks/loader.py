"""A training batch's data work on one core (what a loader worker does per step), with and without its caches.

    .venv/bin/python benchmarks/loader.py --corpus runs/learning/random/train_data/corpus [--batches 40]

Builds the `learn-cpu` trainer's dataset on the given corpus (a shard folder; `benchmarks/learning.py`
writes them) and times `batch k -> collated tensors` (decode, augmentation, image processor, tokenizer) for
the same batch indices in two settings of one run:
  - baseline: no prompt-piece token cache and 32 row groups kept (what the loader did before);
  - cached:   the adapter's token cache and the row-group cache bounded by bytes (`Corpus(cache_mib=512)`).
Each setting first samples --warmup batches untimed (a random-access sampler fills its row-group cache
over the first passes, as it does in a long run); the timed batches follow. Prints seconds per batch and
the ratio. The batches of both settings are checked equal (the caches must not change a value).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from _common import pin_one_core


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", type=Path, required=True, help="a shard folder (holds corpus.json)")
    ap.add_argument("--backbone", type=Path, default=None, help="tiny backbone folder (default: build one)")
    ap.add_argument("--warmup", type=int, default=40, help="untimed batches per setting")
    ap.add_argument("--batches", type=int, default=40, help="timed batches per setting")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    pinned = pin_one_core()
    torch.set_num_threads(1)

    import ervla.model.vlm.adapters.base as adapters
    from ervla.model.vlm.tiny import build_tiny_checkpoint
    from ervla.train.config import CorpusEntry, get_train_preset
    from ervla.train.loader import MicroBatches
    from ervla.train.trainer import Trainer

    with tempfile.TemporaryDirectory() as tmp:
        backbone = args.backbone
        if backbone is None:
            backbone = Path(tmp) / "tiny"
            build_tiny_checkpoint(backbone)
        cfg = get_train_preset("learn-cpu", [f"model.backbone.model_id={backbone}", f"output_dir={tmp}/t"])
        cfg = replace(
            cfg, data=replace(cfg.data, corpora=(CorpusEntry("c", str(args.corpus), 1.0),), num_workers=0)
        )
        tr = Trainer(cfg)
    (corpus,) = tr.data.corpora
    group_bytes = corpus._row_group(0, 0)[0].nbytes  # the first group's size stands for all
    settings = {
        "baseline": (0, 32 * group_bytes),  # token cache size, row-group cache bytes
        "cached": (adapters.TOK_CACHE_SIZE, corpus._cache_bytes),
    }
    ks = range(args.warmup, args.warmup + args.batches)
    times, batches = {}, {}
    for name, (tok_size, cache_bytes) in settings.items():
        adapters.TOK_CACHE_SIZE = tok_size
        tr.processor.adapter._tok_cache.clear()
        corpus._groups.clear()
        corpus._cached_bytes, corpus._cache_bytes = 0, cache_bytes
        ds = MicroBatches(tr.data, tr.processor, 0, 1, tr.per)
        for k in range(args.warmup):
            ds[k]
        t = time.perf_counter()
        batches[name] = [ds[k] for k in ks]
        times[name] = (time.perf_counter() - t) / len(ks)
    for a, b in zip(batches["baseline"], batches["cached"], strict=True):
        for key, v in a.items():
            same = torch.equal(v, b[key]) if isinstance(v, torch.Tensor) else v == b[key]
            if not same:
                raise SystemExit(f"the caches changed batch field {key!r}: a bug")
    groups = sum(pf.metadata.num_row_groups for pf in corpus._files.values())
    print(
        f"loader, learn-cpu batch {tr.per} on {args.corpus} ({len(corpus)} frames, {groups}+ row groups of "
        f"~{group_bytes / 2**20:.1f} MiB), {pinned}, batches {ks.start}-{ks.stop - 1}:"
    )
    for name, s in times.items():
        print(f"  {name:9s} {s:.3f} s/batch")
    print(f"  speed-up  {times['baseline'] / times['cached']:.2f}x (the same batches, checked equal)")


if __name__ == "__main__":
    main()
