"""`ervla eval --latency-ms D`: the env keeps executing the previous chunk for ceil(D / control period) steps
while the policy thinks; the new chunk then acts, its first actions stale (issue 30 item 3)."""

from __future__ import annotations

import numpy as np
import pytest

from ervla.eval.args import EvalArgs, check_args, with_benchmark_defaults
from ervla.eval.config import EvalConfig
from ervla.eval.runner import evaluate

T, K = 8, 4  # the fake's chunk length, actions executed per chunk


class Coded:
    """A policy factory's policy: chunk q's row i is the action [q, i, 0...] * 1e-4 (a tiny motion), so the
    executed actions tell which chunk and which row acted at each step; it records the step of each query
    and every rtc request."""

    def __init__(self, env):
        self.env, self.asked, self.rtc, self.executed = env, [], [], []
        step = env.step

        def recording_step(action):
            self.executed.append(tuple(int(v) for v in np.rint(np.asarray(action)[:2] * 1e4)))
            return step(action)

        env.step = recording_step

    def reset(self) -> None:
        pass

    def infer(self, obs, rtc=None) -> dict:
        q = len(self.asked)
        self.asked.append(self.env.steps)
        self.rtc.append(rtc)
        chunk = np.zeros((T, 7), np.float32)
        chunk[:, 0], chunk[:, 1] = q * 1e-4, np.arange(T) * 1e-4
        return {"actions": chunk}


def rollout(executor: str, latency_ms: float) -> Coded:
    made: list[Coded] = []
    records = []

    def factory(env):
        made.append(Coded(env))
        return made[-1]

    cfg = EvalConfig(tasks="clearing/basic/red_can", episodes=1, max_steps=16, stall_steps=0, render=False,
                     progress=False, execute_steps=K, executor=executor, latency_ms=latency_ms)  # fmt: skip
    records.extend(evaluate(factory, cfg).records)
    made[0].record = records[0]
    return made[0]


def test_latency_steps_round_up_to_whole_control_periods():
    assert [EvalConfig(latency_ms=d).latency_steps(10.0) for d in (0, 1, 100, 150, 250)] == [0, 1, 1, 2, 3]
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="--latency-ms"):
            EvalConfig(latency_ms=bad)


def test_broker_under_delay_keeps_executing_the_old_chunk_and_enters_the_new_one_late():
    undelayed = rollout("broker", 0.0)
    assert undelayed.asked == [0, 4, 8, 12]
    # seams 4, 8, 12: rows (q-1, 2), (q-1, 3), (q, 0) -> second difference (1, -4) * 1e-4 on the arm dims
    assert undelayed.record.seam_jerk == pytest.approx(np.sqrt(17) * 1e-4, rel=1e-4)
    p = rollout("broker", 200.0)  # 10 Hz control: 2 steps of thinking
    assert p.asked == [0, 4, 10]  # asked after 4 actions; the 4 of the next chunk start 2 steps later
    # seam 6: rows (0, 4), (0, 5), (1, 2) -> (1, -4); seam 12: (1, 6), (1, 7) -> (2, 2) -> (1, -6)
    assert p.record.seam_jerk == pytest.approx((np.sqrt(17) + np.sqrt(37)) / 2 * 1e-4, rel=1e-4)
    # steps 4-5 run rows 4-5 of chunk 0 while chunk 1 is computed; chunk 1 enters at row 2 (rows 0-1 stale)
    assert p.executed[:10] == [(0, i) for i in range(6)] + [(1, i) for i in range(2, 6)]
    assert p.executed[10:12] == [(1, 6), (1, 7)] and p.executed[12:] == [(2, i) for i in range(2, 6)]


def test_rtc_under_delay_sends_the_rows_the_robot_executes_meanwhile():
    p = rollout("rtc", 200.0)
    assert p.rtc[0] is None and p.asked[:3] == [0, 2, 6]  # the request lead covers the 2-step delay
    first = p.rtc[1]
    assert first["delay"] == 2 and np.rint(first["prefix"][:, 1] * 1e4).tolist() == [2, 3, 4, 5, 6, 7]
    assert p.executed[:8] == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (1, 4), (1, 5)]


@pytest.mark.parametrize("executor", ["ensemble", "async"])
def test_every_executor_takes_the_delay(executor):
    p = rollout(executor, 300.0)
    assert len(p.executed) == 16 and p.asked[0] == 0
    late = [s for s in p.asked if s > 0]
    # the chunk asked at step s acts from s + 3 on: no executed row of chunk q precedes its arrival
    for q, s in enumerate(p.asked):
        steps = [t for t, (qq, _) in enumerate(p.executed) if qq == q]
        assert not steps or q == 0 or min(steps) >= s + 3, (q, s, steps)
    assert late


def test_cli_checks_the_latency_flag():
    def check(**kw):
        check_args(
            with_benchmark_defaults(EvalArgs(expert=True, tasks="clearing/basic/red_can", **kw), False)
        )

    check(latency_ms=300.0)
    with pytest.raises(ValueError, match="--latency-ms -5"):
        check(latency_ms=-5.0)
    with pytest.raises(ValueError, match="--latency-ms nan"):
        check(latency_ms=float("nan"))
    with pytest.raises(ValueError, match="--executor rtc"):
        check(executor="rtc")


def test_rtc_refuses_a_policy_that_takes_no_prefix():
    class Plain(Coded):
        def infer(self, obs):  # no rtc argument
            return super().infer(obs)

    cfg = EvalConfig(
        tasks="clearing/basic/red_can", max_steps=4, render=False, progress=False, executor="rtc"
    )
    with pytest.raises(ValueError, match=r"--executor rtc .* Plain\.infer does not take"):
        evaluate(Plain, cfg)
