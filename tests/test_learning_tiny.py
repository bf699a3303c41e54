"""benchmarks/learning.py --tiny: the work folder's backbone is built with the sizes asked for (patch_size=8
gives a 128-pixel view 8 x 8 tokens, not 4 x 4), recorded, and a folder built with other sizes is refused."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

_ROOT = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):  # benchmarks/learning.py under a name of its own
    spec = importlib.util.spec_from_file_location(name, _ROOT / "learning.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up while the module runs
    spec.loader.exec_module(mod)
    return mod


learning = _load("learning_benchmark_under_test")


def test_tiny_config_casts_to_the_field_type_and_names_bad_keys():
    cfg = learning.tiny_config(["patch_size=8", "vision_pos_sincos=0.5", "tie_word_embeddings=false"])
    assert (cfg.patch_size, cfg.vision_pos_sincos, cfg.tie_word_embeddings) == (8, 0.5, False)
    assert learning.tiny_config([]) == type(cfg)()
    with pytest.raises(SystemExit, match=r"patch_sise.*patch_size"):
        learning.tiny_config(["patch_sise=8"])
    with pytest.raises(SystemExit, match="patch_size takes a int"):
        learning.tiny_config(["patch_size=eight"])
    with pytest.raises(SystemExit, match="key=value"):
        learning.tiny_config(["patch_size"])


def _tokens_per_view(folder: Path) -> int:
    from transformers import AutoImageProcessor

    proc = AutoImageProcessor.from_pretrained(folder)
    grid = proc(images=[np.zeros((128, 128, 3), np.uint8)], return_tensors="pt")["image_grid_thw"]
    return int(grid.prod()) // 4  # spatial merge 2 x 2 patches per token


def test_ensure_backbone_builds_the_asked_sizes_and_refuses_other_ones(tmp_path):
    fine = tmp_path / "p8"
    learning.ensure_backbone(fine, learning.tiny_config(["patch_size=8"]))
    assert json.loads((fine / "tiny_vlm.json").read_text())["patch_size"] == 8
    assert json.loads((fine / "config.json").read_text())["vision_config"]["patch_size"] == 8
    assert _tokens_per_view(fine) == 64
    learning.ensure_backbone(fine, learning.tiny_config(["patch_size=8"]))  # the same sizes: reused
    with pytest.raises(SystemExit, match="other tiny-VLM sizes"):
        learning.ensure_backbone(fine, learning.tiny_config([]))

    coarse = tmp_path / "p16"
    learning.ensure_backbone(coarse, learning.tiny_config([]))
    assert _tokens_per_view(coarse) == 16
    (coarse / "tiny_vlm.json").unlink()  # a folder from before --tiny: it holds the defaults
    learning.ensure_backbone(coarse, learning.tiny_config([]))
    with pytest.raises(SystemExit, match="the defaults"):
        learning.ensure_backbone(coarse, learning.tiny_config(["patch_size=8"]))


def _report(folder: Path, choice_k: int, **protocol) -> Path:
    """A learning.json with one setting: the choice head at choice_k of 60 and the expert at 60 of 60."""
    folder.mkdir(parents=True)
    base = {"tasks": "drawer/basic", "layout_spread": 1.0, "eval_seed": 5, "task_seeds": "distinct",
            "eval_episodes_per_task": 12}  # fmt: skip
    heads = {"choice head": {"success_rate": choice_k / 60, "episodes": 60},
             "expert": {"success_rate": 1.0, "episodes": 60}}  # fmt: skip
    report = {k: v for k, v in {**base, **protocol}.items() if v is not None}
    (folder / "learning.json").write_text(json.dumps({**report, "closed_loop": {"": heads}}))
    return folder


def test_versus_compares_heads_on_the_same_episodes_and_refuses_other_ones(tmp_path, capsys):
    a, b = _report(tmp_path / "a", 30), _report(tmp_path / "b", 6)
    out = learning.versus(a, b)
    assert list(out) == ["start as demonstrated / choice head"]  # the references are not compared
    d, lo, hi = out["start as demonstrated / choice head"]
    assert d == pytest.approx(0.4) and lo > 0.2 and hi < 0.6
    assert "+0.40" in capsys.readouterr().out
    old = _report(tmp_path / "old", 6, task_seeds=None)  # a report from before the field: shared seeds
    with pytest.raises(SystemExit, match="task_seeds 'distinct' vs 'shared'"):
        learning.versus(a, old)
    other = _report(tmp_path / "other", 6, eval_seed=6)
    with pytest.raises(SystemExit, match="eval_seed 5 vs 6"):
        learning.versus(a, other)


def test_versus_pools_training_seeds_with_a_two_stage_interval(tmp_path, capsys):
    """Two seeds a side: the difference is the pooled one, and seeds that disagree widen the interval
    beyond the one-seed-a-side comparison of the same mean (seed-to-seed spread counts)."""
    a1, a2 = _report(tmp_path / "a1", 40), _report(tmp_path / "a2", 20)
    b1, b2 = _report(tmp_path / "b1", 6), _report(tmp_path / "b2", 6)
    d, lo, hi = learning.versus([a1, a2], [b1, b2])["start as demonstrated / choice head"]
    assert d == pytest.approx(0.4)
    assert "0.67 / 0.33 vs 0.10 / 0.10" in capsys.readouterr().out
    one = learning.versus(_report(tmp_path / "mean", 30), b1)["start as demonstrated / choice head"]
    assert one[0] == pytest.approx(d) and hi - lo > (one[2] - one[1])
    with pytest.raises(SystemExit, match="eval_seed 5 vs 6"):
        learning.versus([a1, _report(tmp_path / "a3", 6, eval_seed=6)], [b1])


def test_episode_noise_heads_are_extra_heads_and_leave_the_old_keys_alone():
    """--episode-noise-scales adds flow heads that draw their noise once per episode; the heads that were
    there keep their fields exactly (their cached evaluations are keyed by them), and every head is a
    valid PolicyConfig override."""
    from dataclasses import replace

    from ervla.policy import PolicyConfig

    plain = learning.heads((1.0, 0.0))
    both = learning.heads((1.0, 0.0), (1.0,))
    assert {k: both[k] for k in plain} == plain
    assert plain["flow (DiT)"] == {"head": "flow", "noise_scale": 1.0}
    extra = set(both) - set(plain)
    assert extra == {"flow, noise 1, one draw per episode"}
    assert both["flow, noise 1, one draw per episode"]["noise_draw"] == "episode"
    for h in both.values():
        cfg = replace(PolicyConfig(), **h)
        assert cfg.noise_draw == h.get("noise_draw", "chunk")
