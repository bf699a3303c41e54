"""Training corpora: a weighted mixture of shard folders and a stateless deterministic sampler.

The shard folder's format (corpus.json, episodes.parquet, frames-*.parquet, stats.json and their
caches) is `ervla.data.shards`; `Corpus`, `write_corpus` and the file names are importable from here too.

Sampler (`MixtureSampler`): global sample slot g = micro_step * global_micro_batch + rank * per_rank + j.
Slot g picks its corpus with a counter-based hash of (seed, g) against the cumulative weights, and its
frame as position g mod n_c of a keyed bijection of [0, n_c) (a Feistel permutation, one key per
(seed, corpus, epoch = g // n_c)). Everything is a pure function of (seed, step, rank, world size): resume
needs no sampler state, ranks get disjoint slots, and within one epoch a corpus never repeats a frame.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ervla.data.convert import convert
from ervla.data.embodiments import EmbodimentStats, check_embodiment_name
from ervla.data.samples import SampleConfig

# the shard format's public names stay importable from here, where scripts and tests have imported them
from ervla.data.shards import CORPUS_FORMAT as CORPUS_FORMAT
from ervla.data.shards import EPISODES_FILE as EPISODES_FILE
from ervla.data.shards import META_FILE as META_FILE
from ervla.data.shards import STATS_FILE as STATS_FILE
from ervla.data.shards import Corpus
from ervla.data.shards import sim_setting as sim_setting
from ervla.data.shards import write_corpus as write_corpus
from ervla.data.stats import DatasetStats
from ervla.data.vqa import VqaCorpus, build_vqa_sample, is_vqa_corpus

logger = logging.getLogger(__name__)

# Appendix C, Table "Pre-training data mixture": nominal sampling weights
PRETRAIN_MIXTURE_WEIGHTS: dict[str, float] = {
    "agibot": 0.518,
    "droid": 0.180,
    "fractal": 0.120,
    "bridge": 0.100,
    "molmoact": 0.082,
}


def convert_dataset(
    path: str | Path, out: str, name: str, spec: Any = None, skip_invalid: bool = True, **kwargs: Any
) -> str:
    """Any dataset `ervla.data.source.open_source` reads (LeRobot v3/v2.1, HDF5) -> a shard folder.

    Built in a temporary folder and swapped in whole; frames are decoded before writing (undecodable
    episodes are skipped and counted with skip_invalid); outliers stop it unless accept_outliers=True.
    See `ervla.data.convert.convert` (which returns the full report) for the options.
    """
    return convert(path, out, name, spec, skip_invalid=skip_invalid, **kwargs).out


# ---------------------------------------------------------------------------------------------------------
# the mixture sampler

_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finalizer on uint64 arrays (wrapping arithmetic): a counter-based hash."""
    with np.errstate(over="ignore"):
        x = np.asarray(x, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def hash_key(*parts: int) -> np.uint64:
    """A 64-bit key mixed from integer parts (seed, corpus, epoch, ...): the sampler's only randomness."""
    h = np.zeros(1, dtype=np.uint64)
    for p in parts:
        h = _mix64(h ^ np.uint64(int(p) & 0xFFFFFFFFFFFFFFFF))
    return h[0]


def feistel_permute(x: np.ndarray, n: int, key: int) -> np.ndarray:
    """A keyed bijection of [0, n) applied to x (values in [0, n)): 4 Feistel rounds + cycle walking."""
    x = np.asarray(x, dtype=np.uint64)
    if n <= 1:
        return np.zeros_like(x)
    half = max(1, (int(n - 1).bit_length() + 1) // 2)
    mask = np.uint64((1 << half) - 1)
    keys = [hash_key(key, r) for r in range(4)]

    def rounds(v: np.ndarray) -> np.ndarray:
        left, right = v >> np.uint64(half), v & mask
        for k in keys:
            left, right = right, left ^ (_mix64(right ^ k) & mask)
        return (left << np.uint64(half)) | right

    out = rounds(x)
    bad = out >= np.uint64(n)
    while bad.any():  # cycle walking: the domain 2^(2 half) < 4 n, so few walks are expected
        out[bad] = rounds(out[bad])
        bad = out >= np.uint64(n)
    return out


def sample_seed(seed: int, slot: int | np.ndarray) -> np.ndarray:
    """The per-sample seed (augmentation, CoT dropout) of global slot(s) g: a hash of (seed, g)."""
    return _mix64(np.asarray(slot, dtype=np.uint64) ^ hash_key(seed, 0x5A))


@dataclass(frozen=True)
class MixtureSampler:
    """Weighted mixture of corpora of `sizes` samples; `draw(slots)` -> (corpus ids, local indices)."""

    sizes: tuple[int, ...]  # samples per corpus (its sample_rows length)
    weights: tuple[float, ...]  # nominal sampling weights (normalized here)
    seed: int = 0  # the run seed

    def __post_init__(self) -> None:
        if len(self.sizes) != len(self.weights) or not self.sizes:
            raise ValueError(f"mixture: {len(self.sizes)} corpora but {len(self.weights)} weights; one each")
        if any(w < 0 for w in self.weights) or sum(self.weights) <= 0:
            raise ValueError(f"mixture weights {self.weights} must be >= 0 with a positive sum")
        bad = [i for i, (n, w) in enumerate(zip(self.sizes, self.weights, strict=True)) if w > 0 and n < 1]
        if bad:
            raise ValueError(
                f"mixture corpora {bad} have weight > 0 but no samples; give them data or weight 0"
            )

    @property
    def probabilities(self) -> np.ndarray:
        w = np.asarray(self.weights, dtype=np.float64)
        return w / w.sum()

    def draw(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global slots g (K,) -> corpus ids (K,) int64 and indices into that corpus (K,) int64."""
        slots = np.asarray(slots, dtype=np.uint64)
        u = (_mix64(slots ^ hash_key(self.seed, 0xC0)) >> np.uint64(11)).astype(np.float64) / float(1 << 53)
        cum = np.cumsum(self.probabilities)
        cid = np.minimum(np.searchsorted(cum, u, side="right"), len(cum) - 1).astype(np.int64)
        idx = np.zeros(len(slots), dtype=np.int64)
        for c in np.unique(cid):
            sel = cid == c
            n = np.uint64(self.sizes[c])
            g = slots[sel]
            epoch, pos = g // n, g % n
            out = np.zeros(len(g), dtype=np.uint64)
            for e in np.unique(epoch):
                m = epoch == e
                out[m] = feistel_permute(pos[m], int(n), int(hash_key(self.seed, int(c), int(e))))
            idx[sel] = out.astype(np.int64)
        return cid, idx

    def slots(self, step: int, rank: int, world_size: int, per_rank: int) -> np.ndarray:
        """The global slots of (micro) step `step` on `rank`: disjoint across ranks, contiguous per rank."""
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world_size {world_size}")
        start = (step * world_size + rank) * per_rank
        return np.arange(start, start + per_rank, dtype=np.uint64)

    def indices(self, step: int, rank: int, world_size: int, per_rank: int) -> tuple[np.ndarray, np.ndarray]:
        return self.draw(self.slots(step, rank, world_size, per_rank))


# ---------------------------------------------------------------------------------------------------------
# the mixture of corpora as samples


def open_corpus(url: str | Path, cache_mib: float = 512.0) -> Any:
    """A training shard folder (`Corpus`, keeping up to cache_mib of decoded row groups) or an action-free
    VQA corpus (`ervla.data.vqa.VqaCorpus`: a LLaVA-style JSON, or a folder holding vqa.json), whichever
    `url` is."""
    return VqaCorpus(url) if is_vqa_corpus(url) else Corpus(url, cache_mib=cache_mib)


class MixtureDataset:
    """Corpora + weights + SampleConfig -> samples of global slots (`ervla.data.samples.build_sample`).

    Normalization is per embodiment (`ervla.data.embodiments`): corpora are grouped by `embodiments`
    (one name per corpus; default each corpus's own name), each group gets the stats of its transformed
    targets, and every sample is normalized with its group's stats before the padding to the shared width.
    A group's corpora must share the action/state layout; different groups may differ in width (7-d + 14-d).
    Pass `stats` to reuse saved ones (resume, validation): an `EmbodimentStats` must hold every group,
    except that a one-embodiment set serves a one-group mixture of any name (a validation corpus under its
    own label); a plain `DatasetStats` normalizes every corpus (they then share one layout).
    """

    def __init__(
        self,
        corpora: Sequence[Corpus],
        weights: Sequence[float],
        cfg: SampleConfig,
        seed: int = 0,
        stats: DatasetStats | EmbodimentStats | None = None,
        embodiments: Sequence[str | None] | None = None,
    ):
        from ervla.data.normalize import Normalizer

        self.corpora = list(corpora)  # the opened shard folders
        self.cfg = cfg  # chunking, deltas, augmentation
        self.seed = seed  # run seed: fixes the mixture draws and every sample's augmentation
        self.rows = [c.sample_rows(cfg) for c in self.corpora]  # per corpus: rows that start a sample
        self.sampler = MixtureSampler(tuple(len(r) for r in self.rows), tuple(weights), seed)
        names = list(embodiments) if embodiments is not None else [None] * len(self.corpora)
        if len(names) != len(self.corpora):
            raise ValueError(f"mixture: {len(self.corpora)} corpora but {len(names)} embodiment names")
        # per corpus: the embodiment (stats group) it is normalized with; None: action-free (VQA) corpora
        self.embodiment_of: list[str | None] = [
            None if c.kind == "vqa" else check_embodiment_name(n or c.name, c.url)
            for n, c in zip(names, self.corpora, strict=True)
        ]
        groups = [g for g in dict.fromkeys(self.embodiment_of) if g is not None]
        if not groups:
            raise ValueError(
                "the mixture has only action-free (VQA) corpora; add at least one action corpus (its stats "
                "are what the policy normalizes with)"
            )
        _check_group_layouts(self.corpora, self.embodiment_of)
        if stats is None:
            self.embodiment_stats = self._compute_stats(groups)
        elif isinstance(stats, DatasetStats):  # one set given: every corpus is normalized with it
            self.embodiment_stats = EmbodimentStats(dict.fromkeys(groups, stats), groups[0])
        else:
            self.embodiment_stats = _match_stats(EmbodimentStats.coerce(stats, groups[0]), groups)
            if len(groups) == 1 and groups[0] not in self.embodiment_stats:  # a validation label
                default = self.embodiment_stats.default
                self.embodiment_of = [None if e is None else default for e in self.embodiment_of]
        # per embodiment: the Gaussian normalizer of its samples
        self.normalizers = {
            n: Normalizer(self.embodiment_stats[n], "gaussian")
            for n in dict.fromkeys(self.embodiment_of)
            if n is not None
        }

    def _compute_stats(self, groups: list[str]) -> EmbodimentStats:
        from ervla.data.samples import sample_stats
        from ervla.data.stats_cache import cached_sample_stats, local_folder

        by_name = {}
        for g in groups:
            members = [c for c, n in zip(self.corpora, self.embodiment_of, strict=True) if n == g]

            def compute(members: list[Corpus] = members) -> DatasetStats:
                arrays = (c.episode_arrays(e) for c in members for e in range(c.num_episodes))
                return sample_stats(arrays, self.cfg)

            # computed once per (corpora, config) and cached in the first member's folder: every rank and
            # every later run reads the same bits (`ervla.data.stats_cache`)
            identities = [getattr(c, "identity", None) for c in members]
            folder = local_folder(members[0].url) if all(identities) else None
            stats = cached_sample_stats(folder, identities, self.cfg, compute)
            by_name[g] = _with_names(stats, members[0]).with_scale_floor(self.cfg.scale_floor)
        return EmbodimentStats(by_name, groups[0])

    @property
    def stats(self) -> DatasetStats:
        """The default (first) embodiment's stats: all of them for a one-embodiment mixture."""
        return self.embodiment_stats.default_stats

    @property
    def normalizer(self) -> Any:
        """The default embodiment's normalizer."""
        return self.normalizers[next(e for e in self.embodiment_of if e is not None)]

    def sample(self, slot: int, train: bool = True) -> dict[str, Any]:
        """Global slot g -> processor sample + "state", "actions", "action_mask", "slot", "source",
        "embodiment" (whose stats normalized it; None for an action-free VQA sample, `ervla.data.vqa`)."""
        from ervla.data.samples import build_sample

        cid, idx = self.sampler.draw(np.asarray([slot]))
        c, i = int(cid[0]), int(idx[0])
        corpus = self.corpora[c]
        row = int(self.rows[c][i])
        if self.embodiment_of[c] is None:  # images + conversation: VLM loss only
            rng = np.random.default_rng(int(sample_seed(self.seed, slot)))
            s = build_vqa_sample(corpus.vqa_sample(row), self.cfg, rng, train)
            s["slot"], s["source"], s["embodiment"] = int(slot), f"{corpus.name}[vqa {row}]", None
            s["rng_seed"] = int(sample_seed(self.seed, slot) >> np.uint64(1))
            return s
        frame = corpus.frame(row, self.cfg.views)
        actions, states = corpus.episode_arrays(frame["episode"])
        rng = np.random.default_rng(int(sample_seed(self.seed, slot)))
        emb = self.embodiment_of[c]
        s = build_sample(frame, actions, states, self.normalizers[emb], self.cfg, rng, train=train)
        s["slot"], s["source"], s["embodiment"] = int(slot), f"{corpus.name}[row {row}]", emb
        s["rng_seed"] = int(sample_seed(self.seed, slot) >> np.uint64(1))  # the processor's dropout draws
        return s


def _check_group_layouts(corpora: Sequence[Corpus], names: Sequence[str | None]) -> None:
    """Corpora of one embodiment share action/state widths (they share one set of stats)."""
    first: dict[str, Corpus] = {}
    for c, n in zip(corpora, names, strict=True):
        if n is None:  # action-free
            continue
        ref = first.setdefault(n, c)
        a, b = (ref.meta["action_dim"], ref.meta["state_dim"]), (c.meta["action_dim"], c.meta["state_dim"])
        if a != b:
            raise ValueError(
                f"corpora {ref.name!r} and {c.name!r} are both embodiment {n!r} but have action/state "
                f"widths {a[0]}/{a[1]} and {b[0]}/{b[1]}; give them different CorpusEntry.embodiment names"
            )


def _with_names(stats: DatasetStats, corpus: Corpus) -> DatasetStats:
    """The sample stats with the per-dim names of the corpus's own stats.json ("main.pos.x", ...), which the
    sample stats do not carry: a checkpoint's policy.json and the server's metadata name the action dims."""
    try:
        raw = corpus.stats()
    except (OSError, ValueError):
        return stats
    feats = dict(stats.features)
    for key, fs in feats.items():
        names = raw[key].names if key in raw else None
        if fs.names is None and names is not None and len(names) == fs.width:
            feats[key] = replace(fs, names=names)
    return replace(stats, features=feats)


def _match_stats(stats: EmbodimentStats, groups: list[str]) -> EmbodimentStats:
    missing = [g for g in groups if g not in stats]
    if missing and not (len(groups) == 1 and len(stats) == 1):
        raise ValueError(
            f"the saved stats have embodiments {stats.names} but the mixture needs {missing}; set "
            "CorpusEntry.embodiment to one of the saved names (or train without them)"
        )
    return stats
