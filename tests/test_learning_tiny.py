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
