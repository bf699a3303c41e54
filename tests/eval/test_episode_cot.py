"""An episode record keeps the CoT texts the policy wrote (`EpisodeRecord.cot`): each new text once, in
order, capped in count and length, through the runner's own chunk queue and through the chunk executor."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.eval import EvalConfig, evaluate
from ervla.eval.config import COT_CHARS, COT_KEPT

LONG = "subtask: " + "x" * (2 * COT_CHARS)


def talker(texts: list[str | None]):
    """A policy that holds the arm still and writes texts[i] as its CoT at its i-th query (then the last)."""

    class Talk:
        n = 0

        def reset(self):
            self.n = 0

        def infer(self, obs):
            text = texts[min(self.n, len(texts) - 1)]
            self.n += 1
            a = np.zeros((4, 7), np.float32)
            a[:, -1] = -1.0
            return {"actions": a, "cot": text}

    return lambda env: Talk()


@pytest.mark.parametrize("executor", ["broker", "ensemble"])
def test_new_cot_texts_are_kept_once_in_order(executor):
    texts = ["subtask: pick up the red can", "subtask: pick up the red can", None, "subtask: put it", LONG]
    cfg = EvalConfig(tasks="clearing/basic/red_can", episodes=1, seed=3, render=False, progress=False,
                     max_steps=40, execute_steps=4, executor=executor)  # fmt: skip
    rec = evaluate(talker(texts), cfg).records[0]
    assert rec.cot == ["subtask: pick up the red can", "subtask: put it", LONG[:COT_CHARS]]
    assert rec.to_dict()["cot"] == rec.cot


def test_the_record_keeps_at_most_cot_kept_texts_and_none_without_cot():
    many = [f"subtask: step {i}" for i in range(3 * COT_KEPT)]
    cfg = EvalConfig(tasks="clearing/basic/red_can", episodes=1, seed=3, render=False, progress=False,
                     max_steps=200, execute_steps=1)  # fmt: skip
    rec = evaluate(talker(many), cfg).records[0]
    assert rec.cot == many[:COT_KEPT]
    assert evaluate(talker([None]), cfg).records[0].cot == []
