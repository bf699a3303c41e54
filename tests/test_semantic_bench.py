"""benchmarks/semantic.py's "target picked up": only the episode's own targets count, every one of them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "semantic.py"
_spec = importlib.util.spec_from_file_location("semantic_bench", _PATH)
semantic = importlib.util.module_from_spec(_spec)
sys.modules["semantic_bench"] = semantic  # its dataclass resolves its module by name
_spec.loader.exec_module(semantic)


def test_the_target_counts_only_when_every_pick_of_the_task_was_reached():
    picked = {"pick up the red can": True, "put the red can into the basket": False}
    assert semantic.target_picked({"subtasks": picked})
    assert not semantic.target_picked({"subtasks": {**picked, "pick up the red can": False}})
    two = {"pick up the a": True, "put the a into the basket": True, "pick up the b": False}
    assert not semantic.target_picked({"subtasks": two})  # a long-horizon task half done
    assert not semantic.target_picked({"subtasks": {}}) and not semantic.target_picked({})  # older records


def test_every_setting_is_evaluated_on_its_tier():
    table = semantic.settings("clearing", 4, 8, 0.0)
    assert tuple(table) == semantic.SETTINGS
    assert table["long horizon"][0].tasks == "clearing/long_horizon"
    assert table["semantic, shuffled"] == (table["semantic"][0], "shuffled")
    assert table["paraphrased"][0].perturbations == "language=1" and table["trained"][0].perturbations == ""


def test_every_setting_starts_at_the_folders_seed():
    table = semantic.settings("clearing", 4, 8, 0.0, eval_seed=4_242_424)
    assert {st.eval_seed for st, _ in table.values()} == {4_242_424}
    assert {st.eval_seed for st, _ in semantic.settings("clearing", 4, 8, 0.0).values()} == {None}
