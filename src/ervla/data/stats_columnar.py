"""Columnar statistics: the `RunningStats` results from whole columns in vectorized chunks (no per-row or
per-column Python work), read straight from Parquet.

`ColumnarStats` is a drop-in `RunningStats`: the exact moments (count/mean/std/min/max, Chan's combination
in float64) are computed by the same code, so they are bit-identical for the same batches. The quantile
sketches are the same KLL sketches (`datasketches.kll_doubles_sketch`, same k, same serialised form), but
the compaction runs in numpy across all D columns at once:

- rows are buffered into chunks of `chunk_rows` (default 65,536) and appended to level 0 of a KLL compactor
  stack held as one (D, n_h) array per level (every column of a stream sees the same number of items, so
  all columns share the level sizes);
- while the stack holds more items than KLL's capacity for its number of levels, the lowest level at or
  above its capacity is sorted along the rows (float32 data stays float32: the SIMD sort is ~7x faster
  and the order is the float64 order) and halved by keeping every other item from a random offset (one
  random bit per compaction, as KLL; the odd item stays), the survivors merged into the next level;
- on `result` / `merge` / `to_dict` the stack is written in KLL's serialised layout and deserialised into
  real datasketches sketches, which then merge with any other partial stats.

Accuracy: a compaction at level h moves every rank estimate by at most 2^h with a zero-mean random sign,
exactly as in KLL; compacting larger buffers (the chunk) means fewer compactions per level, so the rank
error stays within KLL's documented bound (`kll_rank_error(k)`; tests check it against numpy). Below
~k rows the sketch is exact, as before. The offsets come from a seeded numpy Generator, so one stream
gives one result (datasketches' own compactions are not seeded).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from datasketches import kll_doubles_sketch

from ervla.data.running_stats import DEFAULT_K, FeatureStats, RunningStats, combine_moments

KLL_M = 8  # datasketches' minimum level width (kll_sketch default m)
DEFAULT_CHUNK_ROWS = 65_536  # rows buffered before one vectorized compaction (~16 MiB at D=60, float32)
_KLL_FAMILY, _KLL_SERIAL_FULL, _KLL_PREAMBLE_FULL = 15, 1, 5  # datasketches KLL serialisation constants


def _cap_aux_aux(k: int, depth: int) -> int:
    return (((2 * k) << depth) // 3**depth + 1) >> 1


def _cap_aux(k: int, depth: int) -> int:
    if depth <= 30:
        return _cap_aux_aux(k, depth)
    half = depth // 2
    return _cap_aux_aux(_cap_aux_aux(k, half), depth - half)


def kll_level_capacities(k: int, num_levels: int, m: int = KLL_M) -> list[int]:
    """Capacity of each level (0 = lowest weight) of a KLL sketch with `num_levels` levels (datasketches)."""
    return [max(m, _cap_aux(k, num_levels - h - 1)) for h in range(num_levels)]


class _Compactor:
    """KLL compactor stack of D columns at once: level h is a (D, n_h) array of items of weight 2^h."""

    def __init__(self, dim: int, k: int, rng: np.random.Generator):
        self.dim, self.k, self.rng = dim, k, rng
        self.levels: list[np.ndarray] = [np.empty((dim, 0), np.float32)]  # level 0 unsorted, >=1 sorted
        self.n = 0  # items added per column

    def add(self, cols: np.ndarray) -> None:
        """cols (D, n) finite values (float32 kept, anything else float64)."""
        if cols.dtype != self.levels[0].dtype:
            if cols.dtype == np.float32:
                cols = cols.astype(self.levels[0].dtype)
            else:
                self.levels = [lv.astype(np.float64) for lv in self.levels]
        self.levels[0] = np.concatenate([self.levels[0], cols], axis=1)
        self.n += cols.shape[1]
        self._compress()

    def _compress(self) -> None:
        while True:
            caps = kll_level_capacities(self.k, len(self.levels))
            if sum(lv.shape[1] for lv in self.levels) <= sum(caps):
                return
            h = next(i for i, (lv, c) in enumerate(zip(self.levels, caps, strict=True)) if lv.shape[1] >= c)
            self._compact(h)

    def _compact(self, h: int) -> None:
        x = self.levels[h]
        if h == 0:
            x = np.sort(x, axis=1)
        odd = x.shape[1] % 2
        keep, y = x[:, :odd], x[:, odd:]
        up = y[:, int(self.rng.integers(0, 2)) :: 2]  # one random offset per compaction, as KLL; sorted
        self.levels[h] = np.ascontiguousarray(keep)
        if h + 1 == len(self.levels):
            self.levels.append(np.ascontiguousarray(up))
        else:
            self.levels[h + 1] = np.sort(np.concatenate([self.levels[h + 1], up], axis=1), axis=1)

    def to_sketches(self, mins: np.ndarray, maxs: np.ndarray) -> list[kll_doubles_sketch]:
        """The stack as datasketches KLL sketches (one per column), via KLL's serialised layout."""
        if self.n == 0:
            return [kll_doubles_sketch(self.k) for _ in range(self.dim)]
        if self.n == 1:  # datasketches serialises a single item in its own format: build it by update
            out = []
            for v in self.levels[0][:, 0]:
                s = kll_doubles_sketch(self.k)
                s.update(float(v))
                out.append(s)
            return out
        nl = len(self.levels)
        capacity = sum(kll_level_capacities(self.k, nl))
        sizes = [lv.shape[1] for lv in self.levels]
        offsets = np.cumsum([capacity - sum(sizes), *sizes[:-1]]).tolist()
        head = struct.pack(
            f"<BBBBHBBQHBB{nl}I",
            _KLL_PREAMBLE_FULL,
            _KLL_SERIAL_FULL,
            _KLL_FAMILY,
            0,  # flags: not empty, level 0 not sorted, not a single item
            self.k,
            KLL_M,
            0,
            self.n,
            self.k,  # min_k
            nl,
            0,
            *offsets,
        )
        items = np.concatenate(self.levels, axis=1).astype("<f8")  # (D, retained), level 0 first
        ends = np.stack([mins, maxs], axis=1).astype("<f8")
        return [
            kll_doubles_sketch.deserialize(head + ends[j].tobytes() + items[j].tobytes())
            for j in range(self.dim)
        ]


