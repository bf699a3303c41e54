"""Dataset statistics in one streaming pass: exact moments, bounded-memory quantiles, stats.json I/O.

- `RunningStats` (`ervla.data.running_stats`, the engine below this module and `ervla.data.stats_columnar`;
  importable from here too): streaming per-dimension stats of (N, D) batches. count/mean/std/min/max are
  exact (Chan's parallel combination of per-batch two-pass moments, float64); q01..q99 come from one KLL
  sketch per dimension (bounded memory, mergeable). Partial stats from workers merge and serialise to JSON.
- `compute_stats`: one streaming pass over Episodes -> `DatasetStats` (per key a `FeatureStats`), saved as
  a LeRobot-shaped stats.json (`{"action": {"mean": [...], ..., "count": [N]}}`) with our extras under
  `"_ervla"`, a key no LeRobot feature uses.


Quantile accuracy: KLL's documented single-sided normalized rank error (99% confidence, max over all ranks)
is `kll_doubles_sketch.get_normalized_rank_error(k, False)`. A tail quantile needs a rank error well
below its own rank: with k=200 (the library default) it is 1.33%, larger than q01 itself. `DEFAULT_K`
= 3000 gives 0.096%, i.e. q01 has a true rank in [0.904%, 1.096%] -- under 10% of the 1% tail -- at
about 65 KiB per dimension once the stream exceeds ~k rows (below that the sketch is exact).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ervla.data.episode import ActionSpec, Episode
from ervla.data.running_stats import (
    DEFAULT_K,
    QUANTILES,
    STAT_FIELDS,
    FeatureStats,
    RunningStats,
    kll_rank_error,
)
from ervla.data.stats_columnar import ColumnarStats
from ervla.geometry import RotationFormat
from ervla.io_utils import atomic_write_json
from ervla.progress import progress_bar

logger = logging.getLogger(__name__)

EXTRAS_KEY = "_ervla"  # top-level stats.json key holding our extras; never a LeRobot feature name
STATS_FORMAT = "ervla.stats/1"  # version tag of the extras block
DEFAULT_MIN_STD = 1e-6  # std (or quantile half-range) below this marks a dimension near-constant


def _vector(entry: Mapping[str, Any], key: str, field: str, width: int | None) -> np.ndarray:
    if field not in entry:
        raise ValueError(
            f"stats {key!r} is missing {field!r}; recompute the stats (ervla stats / compute_stats)"
        )
    try:
        v = np.asarray(entry[field], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"stats {key!r}.{field} is not a list of numbers ({e}); recompute the stats") from e
    if v.ndim != 1 or (width is not None and v.shape[0] != width):
        raise ValueError(
            f"stats {key!r}.{field} has shape {v.shape}, expected ({width},); recompute the stats"
        )
    if not np.isfinite(v).all():
        raise ValueError(
            f"stats {key!r}.{field} has NaN/Inf at dim {int(np.argmin(np.isfinite(v)))}; recompute"
        )
    return v


def _feature_from_lerobot(key: str, entry: Any, names: Any) -> FeatureStats:
    if not isinstance(entry, Mapping):
        raise ValueError(
            f"stats {key!r} is a {type(entry).__name__}, expected a mapping of stat name -> list"
        )
    mean = _vector(entry, key, "mean", None)
    vals = {f: _vector(entry, key, f, mean.shape[0]) for f in STAT_FIELDS}
    count = entry.get("count")
    if not (isinstance(count, list) and len(count) == 1 and type(count[0]) is int and count[0] > 0):
        raise ValueError(f"stats {key!r}.count is {count!r}; expected [N] with N a positive integer")
    if names is not None and (not isinstance(names, list) or len(names) != mean.shape[0]):
        raise ValueError(f"stats {key!r}.names has {names!r}; expected {mean.shape[0]} names or null")
    tol = 1e-9 * max(1.0, float(np.abs(vals["min"]).max()), float(np.abs(vals["max"]).max()))
    order = ["min", *QUANTILES, "max"]
    for lo, hi in [*itertools.pairwise(order), ("min", "mean"), ("mean", "max")]:
        bad = vals[lo] > vals[hi] + tol
        if bad.any():
            j = int(np.argmax(bad))
            raise ValueError(
                f"stats {key!r}: {lo} > {hi} at dim {j} ({vals[lo][j]} > {vals[hi][j]}); corrupted"
            )
    if (vals["std"] < 0).any():
        raise ValueError(f"stats {key!r}.std is negative at dim {int(np.argmax(vals['std'] < 0))}; corrupted")
    return FeatureStats(**vals, count=count[0], names=None if names is None else tuple(map(str, names)))


def near_constant_dims(fs: FeatureStats, threshold: float) -> tuple[int, ...]:
    """Dims whose std is below `threshold` (the normalizer only centres them)."""
    return tuple(int(j) for j in np.flatnonzero(fs.std < threshold))


@dataclass(frozen=True, eq=False)
class DatasetStats:
    """Normalization statistics of a dataset: one `FeatureStats` per key, plus near-constant dims."""

    features: dict[str, FeatureStats]  # per key, e.g. "action", "observation.state"
    near_constant: dict[str, tuple[int, ...]]  # per key, dims with std < constant_threshold (only centred)
    constant_threshold: float = DEFAULT_MIN_STD  # std threshold that defines near_constant
    sketch_k: int | None = DEFAULT_K  # KLL k behind q01..q99; None when unknown (read from a LeRobot file)
    # normalization scales are floored at this fraction of the median scale of the feature's dims (see
    # `ervla.data.normalize.affine_params`); 0 = per-dim scales as they are (files written before it)
    scale_floor: float = 0.0

    def with_scale_floor(self, ratio: float) -> DatasetStats:
        """The same statistics, normalized with scales floored at `ratio` x the median scale."""
        if not (math.isfinite(ratio) and 0.0 <= ratio <= 1.0):
            raise ValueError(f"scale_floor is {ratio!r}; give a fraction in [0, 1] (0 = off)")
        return replace(self, scale_floor=float(ratio))

    @classmethod
    def build(
        cls,
        features: Mapping[str, FeatureStats],
        constant_threshold: float = DEFAULT_MIN_STD,
        sketch_k: int | None = DEFAULT_K,
        log_level: int = logging.WARNING,
    ) -> DatasetStats:
        """Derive the near-constant dims of every feature and log them (with names) at `log_level`."""
        near = {key: near_constant_dims(fs, constant_threshold) for key, fs in features.items()}
        for key, dims in near.items():
            if dims:
                fs = features[key]
                desc = ", ".join(f"{fs.names[j] if fs.names else j} (std={fs.std[j]:.3g})" for j in dims)
                msg = "%s: %d near-constant dim(s) with std < %g: %s; they are only centred when normalized"
                logger.log(log_level, msg, key, len(dims), constant_threshold, desc)
        return cls(dict(features), near, float(constant_threshold), sketch_k)

    def __getitem__(self, key: str) -> FeatureStats:
        if key not in self.features:
            raise KeyError(
                f"no stats for key {key!r}; the stats have {sorted(self.features)}; "
                f"recompute them with compute_stats(..., keys=(..., {key!r}))"
            )
        return self.features[key]

    def __contains__(self, key: object) -> bool:
        return key in self.features

    def __iter__(self) -> Iterator[str]:
        return iter(self.features)

    def keys(self) -> list[str]:
        """Feature keys in insertion order."""
        return list(self.features)

    def to_dict(self) -> dict[str, Any]:
        """LeRobot-shaped dict (also embedded in checkpoints); extras under `EXTRAS_KEY`."""
        out: dict[str, Any] = {key: fs.to_lerobot() for key, fs in self.features.items()}
        out[EXTRAS_KEY] = {
            "format": STATS_FORMAT,
            "constant_threshold": self.constant_threshold,
            "scale_floor": self.scale_floor,
            "sketch_k": self.sketch_k,
            "quantile_rank_error": None if self.sketch_k is None else kll_rank_error(self.sketch_k),
            "features": {
                key: {
                    "names": None if fs.names is None else list(fs.names),
                    "near_constant": list(self.near_constant[key]),
                }
                for key, fs in self.features.items()
            },
        }
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], keys: Sequence[str] | None = None) -> DatasetStats:
        """Inverse of `to_dict`, validating every field. `keys` reads only those features; with `keys` a
        plain LeRobot stats.json (no extras block) is accepted as well."""
        if not isinstance(d, Mapping):
            raise ValueError(f"stats must be a JSON object, got {type(d).__name__}")
        extras = d.get(EXTRAS_KEY)
        if extras is None:
            if keys is None:
                raise ValueError(
                    f"stats have no {EXTRAS_KEY!r} block (not written by ervla); pass keys=(...) to read "
                    "the features of a LeRobot stats.json"
                )
            extras = {
                "format": STATS_FORMAT,
                "constant_threshold": DEFAULT_MIN_STD,
                "sketch_k": None,
                "features": {},
            }
        if not isinstance(extras, Mapping) or extras.get("format") != STATS_FORMAT:
            got = extras.get("format") if isinstance(extras, Mapping) else extras
            raise ValueError(f"stats {EXTRAS_KEY}.format is {got!r}, expected {STATS_FORMAT!r}")
        for field in ("constant_threshold", "sketch_k", "features"):
            if field not in extras:
                raise ValueError(f"stats {EXTRAS_KEY} is missing {field!r}; recompute the stats")
        thr, sketch_k, per_key = extras["constant_threshold"], extras["sketch_k"], extras["features"]
        if not isinstance(thr, int | float) or not math.isfinite(thr) or thr < 0:
            raise ValueError(
                f"stats {EXTRAS_KEY}.constant_threshold is {thr!r}; expected a finite number >= 0"
            )
        if sketch_k is not None and (not isinstance(sketch_k, int) or sketch_k < 8):
            raise ValueError(f"stats {EXTRAS_KEY}.sketch_k is {sketch_k!r}; expected an integer >= 8 or null")
        if not isinstance(per_key, Mapping):
            raise ValueError(f"stats {EXTRAS_KEY}.features is {type(per_key).__name__}, expected a mapping")
        wanted = list(per_key) if keys is None else list(keys)
        features: dict[str, FeatureStats] = {}
        for key in wanted:
            if key not in d:
                raise ValueError(
                    f"stats have no entry for key {key!r}; present: {sorted(set(d) - {EXTRAS_KEY})}"
                )
            meta = per_key.get(key, {})
            if not isinstance(meta, Mapping):
                raise ValueError(f"stats {EXTRAS_KEY}.features[{key!r}] is {meta!r}, expected a mapping")
            features[key] = _feature_from_lerobot(key, d[key], meta.get("names"))
        out = cls.build(features, float(thr), sketch_k, log_level=logging.DEBUG)
        floor = extras.get("scale_floor", 0.0)  # absent in files written before it: no floor
        if not isinstance(floor, int | float) or not 0.0 <= floor <= 1.0:
            raise ValueError(f"stats {EXTRAS_KEY}.scale_floor is {floor!r}; expected a fraction in [0, 1]")
        out = out.with_scale_floor(float(floor)) if floor else out
        for key in wanted:
            stored = per_key.get(key, {}).get("near_constant")
            if stored is not None and tuple(stored) != out.near_constant[key]:
                raise ValueError(
                    f"stats {key!r}: stored near_constant {stored} disagrees with std < {thr} "
                    f"-> {list(out.near_constant[key])}; the file was edited or corrupted, recompute it"
                )
        return out

    def save(self, path: str | os.PathLike) -> None:
        """Write stats.json atomically (a crash never leaves a half-written file)."""
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike, keys: Sequence[str] | None = None) -> DatasetStats:
        """Read and validate a stats.json written by `save` (or a LeRobot one, with `keys`)."""
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e}); recompute the stats") from e
        return cls.from_dict(d, keys=keys)


# ---------------------------------------------------------------------------------------------------------
# Streaming over episodes

Extractor = Callable[[Episode], np.ndarray]  # episode -> (T, D) rows of one feature


def action_names(spec: ActionSpec) -> list[str]:
    """Names of the action columns, e.g. "main.pos.x", "main.rot.0", "main.gripper"."""
    names: list[str] = []
    for f in spec.fields:
        if f.part == "pos" and f.width == 3:
            names += [f"{f.arm}.pos.{c}" for c in "xyz"]
        elif f.part == "gripper" and f.width == 1:
            names.append(f"{f.arm}.gripper")
        else:
            names += [f"{f.arm}.{f.part}.{i}" for i in range(f.width)]
    return names


def _rows_and_names(
    ep: Episode, key: str, rotation: RotationFormat, extractors: Mapping[str, Extractor]
) -> tuple[np.ndarray, list[str] | None]:
    if key in extractors:
        return np.asarray(extractors[key](ep)), None
    if key == "action":
        return np.asarray(ep.actions), action_names(ep.action_spec)
    if key == "observation.state":
        return ep.state_vector(rotation), ep.state_names(rotation)
    raise ValueError(
        f"no extractor for key {key!r}; built in are 'action' and 'observation.state', "
        "pass extractors={key: episode -> (T, D) array} for others"
    )


def accumulate_stats(
    episodes: Iterable[Episode],
    keys: Sequence[str] = ("action", "observation.state"),
    *,
    state_rotation: RotationFormat = "axis_angle",
    extractors: Mapping[str, Extractor] | None = None,
    k: int = DEFAULT_K,
    progress: bool = False,
    total: int | None = None,
) -> dict[str, RunningStats]:
    """One streaming pass over `episodes` -> partial `RunningStats` per key (merge them across workers)."""
    extractors = extractors or {}
    running: dict[str, RunningStats] = {key: ColumnarStats(key, k=k) for key in keys}
    for ep in progress_bar(episodes, total=total, enabled=progress, desc="stats", unit="ep"):
        for key, rs in running.items():
            rows, names = _rows_and_names(ep, key, state_rotation, extractors)
            if names is not None:
                if rs.names is None and rs.count == 0:
                    rs.names = tuple(names)
                elif rs.names != tuple(names):
                    raise ValueError(
                        f"episode {ep.episode_id!r}: {key} columns are {names}, earlier episodes had "
                        f"{list(rs.names or [])}; compute stats per embodiment/action layout"
                    )
            try:
                rs.update(rows)
            except ValueError as e:
                raise ValueError(f"episode {ep.episode_id!r}: {e}") from e
    return running


def stats_from_running(
    running: Mapping[str, RunningStats], constant_threshold: float = DEFAULT_MIN_STD
) -> DatasetStats:
    """Finish merged partial stats into a `DatasetStats`."""
    ks = {rs.k for rs in running.values()}
    return DatasetStats.build(
        {key: rs.result() for key, rs in running.items()},
        constant_threshold,
        ks.pop() if len(ks) == 1 else None,
    )


def compute_stats(
    episodes: Iterable[Episode],
    keys: Sequence[str] = ("action", "observation.state"),
    *,
    state_rotation: RotationFormat = "axis_angle",
    extractors: Mapping[str, Extractor] | None = None,
    k: int = DEFAULT_K,
    constant_threshold: float = DEFAULT_MIN_STD,
    progress: bool = False,
    total: int | None = None,
) -> DatasetStats:
    """Stats of `keys` over all episodes in one streaming pass (episodes are never concatenated)."""
    running = accumulate_stats(
        episodes,
        keys,
        state_rotation=state_rotation,
        extractors=extractors,
        k=k,
        progress=progress,
        total=total,
    )
    return stats_from_running(running, constant_threshold)
