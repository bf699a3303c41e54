"""The training shard format: `write_corpus` writes a folder, `Corpus` reads it.

Below everything that makes or mixes shards: `ervla.data.convert` (dataset -> shards), `ervla.data.vqa`
(embodied VQA built from annotated shards) and `ervla.data.corpus` (the mixture sampler over them) all
import it, and it imports none of them.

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
"""

from __future__ import annotations

import io
import json
import logging
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ervla.data.episode import Episode
from ervla.data.samples import SampleConfig, valid_frames
from ervla.data.stats import DatasetStats, compute_stats

logger = logging.getLogger(__name__)

CORPUS_FORMAT = "ervla.corpus/1"  # version tag of corpus.json
META_FILE, EPISODES_FILE, STATS_FILE = "corpus.json", "episodes.parquet", "stats.json"
AnnotationLookup = (
    Callable[[str, int], Mapping[str, Any] | None] | Mapping[tuple[str, int], Mapping[str, Any]]
)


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
    """What the simulator's episodes were generated with (their metadata, `ervla.envs.tabletop.record`): the
    task ids, layout spreads and perturbation settings, each value once in first-seen order; None when any
    episode is not simulator data. A checkpoint trained on the corpus records it
    (`ervla.train.trained_for`)."""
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
