"""ChunkExecutor's "rtc" mode (each request carries the committed prefix and its delay) and the simulated
inference delay (`latency_steps`) of every mode: the robot keeps executing while the policy thinks, and the
late chunk is entered where it belongs, its first actions stale."""

from __future__ import annotations

import numpy as np
import pytest

from ervla_client.executor import ChunkExecutor, policy_chunk_fn


class Fake:
    """obs = the step t; row i of a chunk is [t + i, query number, t], so an aligned executor returns
    action[0] == the current step; rtc requests are recorded."""

    def __init__(self, horizon: int):
        self.horizon = horizon
        self.seen: list[int] = []
        self.rtc: list[dict | None] = []

    def __call__(self, obs: int, rtc: dict | None = None) -> np.ndarray:
        q = len(self.seen)
        self.seen.append(obs)
        self.rtc.append(rtc)
        return np.array([[obs + i, q, obs] for i in range(self.horizon)], dtype=np.float32)


def run(ex: ChunkExecutor, steps: int) -> np.ndarray:
    out = np.stack([ex.step(t) for t in range(steps)])
    ex.close()
    return out


def test_delayed_broker_keeps_executing_the_old_chunk_then_enters_the_new_one_late():
    fake = Fake(horizon=6)
    ex = ChunkExecutor(fake, mode="broker", execute_steps=4, latency_steps=2)
    out = run(ex, 14)
    assert fake.seen == [0, 4, 10]  # asked when its 4 actions are done, 4 more each after the late switch
    # steps 4-5 run on the old chunk (still meant for them), step 6 enters chunk 1 at index 2
    np.testing.assert_array_equal(out[:10, 0], np.arange(10))
    np.testing.assert_array_equal(out[:, 2], [0] * 6 + [4] * 6 + [10] * 2)
    # chunk 1 ran out at step 9 (it covers 4..9): steps 10-11 hold its last action until chunk 2 arrives
    np.testing.assert_array_equal(out[10:12, 0], [9, 9])
    assert ex.holds == 2 and out[12, 0] == 12


def test_delayed_ensemble_averages_each_chunk_from_its_arrival_on():
    fake = Fake(horizon=4)
    ex = ChunkExecutor(fake, mode="ensemble", ensemble_decay=0.0, latency_steps=2)
    out = run(ex, 9)
    assert fake.seen == list(range(9))
    np.testing.assert_allclose(out[:, 0], np.arange(9), atol=1e-5)  # aligned: late rows are skipped
    for t in range(9):  # chunk s (query number s) acts on s+2 .. s+3; the first chunk at once
        covering = [s for s in range(9) if (s == 0 or s + 2 <= t) and t - s < 4]
        if covering:
            assert out[t, 1] == pytest.approx(np.mean(covering), abs=1e-5), t


def test_rtc_requests_carry_the_committed_prefix_and_its_delay():
    fake = Fake(horizon=8)
    ex = ChunkExecutor(fake, mode="rtc", execute_steps=4, async_lead=2)
    out = run(ex, 12)
    assert fake.seen == [0, 2, 6, 10] and fake.rtc[0] is None  # the first chunk has nothing to continue
    np.testing.assert_allclose(out[:, 0], np.arange(12), atol=1e-6)
    np.testing.assert_array_equal(out[:, 1], [0] * 4 + [1] * 4 + [2] * 4)  # no cross-fade at the seams
    first, second = fake.rtc[1], fake.rtc[2]
    # at step 2 chunk 0 still holds rows 2..7; 2 of them execute before the switch at step 4
    assert first["delay"] == 2 and first["prefix"][:, 0].tolist() == [2, 3, 4, 5, 6, 7]
    assert first["prefix"].dtype == np.float32 and (first["prefix"][:, 1] == 0).all()
    assert second["delay"] == 2 and second["prefix"][:, 0].tolist() == [6, 7, 8, 9]  # chunk 1's rows 4..7


def test_rtc_lead_covers_a_simulated_delay():
    fake = Fake(horizon=8)
    ex = ChunkExecutor(fake, mode="rtc", latency_steps=3)  # default k = 4, lead raised to 3
    out = run(ex, 9)
    assert fake.seen == [0, 1, 5] and fake.rtc[1]["delay"] == 3
    np.testing.assert_allclose(out[:, 0], np.arange(9), atol=1e-6)
    assert ex.holds == 0


def test_async_with_a_delay_longer_than_its_lead_switches_late_but_aligned():
    fake = Fake(horizon=8)
    ex = ChunkExecutor(fake, mode="async", execute_steps=2, async_lead=1, blend_steps=0, latency_steps=3)
    out = run(ex, 8)
    assert fake.seen[:2] == [0, 1]
    np.testing.assert_allclose(out[:, 0], np.arange(8), atol=1e-6)
    np.testing.assert_array_equal(out[:5, 2], [0, 0, 0, 0, 1])  # chunk 0 ran until step 1 + 3


def test_rtc_prefix_holds_the_last_action_when_the_chunk_runs_out():
    fake = Fake(horizon=4)
    ex = ChunkExecutor(fake, mode="rtc", execute_steps=2, async_lead=1, latency_steps=4)
    out = run(ex, 6)
    rtc = fake.rtc[1]  # asked at step 1: rows 1..3 remain, 4 steps pass before the switch
    assert rtc["delay"] == 4 and rtc["prefix"][:, 0].tolist() == [1, 2, 3, 3]
    assert out[4, 0] == 3 and ex.holds >= 1  # step 4 held row 3: what the prefix told the model


@pytest.mark.parametrize("bad", [-1, True, 1.5])
def test_latency_steps_is_validated(bad):
    with pytest.raises(ValueError, match="latency_steps"):
        ChunkExecutor(Fake(4), mode="broker", latency_steps=bad)


def test_policy_adapter_passes_the_rtc_request():
    calls = []

    class P:
        def infer(self, obs, rtc=None):
            calls.append(rtc)
            return {"actions": np.zeros((4, 2), np.float32)}

    fn = policy_chunk_fn(P())
    fn(0)
    fn(0, rtc={"prefix": np.zeros((2, 2)), "delay": 1})
    assert calls[0] is None and calls[1]["delay"] == 1


def test_async_with_a_lead_longer_than_its_chunk_steps_asks_at_once_and_stays_aligned():
    fake = Fake(horizon=6)  # the old executor asked only when exactly `lead` steps were left: never here
    ex = ChunkExecutor(fake, mode="async", execute_steps=2, async_lead=3, blend_steps=0)
    out = run(ex, 8)
    assert fake.seen == [0, 0, 2, 4, 6]  # each chunk asks for the next as it starts
    np.testing.assert_allclose(out[:, 0], np.arange(8), atol=1e-6)
