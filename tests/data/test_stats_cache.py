"""Caches next to the shards (`ervla.data.stats_cache`): the mixture's sample stats computed once and read
back bit for bit, keyed by corpus + SampleConfig; the episode table memory-mapped from .npy files."""

from __future__ import annotations

import contextlib
import json
import os
import pickle

import numpy as np
import pyarrow.parquet as pq
import pytest

import ervla.data.samples as samples_mod
from ervla.data import stats_cache
from ervla.data.corpus import Corpus, MixtureDataset, write_corpus
from ervla.data.samples import DeltaConfig, SampleConfig, sample_stats
from ervla.data.synthetic import make_episode


@pytest.fixture(scope="module")
def episodes():
    eps = [make_episode(seed=s, length=11 + s, image_size=(8, 8)) for s in range(4)]
    for ep in eps:
        for v in [v for v in ep.frames if v != "front"]:
            ep.frames.pop(v)
    return eps


@pytest.fixture
def corpus_dir(episodes, tmp_path):
    return write_corpus(episodes, str(tmp_path / "c"), "syn", frames_per_shard=16)


def _stats_files(folder) -> list[str]:
    return sorted(p for p in os.listdir(folder) if p.startswith("sample_stats."))


def _parquet_arrays(url: str, A: int, S: int):
    t = pq.read_table(f"{url}/episodes.parquet")
    return [
        (np.asarray(a, np.float32).reshape(-1, A), np.asarray(s, np.float32).reshape(-1, S))
        for a, s in zip(t["actions"].to_numpy(), t["states"].to_numpy(), strict=True)
    ]


def _named(stats, corpus: Corpus):
    """`stats` with the per-dim names the mixture takes from the corpus's stats.json ("main.pos.x", ...)."""
    from dataclasses import replace

    raw = corpus.stats()
    return replace(stats, features={k: replace(f, names=raw[k].names) for k, f in stats.features.items()})


def _fresh_stats(url: str, cfg: SampleConfig):
    corpus = Corpus(url)
    meta = corpus.meta
    fresh = sample_stats(_parquet_arrays(url, meta["action_dim"], meta["state_dim"]), cfg).with_scale_floor(
        cfg.scale_floor
    )
    return _named(fresh, corpus)


def _assert_bitwise(a, b) -> None:
    assert a.to_dict() == b.to_dict()
    for key in a:
        for f in ("mean", "std", "min", "max", "q01", "q10", "q50", "q90", "q99"):
            assert getattr(a[key], f).tobytes() == getattr(b[key], f).tobytes(), (key, f)
        assert a[key].count == b[key].count
    assert (a.near_constant, a.scale_floor, a.sketch_k) == (b.near_constant, b.scale_floor, b.sketch_k)


def test_cache_hit_is_bitwise_equal_to_a_fresh_computation(corpus_dir, monkeypatch):
    cfg = SampleConfig(horizon=4, scale_floor=0.25)
    cold = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats
    files = _stats_files(corpus_dir)
    assert len(files) == 1
    calls = []
    monkeypatch.setattr(samples_mod, "sample_stats", lambda *a, **k: calls.append(1) or 1 / 0)
    warm = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats  # another process / rank: reads the file
    assert calls == []  # a hit computes nothing
    monkeypatch.undo()
    fresh = _fresh_stats(corpus_dir, cfg)
    _assert_bitwise(warm, cold)
    _assert_bitwise(warm, fresh)
    assert warm.scale_floor == 0.25


def test_changed_sample_config_misses(corpus_dir):
    base = SampleConfig(horizon=4)
    s0 = MixtureDataset([Corpus(corpus_dir)], [1.0], base).stats
    changed = {
        "horizon": SampleConfig(horizon=5),
        "truncation": SampleConfig(horizon=4, truncation="repeat"),
        "use_ideal_length": SampleConfig(horizon=4, use_ideal_length=True),
        "delta": SampleConfig(horizon=4, delta=DeltaConfig(action_dims=(0,), state_dims=(0,))),
    }
    for field, cfg in changed.items():
        before = _stats_files(corpus_dir)
        s = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats
        assert len(_stats_files(corpus_dir)) == len(before) + 1, field  # a new key, not the old file
        _assert_bitwise(s, _fresh_stats(corpus_dir, cfg))
        assert s.to_dict() != s0.to_dict(), field
    # the padded width and the scale floor do not change the stats themselves: same file
    n = len(_stats_files(corpus_dir))
    MixtureDataset([Corpus(corpus_dir)], [1.0], SampleConfig(horizon=4, width=32, scale_floor=0.5))
    assert len(_stats_files(corpus_dir)) == n


