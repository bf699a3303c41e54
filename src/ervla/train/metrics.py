"""Where a run's scalars go (rank 0): metrics.jsonl always, TensorBoard and W&B when asked and installed;
and the truncation of metrics.jsonl to a resumed checkpoint's step."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from ervla.io_utils import atomic_write_text
from ervla.train.checkpoint import write_metrics_line
from ervla.train.config import TrainConfig

logger = logging.getLogger(__name__)


class RunLogs:
    """The scalar sinks of one run; `open()` on rank 0 only, `log` / `close` are no-ops until then."""

    def __init__(self, cfg: TrainConfig, out: Path):
        self.cfg, self.out = cfg, out
        self.opened = False  # rank 0 after open(): only it writes
        self._tb = self._wandb = None

    def open(self) -> None:
        self.opened = True
        log = self.cfg.log
        if log.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.out / "logs"))
            except ImportError:
                logger.warning("tensorboard is not installed: scalars go to metrics.jsonl only")
        if log.wandb:
            try:
                import wandb

                self._wandb = wandb.init(project=log.wandb_project, config=self.cfg.to_dict())
            except ImportError:
                logger.warning("log.wandb=True but wandb is not installed (pip install wandb); skipping W&B")

    def log(self, record: dict[str, Any], step: int) -> None:
        """The record's scalars at `step` (its own "step" key is not one)."""
        if not self.opened:
            return
        scalars = {
            k: float(v) for k, v in record.items() if k != "step" and isinstance(v, int | float | bool)
        }
        write_metrics_line(self.out / "metrics.jsonl", {"step": step, **scalars})
        if self._tb is not None:
            for k, v in scalars.items():
                self._tb.add_scalar(k if "/" in k else f"train/{k}", v, step)
        if self._wandb is not None:
            self._wandb.log(scalars, step=step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def truncate_metrics(path: Path, step: int) -> int:
    """Keep only the metrics.jsonl lines with "step" <= step (and drop torn ones); returns lines dropped.

    A resumed run logs the steps after its checkpoint again; without this, the log holds them twice.
    """
    if not path.exists():
        return 0
    lines = path.read_text().splitlines()
    keep = []
    for line in lines:
        try:
            if int(json.loads(line).get("step", 0)) <= step:
                keep.append(line)
        except (ValueError, TypeError, AttributeError):
            continue  # a line torn by the crash
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(f"{line}\n" for line in keep))
    return len(lines) - len(keep)
