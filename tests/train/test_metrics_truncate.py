"""A resumed run's metrics.jsonl holds every step once: lines a crashed run wrote after its checkpoint go."""

from __future__ import annotations

import json

from ervla.train.metrics import truncate_metrics


def test_metrics_are_truncated_to_the_resumed_step(tmp_path):
    path = tmp_path / "metrics.jsonl"
    lines = [json.dumps({"step": s, "loss": 1.0 / s}) for s in (5, 10, 15, 20)]
    path.write_text("\n".join(lines) + '\n{"step": 2')  # + a line torn by the kill
    assert truncate_metrics(path, 10) == 3
    assert [json.loads(x)["step"] for x in path.read_text().splitlines()] == [5, 10]
    assert truncate_metrics(path, 10) == 0 and truncate_metrics(tmp_path / "none.jsonl", 3) == 0
