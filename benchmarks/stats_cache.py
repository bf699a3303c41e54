"""Caches next to the shards (`ervla.data.stats_cache`): cold vs warm in one run.

Prints, for a synthetic corpus folder of --frames frames (episode table only: the image shards play no part):
- the time to open the corpus and build the `MixtureDataset` per-embodiment sample stats cold (no caches:
  episode table read from Parquet, .npy cache written, stats computed and written) vs warm (a cache hit, what
  every other rank and every later run pays), and the ratio;
- the memory of N=2 processes holding the episode table at the same time (each touches every value), from
  /proc/self/smaps_rollup: in memory (the table read from Parquet into each process, as before the cache) vs
  memory-mapped from the .npy cache (pages shared): the sum of private bytes and of PSS, and the ratios.
CPU times are this process's (`time.process_time`, pinned to one core).

Measured (defaults, 1M frames, 14-d + 20-d, 130 MiB table; shared 2-core dev machine, 2026-12-15): open
0.871 s cold vs 0.003 s warm; sample stats 2.825 s cold vs 0.010 s warm (282x), bitwise equal; 2 processes:
private 713 vs 160 MiB (4.46x), PSS 737 vs 317 MiB (2.32x) in memory vs mmap. Since the cache key hashes
the bytes of episodes.parquet instead of trusting its size + mtime (issue 28, 2026-12-23): open 0.699 s
cold vs 0.201 s warm (the warm open reads and hashes the 130 MiB file once per process), sample stats
4.047 s cold vs 0.014 s warm, memory unchanged (713 vs 160 MiB private).

    .venv/bin/python benchmarks/stats_cache.py [--frames 1000000] [--episode-length 500] [--adim 14]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from _common import pin_one_core  # noqa: E402
from ervla.data.corpus import CORPUS_FORMAT, Corpus, MixtureDataset  # noqa: E402
from ervla.data.samples import SampleConfig  # noqa: E402

_CHILD = r"""
import os, sys, time, json
from pathlib import Path
import numpy as np
from ervla.data import stats_cache
from ervla.data.corpus import Corpus
folder, mode, me, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if mode == "memory":  # the table read into this process (what every process did before the cache)
    stats_cache.load_episode_cache = lambda *a, **k: None
    stats_cache.write_episode_cache = lambda *a, **k: False
c = Corpus(folder)
total = 0.0
for e in range(c.num_episodes):
    a, s = c.episode_arrays(e)
    total += float(a.sum()) + float(s.sum())  # touch every page
sync = Path(folder) / f".bench-{mode}"
(sync / f"{me}").touch()
while len(os.listdir(sync)) < n:  # both processes alive with the table touched
    time.sleep(0.01)
fields = {}
for line in open("/proc/self/smaps_rollup"):
    parts = line.split()
    if len(parts) == 3 and parts[2] == "kB":
        fields[parts[0].rstrip(":")] = int(parts[1]) * 1024
