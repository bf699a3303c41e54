"""Faster evaluation: early termination on no progress, the policy's camera subset, N envs in lockstep with
one batched forward (records equal to the serial path), chunk-executor modes, reference policies."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ervla.eval import EvalConfig, ExpertPolicy, evaluate
from ervla.eval.references import RandomPolicy, evaluate_references
from ervla_client.executor import EXEC_MODES

CAN = "clearing/basic/empty_can"
TWO = "clearing/basic/empty_can,drawer/basic/blue_car"


class Still:
    """Zero motion, gripper command 0: nothing moves, so progress never changes."""

    def reset(self):
        pass

    def infer(self, obs):
        return {"actions": np.zeros((4, 7), np.float32)}


class Wander(Still):
    """Moves 2 cm one way then back, forever: motion without progress is not a stall."""

    def __init__(self):
        self.t = 0

    def reset(self):
        self.t = 0

    def infer(self, obs):
        self.t += 1
        a = np.zeros((4, 7), np.float32)
        a[:, 0] = 0.005 if (self.t // 2) % 2 == 0 else -0.005
        return {"actions": a}


def test_stalled_episode_stops_after_k_steps_and_says_so():
    base = EvalConfig(tasks=CAN, render=False, progress=False, max_steps=200)
    (r,) = evaluate(Still(), replace(base, stall_steps=30)).records
    assert (r.stop, r.budget, r.success) == ("stalled", 200, False)
    assert 30 < r.steps <= 36  # 30 still steps after the arm settled (its first few steps)
    (r,) = evaluate(Still(), replace(base, stall_steps=0)).records  # the rule off: the whole budget
    assert (r.stop, r.steps) == ("budget", 200)
    (r,) = evaluate(Wander(), replace(base, stall_steps=30)).records  # moving is not stalling
    assert (r.stop, r.steps) == ("budget", 200)


def test_expert_is_never_cut_by_the_stall_rule():
    cfg = EvalConfig(tasks=TWO, episodes=2, render=False, progress=False)  # default stall_steps=50
    recs = evaluate(ExpertPolicy, cfg).records
    assert all(r.success and r.stop == "success" for r in recs)


def test_only_the_policys_cameras_are_rendered(monkeypatch):
    from ervla.envs.tabletop.render import CameraRig

    rendered: list[str] = []
    orig = CameraRig.rgb
    monkeypatch.setattr(CameraRig, "rgb", lambda self, cam: rendered.append(cam) or orig(self, cam))
    seen = []

    class Spy(Still):
        def infer(self, obs):
            seen.append(sorted(obs["images"]))
            return super().infer(obs)

    cfg = EvalConfig(tasks=CAN, image_size=(24, 24), cameras=("front",), max_steps=8, progress=False)
    evaluate(Spy(), cfg)
    assert set(rendered) == {"front"} and len(rendered) == 9  # reset + 8 steps, one camera
    assert seen and all(v == ["front"] for v in seen)
    rendered.clear(), seen.clear()
    evaluate(Spy(), replace(cfg, save_videos=True, video_dir=__import__("pathlib").Path("/tmp/ervla-v")))
    assert set(rendered) == {"front", "side", "wrist"}  # the video shows every camera ...
    assert all(v == ["front"] for v in seen)  # ... the policy still gets its own


def test_batched_infer_equals_single_infer(tiny_policy):
    import ervla.envs.tabletop as sim

    obs = []
    for task, seed in ((CAN, 0), ("drawer/basic/blue_car", 1), (CAN, 2)):
        o, info = sim.make(task, image_size=(32, 32), cameras=("front",)).reset(seed=seed)
        obs.append({"images": o["images"], "instruction": info["instruction"], "state": o["state"]})
    eps = [tiny_policy.episode_state() for _ in obs]
    batched = tiny_policy.infer_batch(obs, eps)
    for o, b in zip(obs, batched, strict=True):
        single = tiny_policy.infer(o, episode=tiny_policy.episode_state())
        np.testing.assert_allclose(b["actions"], single["actions"], rtol=1e-4, atol=1e-5)
    assert not np.allclose(batched[0]["actions"], batched[1]["actions"])  # not one chunk for all
    assert [e.calls for e in eps] == [1, 1, 1]


def test_lockstep_envs_give_the_serial_records_with_batched_forwards(tiny_policy, monkeypatch):
    sizes = []
    orig = type(tiny_policy).infer_batch
    monkeypatch.setattr(
        type(tiny_policy), "infer_batch", lambda self, o, e: sizes.append(len(o)) or orig(self, o, e)
    )
    cfg = EvalConfig(tasks=TWO, episodes=2, image_size=(32, 32), cameras=("front",), max_steps=6,
                     execute_steps=2, stall_steps=0, progress=False)  # fmt: skip
    serial = evaluate(tiny_policy, cfg).records
    assert set(sizes) == {1} and len(sizes) == 12  # one env: one observation per forward
    sizes.clear()
    par = evaluate(tiny_policy, replace(cfg, num_envs=3)).records
    assert max(sizes) == 3 and sum(sizes) == sum(r.queries for r in par) == 12
    assert [(r.task_id, r.seed, r.steps, r.queries) for r in par] == [
        (r.task_id, r.seed, r.steps, r.queries) for r in serial
    ]
    for a, b in zip(par, serial, strict=True):
        assert a.progress == b.progress and a.success == b.success


def test_lockstep_refuses_an_unbatched_shared_policy_but_takes_factories():
    with pytest.raises(ValueError, match="num_envs=2 needs a policy with infer_batch"):
        evaluate(Still(), EvalConfig(tasks=CAN, render=False, progress=False, num_envs=2))
    cfg = EvalConfig(tasks=TWO, episodes=2, render=False, progress=False)
    assert evaluate(ExpertPolicy, replace(cfg, num_envs=3)).records == evaluate(ExpertPolicy, cfg).records


class Ramp:
    """Chunk j of an episode is [j*10 + 0, j*10 + 1, ...] in dim 0 (tiny, so the arm barely moves)."""

    def __init__(self):
        self.j, self.seen = 0, []

    def reset(self):
        self.j = 0

    def infer(self, obs, rtc=None):  # rtc: the "rtc" executor's committed prefix (ignored here)
        a = np.zeros((4, 7), np.float32)
        a[:, 0] = (self.j * 10 + np.arange(4)) * 1e-5
        self.j += 1
        return {"actions": a}


@pytest.mark.parametrize("mode", EXEC_MODES)
def test_executor_modes_run_in_the_runner(mode, monkeypatch):
    from ervla.envs.tabletop.env import TabletopEnv
    from ervla.serve.executor import EXEC_MODES as SERVE_MODES

    assert SERVE_MODES == EXEC_MODES
    sent = []
    orig = TabletopEnv.step
    monkeypatch.setattr(TabletopEnv, "step", lambda self, a: sent.append(float(a[0])) or orig(self, a))
    cfg = EvalConfig(tasks=CAN, render=False, progress=False, max_steps=8, stall_steps=0, executor=mode,
                     execute_steps=2)  # fmt: skip
    (r,) = evaluate(Ramp(), cfg).records
    assert r.steps == 8
    got = np.round(np.array(sent) / 1e-5, 3)
    if mode == "broker":  # 2 actions of each chunk, then re-query: what the robot-side executor does
        from ervla.serve.executor import ChunkExecutor

        pol = Ramp()
        ex = ChunkExecutor(lambda o: pol.infer(o)["actions"], "broker", execute_steps=2)
        robot = np.round(np.array([ex.step({})[0] for _ in range(8)]) / 1e-5, 3)
        assert r.queries == 4 and got.tolist() == robot.tolist() == [0, 1, 10, 11, 20, 21, 30, 31]
    elif mode == "ensemble":  # a query every 2 steps; overlapping chunks averaged (older weigh more)
        assert r.queries == 4
        w = np.exp(-0.01 * np.arange(2))
        assert got[2] == pytest.approx(np.round((w @ [2, 10]) / w.sum(), 3), abs=1e-3)
    else:  # async / rtc: the next chunk requested a step before the switch and entered at that index
        assert r.queries >= 3 and got[0] == 0 and got[1] == 1


def test_references_share_tasks_seeds_and_budget():
    cfg = EvalConfig(tasks=TWO, episodes=2, seed=5, max_steps=60, progress=False, cameras=("front",))
    refs = evaluate_references(cfg)
    assert set(refs) == {"expert", "random"}
    for res in refs.values():
        # each task its own seed range (task_seeds "distinct"): task k runs 5 + 2k, 6 + 2k
        assert [(r.task_id, r.seed, r.budget) for r in res.records] == [
            (t, s + 2 * k, 60) for k, t in enumerate(TWO.split(",")) for s in (5, 6)
        ]
    assert refs["random"].summary()["overall"]["success_rate"] == 0.0
    a, b = evaluate(RandomPolicy, refs["random"].config), evaluate(RandomPolicy, refs["random"].config)
    assert a.records == b.records  # seeded by the episode seed
    with pytest.raises(ValueError, match="--references oracle unknown; choose from expert,random"):
        evaluate_references(cfg, ["oracle"])
