"""Training checkpoints carry a manifest: `--resume` refuses an altered policy folder by name, and a
truncated optimizer state is one error line naming the file."""

from __future__ import annotations

import json

import pytest

from ervla.integrity import MANIFEST_FILE, CheckpointError
from ervla.train.config import CheckpointConfig, ValConfig
from ervla.train.trainer import Trainer


def test_resume_refuses_an_altered_checkpoint(train_config, tmp_path):
    cfg = train_config(
        steps=2,
        checkpoint=CheckpointConfig(every=2, keep_last=1),
        val=ValConfig(every=0),
        output_dir=str(tmp_path / "r"),
    )
    Trainer(cfg).fit()
    ckpt = tmp_path / "r" / "checkpoints" / "step-00000002"
    files = json.loads((ckpt / MANIFEST_FILE).read_text())["files"]
    assert "train_config.json" in files and "backbone/chat_template.jinja" in files
    assert not any(f.startswith("train_state/") for f in files)  # resume state: read by --resume only
    template = ckpt / "backbone" / "chat_template.jinja"
    original = template.read_text()
    template.write_text(original.replace("assistant", "helper"))
    with pytest.raises(CheckpointError, match=rf"^{template}: "):
        Trainer(cfg, resume="latest")
    template.write_text(original)
    optimizer = ckpt / "train_state" / "optimizer.safetensors"
    optimizer.write_bytes(optimizer.read_bytes()[:-64])
    with pytest.raises(CheckpointError, match=rf"^{optimizer}: not a whole safetensors file"):
        Trainer(cfg, resume="latest")


def test_the_ema_live_weights_are_checked_whole_and_by_shape(tmp_path):
    import torch
    from safetensors.torch import save_file

    from ervla.train.ema import LIVE_FILE, restore_live

    model = torch.nn.Linear(3, 2)
    path = tmp_path / LIVE_FILE
    save_file({"weight": torch.zeros(2, 4), "bias": torch.zeros(2)}, path)  # weight of another shape
    with pytest.raises(
        CheckpointError, match=r"1 key\(s\) of another shape: weight \(2, 4\) in the file vs \(2, 3\)"
    ):
        restore_live(model, tmp_path, 0.9, 0)
    save_file({"weight": torch.zeros(2, 3), "bias": torch.zeros(2)}, path)
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(CheckpointError, match=rf"^{path}: not a whole safetensors file"):
        restore_live(model, tmp_path, 0.9, 0)
