"""The episode seeds of an evaluation folder: drawn once per folder and recorded, never one fixed range.

A recipe tuned on one fixed range of evaluation seeds overstates its rate: one checkpoint scored 0.85 on its
20 episodes from seed 100,000 and 28/60 = 0.47 on two other ranges (issue 27). So a work folder (a study's
--out, a benchmark's run folder) draws the first episode seed of its closed-loop evaluations from the OS's
entropy at its first evaluation and records it in `<folder>/eval_seed.json`; every row, arm and seed of that
folder then shares those episodes (comparisons between them stay paired), and a rerun reads the same range.

The record also says how the folder's tasks share those seeds out (`EvalConfig.task_seeds`): a folder recorded
from 2026-12-25 on runs "distinct" seeds per task; one recorded before keeps "shared", the protocol its
cached evaluations were made with (`folder_task_seeds`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ervla.io_utils import atomic_write_json

# training demonstrations use seeds from 0, held-out ones from 50,000, the fixed range of the studies
# before this module from 100,000: drawn ranges start above them all
EVAL_SEED_RANGE = (1_000_000, 1_000_000_000)
LEGACY_EVAL_SEED = 100_000  # the studies' fixed first episode seed before seeds were drawn per folder
RECORD = "eval_seed.json"  # the record's file name inside a work folder


def folder_eval_seed(folder: Path, given: int | None = None, legacy_if_evaluated: bool = False) -> int:
    """The first episode seed of `folder`'s evaluations.

    given: an explicit seed (a flag): returned as is, nothing recorded.
    Otherwise the seed recorded in <folder>/eval_seed.json; without a record, one drawn now from
    EVAL_SEED_RANGE and recorded (atomically: whole or absent), except that with `legacy_if_evaluated` a
    folder already holding cached evaluations (`has_cached_evaluations`, made before seeds were drawn per
    folder) keeps LEGACY_EVAL_SEED, recorded as such, so its caches still hit and its tables still compare.
    The folder is searched for such evaluations only while it has no record."""
    if given is not None:
        if given < 0:
            raise ValueError(f"eval seed {given}: give a non-negative episode seed")
        return given
    rec = Path(folder) / RECORD
    if rec.is_file():
        try:
            seed = json.loads(rec.read_text())["seed"]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{rec} is not an eval-seed record ({e}); delete it to draw a new range") from e
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ValueError(
                f"{rec}: seed {seed!r} is not a non-negative integer; delete it to draw a new range"
            )
        return seed
    if legacy_if_evaluated and has_cached_evaluations(folder):
        seed, how = LEGACY_EVAL_SEED, {"legacy": "evaluated before seeds were drawn per folder"}
        how["task_seeds"] = "shared"  # as those evaluations ran
    else:
        lo, hi = EVAL_SEED_RANGE
        seed, how = (
            int.from_bytes(os.urandom(8), "little") % (hi - lo) + lo,
            {"drawn_from": list(EVAL_SEED_RANGE), "task_seeds": "distinct"},
        )
    Path(folder).mkdir(parents=True, exist_ok=True)
    atomic_write_json(rec, {"seed": seed, **how}, indent=None)
    return seed


def folder_task_seeds(folder: Path) -> str:
    """How `folder`'s evaluations share their seeds out across tasks (`EvalConfig.task_seeds`): its record's
    "task_seeds"; "shared" for a record written before the field (its evaluations ran that way); "distinct"
    for a folder with no record yet (a new one)."""
    rec = Path(folder) / RECORD
    if not rec.is_file():
        return "distinct"
    from ervla.eval.config import TASK_SEED_MODES

    mode = json.loads(rec.read_text()).get("task_seeds", "shared")
    if mode not in TASK_SEED_MODES:
        raise ValueError(
            f"{rec}: task_seeds {mode!r} is not one of {TASK_SEED_MODES}; fix or delete the record"
        )
    return mode


def has_cached_evaluations(folder: Path) -> bool:
    """Whether `folder` already holds evaluations of the `ervla.eval.cache` layout (<run>/eval/*.json) from
    before its seed was recorded: a legacy folder (`folder_eval_seed(legacy_if_evaluated=True)`)."""
    return any(Path(folder).glob("**/eval/*.json"))
