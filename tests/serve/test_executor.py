"""ChunkExecutor: broker replays k steps then re-queries; ensembling matches ACT's weights by hand; async
requests the next chunk while the current one executes and cross-fades the seam."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ervla.serve.executor import ChunkExecutor, as_chunk, policy_chunk_fn

T = 6


class FakePolicy:
    """obs = the step number t; the chunk's row i is [t + i, query number, t]: dim 0 is the step the row is
    meant for, so a correctly aligned executor always returns action[0] == the current step."""

    def __init__(self, horizon: int = T, delay_s: float = 0.0):
        self.horizon, self.delay_s = horizon, delay_s
        self.seen: list[int] = []  # observations queried, in order
        self.threads: set[str] = set()

    def __call__(self, obs: int) -> np.ndarray:
        time.sleep(self.delay_s)
        self.threads.add(threading.current_thread().name)
        q = len(self.seen)
        self.seen.append(obs)
        return np.array([[obs + i, q, obs] for i in range(self.horizon)], dtype=np.float32)


def run(ex: ChunkExecutor, steps: int) -> np.ndarray:
    return np.stack([ex.step(t) for t in range(steps)])


@pytest.mark.parametrize(
    ("k", "queried"), [(None, [0, 6, 12]), (2, [0, 2, 4, 6, 8, 10, 12, 14]), (4, [0, 4, 8, 12])]
)
def test_broker_replays_k_steps_then_requeries(k, queried):
    fake = FakePolicy()
    ex = ChunkExecutor(fake, mode="broker", execute_steps=k)
    out = run(ex, 15)
    assert fake.seen == queried and ex.queries == len(queried) and ex.steps == 15
    np.testing.assert_array_equal(out[:, 0], np.arange(15))  # each action is the one meant for its step
    # step t executes the chunk of the latest query at or before t
    np.testing.assert_array_equal(out[:, 2], [max(q for q in queried if q <= t) for t in range(15)])


def test_broker_clips_k_to_the_chunk_and_reset_starts_over():
    fake = FakePolicy(horizon=3)
    ex = ChunkExecutor(fake, mode="broker", execute_steps=10)
    run(ex, 7)
    assert fake.seen == [0, 3, 6]
    ex.reset()
    assert ex.queries == 0
    ex.step(100)
    assert fake.seen[-1] == 100


def test_ensemble_matches_a_hand_computation_with_act_weights():
    m = 0.5
    fake = FakePolicy(horizon=4)
    ex = ChunkExecutor(fake, mode="ensemble", ensemble_decay=m)  # query every step
    out = run(ex, 8)
    assert fake.seen == list(range(8))
    np.testing.assert_allclose(out[:, 0], np.arange(8), rtol=0, atol=1e-5)  # every prediction agrees on dim 0
    for t in range(8):
        covering = [s for s in range(8) if s <= t < s + 4]  # chunks queried at s cover s .. s+3; oldest first
        w = np.exp(-m * np.arange(len(covering)))
        expected = (w * np.array(covering, float)).sum() / w.sum()  # dim 1 = query number = s
        assert out[t, 1] == pytest.approx(expected, abs=1e-5)
    assert out[5, 1] == pytest.approx(
        (2 + 3 * np.exp(-0.5) + 4 * np.exp(-1) + 5 * np.exp(-1.5)) / sum(np.exp(-0.5 * np.arange(4))),
        abs=1e-5,
    )


def test_ensemble_with_a_query_period_and_zero_decay_is_a_plain_mean():
    fake = FakePolicy(horizon=4)
    ex = ChunkExecutor(fake, mode="ensemble", execute_steps=2, ensemble_decay=0.0)
    out = run(ex, 6)
    assert fake.seen == [0, 2, 4]
    # step 3: chunks from 0 (q0) and 2 (q1) -> mean 0.5; step 4: chunks 2 and 4 (chunk 0 ended at 3)
    np.testing.assert_allclose(out[:, 1], [0, 0, 0.5, 0.5, 1.5, 1.5], atol=1e-6)


@pytest.mark.parametrize("delay_s", [0.0, 0.02])
def test_async_requests_while_executing_and_blends_the_seam(delay_s):
    fake = FakePolicy(horizon=8, delay_s=delay_s)
    k, lead, blend = 4, 2, 2
    ex = ChunkExecutor(fake, mode="async", execute_steps=k, async_lead=lead, blend_steps=blend)
    out = run(ex, 12)
    ex.close()
    # first chunk at step 0; then a request lead=2 steps before each switch (steps 2, 6, 10)
    assert fake.seen == [0, 2, 6, 10]
    assert any(name.startswith("ervla-chunk-request") for name in fake.threads)
    np.testing.assert_allclose(
        out[:, 0], np.arange(12), atol=1e-5
    )  # aligned: the new chunk entered at index lead
    # dim 1 = query number: chunk 0 runs steps 0-3, chunk 1 (requested at 2) from 4, chunk 2 from 8;
    # the first `blend` steps after a switch cross-fade with weights 1/3, 2/3 on the new chunk
    a1, a2 = 1 / 3, 2 / 3
    expected = [0, 0, 0, 0, a1, a2, 1, 1, 1 + a1, 1 + a2, 2, 2]
    np.testing.assert_allclose(out[:, 1], expected, atol=1e-5)


def test_async_stalls_rather_than_running_past_the_chunk():
    fake = FakePolicy(horizon=4, delay_s=0.05)
    ex = ChunkExecutor(fake, mode="async", execute_steps=2, async_lead=1, blend_steps=0)
    out = run(ex, 6)  # steps are instant, so every switch waits for its request
    ex.close()
    assert ex.stalls == 2 and fake.seen == [0, 1, 3, 5]
    np.testing.assert_array_equal(out[:, 0], np.arange(6))
    np.testing.assert_array_equal(out[:, 1], [0, 0, 1, 1, 2, 2])


def test_async_refuses_a_lead_that_does_not_fit_the_chunk():
    ex = ChunkExecutor(FakePolicy(horizon=4), mode="async", execute_steps=3, async_lead=2)
    with pytest.raises(ValueError, match="async_lead \\+ execute_steps"):
        ex.step(0)


def test_non_finite_or_malformed_chunks_are_refused():
    with pytest.raises(ValueError, match="non-finite"):
        ChunkExecutor(lambda obs: np.full((4, 2), np.nan), mode="broker").step(0)
    with pytest.raises(ValueError, match="shape"):
        as_chunk(np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="dtype"):
        as_chunk(np.array(["a"]))
    with pytest.raises(ValueError, match="mode"):
        ChunkExecutor(FakePolicy(), mode="fast")  # type: ignore[arg-type]


def test_torch_chunks_and_policy_infer_adapter():
    torch = pytest.importorskip("torch")

    class P:
        def infer(self, obs):
            return {"actions": torch.arange(6, dtype=torch.float32).reshape(3, 2) + obs}

    ex = ChunkExecutor(policy_chunk_fn(P()), mode="broker")
    a = ex.step(10)
    assert a.dtype == np.float32 and a.tolist() == [10.0, 11.0]
