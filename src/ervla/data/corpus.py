"""Training corpora: datasets -> Parquet shards, a weighted mixture, a stateless deterministic sampler.

Shard folder (local path or any fsspec URL: `s3://`, `gs://`, `memory://`, ...):

    corpus.json            name, views, counts, shard list, action spec, state rotation, format tag
    episodes.parquet       one row per episode: instruction, length, actions and states (flattened float32)
    frames-00000.parquet   one row per frame, episode-contiguous: episode, frame, image.<view> (encoded
                           JPEG/PNG bytes), cot (the frame JSON as a string, null = no annotation -> /no_cot)
    stats.json             `DatasetStats` of the raw actions / states (the trainer recomputes the stats of
                           the transformed targets, see `ervla.data.samples.sample_stats`)

    caches (`ervla.data.stats_cache`, written on first use where the folder is local and writable):
    episodes.*.npy         the episode table (+ episodes.cache.json), memory-mapped by every process
    sample_stats.<key>.json  a mixture's sample stats per (corpora, SampleConfig fields they depend on)

The numeric episode table is memory-mapped from its .npy cache (processes share its pages; a remote or
read-only folder reads it into memory); frames are read one Parquet row group at a time (a small
per-process cache), so a data-loader worker touches only the row groups it samples.

Sampler (`MixtureSampler`): global sample slot g = micro_step * global_micro_batch + rank * per_rank + j.
Slot g picks its corpus with a counter-based hash of (seed, g) against the cumulative weights, and its
frame as position g mod n_c of a keyed bijection of [0, n_c) (a Feistel permutation, one key per
(seed, corpus, epoch = g // n_c)). Everything is a pure function of (seed, step, rank, world size): resume
needs no sampler state, ranks get disjoint slots, and within one epoch a corpus never repeats a frame.
"""

from __future__ import annotations

import io
import json
import logging
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ervla.data.embodiments import EmbodimentStats, check_embodiment_name
from ervla.data.episode import Episode
from ervla.data.samples import SampleConfig, valid_frames
from ervla.data.stats import DatasetStats, compute_stats

logger = logging.getLogger(__name__)

CORPUS_FORMAT = "ervla.corpus/1"  # version tag of corpus.json
META_FILE, EPISODES_FILE, STATS_FILE = "corpus.json", "episodes.parquet", "stats.json"
AnnotationLookup = (
    Callable[[str, int], Mapping[str, Any] | None] | Mapping[tuple[str, int], Mapping[str, Any]]
)

# Appendix C, Table "Pre-training data mixture": nominal sampling weights
PRETRAIN_MIXTURE_WEIGHTS: dict[str, float] = {
    "agibot": 0.518,
    "droid": 0.180,
    "fractal": 0.120,
    "bridge": 0.100,
    "molmoact": 0.082,
}


# ---------------------------------------------------------------------------------------------------------
# writing shards


def _encode_image(img: np.ndarray, fmt: str, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format=fmt.upper(), quality=quality)
    return buf.getvalue()


def _lookup(annotations: AnnotationLookup | None, episode_id: str, frame: int) -> str | None:
    if annotations is None:
        return None
    cot = annotations(episode_id, frame) if callable(annotations) else annotations.get((episode_id, frame))
    return None if cot is None else json.dumps(cot, separators=(",", ":"))


