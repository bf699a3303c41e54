"""Corpus shards and the mixture sampler: round trip, fsspec URLs, determinism, rank disjointness, weights."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.data.corpus import (
    PRETRAIN_MIXTURE_WEIGHTS,
    Corpus,
    MixtureDataset,
    MixtureSampler,
    feistel_permute,
    write_corpus,
)
from ervla.data.samples import SampleConfig
from ervla.data.synthetic import make_episode

COT = {"Understanding": {"goal": "stack"}, "Acting": {"movement_description": "move left"}}


@pytest.fixture(scope="module")
def episodes():
    eps = [make_episode(seed=s, length=9, image_size=(16, 24)) for s in range(3)]
    for ep in eps:
        ep.frames.pop("wrist")
    return eps


@pytest.mark.parametrize("root", ["local", "memory://corpus-test"])
def test_shards_round_trip(episodes, tmp_path, root):
    url = str(tmp_path / "c") if root == "local" else root
    write_corpus(episodes, url, "syn", annotations=lambda e, t: COT if (e, t) == ("1", 4) else None,
                 image_format="png", frames_per_shard=7, row_group_size=3)  # fmt: skip
    c = Corpus(url)
    assert (len(c), c.num_episodes, c.views) == (27, 3, ["front", "side"])
    assert len(c.meta["shards"]) == 4  # 27 frames / 7 per shard
    f = c.frame(9 + 4)  # episode 1, frame 4
    assert (f["episode"], f["frame"], f["cot"]) == (1, 4, COT)
    np.testing.assert_array_equal(f["images"]["side"], episodes[1].frames["side"][4])  # PNG: lossless
    assert c.frame(0)["cot"] is None and c.frame(0)["instruction"] == episodes[0].instruction
    a, s = c.episode_arrays(2)
    np.testing.assert_array_equal(a, episodes[2].actions)
    # the default state rotation is continuous rot6d (axis-angle flips sign at |angle| = pi)
    assert c.meta["state_rotation"] == "rot6d" and s.shape[1] == 3 + 6 + 1
    np.testing.assert_allclose(s, episodes[2].state_vector("rot6d"), atol=1e-6)
    ideal = c.sample_rows(SampleConfig(horizon=4, use_ideal_length=True))
    assert len(ideal) == 3 * 6 and 5 in ideal and 6 not in ideal and 8 not in ideal and 9 in ideal
    with pytest.raises(IndexError, match="outside corpus"):
        c.frame(27)


def test_row_group_cache_is_bounded_by_bytes_and_never_changes_a_frame(episodes, tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    write_corpus(episodes, tmp_path / "c", "syn", image_format="png", frames_per_shard=7, row_group_size=3)
    reads = []
    orig = pq.ParquetFile.read_row_group
    monkeypatch.setattr(
        pq.ParquetFile, "read_row_group", lambda self, g, **k: reads.append(g) or orig(self, g, **k)
    )
    order = np.random.default_rng(0).permutation(27).tolist() * 2  # random access, every row twice
    frames = {}
    for mib in (512.0, 0.0):
        reads.clear()
        c = Corpus(tmp_path / "c", cache_mib=mib)
        got = [c.frame(r) for r in order]
        frames[mib] = got
        if mib:  # 11 groups (shards of 7, 7, 7, 6 rows in groups of <= 3): each decoded once, all kept
            assert len(reads) == 11 and len(c._groups) == 11
        else:  # only the group in use is kept: most visits re-read
            assert len(c._groups) == 1 and len(reads) > 40
        assert c._cached_bytes == sum(t.nbytes for t in c._groups.values())
    for a, b in zip(frames[512.0], frames[0.0], strict=True):
        assert a["episode"] == b["episode"] and a["frame"] == b["frame"]
        np.testing.assert_array_equal(a["images"]["front"], b["images"]["front"])
    with pytest.raises(ValueError, match="cache_mib"):
        Corpus(tmp_path / "c", cache_mib=-1)


def test_unfinished_corpus_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"corpus.json"):
        Corpus(tmp_path)


def test_feistel_is_a_bijection():
    for n in (1, 2, 7, 1000, 1025):
        out = feistel_permute(np.arange(n), n, key=123)
        assert sorted(out.tolist()) == list(range(n))
    assert not np.array_equal(feistel_permute(np.arange(50), 50, 1), feistel_permute(np.arange(50), 50, 2))


def test_sampler_is_a_pure_function_and_ranks_are_disjoint():
    s = MixtureSampler((1000, 500, 300), (0.5, 0.3, 0.2), seed=7)
    a = s.indices(step=11, rank=1, world_size=4, per_rank=8)
    b = MixtureSampler((1000, 500, 300), (0.5, 0.3, 0.2), seed=7).indices(11, 1, 4, 8)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(s.indices(11, 1, 4, 8)[1], s.indices(12, 1, 4, 8)[1])
    for step in range(5):  # all ranks of a step: distinct (corpus, index) pairs, within an epoch
        pairs = [p for r in range(4) for p in zip(*s.indices(step, r, 4, 8), strict=True)]
        assert len(set(pairs)) == len(pairs)
    # world 2 x per 4 covers exactly the slots of world 1 x per 8: the stream does not depend on the split
    one = s.indices(3, 0, 1, 8)
    two = [s.indices(3, r, 2, 4) for r in range(2)]
    assert np.array_equal(one[1], np.concatenate([t[1] for t in two]))
    # one epoch of a single corpus never repeats a frame
    single = MixtureSampler((64,), (1.0,), seed=3)
    assert sorted(single.draw(np.arange(64))[1].tolist()) == list(range(64))


def test_mixture_proportions_match_the_pretrain_weights():
    w = tuple(PRETRAIN_MIXTURE_WEIGHTS.values())
    assert w == (0.518, 0.180, 0.120, 0.100, 0.082) and abs(sum(w) - 1) < 1e-9
    s = MixtureSampler((10**8, 10**7, 10**6, 10**6, 10**6), w, seed=0)
    n = 40_000
    cid, _ = s.draw(np.arange(n))
    counts = np.bincount(cid, minlength=5)
    p = np.asarray(w)
    sigma = np.sqrt(n * p * (1 - p))
    assert np.all(np.abs(counts - n * p) < 4 * sigma), (counts, n * p)


def test_mixture_dataset_samples_are_seeded(episodes, tmp_path):
    write_corpus(episodes, str(tmp_path / "a"), "a", image_format="png")
    write_corpus(episodes[:1], str(tmp_path / "b"), "b", image_format="png")
    cfg = SampleConfig(horizon=4)
    ds = MixtureDataset([Corpus(tmp_path / "a"), Corpus(tmp_path / "b")], [0.7, 0.3], cfg, seed=1)
    again = MixtureDataset(ds.corpora, [0.7, 0.3], cfg, seed=1, stats=ds.embodiment_stats)
    x, y = ds.sample(5), again.sample(5)
    np.testing.assert_array_equal(x["images"]["front"], y["images"]["front"])
    np.testing.assert_array_equal(x["actions"], y["actions"])
    assert x["actions"].shape == (4, 60) and x["action_mask"].shape == (4, 60) and x["state"].shape == (60,)
    assert x["source"] == y["source"]
