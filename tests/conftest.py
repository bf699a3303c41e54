"""Fixtures shared by every test folder: one tiny Qwen3-VL checkpoint per session, one torch thread."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    """Tiny models run on one intra-op thread: their ops are too small to split, and on 2 shared cores a
    second thread made a tiny forward ~50x slower (1.3 s vs 0.02 s, measured) by spinning against the other
    processes. Applied per test module and restored afterwards; subprocess tests set their own."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _root_logging_restored():
    """A CLI main() run in-process adds stream handlers on the sys.stderr of that moment, which is pytest's
    capture of the test and is closed after it; left on the root logger they made every later record (a
    policy server's thread logging "connection ... closed" in another test) print a '--- Logging error ---'
    trace. The handlers and levels a test adds are removed / restored when it ends."""
    root, ervla = logging.getLogger(), logging.getLogger("ervla")
    handlers, levels = list(root.handlers), (root.level, ervla.level)
    yield
    for h in [h for h in root.handlers if h not in handlers]:
        root.removeHandler(h)
    root.setLevel(levels[0])
    ervla.setLevel(levels[1])


@pytest.fixture(scope="session")
def tiny_backbone_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random Qwen3-VL checkpoint folder (model + tokenizer + image processor), built once."""
    from transformers.utils import logging as hf_logging

    from ervla.model.vlm.tiny import build_tiny_checkpoint

    hf_logging.disable_progress_bar()
    return build_tiny_checkpoint(tmp_path_factory.mktemp("tiny_qwen3vl") / "ckpt")