time.sleep(0.5)  # let the sibling read its numbers too
print(json.dumps(fields))
"""


def write_table_corpus(folder: Path, frames: int, length: int, adim: int, sdim: int) -> None:
    """A corpus folder with corpus.json + episodes.parquet of random float32 actions/states."""
    rng = np.random.default_rng(0)
    n_eps = frames // length
    n = n_eps * length
    folder.mkdir(parents=True)
    offs_a = pa.array(np.arange(n_eps + 1, dtype=np.int32) * length * adim)
    offs_s = pa.array(np.arange(n_eps + 1, dtype=np.int32) * length * sdim)
    actions = rng.normal(size=n * adim).astype(np.float32)
    states = rng.normal(size=n * sdim).astype(np.float32)
    table = pa.table(
        {
            "episode": np.arange(n_eps),
            "episode_id": [str(e) for e in range(n_eps)],
            "instruction": ["pick"] * n_eps,
            "length": np.full(n_eps, length),
            "actions": pa.ListArray.from_arrays(offs_a, pa.array(actions)),
            "states": pa.ListArray.from_arrays(offs_s, pa.array(states)),
        }
    )
    pq.write_table(table, folder / "episodes.parquet")
    meta = {"format": CORPUS_FORMAT, "name": "bench", "views": [], "num_episodes": n_eps, "num_frames": n,
            "action_dim": adim, "state_dim": sdim, "action_spec": None, "state_rotation": "rot6d",
            "image_format": "jpeg", "shards": []}  # fmt: skip
    (folder / "corpus.json").write_text(json.dumps(meta))


def open_and_stats(folder: Path, cfg: SampleConfig) -> tuple[float, float, object]:
    t0 = time.process_time()
    c = Corpus(folder)
    t1 = time.process_time()
    ds = MixtureDataset([c], [1.0], cfg)
    return t1 - t0, time.process_time() - t1, ds.stats


def memory(folder: Path, mode: str, n: int) -> list[dict]:
    (folder / f".bench-{mode}").mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    procs = [
        subprocess.Popen([sys.executable, "-c", _CHILD, str(folder), mode, str(i), str(n)],
                         stdout=subprocess.PIPE, env=env, text=True)
        for i in range(n)
    ]  # fmt: skip
    out = []
    for p in procs:
        stdout, _ = p.communicate(timeout=600)
        if p.returncode != 0:
            raise SystemExit(f"child process failed (exit {p.returncode})")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="frames of the synthetic episode table")
    ap.add_argument("--episode-length", type=int, default=500, help="frames per episode")
    ap.add_argument("--adim", type=int, default=14, help="action width (bimanual: 14)")
    ap.add_argument("--sdim", type=int, default=20, help="state width")
    ap.add_argument("--horizon", type=int, default=10, help="SampleConfig.horizon")
    ap.add_argument("--procs", type=int, default=2, help="processes opening the corpus at once")
    args = ap.parse_args()
    pin = pin_one_core()
    cfg = SampleConfig(horizon=args.horizon)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "corpus"
        write_table_corpus(folder, args.frames, args.episode_length, args.adim, args.sdim)
        n = (args.frames // args.episode_length) * args.episode_length
        mib = n * (args.adim + args.sdim) * 4 / 2**20
        print(f"{n:,} frames, actions {args.adim}-d + states {args.sdim}-d float32 ({mib:.0f} MiB), {pin}")
        # memory first, on an uncached folder (the in-memory children must not find a cache)
        mem = memory(folder, "memory", args.procs)
        o_cold, s_cold, st_cold = open_and_stats(folder, cfg)  # builds both caches
        o_warm, s_warm, st_warm = open_and_stats(folder, cfg)
        same = st_cold.to_dict() == st_warm.to_dict()
        print(
            f"open corpus: cold (parquet + write .npy) {o_cold:.3f} s, warm (mmap) {o_warm:.3f} s "
            f"({o_cold / max(o_warm, 1e-9):.1f}x)"
        )
        print(
            f"mixture sample stats (horizon {args.horizon}): cold (computed + cached) {s_cold:.3f} s, "
            f"warm (cache hit) {s_warm:.4f} s ({s_cold / max(s_warm, 1e-9):.0f}x); bitwise equal: {same}"
        )
        mm = memory(folder, "mmap", args.procs)

    def tot(rows: list[dict], *keys: str) -> float:
        return sum(r.get(k, 0) for r in rows for k in keys) / 2**20

    priv = ("Private_Clean", "Private_Dirty")
    pm, pp = tot(mem, *priv), tot(mm, *priv)
    qm, qp = tot(mem, "Pss"), tot(mm, "Pss")
    print(
        f"{args.procs} processes holding the table: private {pm:,.0f} MiB in memory vs {pp:,.0f} MiB mmap "
        f"({pm / pp:.2f}x); PSS {qm:,.0f} vs {qp:,.0f} MiB ({qm / qp:.2f}x); RSS {tot(mem, 'Rss'):,.0f} vs "
        f"{tot(mm, 'Rss'):,.0f} MiB; shared {tot(mem, 'Shared_Clean'):,.0f} vs "
        f"{tot(mm, 'Shared_Clean'):,.0f} MiB (the interpreter + imports are in every figure)"
    )


if __name__ == "__main__":
    main()
