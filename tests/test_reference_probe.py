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
