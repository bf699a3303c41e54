"""The training data as the loop reads it: micro-step k -> this rank's collated (optionally packed) batch, a
pure function of k (`MicroBatches`), its DataLoader, the per-draw seeds, and the torch threads a one-process
CPU run leaves to its loader workers."""

from __future__ import annotations

import contextlib
import logging
import os
import random
from typing import Any

import numpy as np
import torch

from ervla.data.corpus import MixtureDataset, hash_key
from ervla.model.vlm.packing import PackingConfig, pack_batch
from ervla.model.vlm.processor import ErvlaProcessor

logger = logging.getLogger(__name__)

GOAL_KEYS = ("goal", "goal_mask")  # the grasp-goal targets: only with data.sample.goal (`ervla.data.goal`)
MODEL_KEYS = ("state", "actions", "action_mask", "slots", "sources", "pack_stats", *GOAL_KEYS)  # not inputs
PACK_EXTRAS = ("state", "actions", "action_mask", "slots", *GOAL_KEYS)  # per-sample tensors packing reorders


def seed_of(*parts: int) -> int:
    """A seed that is a pure function of its parts (seed, micro-step or slot, rank, purpose tag)."""
    return int(hash_key(*parts) >> np.uint64(2))


class MicroBatches(torch.utils.data.Dataset):
    """Map-style: micro-step k -> this rank's collated batch (a pure function of k; safe in workers)."""

    def __init__(
        self,
        data: MixtureDataset,
        processor: ErvlaProcessor,
        rank: int,
        world: int,
        per: int,
        train: bool = True,
        packing: PackingConfig | None = None,
        force_cot: bool | None = None,
    ):
        self.data, self.processor, self.train = data, processor, train
        # validation: False = every sample /no_cot (what a deployed policy runs), True = /cot with the
        # ground-truth CoT wherever one exists (teacher forcing); None = the processor's reasoning dropout
        self.force_cot = force_cot
        self.rank, self.world, self.per = rank, world, per
        self.packing = packing if train else None  # validation batches stay right padded

    def __len__(self) -> int:
        return 2**62

    def __getitem__(self, k: int) -> dict[str, Any]:
        slots = self.data.sampler.slots(int(k), self.rank, self.world, self.per)
        samples = [self.data.sample(int(g), train=self.train) for g in slots]
        if self.force_cot is not None:
            for s in samples:
                s["force_cot"] = self.force_cot and bool(self.processor.serialize(s["cot"]))
        # the processor draws once per sample, in order: hand it each sample's own draw (reasoning dropout
        # then depends on the slot only, not on how the batch is split over ranks)
        draws = Draws([random.Random(s["rng_seed"]).random() for s in samples])
        batch = dict(self.processor(samples, train=self.train, rng=draws))
        batch["state"] = torch.as_tensor(np.stack([s["state"] for s in samples]))
        batch["actions"] = torch.as_tensor(np.stack([s["actions"] for s in samples]))
        batch["action_mask"] = torch.as_tensor(np.stack([s["action_mask"] for s in samples]))
        batch["slots"] = torch.as_tensor(np.asarray(slots, dtype=np.int64))
        batch["sources"] = [s["source"] for s in samples]
        if any("goal" in s for s in samples):  # an action-free (VQA) sample has no goal: masked out
            width = batch["state"].shape[1]
            batch["goal"] = torch.as_tensor(
                np.stack([s.get("goal", np.zeros(width, np.float32)) for s in samples])
            )
            batch["goal_mask"] = torch.as_tensor(
                np.stack([s.get("goal_mask", np.zeros(width, bool)) for s in samples])
            )
        if self.packing is not None:
            batch = self._pack(batch)
        return batch

    def _pack(self, batch: dict[str, Any]) -> dict[str, Any]:
        """FFD-pack this draw: per-sample tensors (and the slots that seed each sample's flow noise) follow
        their sample into the packed order; samples over the budget are dropped and counted."""
        extras = {k: batch[k] for k in PACK_EXTRAS if k in batch}
        inputs = {k: v for k, v in batch.items() if k not in MODEL_KEYS}
        merge = int(getattr(self.processor.image_processor, "merge_size", 2))  # image tokens per patch grid
        packed, stats = pack_batch(inputs, self.packing, extras=extras, merge_size=merge)
        packed["sources"] = [batch["sources"][i] for i in packed["sample_index"].tolist()]
        packed["pack_stats"] = {
            "pack/rows": stats.n_rows,
            "pack/samples": stats.n_packed,
            "pack/skipped": len(stats.skipped),
            "pack/tokens": stats.tokens,
            "pack/efficiency": stats.efficiency,
        }
        return packed


class Draws:
    """A `random()` source replaying given values (one per sample) for `ErvlaProcessor.__call__`."""

    def __init__(self, values: list[float]):
        self._it = iter(values)

    def random(self) -> float:
        return next(self._it)


def identity(batch: Any) -> Any:
    return batch


def make_loader(dataset: MicroBatches, start: int, stop: int, workers: int) -> torch.utils.data.DataLoader:
    """Micro-steps start..stop-1 of `dataset`, in order, decoded in `workers` processes."""
    return torch.utils.data.DataLoader(
        dataset, batch_size=None, sampler=range(start, stop), num_workers=workers, collate_fn=identity
    )


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def training_threads(workers: int) -> int:
    """Intra-op threads for a one-process CPU run beside `workers` loader processes: the cores this process
    may use minus one per worker (at least 1). A worker decodes and augments on a core of its own, and
    threads beyond the rest contend with it: learn-cpu on 2 cores, 1 thread + 1 worker 0.43 s/step against
    0.51 for 2 threads + 1 worker (and 0.58 for 2 threads in-process)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores - workers)


@contextlib.contextmanager
def cpu_threads_beside_loader(device: torch.device, workers: int, world: int):
    """Lower torch's intra-op threads to `training_threads(workers)` for a one-process CPU run with loader
    workers, and restore them after. Never raises the count (a caller's lower setting stands); multi-process
    runs are left to their launcher (torchrun sets OMP_NUM_THREADS per rank)."""
    before = torch.get_num_threads()
    n = training_threads(workers)
    lower = device.type == "cpu" and workers > 0 and world == 1 and n < before
    if lower:
        torch.set_num_threads(n)
        logger.info(
            "training on %d torch thread(s) instead of %d, leaving cores to %d data loader worker(s)",
            n, before, workers,
        )  # fmt: skip
    try:
        yield
    finally:
        if lower:
            torch.set_num_threads(before)
