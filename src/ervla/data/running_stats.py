"""Streaming statistics of one feature: exact moments and bounded-memory KLL quantiles of (N, D) rows.

The engine below `ervla.data.stats` (datasets, stats.json, the pass over episodes) and
`ervla.data.stats_columnar` (the vectorized drop-in that the pass streams through): both build on it, so
neither imports the other to reach it.

- `RunningStats`: count/mean/std/min/max are exact (Chan's parallel combination of per-batch two-pass
  moments, float64); q01..q99 come from one KLL sketch per dimension (bounded memory, mergeable). Partial
  stats from workers merge and serialise to JSON/bytes (no pickle).
- `FeatureStats`: the finished statistics of one feature, as LeRobot's stats.json stores them.

Quantile accuracy: see `ervla.data.stats` (`DEFAULT_K` = 3000 gives a rank error of 0.096%).
"""

from __future__ import annotations

import base64
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from datasketches import kll_doubles_sketch

DEFAULT_K = 3000  # KLL k: rank error 0.096% (see `ervla.data.stats`); ~65 KiB per dimension
QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_FIELDS = ("mean", "std", "min", "max", *QUANTILES)  # the (D,) vectors of a feature, LeRobot names
RUNNING_FORMAT = "ervla.running_stats/1"  # version tag of serialised RunningStats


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
