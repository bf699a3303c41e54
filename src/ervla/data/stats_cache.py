"""Caches kept next to a corpus's shards, so ranks and data-loader workers share work and pages.

    sample_stats.<key>.json      the `sample_stats` of an embodiment group (`MixtureDataset._compute_stats`)
                                 under one SampleConfig; <key> hashes the identities of the group's corpora
                                 and the config fields `sample_stats` reads (horizon, truncation,
                                 use_ideal_length, delta), so a changed corpus or config never reuses stale
                                 stats. The scale floor is applied after reading (it is not part of the key).
    episodes.actions.npy         every episode's actions, concatenated (num_frames, A) float32, memory-mapped
    episodes.states.npy          the same for the states (num_frames, S) float32
    episodes.cache.json          format + the corpus identity the .npy files were built from (written last)

A corpus's identity is the SHA-256 of its corpus.json content plus the SHA-256 of the bytes of
episodes.parquet (read once: the same bytes are parsed): a corpus rewritten or edited in place gets new
caches, also when the edit keeps the file's size and mtime (`cp -p`, `rsync -a`, `os.utime`). The hash
costs less than parsing the table (one core of the 2-core dev machine: 0.1 ms for the demo's 4 episodes of
300 steps, 9 ms for 120 episodes (3.6 MB), 51 ms for 1000 (22 MB); parsing took 14 / 24 / 140 ms). At 1M
frames (130 MiB) a warm open takes 0.20 s instead of the 0.003 s of the old size + mtime key
(benchmarks/stats_cache.py), once per process.

Caches live only in local folders; a remote (fsspec URL) or read-only folder computes in memory as before
(logged once per folder). Every write is atomic (temporary sibling + rename), a stats computation runs under
an flock so concurrent ranks compute once and the others read the file, and a corrupted or partial cache
file is ignored and rewritten. The cached stats are the JSON of `DatasetStats.to_dict` (float64 written with
repr, so they read back bit for bit).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import fsspec
import numpy as np

from ervla.data.stats import DatasetStats
from ervla.io_utils import atomic_path, atomic_write_json

logger = logging.getLogger(__name__)

STATS_CACHE_FORMAT = "ervla.sample_stats_cache/1"  # version tag of sample_stats.<key>.json
EPISODE_CACHE_FORMAT = "ervla.episode_arrays/1"  # version tag of episodes.cache.json
EPISODE_CACHE_META = "episodes.cache.json"
EPISODE_ACTIONS_NPY, EPISODE_STATES_NPY = "episodes.actions.npy", "episodes.states.npy"
CACHE_FILES = (EPISODE_CACHE_META, EPISODE_ACTIONS_NPY, EPISODE_STATES_NPY)  # plus sample_stats.*.json

_warned: set[str] = set()  # folders already logged as not cacheable


def _warn_once(folder: str, why: str) -> None:
    if folder not in _warned:
        _warned.add(folder)
        logger.info("corpus %s: caches not written (%s); computing in memory", folder, why)


def _is_local(fs: Any) -> bool:
    protocols = (fs.protocol,) if isinstance(fs.protocol, str) else tuple(fs.protocol)
    return bool({"file", "local"} & set(protocols))


def local_folder(url: str) -> Path | None:
    """The local folder of a corpus url, or None for a remote fsspec URL."""
    fs, root = fsspec.core.url_to_fs(str(url))
    return Path(root) if _is_local(fs) else None


def corpus_identity(meta: dict[str, Any], episodes: bytes) -> dict[str, Any]:
    """What a cache built from this corpus is valid for: corpus.json content + the episodes.parquet bytes."""
    meta_sha = hashlib.sha256(json.dumps(meta, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    return {
        "meta_sha256": meta_sha,
        "episodes_sha256": hashlib.sha256(episodes).hexdigest(),
        "episodes_size": len(episodes),
    }


def identity_fingerprint(identity: dict[str, Any]) -> str:
    """One hex digest of a corpus identity (what a training run records of each corpus it started on)."""
    return hashlib.sha256(json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        logger.warning("%s is unreadable (%s); ignoring it and rebuilding", path, e)
        return None


# ---------------------------------------------------------------------------------------------------------
# episode arrays


def load_episode_cache(folder: Path, identity: dict[str, Any], n: int, a: int, s: int) -> tuple | None:
    """The memory-mapped (actions (n, a), states (n, s)) float32 of a valid cache, else None."""
    meta = _read_json(folder / EPISODE_CACHE_META)
    if meta is None:
        return None
    if (
        not isinstance(meta, dict)
        or meta.get("format") != EPISODE_CACHE_FORMAT
        or meta.get("identity") != identity
    ):
        logger.info("%s: episode cache is stale or foreign; rebuilding it", folder)
        return None
    try:
        actions = np.load(folder / EPISODE_ACTIONS_NPY, mmap_mode="r", allow_pickle=False)
        states = np.load(folder / EPISODE_STATES_NPY, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as e:
        logger.warning("%s: episode cache unreadable (%s); rebuilding it", folder, e)
        return None
    if (
        actions.shape != (n, a)
        or states.shape != (n, s)
        or actions.dtype != np.float32
        or states.dtype != np.float32
    ):
        logger.warning(
            "%s: episode cache has shapes %s/%s (%s/%s), expected (%d, %d)/(%d, %d) float32; rebuilding it",
            folder, actions.shape, states.shape, actions.dtype, states.dtype, n, a, n, s,
        )  # fmt: skip
        return None
    return actions, states


def write_episode_cache(
    folder: Path, identity: dict[str, Any], actions: np.ndarray, states: np.ndarray
) -> bool:
    """Write the .npy files then episodes.cache.json (each atomically); False where the folder refuses."""
    try:
        for name, arr in ((EPISODE_ACTIONS_NPY, actions), (EPISODE_STATES_NPY, states)):
            with atomic_path(folder / name) as tmp, open(tmp, "wb") as f:
                np.save(f, np.ascontiguousarray(arr, dtype=np.float32), allow_pickle=False)
        atomic_write_json(folder / EPISODE_CACHE_META, {"format": EPISODE_CACHE_FORMAT, "identity": identity})
    except OSError as e:
        _warn_once(str(folder), f"{type(e).__name__}: {e}")
        return False
    return True


def open_memmap_pair(paths: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """Re-open a cache's two arrays (a worker process that received a pickled Corpus)."""
    return tuple(np.load(p, mmap_mode="r", allow_pickle=False) for p in paths)  # type: ignore[return-value]


