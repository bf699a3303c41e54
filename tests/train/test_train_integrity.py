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