def test_rewritten_corpus_misses(episodes, corpus_dir):
    cfg = SampleConfig(horizon=4)
    MixtureDataset([Corpus(corpus_dir)], [1.0], cfg)
    write_corpus(episodes[:3], corpus_dir, "syn", frames_per_shard=16)  # in place, other episodes
    s = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats
    _assert_bitwise(s, _fresh_stats(corpus_dir, cfg))
    a, _ = Corpus(corpus_dir).episode_arrays(2)
    np.testing.assert_array_equal(a, episodes[2].actions.astype(np.float32))


@pytest.mark.parametrize("damage", ["truncated", "wrong_key", "not_stats"])
def test_corrupted_cache_is_ignored_and_rewritten(corpus_dir, damage):
    cfg = SampleConfig(horizon=4)
    MixtureDataset([Corpus(corpus_dir)], [1.0], cfg)
    (name,) = _stats_files(corpus_dir)
    path = os.path.join(corpus_dir, name)
    with open(path) as f:
        text = f.read()
    bad = {
        "truncated": text[: len(text) // 2],
        "wrong_key": text.replace('"key": "', '"key": "0'),
        "not_stats": json.dumps({"format": stats_cache.STATS_CACHE_FORMAT, "key": "x", "stats": [1, 2]}),
    }[damage]
    with open(path, "w") as f:
        f.write(bad)
    s = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats
    _assert_bitwise(s, _fresh_stats(corpus_dir, cfg))
    with open(path) as f:
        assert f.read() == text  # rewritten whole


def test_read_only_folder_still_works(corpus_dir, episodes, monkeypatch):
    def refuse(*a, **k):
        raise PermissionError(13, "Read-only file system")

    # as root a chmod does not stop writes: refuse them where the cache writes (and chmod for non-root)
    monkeypatch.setattr(stats_cache, "atomic_write_json", refuse)
    monkeypatch.setattr(stats_cache, "atomic_path", refuse)
    monkeypatch.setattr(stats_cache, "_flock", contextlib.contextmanager(lambda path: (yield False)))
    os.chmod(corpus_dir, 0o555)
    try:
        c = Corpus(corpus_dir)
        assert c._episode_npy is None and not isinstance(c._actions_all, np.memmap)  # in memory, as before
        for e, ep in enumerate(episodes):
            np.testing.assert_array_equal(c.episode_arrays(e)[0], ep.actions.astype(np.float32))
        cfg = SampleConfig(horizon=4)
        s = MixtureDataset([c], [1.0], cfg).stats
    finally:
        os.chmod(corpus_dir, 0o755)
    monkeypatch.undo()
    assert _stats_files(corpus_dir) == [] and not os.path.exists(f"{corpus_dir}/episodes.cache.json")
    _assert_bitwise(s, _fresh_stats(corpus_dir, cfg))


def test_remote_corpus_computes_without_caches(episodes):
    url = "memory://stats-cache-remote"
    write_corpus(episodes, url, "syn", frames_per_shard=16)
    c = Corpus(url)
    assert c._episode_npy is None
    cfg = SampleConfig(horizon=4)
    s = MixtureDataset([c], [1.0], cfg).stats
    local = [c.episode_arrays(e) for e in range(c.num_episodes)]
    _assert_bitwise(s, _named(sample_stats(local, cfg), c))


def test_mmap_episode_arrays_equal_the_parquet_ones(corpus_dir, episodes):
    c = Corpus(corpus_dir)  # first open of an old corpus (no caches): builds them
    assert c._episode_npy is not None and isinstance(c._actions_all, np.memmap)
    assert os.path.exists(f"{corpus_dir}/episodes.cache.json")
    meta = c.meta
    ref = _parquet_arrays(corpus_dir, meta["action_dim"], meta["state_dim"])
    # built, read back, a spawned worker
    for reopen in (c, Corpus(corpus_dir), pickle.loads(pickle.dumps(c))):
        assert isinstance(reopen._actions_all, np.memmap) and isinstance(reopen._states_all, np.memmap)
        for e, (a, s) in enumerate(ref):
            ga, gs = reopen.episode_arrays(e)
            assert ga.dtype == gs.dtype == np.float32
            np.testing.assert_array_equal(ga, a)
            np.testing.assert_array_equal(gs, s)
            assert not ga.flags.writeable
    assert c.__getstate__()["_actions_all"] is None  # a spawned worker re-maps, it is not sent the table
    with pytest.raises(IndexError, match="outside corpus"):
        c.episode_arrays(len(episodes))


@pytest.mark.parametrize("damage", ["truncated_npy", "stale_identity", "wrong_shape"])
def test_damaged_or_stale_episode_cache_is_rebuilt(corpus_dir, episodes, damage):
    Corpus(corpus_dir)
    npy = f"{corpus_dir}/{stats_cache.EPISODE_ACTIONS_NPY}"
    if damage == "truncated_npy":
        with open(npy, "rb") as f:
            data = f.read()
        with open(npy, "wb") as f:
            f.write(data[: len(data) // 2])
    elif damage == "stale_identity":
        st = os.stat(f"{corpus_dir}/episodes.parquet")
        os.utime(f"{corpus_dir}/episodes.parquet", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    else:
        np.save(npy, np.zeros((3, 2), np.float32))
    c = Corpus(corpus_dir)
    assert isinstance(c._actions_all, np.memmap)
    for e, ep in enumerate(episodes):
        np.testing.assert_array_equal(c.episode_arrays(e)[0], ep.actions.astype(np.float32))


def test_old_corpus_without_caches_loads_and_trains(corpus_dir):
    for name in stats_cache.CACHE_FILES:
        assert not os.path.exists(f"{corpus_dir}/{name}")  # write_corpus writes none of them
    ds = MixtureDataset([Corpus(corpus_dir)], [1.0], SampleConfig(horizon=4))
    s = ds.sample(3)
    assert s["actions"].shape == (4, 60) and np.isfinite(s["actions"]).all()


def _rank(url: str, cfg: SampleConfig, barrier, queue) -> None:
    c = Corpus(url)
    barrier.wait()  # both "ranks" build the mixture at the same time
    queue.put(json.dumps(MixtureDataset([c], [1.0], cfg).stats.to_dict()))


def test_concurrent_ranks_compute_once_and_agree_bitwise(corpus_dir, monkeypatch, tmp_path):
    import multiprocessing as mp

    real, marks = samples_mod.sample_stats, tmp_path / "computed"
    marks.mkdir()

    def counting(*a, **k):
        (marks / str(os.getpid())).touch()
        return real(*a, **k)

    monkeypatch.setattr(samples_mod, "sample_stats", counting)  # inherited by the forked ranks
    ctx = mp.get_context("fork")
    barrier, queue = ctx.Barrier(2), ctx.Queue()
    cfg = SampleConfig(horizon=4)
    procs = [ctx.Process(target=_rank, args=(corpus_dir, cfg, barrier, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert results[0] == results[1]  # float64 repr: equal text is equal bits
    assert len(os.listdir(marks)) == 1  # the other rank waited on the lock and read the file
    monkeypatch.undo()
    _assert_bitwise(MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats, _fresh_stats(corpus_dir, cfg))


def test_an_edit_keeping_size_and_mtime_misses(episodes, corpus_dir, tmp_path):
    """What `cp -p` / `rsync -a` of an edited file produce: same size, same mtime, other content. The caches
    are keyed on the bytes of episodes.parquet, so neither the stats nor the episode arrays are served stale
    (the old key, size + mtime, served both)."""
    import dataclasses
    import shutil

    cfg = SampleConfig(horizon=4)
    before = MixtureDataset([Corpus(corpus_dir)], [1.0], cfg).stats
    flipped = [dataclasses.replace(ep, actions=-ep.actions) for ep in episodes]
    other = write_corpus(flipped, str(tmp_path / "other"), "syn", frames_per_shard=16)
    target = f"{corpus_dir}/episodes.parquet"
    st = os.stat(target)
    assert os.path.getsize(f"{other}/episodes.parquet") == st.st_size  # the edit keeps the size ...
    shutil.copyfile(f"{other}/episodes.parquet", target)
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns))  # ... and the mtime
    c = Corpus(corpus_dir)
    np.testing.assert_array_equal(c.episode_arrays(1)[0], -episodes[1].actions.astype(np.float32))
    after = MixtureDataset([c], [1.0], cfg).stats
    _assert_bitwise(after, _fresh_stats(corpus_dir, cfg))
    assert after.to_dict() != before.to_dict()
