"""Columnar statistics (`ColumnarStats`, Parquet reader) against the per-column `RunningStats` in one run.

Prints rows/s on one core for 60-d float32 columns: the current path (`RunningStats.update`, one
datasketches update per column), the columnar path fed numpy batches, and the columnar path reading a
Parquet file (list<float32> column, pyarrow record batches); the ratio; the accuracy of both against
numpy (moments, worst quantile rank error against the KLL bound); and `sample_stats` (vectorized chunk
rows) against the per-frame `action_chunk` loop it replaced. Times are this process's CPU time
(`time.process_time`, one thread pinned to one core), so a machine shared with other jobs does not
distort the per-core rates.

    .venv/bin/python benchmarks/stats_columnar.py [--rows 1000000] [--dim 60] [--k 3000]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from _common import pin_one_core  # noqa: E402
from ervla.data.samples import DeltaConfig, SampleConfig, action_chunk, sample_stats, valid_frames  # noqa: E402
from ervla.data.stats import DEFAULT_K, QUANTILES, RunningStats, kll_rank_error  # noqa: E402
from ervla.data.stats_columnar import ColumnarStats, parquet_stats  # noqa: E402


def _worst_rank(sorted_cols: np.ndarray, fs) -> float:
    n, worst = len(sorted_cols), 0.0
    for name, q in QUANTILES.items():
        v = getattr(fs, name)
        for j in range(sorted_cols.shape[1]):
            lo = np.searchsorted(sorted_cols[:, j], v[j], "left") / n
            hi = np.searchsorted(sorted_cols[:, j], v[j], "right") / n
            worst = max(worst, lo - q, q - hi, 0.0)
    return worst


def _feed(rs, data: np.ndarray, batch: int) -> float:
    t0 = time.process_time()
    for i in range(0, len(data), batch):
        rs.update(data[i : i + batch])
    rs.result()
    return time.process_time() - t0


def _sample_stats_loop(eps, cfg: SampleConfig) -> None:  # the per-frame path sample_stats used before
    ra, rs = RunningStats("action"), RunningStats("observation.state")
    for actions, states in eps:
        frames = valid_frames(len(actions), cfg)
        ra.update(
            np.concatenate([c[m] for c, m in (action_chunk(actions, states, int(t), cfg) for t in frames)])
        )
        rs.update(np.asarray(states, dtype=np.float64)[frames])
    ra.result(), rs.result()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000, help="rows of the columnar runs")
    ap.add_argument("--baseline-rows", type=int, default=200_000, help="rows of the (slow) current path")
    ap.add_argument("--dim", type=int, default=60, help="width D (paper: padded to 60)")
    ap.add_argument("--k", type=int, default=DEFAULT_K, help="KLL k")
    ap.add_argument("--batch", type=int, default=65_536, help="rows per update call (numpy runs)")
    args = ap.parse_args()
    pin = pin_one_core()
    rng = np.random.default_rng(0)
    N, D = args.rows, args.dim
    data = (rng.normal(0, 1, (N, D)) * rng.uniform(0.01, 2, D) + rng.normal(0, 1, D)).astype(np.float32)
    print(f"D={D} float32, KLL k={args.k} (rank error bound {kll_rank_error(args.k):.4%}), {pin}")

    nb = min(args.baseline_rows, N)
    t_old = _feed(old := RunningStats("x", k=args.k), data[:nb], args.batch)
    t_new = _feed(new := ColumnarStats("x", k=args.k), data, args.batch)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cols.parquet"
        pq.write_table(
            pa.table({"x": pa.array(list(data), pa.list_(pa.float32()))}), path, row_group_size=65_536
        )
        t0 = time.process_time()
        pstats = parquet_stats([path], {"x": "x"}, k=args.k)["x"]
        fs_pq = pstats.result()
        t_pq = time.process_time() - t0
    r_old, r_new, r_pq = nb / t_old, N / t_new, N / t_pq
    print(f"current  RunningStats.update ({nb:,} rows, batch {args.batch}): {r_old:>12,.0f} rows/s")
    print(
        f"columnar ColumnarStats.update ({N:,} rows, batch {args.batch}): {r_new:>12,.0f} rows/s  "
        f"({r_new / r_old:.1f}x)"
    )
    print(
        f"columnar parquet_stats (list<float32> column, {N:,} rows): {r_pq:>12,.0f} rows/s  "
        f"({r_pq / r_old:.1f}x)"
    )

    x64 = data.astype(np.float64)
    srt = np.sort(x64, axis=0)
    fs_new = new.result()
    for name, fs, rows in (("current", old.result(), nb), ("columnar", fs_new, N), ("parquet", fs_pq, N)):
        ref = x64[:rows]
        s = srt if rows == N else np.sort(ref, axis=0)
        mean_rel = np.max(np.abs(fs.mean - ref.mean(0)) / np.abs(ref.mean(0)))
        exact = bool(np.array_equal(fs.min, ref.min(0)) and np.array_equal(fs.max, ref.max(0)))
        print(
            f"accuracy {name:<8}: mean max rel {mean_rel:.1e}, "
            f"std max rel {np.max(np.abs(fs.std - ref.std(0)) / ref.std(0)):.1e}, min/max exact "
            f"{exact}, worst quantile rank error {_worst_rank(s, fs):.4%}"
        )

    cfg = SampleConfig(
        horizon=10,
        delta=DeltaConfig(action_dims=(0, 1, 2, 3, 4, 5), state_dims=(0, 1, 2, 3, 4, 5), wrap_dims=(3, 4, 5)),
    )
    eps = [
        (rng.normal(size=(300, 7)).astype(np.float32), rng.normal(size=(300, 8)).astype(np.float32))
        for _ in range(40)
    ]
    t0 = time.process_time()
    _sample_stats_loop(eps, cfg)
    t1 = time.process_time()
    sample_stats(eps, cfg)
    t2 = time.process_time()
    n_frames = sum(len(a) for a, _ in eps)
    print(
        f"sample_stats (40 episodes x 300 frames, horizon 10, delta on 6 dims): per-frame loop "
        f"{n_frames / (t1 - t0):,.0f} frames/s, vectorized {n_frames / (t2 - t1):,.0f} frames/s "
        f"({(t1 - t0) / (t2 - t1):.1f}x)"
    )


if __name__ == "__main__":
    main()
