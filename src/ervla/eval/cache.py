"""One closed-loop evaluation cache for the studies (`ervla.experiments.stages`) and the learning benchmark
(`benchmarks/learning.py`): a result is stored beside the run it judges, under a name and a hash of every
setting that changes it, so a stopped study or benchmark that is rerun (or rerun with more rows / heads)
evaluates nothing twice, and a changed setting can never be served a stale result.

    <run>/eval/<slug of name>-<first 16 hex of sha256(json(key))>.json

The key's JSON is `sort_keys` with `str` for anything JSON cannot hold (paths, tuples stay lists): the same
bytes the two callers hashed before they shared this module, so their existing caches still hit.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ervla.io_utils import atomic_write_json


def cache_key(key: Any) -> str:
    """16 hex digits of the SHA-256 of `key`'s canonical JSON (sorted keys, `str` for non-JSON values)."""
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def cache_path(run: Path, name: str, key: Any) -> Path:
    """Where the evaluation `name` (a mode, a head: any label; lower-cased, runs of other characters than
    a-z / 0-9 made one '-') of the run folder `run` under settings `key` is cached."""
    slug = re.sub(r"[^a-z0-9]+", "-", name.lower())
    return Path(run) / "eval" / f"{slug}-{cache_key(key)}.json"


def cached(path: Path, compute: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The JSON object stored at `path`, else `compute()`'s, written whole (atomically: a killed run leaves
    no half-written cache that a rerun would trust) and returned as a rerun will read it (tuples as lists):
    the first run and every later one see the same value."""
    if path.exists():
        value = json.loads(path.read_text())
        if not isinstance(value, dict):
            kind = type(value).__name__
            raise ValueError(f"evaluation cache {path} holds a JSON {kind}, not an object; delete it")
        return value
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, value, indent=None)
    return json.loads(path.read_text())
