"""Evaluation seeds are drawn once per work folder and recorded (`ervla.eval.seeds`), never one fixed range a
recipe could be tuned on; a folder evaluated before the record keeps the former range so its caches hit."""

from __future__ import annotations

import json

import pytest

from ervla.eval.seeds import EVAL_SEED_RANGE, LEGACY_EVAL_SEED, folder_eval_seed, has_cached_evaluations
from ervla.experiments.stages import eval_seed_of


def test_a_folder_draws_its_range_once_and_every_later_call_reads_it(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    sa = folder_eval_seed(a)
    assert EVAL_SEED_RANGE[0] <= sa < EVAL_SEED_RANGE[1]
    assert json.loads((a / "eval_seed.json").read_text()) == {"seed": sa, "drawn_from": list(EVAL_SEED_RANGE)}
    assert folder_eval_seed(a) == sa == folder_eval_seed(a, legacy_if_evaluated=True)  # the record wins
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
    assert folder_eval_seed(study, None, legacy_if_evaluated=True) == LEGACY_EVAL_SEED
    assert json.loads((study / "eval_seed.json").read_text())["seed"] == LEGACY_EVAL_SEED
    fresh = tmp_path / "fresh"
    assert folder_eval_seed(fresh, None, legacy_if_evaluated=True) >= EVAL_SEED_RANGE[0]  # nothing cached
    other = tmp_path / "other"
    (other / "r" / "eval").mkdir(parents=True)
    (other / "r" / "eval" / "x.json").write_text("{}")
    assert folder_eval_seed(other) >= EVAL_SEED_RANGE[0]  # without the switch: drawn whatever is cached


def test_a_broken_record_is_refused_by_name(tmp_path):
    (tmp_path / "eval_seed.json").write_text('{"seed": "soon"}')
    with pytest.raises(ValueError, match=r"eval_seed\.json.*delete it"):
        folder_eval_seed(tmp_path)
    (tmp_path / "eval_seed.json").write_text("not json")
    with pytest.raises(ValueError, match="not an eval-seed record"):
        folder_eval_seed(tmp_path)


def test_study_settings_without_a_folder_seed_use_the_former_range():
    from types import SimpleNamespace

    assert eval_seed_of(SimpleNamespace(eval_seed=None)) == LEGACY_EVAL_SEED
    assert eval_seed_of(SimpleNamespace(eval_seed=123_456_789)) == 123_456_789


def test_a_recorded_folder_is_not_searched_again(tmp_path, monkeypatch):
    """The record is read first: the tree walk for cached evaluations runs only while a folder has none."""
    import ervla.eval.seeds as seeds

    first = folder_eval_seed(tmp_path, legacy_if_evaluated=True)

    def walk(folder):
        raise AssertionError("searched a folder that has a record")

    monkeypatch.setattr(seeds, "has_cached_evaluations", walk)
    assert folder_eval_seed(tmp_path, legacy_if_evaluated=True) == first
