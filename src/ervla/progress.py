"""Progress bars only where a person watches them: on a terminal.

A bar redraws itself with '\\r' several times a second; written into a log file (`ervla demo 2> log`, nohup,
CI) every redraw stays there (a 129-line demo log held 3,199 bar updates). Every bar of the package comes
from `progress_bar`, which draws nothing when stderr is not a terminal; `quiet_library_bars` does the same
for the bars transformers ("Loading weights") and huggingface_hub (downloads, uploads) draw themselves.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import IO, Any

# huggingface_hub reads it when it is imported, and transformers asks huggingface_hub at its own import
HF_BARS_OFF = "HF_HUB_DISABLE_PROGRESS_BARS"


def on_terminal(stream: IO[str] | None = None) -> bool:
    """True when `stream` (default: the current sys.stderr) is an interactive terminal."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed file
        return False


def progress_bar(iterable: Iterable[Any] | None = None, *, enabled: bool = True, **kwargs: Any) -> Any:
    """A tqdm bar (same arguments) that draws only when `enabled` and stderr is a terminal; off, it still
    iterates, counts and supports update()/close(), so callers need no second code path."""
    from tqdm.auto import tqdm

    return tqdm(iterable, disable=not (enabled and on_terminal()), **kwargs)


def quiet_library_bars() -> None:
    """Turn transformers' and huggingface_hub's bars off when stderr is not a terminal (call it early: the
    environment variable covers libraries imported later and subprocesses; imported ones are told too)."""
    if on_terminal() or os.environ.setdefault(HF_BARS_OFF, "1") != "1":  # a user's own setting stands
        return
    if "huggingface_hub" in sys.modules:
        from huggingface_hub.utils import disable_progress_bars

        disable_progress_bars()
    if "transformers" in sys.modules:
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