# ---------------------------------------------------------------------------------------------------------
# sample stats


def sample_stats_key(identities: Sequence[dict[str, Any]], cfg: Any) -> str:
    """Hash of the group's corpora + the SampleConfig fields `sample_stats` reads."""
    doc = {
        "format": STATS_CACHE_FORMAT,
        "corpora": list(identities),
        "horizon": cfg.horizon,
        "truncation": cfg.truncation,
        "use_ideal_length": cfg.use_ideal_length,
        "delta": dataclasses.asdict(cfg.delta),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _read_stats(path: Path, key: str) -> DatasetStats | None:
    doc = _read_json(path)
    if doc is None:
        return None
    try:
        if doc.get("format") != STATS_CACHE_FORMAT or doc.get("key") != key:
            raise ValueError(f"format {doc.get('format')!r} / key {str(doc.get('key'))[:12]!r} do not match")
        return DatasetStats.from_dict(doc["stats"])
    except (AttributeError, KeyError, TypeError, ValueError) as e:
        logger.warning("%s is not a valid stats cache (%s); ignoring it and recomputing", path, e)
        return None


@contextlib.contextmanager
def _flock(path: Path) -> Iterator[bool]:
    """Exclusive flock on `path` (created); yields False where it cannot be created (read-only folder)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        yield False
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield True
    finally:
        os.close(fd)


def cached_sample_stats(
    folder: Path | None, identities: Sequence[dict[str, Any]], cfg: Any, compute: Callable[[], DatasetStats]
) -> DatasetStats:
    """`compute()` once per (corpora, config): read from `folder`'s cache, or computed under a lock and
    written there; without a folder (remote) or where it is read-only, just `compute()`."""
    if folder is None:
        return compute()
    key = sample_stats_key(identities, cfg)
    path = folder / f"sample_stats.{key[:24]}.json"
    hit = _read_stats(path, key)
    if hit is not None:
        logger.debug("sample stats cache hit: %s", path)
        return hit
    with _flock(folder / f".sample_stats.{key[:24]}.lock") as locked:
        if locked:  # another rank may have written it while this one waited for the lock
            hit = _read_stats(path, key)
            if hit is not None:
                return hit
        stats = compute()
        try:
            atomic_write_json(path, {"format": STATS_CACHE_FORMAT, "key": key, "stats": stats.to_dict()})
        except OSError as e:
            _warn_once(str(folder), f"{type(e).__name__}: {e}")
        return stats