class ColumnarStats(RunningStats):
    """`RunningStats` fed by vectorized chunks (see the module docstring); same results, same format.

    Rows are copied into a (chunk_rows, D) buffer; each full chunk updates the moments (one Chan
    combination per chunk) and the vectorized KLL stack. Anything that reads the state (`result`, `merge`,
    `to_dict`, `sketch_nbytes`) flushes the buffer first."""

    def __init__(
        self,
        key: str = "x",
        dim: int | None = None,
        k: int = DEFAULT_K,
        names: Sequence[str] | None = None,
        *,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
        seed: int = 0,
    ):
        if chunk_rows < 1:
            raise ValueError(
                f"{key}: chunk_rows={chunk_rows}; it must be >= 1 (default {DEFAULT_CHUNK_ROWS})"
            )
        self.chunk_rows = int(chunk_rows)  # rows buffered before one vectorized update
        self._rng = np.random.default_rng(seed)  # KLL compaction offsets (one stream -> one result)
        self._buf: np.ndarray | None = None  # (chunk_rows, D) rows not yet folded in
        self._buf_rows = 0
        self._n_done = 0  # rows folded into the moments (count minus the buffered rows)
        self._compactor: _Compactor | None = None
        super().__init__(key, dim, k, names)

    def _init(self, dim: int) -> None:
        super()._init(dim)
        self._compactor = _Compactor(dim, self.k, self._rng)

    def update(self, batch: Any) -> None:
        """Add rows: batch (N, D) of finite numbers; float32 stays float32 until the float64 moments."""
        raw = np.asarray(batch)
        x = self._checked(raw, np.float32 if raw.dtype == np.float32 else np.float64)
        n = x.shape[0]
        if n == 0:
            return
        if self._buf is not None and self._buf.dtype != x.dtype and x.dtype == np.float64:
            self._drain()
            self._buf = None
        i = 0
        while i < n:
            if self._buf_rows == 0 and n - i >= self.chunk_rows:  # a whole chunk: no buffer copy
                self._fold(x[i : i + self.chunk_rows])
                i += self.chunk_rows
                continue
            if self._buf is None:
                self._buf = np.empty((self.chunk_rows, self.dim), x.dtype)
            take = min(n - i, self.chunk_rows - self._buf_rows)
            self._buf[self._buf_rows : self._buf_rows + take] = x[i : i + take]
            self._buf_rows += take
            i += take
            if self._buf_rows == self.chunk_rows:
                self._drain()
        self.count += n

    def _drain(self) -> None:
        if self._buf_rows:
            rows, self._buf_rows = self._buf[: self._buf_rows], 0
            self._fold(rows)

    def _fold(self, rows: np.ndarray) -> None:
        """rows (n, D) -> moments, min/max and the KLL stack, all on a (D, n) column-major copy."""
        n = rows.shape[0]
        cols = np.empty((self.dim, n), rows.dtype)
        for i in range(0, n, 2048):  # blocked transpose: ~4x faster than one strided copy
            cols[:, i : i + 2048] = rows[i : i + 2048].T
        mean_b = cols.sum(axis=1, dtype=np.float64) / n
        m2_b = np.empty(self.dim)
        for j in range(0, self.dim, 8):  # float64 deviations of 8 columns at a time stay in cache
            d = cols[j : j + 8].astype(np.float64)
            d -= mean_b[j : j + 8, None]
            m2_b[j : j + 8] = np.einsum("ij,ij->i", d, d)
        _, self._mean, self._m2 = combine_moments(self._n_done, self._mean, self._m2, n, mean_b, m2_b)
        self._n_done += n
        np.minimum(self._min, cols.min(axis=1), out=self._min)
        np.maximum(self._max, cols.max(axis=1), out=self._max)
        assert self._compactor is not None
        self._compactor.add(cols)

    def _flush(self) -> None:
        """Fold the buffer and the KLL stack into the datasketches sketches (before anything reads them)."""
        self._drain()
        c = self._compactor
        if c is None or c.n == 0:
            return
        fresh = c.to_sketches(self._min, self._max)
        if all(s.is_empty() for s in self._sketches):
            self._sketches = fresh
        else:
            for mine, theirs in zip(self._sketches, fresh, strict=True):
                mine.merge(theirs)
        self._compactor = _Compactor(c.dim, self.k, self._rng)

    def merge(self, other: RunningStats) -> None:
        """Fold `other` (a RunningStats or ColumnarStats of the same key) into self."""
        if isinstance(other, ColumnarStats):
            other._flush()
        self._flush()
        super().merge(other)
        self._n_done = self.count

    def sketch_nbytes(self) -> int:
        self._flush()
        return super().sketch_nbytes()

    def result(self) -> FeatureStats:
        self._flush()
        return super().result()

    def to_dict(self) -> dict[str, Any]:
        self._flush()
        return super().to_dict()

    @classmethod
    def _from_dict(cls, key: str, d: Mapping[str, Any]) -> ColumnarStats:
        out = super()._from_dict(key, d)
        out._n_done = out.count
        return out


