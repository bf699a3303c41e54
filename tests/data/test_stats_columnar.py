"""Columnar (vectorized) statistics against numpy and against the per-column RunningStats path."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from datasketches import kll_doubles_sketch

from ervla.data.samples import DeltaConfig, SampleConfig, action_chunk, chunk_rows, sample_stats, valid_frames
from ervla.data.stats import QUANTILES, RunningStats, kll_rank_error, stats_from_running
from ervla.data.stats_columnar import ColumnarStats, kll_level_capacities, parquet_stats


def _data(n, d, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 1, (n, d)) * rng.uniform(0.01, 2, d) + rng.normal(0, 3, d)
    x[:, 0] = rng.exponential(1.0, n)  # a skewed column
    return x.astype(dtype)


def _worst_rank_error(x, fs):
    srt = np.sort(np.asarray(x, dtype=np.float64), axis=0)
    n, worst = len(srt), 0.0
    for name, q in QUANTILES.items():
        v = getattr(fs, name)
        for j in range(srt.shape[1]):
            lo = np.searchsorted(srt[:, j], v[j], "left") / n
            hi = np.searchsorted(srt[:, j], v[j], "right") / n
            worst = max(worst, lo - q, q - hi)
    return worst


def _assert_matches_numpy(x, fs, k):
    x64 = np.asarray(x, dtype=np.float64)
    assert fs.count == len(x)
    np.testing.assert_allclose(fs.mean, x64.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fs.std, x64.std(0), rtol=1e-10)
    np.testing.assert_array_equal(fs.min, x64.min(0))
    np.testing.assert_array_equal(fs.max, x64.max(0))
    assert _worst_rank_error(x, fs) <= kll_rank_error(k)


def test_kll_capacities_match_datasketches():
    s = kll_doubles_sketch(200)
    s.update(np.arange(1000, dtype=np.float64))
    b = s.serialize()
    num_levels, first = b[18], int.from_bytes(b[20:24], "little")
    assert sum(kll_level_capacities(200, num_levels)) == first + s.num_retained


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_columnar_matches_numpy_with_many_compactions(dtype):
    x, k = _data(60_000, 5, dtype=dtype), 64  # k=64: rank error 4.1%, dozens of compactions per level
    cs = ColumnarStats("action", k=k, chunk_rows=4096)
    for part in np.array_split(x, [1, 7, 5000, 5001, 33_333]):
        cs.update(part)
    fs = cs.result()
    _assert_matches_numpy(x, fs, k)
    assert fs.q50[0] != fs.q50[1]  # columns are not mixed up


def test_small_stream_is_exact_and_equals_running_stats():
    x = _data(500, 4)
    cs, rs = ColumnarStats("a"), RunningStats("a")
    cs.update(x)
    rs.update(x)
    a, b = cs.result(), rs.result()
    for f in ("mean", "std", "min", "max", *QUANTILES):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-13, err_msg=f)
    one = ColumnarStats("a")
    one.update(x[:1])
    np.testing.assert_array_equal(one.result().q50, x[0])


def test_merge_with_running_stats_and_bytes_equals_one_pass():
    x, k = _data(30_000, 3, seed=1), 128
    parts = []
    for i, p in enumerate(np.array_split(x, 5)):
        cls = ColumnarStats if i % 2 == 0 else RunningStats
        s = cls("action", k=k)
        s.update(p)
        parts.append(RunningStats.from_bytes(s.to_bytes()) if i == 2 else s)
    merged = ColumnarStats("action", k=k, chunk_rows=1000)
    for p in parts:
        merged.merge(p)
    fs = merged.result()
    _assert_matches_numpy(x, fs, k)
    back = ColumnarStats.from_bytes(merged.to_bytes())  # continues as a columnar stream
    back.update(x[:100])
    assert back.result().count == len(x) + 100


def test_one_seed_one_result():
    x = _data(20_000, 3, seed=2)

    def run(seed):
        cs = ColumnarStats("a", k=32, chunk_rows=3000, seed=seed)
        for p in np.array_split(x, 9):
            cs.update(p)
        return cs.to_bytes()

    assert run(0) == run(0)


def test_buffered_rows_are_copied():
    buf = np.ones((10, 2), np.float32)
    cs = ColumnarStats("a", chunk_rows=100)
    cs.update(buf)
    buf[:] = 5.0  # the caller reuses its buffer
    cs.update(buf)
    fs = cs.result()
    assert fs.min.tolist() == [1.0, 1.0] and fs.max.tolist() == [5.0, 5.0] and fs.count == 20


def test_errors_name_key_and_row():
    cs = ColumnarStats("action")
    cs.update(np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match=r"action: NaN/Inf at batch row 1 \(stream row 4\), column 0"):
        cs.update(np.array([[0, 0], [np.nan, 0]], np.float32))
    with pytest.raises(ValueError, match="width 3 but the stream has width 2"):
        cs.update(np.zeros((1, 3)))


def _write(path, table):
    pq.write_table(table, path, row_group_size=700)
    return path


def test_parquet_columns_stream_in_batches(tmp_path):
    a, s = _data(5000, 7, seed=3), _data(5000, 60, seed=4)
    t1 = pa.table(
        {
            "action": pa.array(list(a[:3000]), pa.list_(pa.float32())),
            "observation.state": pa.array(list(s[:3000]), pa.list_(pa.float32(), 60)),
        }
    )
    t2 = pa.table(
        {
            "action": pa.array(list(a[3000:]), pa.list_(pa.float32())),
            "observation.state": pa.array(list(s[3000:]), pa.list_(pa.float32(), 60)),
        }
    )
    paths = [_write(tmp_path / "a.parquet", t1), _write(tmp_path / "b.parquet", t2)]
    running = parquet_stats(
        paths, {"action": "action", "observation.state": "observation.state"}, k=200, batch_rows=1024
    )
    stats = stats_from_running(running)
    _assert_matches_numpy(a, stats["action"], 200)
    _assert_matches_numpy(s, stats["observation.state"], 200)
    with pytest.raises(ValueError, match=r"no column\(s\) \['nope'\]"):
        parquet_stats(paths, {"x": "nope"})
    ragged = pa.table({"action": pa.array([[1.0, 2.0], [1.0]], pa.list_(pa.float32()))})
    with pytest.raises(ValueError, match=r"rows of widths 1\.\.2"):
        parquet_stats([_write(tmp_path / "r.parquet", ragged)], {"action": "action"})


CONFIGS = [
    SampleConfig(horizon=5),
    SampleConfig(horizon=5, truncation="repeat"),
    SampleConfig(horizon=5, use_ideal_length=True),
    SampleConfig(horizon=4, delta=DeltaConfig(action_dims=(0, 1, 3), state_dims=(2, 0, 1), wrap_dims=(3,))),
    SampleConfig(
        horizon=4, truncation="repeat", delta=DeltaConfig(action_dims=(2,), state_dims=(2,), wrap_dims=(2,))
    ),
]


@pytest.mark.parametrize("cfg", CONFIGS)
def test_chunk_rows_equal_the_per_frame_loop(cfg):
    rng = np.random.default_rng(5)
    actions = rng.uniform(-3.1, 3.1, (23, 4)).astype(np.float32)
    states = rng.uniform(-3.1, 3.1, (23, 3)).astype(np.float32)
    frames = valid_frames(len(actions), cfg)
    loop = np.concatenate([c[m] for c, m in (action_chunk(actions, states, int(t), cfg) for t in frames)])
    vec = chunk_rows(actions, states, frames, cfg)
    assert vec.dtype == np.float32
    np.testing.assert_array_equal(vec, loop)


def test_sample_stats_equal_the_per_frame_path():
    rng = np.random.default_rng(6)
    eps = [
        (rng.normal(size=(n, 4)).astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32))
        for n in (30, 3, 17)
    ]
    cfg = CONFIGS[3]
    got = sample_stats(eps, cfg)
    ra = RunningStats("action")
    for actions, states in eps:
        for t in valid_frames(len(actions), cfg):
            c, m = action_chunk(actions, states, int(t), cfg)
            ra.update(c[m])
    want = ra.result()  # < k rows: both sketches are exact
    for f in ("mean", "std", "min", "max", *QUANTILES):
        np.testing.assert_allclose(
            getattr(got["action"], f), getattr(want, f), rtol=1e-12, atol=1e-14, err_msg=f
        )
    np.testing.assert_allclose(
        got["observation.state"].mean, np.concatenate([s for _, s in eps]).mean(0), rtol=1e-6
    )