def write_corpus(
    episodes: Iterable[Episode],
    out: str,
    name: str,
    *,
    annotations: AnnotationLookup | None = None,
    views: Sequence[str] | None = None,
    # rot6d: continuous (an axis-angle top-down gripper sits at |angle| = pi, where a dim flips sign), and
    # what the embedded simulator's obs["state"] holds, so its policies get the state they trained on
    state_rotation: Literal["axis_angle", "euler_xyz", "quat_xyzw", "rot6d"] = "rot6d",
    image_format: Literal["jpeg", "png"] = "jpeg",
    jpeg_quality: int = 95,
    frames_per_shard: int = 2048,
    row_group_size: int = 64,
    source: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None,
    final: str | None = None,  # the folder the log names when `out` is a staging folder renamed there
) -> str:
    """Episodes -> a shard folder at `out` (path or fsspec URL). annotations: (episode_id, frame) -> frame
    JSON (a callable or a mapping); frames without one get a null `cot`. source: the fingerprints of what
    the corpus was built from (or a callable giving them once every episode is read), recorded in corpus.json
    (part of the corpus identity a training run checks on --resume). Returns `out`."""
    fs, root = fsspec.core.url_to_fs(out)
    fs.makedirs(root, exist_ok=True)
    ep_rows: dict[str, list] = {k: [] for k in ("episode", "episode_id", "instruction", "length")}
    ep_rows |= {"actions": [], "states": []}
    shards: list[dict[str, Any]] = []
    buf: dict[str, list] = {}
    action_dim = state_dim = None
    action_spec: dict | None = None
    all_eps: list[Episode] = []
    n_frames = 0

    def flush() -> None:
        if not buf or not buf["episode"]:
            return
        fname = f"frames-{len(shards):05d}.parquet"
        table = pa.table(buf)
        with fs.open(f"{root}/{fname}", "wb") as f:
            pq.write_table(table, f, row_group_size=row_group_size)
        shards.append({"file": fname, "rows": table.num_rows})
        buf.clear()

    for e, ep in enumerate(episodes):
        ep_views = list(views) if views is not None else sorted(ep.frames)
        missing = [v for v in ep_views if v not in ep.frames]
        if missing:
            raise ValueError(
                f"episode {ep.episode_id!r} has no frames for views {missing} (has {sorted(ep.frames)}); "
                "pass views= that every episode has"
            )
        if views is None:
            views = ep_views
        states = ep.state_vector(state_rotation)
        if action_dim is None:
            action_dim, state_dim, action_spec = (
                ep.actions.shape[1],
                states.shape[1],
                ep.action_spec.to_dict(),
            )
        elif (ep.actions.shape[1], states.shape[1]) != (action_dim, state_dim):
            raise ValueError(
                f"episode {ep.episode_id!r}: action/state widths {ep.actions.shape[1]}/{states.shape[1]} "
                f"differ from the first episode's {action_dim}/{state_dim}; write one corpus per embodiment"
            )
        ep_rows["episode"].append(e)
        ep_rows["episode_id"].append(ep.episode_id)
        ep_rows["instruction"].append(ep.instruction)
        ep_rows["length"].append(ep.length)
        ep_rows["actions"].append(np.asarray(ep.actions, np.float32).ravel())
        ep_rows["states"].append(states.astype(np.float32).ravel())
        all_eps.append(ep)
        for t in range(ep.length):
            if not buf:
                buf.update({"episode": [], "frame": [], "cot": [], **{f"image.{v}": [] for v in views}})
            buf["episode"].append(e)
            buf["frame"].append(t)
            buf["cot"].append(_lookup(annotations, ep.episode_id, t))
            for v in views:
                buf[f"image.{v}"].append(_encode_image(ep.frames[v][t], image_format, jpeg_quality))
            n_frames += 1
            if len(buf["episode"]) >= frames_per_shard:
                flush()
    flush()
    if not ep_rows["episode"]:
        raise ValueError(f"write_corpus({name!r}): no episodes given")
    table = pa.table(
        {
            **{k: ep_rows[k] for k in ("episode", "episode_id", "instruction", "length")},
            "actions": pa.array(ep_rows["actions"], pa.list_(pa.float32())),
            "states": pa.array(ep_rows["states"], pa.list_(pa.float32())),
        }
    )
    with fs.open(f"{root}/{EPISODES_FILE}", "wb") as f:
        pq.write_table(table, f)
    stats = compute_stats(all_eps, state_rotation=state_rotation)
    with fs.open(f"{root}/{STATS_FILE}", "w") as f:
        f.write(json.dumps(stats.to_dict(), indent=2))
    meta = {
        "format": CORPUS_FORMAT,
        "name": name,
        "views": list(views or ()),
        "fps": float(all_eps[0].fps),  # the control rate a policy trained on it acts at
        "image_size": {v: list(all_eps[0].frames[v].shape[1:3]) for v in views or ()},  # (H, W) per view
        "num_episodes": len(ep_rows["episode"]),
        "num_frames": n_frames,
        "action_dim": action_dim,
        "state_dim": state_dim,
        "action_spec": action_spec,
        "state_rotation": state_rotation,
        "image_format": image_format,
        "shards": shards,
    }
    if source is not None:
        meta["source"] = dict(source() if callable(source) else source)
    if (sim := sim_setting(all_eps)) is not None:
        meta["sim"] = sim
    # corpus.json last: a folder without it is an unfinished write and is refused by `Corpus`
    with fs.open(f"{root}/{META_FILE}", "w") as f:
        f.write(json.dumps(meta, indent=2))
    logger.info(
        "corpus %s: %d episodes, %d frames, %d shards -> %s",
        name, len(all_eps), n_frames, len(shards), final or out,
    )  # fmt: skip
    return out