# ---------------------------------------------------------------------------------------------------------
# Parquet columns


def column_matrix(column: Any, name: str) -> np.ndarray:
    """A pyarrow column (float scalars, list<float> or fixed_size_list<float> of one width) -> (N, D)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if arr.null_count:
        raise ValueError(f"column {name!r} has {arr.null_count} null rows; fill or drop them before stats")
    if (
        pa.types.is_list(arr.type)
        or pa.types.is_large_list(arr.type)
        or pa.types.is_fixed_size_list(arr.type)
    ):
        n = len(arr)
        if n == 0:
            return np.empty((0, 0), np.float32)
        lens = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
        if lens.min() != lens.max():
            raise ValueError(
                f"column {name!r} has rows of widths {int(lens.min())}..{int(lens.max())}; stats need one "
                "width per column (split the data per embodiment)"
            )
        values = arr.flatten()
        if values.null_count:
            raise ValueError(f"column {name!r} has null values inside its lists; fill or drop them")
        return values.to_numpy(zero_copy_only=False).reshape(n, int(lens[0]))
    if pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type):
        return arr.to_numpy(zero_copy_only=False).reshape(-1, 1)
    raise ValueError(f"column {name!r} has type {arr.type}; expected floats or a list of floats")


def parquet_stats(
    paths: Iterable[str | Path],
    columns: Mapping[str, str],
    *,
    k: int = DEFAULT_K,
    batch_rows: int = DEFAULT_CHUNK_ROWS,
    seed: int = 0,
) -> dict[str, ColumnarStats]:
    """Partial stats of Parquet columns, read in record batches: {stats key: column name} -> ColumnarStats.

    Finish with `stats_from_running` (merge partials of several workers first). The files are streamed,
    never loaded whole; memory is one record batch plus the sketches."""
    import pyarrow.parquet as pq

    running = {
        key: ColumnarStats(key, k=k, chunk_rows=batch_rows, seed=seed + i) for i, key in enumerate(columns)
    }
    for path in paths:
        pf = pq.ParquetFile(path)
        missing = sorted(set(columns.values()) - set(pf.schema_arrow.names))
        if missing:
            raise ValueError(f"{path}: no column(s) {missing}; present: {pf.schema_arrow.names}")
        for batch in pf.iter_batches(batch_size=batch_rows, columns=sorted(set(columns.values()))):
            if batch.num_rows == 0:
                continue
            for key, col in columns.items():
                try:
                    running[key].update(column_matrix(batch.column(col), col))
                except ValueError as e:
                    raise ValueError(f"{path}: {e}") from e
    return running
