"""`ervla eval` and `ervla serve` on a damaged checkpoint: one `error:` line naming the file, exit code 2,
before any episode runs or any port opens."""

from __future__ import annotations

import json
import logging
import shutil

import pytest

from ervla.cli import main

CAN = "clearing/basic/empty_can"
QUICK = ["--episodes", "1", "--max-steps", "6", "--image-size", "24", "24", "--no-progress"]


def _errors(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.fixture
def damaged(tiny_policy_dir, tmp_path):
    """A copy of the tiny policy whose backbone weights lost their last 100 bytes."""
    folder = shutil.copytree(tiny_policy_dir, tmp_path / "policy")
    weights = folder / "backbone" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    return folder, weights


def test_eval_refuses_a_truncated_checkpoint_in_one_line(damaged, tmp_path, caplog):
    folder, weights = damaged
    out = tmp_path / "o"
    argv = ["eval", "--checkpoint", str(folder), "--tasks", CAN, *QUICK, "--out", str(out)]
    assert main(argv) == 2
    (msg,) = _errors(caplog)
    assert msg.startswith(f"{weights}: ") and "truncated" in msg
    assert not out.exists()


def test_eval_refuses_a_truncated_checkpoint_without_a_manifest_too(damaged, tmp_path, caplog):
    folder, weights = damaged
    (folder / "ervla_manifest.json").unlink()
    argv = ["eval", "--checkpoint", str(folder), "--tasks", CAN, *QUICK, "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    (msg,) = _errors(caplog)
    assert msg.startswith(f"{weights}: not a whole safetensors file")


def test_serve_refuses_an_edited_backbone_config_in_one_line(tiny_policy_dir, tmp_path, caplog):
    folder = shutil.copytree(tiny_policy_dir, tmp_path / "policy")
    cfg_path = folder / "backbone" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["text_config"]["num_hidden_layers"] += 1
    cfg_path.write_text(json.dumps(cfg))
    assert main(["serve", "--checkpoint", str(folder), "--port", "0"]) == 2
    (msg,) = _errors(caplog)
    assert msg.startswith(f"{cfg_path}: ") and "the manifest records" in msg and "write_manifest" in msg
    (folder / "ervla_manifest.json").unlink()  # an old folder: strict loading still refuses it
    caplog.clear()
    assert main(["serve", "--checkpoint", str(folder), "--port", "0"]) == 2
    (msg,) = _errors(caplog)
    assert "11 missing key(s) model.language_model.layers." in msg and str(cfg_path) in msg