def sim_setting(episodes: Sequence[Episode]) -> dict[str, Any] | None:
    """What the simulator's episodes were generated with (their metadata, `ervla.sim.record`): the task ids,
    layout spreads and perturbation settings, each value once in first-seen order; None when any episode is
    not simulator data. A checkpoint trained on the corpus records it (`ervla.train.trained_for`)."""
    if not episodes or any(ep.metadata.get("source") != "ervla.sim" for ep in episodes):
        return None
    out: dict[str, list] = {"tasks": [], "layout_spread": [], "perturbations": []}
    for ep in episodes:
        m = ep.metadata
        for key, value in (("tasks", m.get("task_id")), ("layout_spread", m.get("layout_spread")),
                           ("perturbations", m.get("perturbations"))):  # fmt: skip
            if value is not None and value not in out[key]:
                out[key].append(value)
    return out


def convert_dataset(
    path: str | Path, out: str, name: str, spec: Any = None, skip_invalid: bool = True, **kwargs: Any
) -> str:
    """Any dataset `ervla.data.source.open_source` reads (LeRobot v3/v2.1, HDF5) -> a shard folder.

    Built in a temporary folder and swapped in whole; frames are decoded before writing (undecodable
    episodes are skipped and counted with skip_invalid); outliers stop it unless accept_outliers=True.
    See `ervla.data.convert.convert` (which returns the full report) for the options.
    """
    from ervla.data.convert import convert

    return convert(path, out, name, spec, skip_invalid=skip_invalid, **kwargs).out


# ---------------------------------------------------------------------------------------------------------
# reading


