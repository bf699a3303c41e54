"""Evaluation seeds are drawn once per work folder and recorded (`ervla.eval.seeds`), never one fixed range a
recipe could be tuned on; a folder evaluated before the record keeps the former range so its caches hit."""

from __future__ import annotations

import json

import pytest

from ervla.eval.seeds import EVAL_SEED_RANGE, LEGACY_EVAL_SEED, folder_eval_seed, has_cached_evaluations
from ervla.experiments.stages import EVAL_SEED, eval_seed_of, study_eval_seed


def test_a_folder_draws_its_range_once_and_every_later_call_reads_it(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sa = folder_eval_seed(a)
    assert EVAL_SEED_RANGE[0] <= sa < EVAL_SEED_RANGE[1]
    assert json.loads((a / "eval_seed.json").read_text()) == {"seed": sa, "drawn_from": list(EVAL_SEED_RANGE)}
    assert folder_eval_seed(a) == sa == folder_eval_seed(a, legacy=True)  # the record wins over everything
    assert folder_eval_seed(b) != sa  # another folder, another range (a 1-in-10^9 collision)


def test_a_given_seed_is_used_as_is_and_not_recorded(tmp_path):
    assert folder_eval_seed(tmp_path, given=7) == 7 and not (tmp_path / "eval_seed.json").exists()
    with pytest.raises(ValueError, match="non-negative"):
        folder_eval_seed(tmp_path, given=-1)


def test_a_folder_with_earlier_evaluations_keeps_the_former_range(tmp_path):
    study = tmp_path / "study"
    assert not has_cached_evaluations(study)
    (study / "row-s0" / "train" / "eval").mkdir(parents=True)
    (study / "row-s0" / "train" / "eval" / "no-cot-0123.json").write_text("{}")
    assert has_cached_evaluations(study)
    assert study_eval_seed(study, None) == LEGACY_EVAL_SEED == EVAL_SEED
    assert json.loads((study / "eval_seed.json").read_text())["seed"] == LEGACY_EVAL_SEED
    fresh = tmp_path / "fresh"
    assert study_eval_seed(fresh, None) >= EVAL_SEED_RANGE[0]  # nothing cached: a drawn range


def test_a_broken_record_is_refused_by_name(tmp_path):
    (tmp_path / "eval_seed.json").write_text('{"seed": "soon"}')
    with pytest.raises(ValueError, match=r"eval_seed\.json.*delete it"):
        folder_eval_seed(tmp_path)
    (tmp_path / "eval_seed.json").write_text("not json")
    with pytest.raises(ValueError, match="not an eval-seed record"):
        folder_eval_seed(tmp_path)


def test_study_settings_without_a_folder_seed_use_the_former_range():
    from types import SimpleNamespace

    assert eval_seed_of(SimpleNamespace(eval_seed=None)) == EVAL_SEED
    assert eval_seed_of(SimpleNamespace(eval_seed=123_456_789)) == 123_456_789
