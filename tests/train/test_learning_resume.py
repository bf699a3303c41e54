"""benchmarks/learning.py's training stage survives a stop: a run stopped after a checkpoint continues from it
on the next call and ends with the weights of one uninterrupted run (the trainer's exact resume), its wall
time summed over both processes."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "learning.py"


@pytest.fixture(scope="module")
def learning():
    spec = importlib.util.spec_from_file_location("learning_bench_resume", _PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up while the module runs
    spec.loader.exec_module(mod)
    return mod


class Stop(Exception):
    pass


def _weights(ckpt: Path) -> dict:
    from safetensors.torch import load_file

    return {f.name: load_file(f) for f in sorted(ckpt.rglob("*.safetensors"))}


def test_a_stopped_run_continues_from_its_checkpoint_to_the_uninterrupted_weights(
    learning, tiny_backbone_dir, corpus_dir, tmp_path, monkeypatch
):
    import ervla.train.trainer as trainer

    monkeypatch.setattr(learning, "RESUME_EVERY", 2)
    over = [
        "data.num_workers=0",
        "batch_size=2",
        "model.readout.kind=none",
        'model.processor.views=["front"]',
    ]
    whole, _ = learning.train(corpus_dir, tmp_path / "whole", tiny_backbone_dir, 4, over, None)

    real = trainer.Trainer

    class StopsAtStep3(real):
        def __init__(self, cfg, resume=None, batch_hook=None):
            def hook(step, m, batch):
                if step == 3:  # after the checkpoint at 2 steps: a session ending mid-run
                    raise Stop
                return batch_hook(step, m, batch) if batch_hook else batch

            super().__init__(cfg, resume=resume, batch_hook=hook)

    monkeypatch.setattr(trainer, "Trainer", StopsAtStep3)
    out = tmp_path / "stopped"
    with pytest.raises(Stop):
        learning.train(corpus_dir, out, tiny_backbone_dir, 4, over, None)
    assert not (out / "train_wall_s.json").exists()  # not a finished stage: a rerun must not trust it
    partial = json.loads((out / "train_wall_partial.json").read_text())
    assert partial["step"] == 2 and partial["wall_s"] > 0
    seen: list[int] = []

    class Counts(real):
        def __init__(self, cfg, resume=None, batch_hook=None):
            def hook(step, m, batch):
                seen.append(step)
                return batch_hook(step, m, batch) if batch_hook else batch

            super().__init__(cfg, resume=resume, batch_hook=hook)

    monkeypatch.setattr(trainer, "Trainer", Counts)
    again, wall = learning.train(corpus_dir, out, tiny_backbone_dir, 4, over, None)
    assert seen == [2, 3]  # only the steps after the checkpoint ran again
    assert again.name == whole.name
    a, b = _weights(whole), _weights(again)
    assert a.keys() == b.keys() and a
    for name in a:
        for key, t in a[name].items():
            assert (t == b[name][key]).all(), f"{name}:{key} differs after the resume"
    done = json.loads((out / "train_wall_s.json").read_text())
    assert done["resumed"] and done["wall_s"] == wall > partial["wall_s"]
    assert not (out / "train_wall_partial.json").exists()