class Corpus:
    """A shard folder: `len` frames, `frame(row)` decoded, `episode_arrays(e)` numeric, `sample_rows(cfg)`."""

    kind = "actions"  # what a mixture entry holds (`ervla.data.vqa.VqaCorpus.kind` is "vqa")

    def __init__(self, url: str | Path, cache_mib: float = 512.0):
        self.url = str(url)  # where the shards live (path or fsspec URL)
        self._fs, self._root = fsspec.core.url_to_fs(self.url)
        if not self._fs.exists(f"{self._root}/{META_FILE}"):
            raise FileNotFoundError(
                f"{self.url} has no {META_FILE}; write it with ervla.data.corpus.write_corpus (a folder "
                "without it is an unfinished write)"
            )
        with self._fs.open(f"{self._root}/{META_FILE}", "r") as f:
            self.meta = json.load(f)  # corpus.json
        if self.meta.get("format") != CORPUS_FORMAT:
            raise ValueError(
                f"{self.url}: corpus format {self.meta.get('format')!r}, expected {CORPUS_FORMAT}"
            )
        self._load_episodes()
        self._shard_starts = np.cumsum([0] + [s["rows"] for s in self.meta["shards"]])
        # decoded row groups kept, least recently used out first, bounded by their Arrow bytes (not a count:
        # a group of 120 CPU frames is ~1.3 MB, one of 1000 full-HD frames is ~GBs). A random-access
        # sampler over a CPU corpus (120 demonstrations, ~150 MB) re-read 85% of its groups with 32 kept
        if not cache_mib >= 0:
            raise ValueError(f"cache_mib={cache_mib}; use a size in MiB >= 0 (0 = keep only the last group)")
        self._cache_bytes = int(cache_mib * 2**20)
        self._cached_bytes = 0
        self._files: dict[int, pq.ParquetFile] = {}
        self._groups: OrderedDict[tuple[int, int], pa.Table] = OrderedDict()

    def _load_episodes(self) -> None:
        """The episode table: instructions and lengths from episodes.parquet; the actions/states as two
        (num_frames, A/S) float32 arrays, memory-mapped from the .npy cache next to the shards
        (`ervla.data.stats_cache`; built on the first open of a writable local folder), so processes
        opening the same corpus share its pages; remote or read-only folders read them into memory."""
        from ervla.data import stats_cache

        cols = ["instruction", "length"]
        with self._fs.open(f"{self._root}/{EPISODES_FILE}", "rb") as f:
            raw = f.read()  # read once: the caches' key hashes the very bytes parsed here
        eps = pq.read_table(pa.BufferReader(raw), columns=cols)
        self.instructions: list[str] = eps["instruction"].to_pylist()
        self.lengths = np.asarray(eps["length"].to_pylist(), dtype=np.int64)  # (E,)
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)])  # (E + 1,) first row of each episode
        A, S, n = self.meta["action_dim"], self.meta["state_dim"], int(self.offsets[-1])
        # corpus.json + episodes.parquet content: what the caches of this folder must have been built from
        self.identity = stats_cache.corpus_identity(self.meta, raw)
        self.fingerprint = stats_cache.identity_fingerprint(self.identity)  # recorded by training runs
        self._episode_npy: tuple[str, str] | None = None  # the memory-mapped cache files, when used
        folder = stats_cache.local_folder(self.url)
        cached = None if folder is None else stats_cache.load_episode_cache(folder, self.identity, n, A, S)
        if cached is None:
            eps = pq.read_table(pa.BufferReader(raw), columns=["actions", "states"])
            actions = self._flat_column(eps, "actions", n, A)
            states = self._flat_column(eps, "states", n, S)
            del eps, raw
            if folder is None:
                stats_cache._warn_once(self.url, "not a local folder")
            elif stats_cache.write_episode_cache(folder, self.identity, actions, states):
                cached = stats_cache.load_episode_cache(folder, self.identity, n, A, S)
        if cached is not None:
            actions, states = cached
            self._episode_npy = tuple(
                str(folder / name)
                for name in (stats_cache.EPISODE_ACTIONS_NPY, stats_cache.EPISODE_STATES_NPY)
            )
        self._actions_all, self._states_all = actions, states  # (num_frames, A), (num_frames, S) float32

    def _flat_column(self, eps: pa.Table, column: str, n: int, width: int) -> np.ndarray:
        flat = (
            eps[column]
            .combine_chunks()
            .flatten()
            .to_numpy(zero_copy_only=False)
            .astype(np.float32, copy=False)
        )
        if flat.size != n * width:
            raise ValueError(
                f"{self.url}/{EPISODES_FILE}: column {column!r} holds {flat.size} values but the episode "
                f"lengths ({n} frames) x width {width} need {n * width}; the corpus is corrupted, rewrite it"
            )
        return flat.reshape(n, width)

    def __getstate__(self) -> dict[str, Any]:  # data-loader workers open their own files
        state = {**self.__dict__, "_files": {}, "_groups": OrderedDict(), "_cached_bytes": 0}
        if self._episode_npy is not None:  # spawned workers re-map the cache instead of copying it
            state["_actions_all"] = state["_states_all"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        if self._episode_npy is not None:
            from ervla.data.stats_cache import open_memmap_pair

            self._actions_all, self._states_all = open_memmap_pair(self._episode_npy)

    @property
    def name(self) -> str:
        return self.meta["name"]

    @property
    def views(self) -> list[str]:
        return list(self.meta["views"])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)

    def stats(self) -> DatasetStats:
        with self._fs.open(f"{self._root}/{STATS_FILE}", "r") as f:
            return DatasetStats.from_dict(json.load(f))

    def episode_arrays(self, e: int) -> tuple[np.ndarray, np.ndarray]:
        """Episode e -> actions (L, A) float32, states (L, S) float32 (read-only views of the table)."""
        if not 0 <= e < self.num_episodes:
            raise IndexError(f"episode {e} is outside corpus {self.name!r} of {self.num_episodes} episodes")
        lo, hi = int(self.offsets[e]), int(self.offsets[e + 1])
        return np.asarray(self._actions_all[lo:hi]), np.asarray(self._states_all[lo:hi])

    def sample_rows(self, cfg: SampleConfig) -> np.ndarray:
        """Rows that may start a sample under cfg (all frames, or those with a full chunk)."""
        parts = [self.offsets[e] + valid_frames(int(n), cfg) for e, n in enumerate(self.lengths)]
        rows = np.concatenate(parts) if parts else np.zeros(0, np.int64)
        if not len(rows):
            raise ValueError(
                f"corpus {self.name!r} has no frame with a full horizon-{cfg.horizon} chunk "
                f"(use_ideal_length={cfg.use_ideal_length}); lower the horizon or disable use_ideal_length"
            )
        return rows

    def _row_group(self, shard: int, local: int) -> tuple[pa.Table, int]:
        if shard not in self._files:
            path = f"{self._root}/{self.meta['shards'][shard]['file']}"
            self._files[shard] = pq.ParquetFile(self._fs.open(path, "rb"))
        pf = self._files[shard]
        g, start = 0, 0
        while start + pf.metadata.row_group(g).num_rows <= local:
            start += pf.metadata.row_group(g).num_rows
            g += 1
        key = (shard, g)
        if key not in self._groups:
            table = pf.read_row_group(g)
            self._groups[key] = table
            self._cached_bytes += table.nbytes
            while len(self._groups) > 1 and self._cached_bytes > self._cache_bytes:
                _, old = self._groups.popitem(last=False)
                self._cached_bytes -= old.nbytes
        self._groups.move_to_end(key)
        return self._groups[key], local - start

    def frame(self, row: int, views: Sequence[str] | None = None) -> dict[str, Any]:
        """Row -> {"episode", "frame", "instruction", "images": {view: (H, W, 3) uint8}, "cot": dict|None}.
        views: decode only these (None = every view of the corpus): a policy reading 2 of 3 cameras
        should not pay for decoding the third."""
        if not 0 <= row < len(self):
            raise IndexError(f"row {row} is outside corpus {self.name!r} of {len(self)} frames")
        views = self.views if views is None else list(views)
        missing = [v for v in views if v not in self.views]
        if missing:
            raise ValueError(
                f"corpus {self.name!r} has no views {missing} (it has {self.views}); set "
                "model.processor.views to views every corpus has"
            )
        shard = int(np.searchsorted(self._shard_starts, row, side="right") - 1)
        table, r = self._row_group(shard, row - int(self._shard_starts[shard]))
        cols = ["episode", "frame", "cot", *(f"image.{v}" for v in views)]
        rec = {c: table.column(c)[r].as_py() for c in cols}
        e = int(rec["episode"])
        images = {v: np.asarray(Image.open(io.BytesIO(rec[f"image.{v}"])).convert("RGB")) for v in views}
        return {
            "episode": e,
            "frame": int(rec["frame"]),
            "instruction": self.instructions[e],
            "images": images,
            "cot": json.loads(rec["cot"]) if rec["cot"] is not None else None,
        }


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
    from ervla.data.vqa import VqaCorpus, is_vqa_corpus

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
            from ervla.data.vqa import build_vqa_sample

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
