"""benchmarks/reference_probe.py asks the pre-training's own referring questions, on the semantic episodes'
first frames, about the episode's own target."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "reference_probe.py"
_spec = importlib.util.spec_from_file_location("reference_probe", _PATH)
probe = importlib.util.module_from_spec(_spec)
sys.modules["reference_probe"] = probe
_spec.loader.exec_module(probe)


def _pretraining_references() -> set[str]:
    """Every referring question `ervla.vlm.scenes` can ask (its templates, filled in every way)."""
    from ervla.vlm.scenes import COLOUR_FACTS, PROPERTIES

    out = {f"Which object on the table {ph}?" for _, phrases in PROPERTIES.values() for ph in phrases}
    out |= {f"Which object is not {w}?" for w in ("a fruit", "a toy", "edible", "waste")}
    out |= {f"Which object has the colour of {t}?" for t in COLOUR_FACTS}
    out |= {f"Which toy car has the colour of {t}?" for t in COLOUR_FACTS}
    return out


def test_every_reference_is_a_pretraining_question_of_a_semantic_task():
    from ervla.envs.tabletop import resolve_tasks

    semantic = {t.task_id for fam in ("clearing", "drawer") for t in resolve_tasks(f"{fam}/semantic")}
    assert set(probe.REFERENCE) <= semantic
    assert set(probe.REFERENCE.values()) <= _pretraining_references()


def test_first_frames_carry_the_episodes_target_and_both_views():
    from ervla.envs.tabletop.catalog import CATALOG

    frames = probe.first_frames("clearing", 1, 123)
    assert [f["seed"] for f in frames] == [123 + k for k in range(5)]  # distinct per task
    names = {k.name for k in CATALOG.values()}
    for f in frames:
        assert f["target"] in names, f
        assert set(f["images"]) == {"front", "wrist"}
        assert f["objects"] >= 2  # a semantic scene names its target among others
        assert all(im.shape == (128, 128, 3) for im in f["images"].values())
    waste = next(f for f in frames if f["task"] == "clearing/semantic/thrown_away")
    kind = next(k for k in CATALOG.values() if k.name == waste["target"])
    assert "waste" in kind.tags, (waste["target"], kind.tags)


def test_runs_of_one_recipe_pool_as_seeds_against_the_first(capsys):
    assert probe.group_of("full-readout-knowledge-s1-30ed5d6f") == "full-readout-knowledge-30ed5d6f"
    hits = {
        "vlm-aux/backbone": {"chat": [True] * 9 + [False] * 3},
        "full-readout-knowledge-s0-30ed5d6f": {"chat": [True] * 4 + [False] * 8, "prompt": [False] * 12},
        "full-readout-knowledge-s1-30ed5d6f": {"chat": [True] * 4 + [False] * 8, "prompt": [False] * 12},
    }
    report: dict = {}
    probe.print_groups(hits, report)
    got = report["versus_first"]["full-readout-knowledge-30ed5d6f/chat"]
    assert got["seeds"] == 2 and abs(got["difference"][0] - (4 / 12 - 9 / 12)) < 1e-9
    assert got["difference"][2] < 0  # 8 of 24 against 9 of 12: resolved below
    assert "2 seed(s)" in capsys.readouterr().out
