"""Dataset statistics in one streaming pass: exact moments, bounded-memory quantiles, stats.json I/O.

- `RunningStats`: streaming per-dimension stats of (N, D) batches. count/mean/std/min/max are exact
  (Chan's parallel combination of per-batch two-pass moments, float64); q01..q99 come from one KLL sketch
  per dimension (bounded memory, mergeable). Partial stats from workers merge and serialise to JSON/bytes.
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

import base64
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
from datasketches import kll_doubles_sketch

from ervla.data.episode import ActionSpec, Episode
from ervla.geometry import RotationFormat
from ervla.io_utils import atomic_write_json
from ervla.progress import progress_bar

logger = logging.getLogger(__name__)

DEFAULT_K = 3000  # KLL k: rank error 0.096% (see module docstring); ~65 KiB per dimension
QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_FIELDS = ("mean", "std", "min", "max", *QUANTILES)  # the (D,) vectors of a feature, LeRobot names
EXTRAS_KEY = "_ervla"  # top-level stats.json key holding our extras; never a LeRobot feature name
STATS_FORMAT = "ervla.stats/1"  # version tag of the extras block
RUNNING_FORMAT = "ervla.running_stats/1"  # version tag of serialised RunningStats
DEFAULT_MIN_STD = 1e-6  # std (or quantile half-range) below this marks a dimension near-constant


def kll_rank_error(k: int) -> float:
    """Documented single-sided normalized rank error of a KLL sketch with parameter k (99% confidence)."""
    return float(kll_doubles_sketch.get_normalized_rank_error(k, False))


def combine_moments(
    n_a: int, mean_a: np.ndarray, m2_a: np.ndarray, n_b: int, mean_b: np.ndarray, m2_b: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray]:
    """Chan et al. parallel combination of (count, mean (D,), M2 (D,)); M2 = sum of squared deviations."""
    n = n_a + n_b
    if n_a == 0 or n_b == 0:
        return (n, mean_b.copy(), m2_b.copy()) if n_a == 0 else (n, mean_a.copy(), m2_a.copy())
    delta = mean_b - mean_a
    return n, mean_a + delta * (n_b / n), m2_a + m2_b + delta * delta * (n_a * n_b / n)


def _first_nonfinite(x: np.ndarray) -> tuple[int, int]:
    row, col = np.argwhere(~np.isfinite(x))[0]
    return int(row), int(col)


class RunningStats:
    """Streaming per-dimension stats of (N, D) float batches; mergeable, serialisable (JSON, no pickle)."""

    def __init__(
        self, key: str = "x", dim: int | None = None, k: int = DEFAULT_K, names: Sequence[str] | None = None
    ):
        if k < 8:
            raise ValueError(f"{key}: KLL k={k} is too small; use k >= 8 (default {DEFAULT_K})")
        self.key = key  # feature name used in every error message
        self.k = int(k)  # KLL accuracy parameter, see `kll_rank_error`
        self.names = None if names is None else tuple(str(n) for n in names)  # per-dim names, if known
        self.dim: int | None = None  # width D, fixed by the constructor or the first batch
        self.count = 0  # rows seen
        if dim is not None:
            self._init(int(dim))
        elif self.names is not None:
            self._init(len(self.names))

    def _init(self, dim: int) -> None:
        if self.names is not None and len(self.names) != dim:
            raise ValueError(
                f"{self.key}: {len(self.names)} names for width {dim}; give one name per dimension"
            )
        self.dim = dim
        self._mean = np.zeros(dim)
        self._m2 = np.zeros(dim)
        self._min = np.full(dim, np.inf)
        self._max = np.full(dim, -np.inf)
        self._sketches = [kll_doubles_sketch(self.k) for _ in range(dim)]

    def update(self, batch: Any) -> None:
        """Add rows: batch (N, D) of finite numbers (any float dtype; accumulated in float64)."""
        x = self._checked(batch, np.float64)
        if x.shape[0] == 0:
            return
        mean_b = x.mean(axis=0)
        m2_b = np.square(x - mean_b).sum(axis=0)
        self.count, self._mean, self._m2 = combine_moments(
            self.count, self._mean, self._m2, x.shape[0], mean_b, m2_b
        )
        np.minimum(self._min, x.min(axis=0), out=self._min)
        np.maximum(self._max, x.max(axis=0), out=self._max)
        self._add_to_sketches(x)

    def _checked(self, batch: Any, dtype: Any) -> np.ndarray:
        """batch as a (N, D) array of `dtype`; fixes the width on the first batch; rejects NaN/Inf."""
        x = np.asarray(batch, dtype=dtype)
        if x.ndim != 2:
            raise ValueError(
                f"{self.key}: batch has shape {x.shape}; pass (N, D) rows (reshape a (N,) as (N, 1))"
            )
        if self.dim is None:
            self._init(x.shape[1])
        if x.shape[1] != self.dim:
            raise ValueError(
                f"{self.key}: batch has width {x.shape[1]} but the stream has width {self.dim}; "
                "every batch of one key must have the same dimensions"
            )
        if x.shape[0] and not np.isfinite(x).all():
            row, col = _first_nonfinite(x)
            raise ValueError(
                f"{self.key}: NaN/Inf at batch row {row} (stream row {self.count + row}), column {col} "
                f"(value {x[row, col]}); fix or drop the corrupted rows before computing stats"
            )
        return x

    def _add_to_sketches(self, x: np.ndarray) -> None:
        """x (N, D) float64 rows (already checked) -> one datasketches update per column."""
        cols = np.ascontiguousarray(x.T)
        for sketch, col in zip(self._sketches, cols, strict=True):
            sketch.update(col)

    def merge(self, other: RunningStats) -> None:
        """Fold `other` (partial stats of the same key) into self; equals one pass over both streams."""
        if other.key != self.key:
            raise ValueError(f"cannot merge stats of key {other.key!r} into {self.key!r}; merge per key")
        if other.k != self.k:
            raise ValueError(
                f"{self.key}: cannot merge KLL k={other.k} into k={self.k}; use one k for all workers"
            )
        if self.names is not None and other.names is not None and self.names != other.names:
            raise ValueError(
                f"{self.key}: dimension names differ between partial stats: {self.names} vs {other.names}"
            )
        if other.dim is None:
            return
        if self.dim is None:
            self.names = self.names or other.names
            self._init(other.dim)
        if other.dim != self.dim:
            raise ValueError(f"{self.key}: cannot merge width {other.dim} into width {self.dim}")
        self.names = self.names or other.names
        self.count, self._mean, self._m2 = combine_moments(
            self.count, self._mean, self._m2, other.count, other._mean, other._m2
        )
        np.minimum(self._min, other._min, out=self._min)
        np.maximum(self._max, other._max, out=self._max)
        for mine, theirs in zip(self._sketches, other._sketches, strict=True):
            mine.merge(theirs)

    def sketch_nbytes(self) -> int:
        """Serialised size of the quantile sketches in bytes (the state that grows with the stream)."""
        return sum(len(s.serialize()) for s in self._sketches) if self.dim is not None else 0

    def result(self) -> FeatureStats:
        """The finished `FeatureStats` (population std, ddof=0, like LeRobot)."""
        if self.count == 0:
            raise ValueError(f"{self.key}: no rows were added; stats of an empty stream are undefined")
        qs = np.array([s.get_quantiles(list(QUANTILES.values())) for s in self._sketches])  # (D, 5)
        return FeatureStats(
            mean=self._mean.copy(),
            std=np.sqrt(self._m2 / self.count),
            min=self._min.copy(),
            max=self._max.copy(),
            **{name: qs[:, i].copy() for i, name in enumerate(QUANTILES)},
            count=self.count,
            names=self.names,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready state (floats round-trip exactly through JSON; sketches as base64)."""
        empty = self.count == 0
        return {
            "format": RUNNING_FORMAT,
            "key": self.key,
            "k": self.k,
            "dim": self.dim,
            "count": self.count,
            "names": None if self.names is None else list(self.names),
            **{f: [] if empty else getattr(self, f"_{f}").tolist() for f in ("mean", "m2", "min", "max")},
            "sketches": []
            if empty
            else [base64.b64encode(s.serialize()).decode("ascii") for s in self._sketches],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunningStats:
        """Inverse of `to_dict`; every field is checked and errors name the key and the field."""
        want = {"format", "key", "k", "dim", "count", "names", "mean", "m2", "min", "max", "sketches"}
        if not isinstance(d, Mapping) or set(d) != want:
            got = sorted(d) if isinstance(d, Mapping) else type(d).__name__
            raise ValueError(f"running stats must have exactly the fields {sorted(want)}, got {got}")
        key = str(d["key"])
        try:
            return cls._from_dict(key, d)
        except Exception as e:
            raise ValueError(f"running stats {key!r}: {e}; the data is corrupted, recompute it") from e

    @classmethod
    def _from_dict(cls, key: str, d: Mapping[str, Any]) -> RunningStats:
        if d["format"] != RUNNING_FORMAT:
            raise ValueError(f"format is {d['format']!r}, expected {RUNNING_FORMAT!r}")
        if d["names"] is not None and not isinstance(d["names"], list):
            raise ValueError(f"names is {d['names']!r}, expected a list or null")
        out = cls(key=key, k=int(d["k"]), dim=d["dim"], names=d["names"])
        n = int(d["count"])
        if n < 0 or (n > 0 and out.dim is None):
            raise ValueError(f"count is {n} with dim {out.dim}")
        if n == 0:
            return out
        for name in ("mean", "m2", "min", "max", "sketches"):
            if len(d[name]) != out.dim:
                raise ValueError(f"field {name!r} has length {len(d[name])}, expected {out.dim}")
        vals = {f: np.asarray(d[f], dtype=np.float64) for f in ("mean", "m2", "min", "max")}
        for f, v in vals.items():
            if v.ndim != 1 or not np.isfinite(v).all():
                raise ValueError(f"field {f!r} is not a list of finite numbers")
        sketches = [kll_doubles_sketch.deserialize(base64.b64decode(s, validate=True)) for s in d["sketches"]]
        for j, s in enumerate(sketches):
            if s.k != out.k or s.n != n:
                raise ValueError(f"sketch {j} has k={s.k}, n={s.n}; expected k={out.k}, n={n}")
        out.count, out._sketches = n, sketches
        out._mean, out._m2, out._min, out._max = vals["mean"], vals["m2"], vals["min"], vals["max"]
        return out

    def to_bytes(self) -> bytes:
        """UTF-8 JSON of `to_dict` (safe to load from untrusted workers: no pickle)."""
        return json.dumps(self.to_dict(), allow_nan=False).encode("utf-8")

    @classmethod
    def from_bytes(cls, data: bytes) -> RunningStats:
        """Inverse of `to_bytes`."""
        return cls.from_dict(json.loads(data.decode("utf-8")))


@dataclass(frozen=True, eq=False)
class FeatureStats:
    """Finished statistics of one feature (D dims), as LeRobot's stats.json stores them."""

    mean: np.ndarray  # (D,) float64 exact mean
    std: np.ndarray  # (D,) float64 exact population std (ddof=0)
    min: np.ndarray  # (D,) float64 exact minimum
    max: np.ndarray  # (D,) float64 exact maximum
    q01: np.ndarray  # (D,) 1% quantile: a data value whose rank is within the sketch's rank error
    q10: np.ndarray  # (D,) 10% quantile (same bound)
    q50: np.ndarray  # (D,) median (same bound)
    q90: np.ndarray  # (D,) 90% quantile (same bound)
    q99: np.ndarray  # (D,) 99% quantile (same bound)
    count: int  # number of rows (time steps) the stats were computed from
    names: tuple[str, ...] | None = None  # per-dimension names ("main.pos.x"), None when unknown

    @property
    def width(self) -> int:
        """Number of dimensions D."""
        return int(self.mean.shape[0])

    def to_lerobot(self) -> dict[str, list]:
        """LeRobot stats.json entry: each stat a list of D floats, count as [N]."""
        return {**{f: getattr(self, f).tolist() for f in STAT_FIELDS}, "count": [int(self.count)]}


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
    from ervla.data.stats_columnar import ColumnarStats  # vectorized drop-in (imports this module)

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
