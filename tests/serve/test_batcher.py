"""The policy server's model thread (`ervla.serve.batcher`) on a stand-in policy: what shares a forward
pass, what runs alone, what never runs, and what one request's failure does to the others."""

from __future__ import annotations

import threading

import pytest

from ervla.serve.batcher import BatchConfig, Batcher, Job, batch_item


class Shared:
    """A stand-in for ErvlaPolicy: infer_batch records its sizes; an observation "bad" fails the batch."""

    def __init__(self) -> None:
        self.sizes: list[int] = []

    def infer_batch(self, observations, episodes, modes, on_cot, **given):
        self.sizes.append(len(observations))
        self.given = given  # the keyword arguments beyond the four every batched policy takes
        if "bad" in observations:
            raise ValueError("one bad observation")
        for ep in episodes:
            ep["calls"] += 1
        return [{"obs": o, "mode": m, "batched": True} for o, m in zip(observations, modes, strict=True)]


class Session:
    def __init__(self, shared: Shared) -> None:
        self.policy = shared
        self.episode = {"calls": 0}

    def infer(self, obs, mode=None, on_cot=None):
        if obs == "bad":
            raise ValueError("bad alone")
        self.episode["calls"] += 1
        return {"obs": obs, "mode": mode, "batched": False}


def job(session: Session, obs, mode=None, cancelled=None) -> Job:
    return Job(lambda: session.infer(obs, mode), batch_item(session, obs, mode, None), cancelled)


@pytest.fixture
def held():
    """A batcher whose model thread is busy on a first job until `release` is set, so the test queues the
    next jobs first (event-ordered); open connections = `opened[0]`."""
    release, opened = threading.Event(), [1]
    b = Batcher(BatchConfig(max_batch=8, wait_ms=10_000), lambda: opened[0])
    b.submit(Job(lambda: release.wait(10)))
    yield b, release, opened
    release.set()
    b.close()


def test_queued_requests_of_one_policy_share_one_pass_each_with_its_own_result(held):
    b, release, opened = held
    shared = Shared()
    sessions = [Session(shared) for _ in range(3)]
    futures = [
        b.submit(job(s, f"obs{i}", mode))
        for i, (s, mode) in enumerate(zip(sessions, ["cot", None, "no_cot"], strict=True))
    ]
    opened[0] = 3
    release.set()
    results = [f.result(10) for f in futures]
    assert shared.sizes == [3]
    assert [(out["obs"], out["mode"], n) for out, n in results] == [
        ("obs0", "cot", 3),
        ("obs1", None, 3),
        ("obs2", "no_cot", 3),
    ]
    assert [s.episode["calls"] for s in sessions] == [1, 1, 1]
    assert shared.given == {}  # no request gave a CoT: the policy is called with the four arguments


def test_given_cots_reach_the_batched_pass_in_request_order(held):
    b, release, opened = held
    shared = Shared()
    sessions = [Session(shared) for _ in range(2)]
    cots = ["lift", None]
    items = [batch_item(s, f"obs{i}", "cot", None, cots[i]) for i, s in enumerate(sessions)]
    futures = [b.submit(Job(lambda: None, item)) for item in items]
    opened[0] = 2
    release.set()
    assert [f.result(10)[1] for f in futures] == [2, 2]
    assert shared.given == {"cots": ["lift", None]}


def test_a_failed_pass_is_answered_one_request_at_a_time(held):
    b, release, opened = held
    shared = Shared()
    sessions = [Session(shared) for _ in range(3)]
    futures = [b.submit(job(s, o)) for s, o in zip(sessions, ["a", "bad", "c"], strict=True)]
    opened[0] = 3
    release.set()
    assert futures[0].result(10) == ({"obs": "a", "mode": None, "batched": False}, 1)
    with pytest.raises(ValueError, match="bad alone"):
        futures[1].result(10)
    assert futures[2].result(10)[0]["obs"] == "c"
    assert shared.sizes == [3] and [s.episode["calls"] for s in sessions] == [1, 0, 1]


def test_a_request_that_gave_up_while_queued_never_runs_nor_takes_a_place(held):
    b, release, opened = held
    shared = Shared()
    gave_up = threading.Event()
    late, live = Session(shared), [Session(shared) for _ in range(2)]
    dead = b.submit(job(late, "late", cancelled=gave_up))
    futures = [b.submit(job(s, f"obs{i}")) for i, s in enumerate(live)]
    gave_up.set()
    opened[0] = 2
    release.set()
    assert [f.result(10)[1] for f in futures] == [2, 2] and shared.sizes == [2]
    assert dead.cancelled() and late.episode["calls"] == 0


def test_alone_jobs_and_other_policies_do_not_share_a_pass(held):
    b, release, opened = held
    one, other = Shared(), Shared()
    reset_done = []
    futures = [
        b.submit(job(Session(one), "a")),
        b.submit(Job(lambda: reset_done.append(True))),  # a reset: alone, in order
        b.submit(job(Session(other), "b")),
        b.submit(job(Session(one), "c")),
    ]
    opened[0] = 4
    release.set()
    assert [f.result(10)[1] for f in futures] == [2, 1, 1, 2]
    assert one.sizes == [2] and other.sizes == [] and reset_done == [True]  # a lone request: infer alone


def test_the_wait_is_bounded_when_an_open_connection_sends_nothing():
    """Five connections open, one request: the pass starts once the (short) wait is over, without the
    four silent ones (the future's 10 s limit would fail an unbounded wait)."""
    b = Batcher(BatchConfig(max_batch=8, wait_ms=50), lambda: 5)
    try:
        shared = Shared()
        out, n = b.submit(job(Session(shared), "only")).result(10)
        assert out["obs"] == "only" and n == 1 and shared.sizes == []
    finally:
        b.close()


def test_max_batch_one_never_waits_and_batch_config_is_checked():
    b = Batcher(BatchConfig(max_batch=1, wait_ms=10_000), lambda: 8)
    try:
        shared = Shared()
        futures = [b.submit(job(Session(shared), f"o{i}")) for i in range(3)]
        assert [f.result(10)[1] for f in futures] == [1, 1, 1] and shared.sizes == []
    finally:
        b.close()
    for kw, match in (
        ({"max_batch": 0}, "max_batch"),
        ({"max_batch": True}, "max_batch"),
        ({"wait_ms": -1.0}, "batch_wait_ms"),
        ({"wait_ms": float("nan")}, "batch_wait_ms"),
        ({"wait_ms": 1e9}, "batch_wait_ms"),
    ):
        with pytest.raises(ValueError, match=match):
            BatchConfig(**kw)


def test_a_closed_batcher_cancels_what_waits_and_refuses_more(held):
    b = held[0]
    waiting = b.submit(job(Session(Shared()), "x"))
    b.close()
    assert waiting.cancelled()
    with pytest.raises(RuntimeError, match="stopping"):
        b.submit(job(Session(Shared()), "y"))
