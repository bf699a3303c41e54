"""ErvlaPolicy: one-folder save/load, de-normalized chunks, no_cot / cot / refresh=k modes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from tests.policy.conftest import normal_stats, obs

from ervla.data.normalize import Normalizer
from ervla.data.stats import DatasetStats, RunningStats
from ervla.integrity import write_manifest
from ervla.model.config import tiny
from ervla.model.ervla.model import ERVLA
from ervla.policy import ActionLimits, ErvlaPolicy, NonFiniteActionError, PolicyConfig

ACTION_DIM, STATE_DIM = 7, 8  # a 7-d arm action and an 8-d state inside the 60-wide padding


def make_stats(seed: int = 0) -> DatasetStats:
    return normal_stats(500, 3.0, 2.0, seed)


@pytest.fixture
def policy(tiny_backbone, tiny_backbone_cfg, tiny_processor):
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=tiny_backbone_cfg), tiny_backbone)
    with torch.no_grad():  # lift AdaLN-zero so the chunk depends on the observation
        for p in model.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return ErvlaPolicy(model, tiny_processor, make_stats(), norm_mode="gaussian", cfg=PolicyConfig(seed=3))


def by_hand_inputs(policy: ErvlaPolicy) -> tuple:
    """What `infer(obs())` hands the model, rebuilt by hand: (normalizer, batch, padded state, dim mask)."""
    norm = Normalizer(make_stats(), "gaussian")
    state = torch.zeros(1, 60)
    state[0, :STATE_DIM] = torch.as_tensor(
        norm.normalize("observation.state", obs()["state"]), dtype=torch.float32
    )
    batch = policy.processor([{k: obs()[k] for k in ("images", "instruction")}], train=False)
    return norm, batch, state, torch.arange(60) < ACTION_DIM


def test_chunk_is_the_denormalized_model_output(policy):
    policy.cfg = dataclasses.replace(policy.cfg, clip_actions=False)
    out = policy.infer(obs())
    assert out["actions"].shape == (4, ACTION_DIM) and out["actions"].dtype == np.float32
    assert out["cot"] is None
    # recompute by hand: normalize + pad the state, sample with the same seed, unpad + unnormalize
    norm, batch, state, dims = by_hand_inputs(policy)
    chunk = policy.model.sample_actions(
        batch, state, dim_mask=dims, generator=torch.Generator().manual_seed(3)
    )
    expected = norm.unnormalize("action", chunk[0, :, :ACTION_DIM].numpy())
    np.testing.assert_allclose(out["actions"], expected, rtol=1e-5, atol=1e-5)
    assert out["clipped"].tolist() == [0] * ACTION_DIM
    # clipping on (the default): the same chunk clipped to the stored limits, counted per dim
    policy.cfg = dataclasses.replace(policy.cfg, clip_actions=True)
    policy.reset()
    clipped = policy.infer(obs())
    lim = policy.action_limits
    np.testing.assert_allclose(clipped["actions"], np.clip(expected, lim.low, lim.high), rtol=1e-5, atol=1e-5)
    outside = (expected < lim.low - 1e-4) | (expected > lim.high + 1e-4)
    assert (clipped["clipped"] >= outside.sum(0)).all() and clipped["clipped"].sum() <= outside.size


def test_save_load_gives_identical_actions(policy, tmp_path):
    first = policy.infer(obs())["actions"]
    second = policy.infer(obs())["actions"]  # the policy's generator moved on: new noise
    policy.save(tmp_path / "policy")
    loaded = ErvlaPolicy.load(tmp_path / "policy")
    assert loaded.model.cfg.dit == policy.model.cfg.dit and loaded.cfg == policy.cfg
    np.testing.assert_array_equal(loaded.infer(obs())["actions"], first)
    np.testing.assert_array_equal(loaded.infer(obs())["actions"], second)
    loaded.reset()  # a new episode restarts the noise stream
    np.testing.assert_array_equal(loaded.infer(obs())["actions"], first)
    assert not np.array_equal(first, second)
    with pytest.raises(FileNotFoundError, match=r"policy\.json"):
        ErvlaPolicy.load(tmp_path)


def _count(policy, monkeypatch) -> dict[str, int]:
    calls = {"generate": 0, "backbone": 0}
    real = policy.model.backbone.generate_cot

    def counted(*args, **kwargs):
        calls["generate"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(policy.model.backbone, "generate_cot", counted)
    policy.model.backbone.register_forward_hook(
        lambda *_: calls.__setitem__("backbone", calls["backbone"] + 1)
    )
    return calls


@pytest.mark.parametrize(("mode", "generations"), [("no_cot", 0), ("cot", 4), ("refresh=3", 2)])
def test_modes_generate_cot_when_due_and_encode_once_per_call(policy, monkeypatch, mode, generations):
    policy.cfg = dataclasses.replace(policy.cfg, mode=mode, max_cot_tokens=6, min_cot_tokens=6)
    policy.reset()
    calls = _count(policy, monkeypatch)
    cots = [policy.infer(obs(i))["cot"] for i in range(4)]
    assert calls == {"generate": generations, "backbone": 4}  # one prefix encoding per call
    if mode == "no_cot":
        assert cots == [None] * 4
    else:
        assert all(isinstance(c, str) and c for c in cots)
    if mode == "refresh=3":  # calls 0 and 3 regenerate; 1 and 2 reuse call 0's CoT
        assert cots[1] == cots[0] and cots[2] == cots[0]


@pytest.mark.parametrize("mode", ["sometimes", "refresh=0", "refresh=x"])
def test_policy_mode_is_validated(mode):
    with pytest.raises(ValueError, match=r"policy\.mode"):
        PolicyConfig(mode=mode)


@pytest.mark.parametrize("mode", ["cot", "refresh=3"])
def test_cot_modes_refuse_a_model_trained_without_cot(policy, mode):
    """A model.cot=false checkpoint never learned to write a CoT: a cot mode is an error naming the fix, not
    generated noise fed to the action head; /no_cot still loads."""
    no_cot = dataclasses.replace(policy.model.cfg, cot=False)
    policy.model.cfg = no_cot
    with pytest.raises(ValueError, match=r"model\.cot=false.*mode='no_cot'"):
        ErvlaPolicy(policy.model, policy.processor, make_stats(), cfg=PolicyConfig(mode=mode))
    assert ErvlaPolicy(policy.model, policy.processor, make_stats()).cfg.mode == "no_cot"


def test_refresh_every():
    assert PolicyConfig().refresh_every is None
    assert PolicyConfig(mode="cot").refresh_every == 1
    assert PolicyConfig(mode="refresh=5").refresh_every == 5


def test_noise_scale_scales_the_flow_noise_and_zero_is_deterministic(policy):
    """noise_scale multiplies the seeded initial noise; at 0 every seed gives the ODE from x = 0."""
    norm, batch, state, dims = by_hand_inputs(policy)
    seeded = torch.randn(1, 4, 60, generator=torch.Generator().manual_seed(3))

    def by_hand(noise):
        chunk = policy.model.sample_actions(batch, state, dim_mask=dims, noise=noise)
        return norm.unnormalize("action", chunk[0, :, :ACTION_DIM].numpy())

    def act(scale, seed):
        policy.cfg = dataclasses.replace(policy.cfg, clip_actions=False, noise_scale=scale, seed=seed)
        policy.reset()
        return policy.infer(obs())["actions"]

    np.testing.assert_allclose(act(0.5, 3), by_hand(0.5 * seeded), rtol=1e-5, atol=1e-5)
    zero = act(0.0, 3)
    np.testing.assert_allclose(zero, by_hand(torch.zeros(1, 4, 60)), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(act(0.0, 4), zero)  # the seed no longer matters ...
    assert not np.allclose(act(1.0, 4), act(1.0, 3), atol=1e-4)  # ... it does at 1
    # batched inference scales each episode's noise the same way
    policy.cfg = dataclasses.replace(policy.cfg, noise_scale=0.0)
    (batched,) = policy.infer_batch([obs()], [policy.episode_state()])
    np.testing.assert_allclose(batched["actions"], zero, rtol=1e-5, atol=1e-5)


def test_episode_noise_draw_reuses_the_first_draw_until_reset(policy):
    """noise_draw "episode": every call of an episode starts the flow from the episode's first draw (the
    same chunk for the same observation), "chunk" draws anew per call; a reset draws the next episode's
    noise, and the per-episode draw is the chunk mode's first one (the same sample of the distribution)."""
    norm, batch, state, dims = by_hand_inputs(policy)
    seeded = torch.randn(1, 4, 60, generator=torch.Generator().manual_seed(3))
    first = policy.model.sample_actions(batch, state, dim_mask=dims, noise=seeded)
    first = norm.unnormalize("action", first[0, :, :ACTION_DIM].numpy())

    def episode(draw, calls=3):
        policy.cfg = dataclasses.replace(policy.cfg, clip_actions=False, noise_draw=draw, seed=3)
        policy.reset()
        return [policy.infer(obs())["actions"] for _ in range(calls)]

    per_episode, per_chunk = episode("episode"), episode("chunk")
    for chunk in per_episode:
        np.testing.assert_allclose(chunk, first, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(per_chunk[0], first, rtol=1e-5, atol=1e-5)
    assert not np.allclose(per_chunk[1], per_chunk[0], atol=1e-4)  # a fresh draw per call
    policy.cfg = dataclasses.replace(policy.cfg, noise_draw="episode")
    policy.reset(episode_seed=11)  # another episode: another draw, kept for its calls
    a, b = policy.infer(obs())["actions"], policy.infer(obs())["actions"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, first, atol=1e-4)
    # batched inference keeps each episode's own draw
    eps = [policy.episode_state(5), policy.episode_state(6)]
    one = [r["actions"] for r in policy.infer_batch([obs(), obs()], eps)]
    two = [r["actions"] for r in policy.infer_batch([obs(), obs()], eps)]
    np.testing.assert_allclose(one[0], two[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(one[1], two[1], rtol=1e-5, atol=1e-5)
    assert not np.allclose(one[0], one[1], atol=1e-4)


def test_noise_draw_is_validated():
    with pytest.raises(ValueError, match=r"policy\.noise_draw='call'.*'chunk'.*'episode'"):
        PolicyConfig(noise_draw="call")


@pytest.mark.parametrize("scale", [-0.1, float("nan"), float("inf")])
def test_noise_scale_is_validated(scale):
    with pytest.raises(ValueError, match=r"policy\.noise_scale"):
        PolicyConfig(noise_scale=scale)


# ---- robot-facing guards -------------------------------------------------------------------------------


def test_action_limits_from_stats_ignore_one_outlier():
    rng = np.random.default_rng(0)
    data = rng.normal(0.0, 0.01, (2000, 3))
    data[17, 2] = 1e6  # one corrupt row: min/max move, q01/q99 do not
    rs = RunningStats("action", 3)
    rs.update(data)
    fs = rs.result()
    lim = ActionLimits.from_stats(fs, margin=0.25)
    band = fs.q99 - fs.q01
    np.testing.assert_allclose(lim.low, np.maximum(fs.min, fs.q01 - 0.25 * band))
    np.testing.assert_allclose(lim.high, np.minimum(fs.max, fs.q99 + 0.25 * band))
    assert fs.max[2] == 1e6 and lim.high[2] < 0.1  # the outlier does not open the bound
    acts, counts = lim.clip(np.array([[0.0, 5.0, -5.0], [1e5, 0.0, 0.0]], np.float32))
    assert counts.tolist() == [1, 1, 1] and acts.dtype == np.float32
    assert (acts >= lim.low.astype(np.float32)).all() and (acts <= lim.high.astype(np.float32)).all()
    with pytest.raises(ValueError, match=r"low\[1\]"):
        ActionLimits(np.array([0.0, 2.0]), np.array([1.0, 1.0]), "test")


def test_limits_and_observation_spec_round_trip_and_a_user_file_overrides(policy, tmp_path):
    policy.save(tmp_path / "p")
    meta = json.loads((tmp_path / "p" / "policy.json").read_text())
    assert meta["observation"]["action_dim"] == ACTION_DIM and meta["observation"]["state_dim"] == STATE_DIM
    assert meta["action_limits"]["source"] == "stats" and len(meta["action_limits"]["low"]) == ACTION_DIM
    loaded = ErvlaPolicy.load(tmp_path / "p")
    np.testing.assert_array_equal(loaded.action_limits.low, policy.action_limits.low)
    assert loaded.observation == policy.observation
    user = tmp_path / "limits.json"
    user.write_text(json.dumps({"low": [-0.1] * ACTION_DIM, "high": [0.1] * ACTION_DIM}))
    tight = ErvlaPolicy.load(tmp_path / "p", action_limits=user)
    out = tight.infer(obs())
    assert tight.action_limits.source == "limits.json" and np.abs(out["actions"]).max() <= np.float32(0.1)
    assert out["clipped"].sum() > 0
    user.write_text(json.dumps({"low": [-0.1] * 3, "high": [0.1] * 3}))
    with pytest.raises(ValueError, match="3 dims"):
        ErvlaPolicy.load(tmp_path / "p", action_limits=user)
    off = ErvlaPolicy.load(tmp_path / "p", cfg=dataclasses.replace(loaded.cfg, clip_actions=False))
    assert off.infer(obs())["clipped"].sum() == 0


def test_stats_of_another_width_fail_before_the_weights_load(policy, tmp_path, monkeypatch):
    policy.save(tmp_path / "p")
    rng = np.random.default_rng(1)
    feats = {}
    for key, d in (("action", 6), ("observation.state", STATE_DIM)):  # a 6-d action stats for a 7-d model
        rs = RunningStats(key, d)
        rs.update(rng.normal(size=(100, d)))
        feats[key] = rs.result()
    DatasetStats.build(feats).save(tmp_path / "p" / "stats.json")
    write_manifest(tmp_path / "p")  # recorded, so the stats check (not the manifest's) refuses it

    def no_weights(*a, **k):
        raise AssertionError("weights were loaded before the stats were checked")

    monkeypatch.setattr(ERVLA, "from_pretrained", no_weights)
    with pytest.raises(
        ValueError, match=r"'action' has width 6 but policy\.json observation\.action_dim = 7"
    ):
        ErvlaPolicy.load(tmp_path / "p")


def test_non_finite_state_is_refused_in_float32(policy):
    for bad in (1e39, np.inf, np.nan):
        o = obs()
        o["state"] = np.full(STATE_DIM, bad)
        with pytest.raises(ValueError, match="'state' is not finite in float32"):
            policy.infer(o)


def test_non_finite_model_output_is_an_error_never_actions(policy, monkeypatch):
    real = policy.model.predict

    def nan_predict(*a, **k):
        out = real(*a, **k)
        out["actions"] = out["actions"].clone()
        out["actions"][0, 1, 2] = float("nan")
        return out

    monkeypatch.setattr(policy.model, "predict", nan_predict)
    with pytest.raises(NonFiniteActionError, match="1 of 28 values, dims \\[2\\]"):
        policy.infer(obs())
    o = obs()
    o["state"] = np.full(STATE_DIM, 1e20)  # finite in float32, overflows inside the model or not:
    monkeypatch.undo()
    try:
        out = policy.infer(o)
    except (ValueError, NonFiniteActionError):
        return
    assert np.isfinite(out["actions"]).all()  # never NaN actions


def test_sessions_keep_their_own_episode_state(policy):
    policy.cfg = dataclasses.replace(policy.cfg, mode="refresh=2", max_cot_tokens=4, min_cot_tokens=4)
    alone = policy.new_session()
    expected = [alone.infer(obs(i)) for i in range(3)]
    a, b = policy.new_session(), policy.new_session()
    got = []
    for i in range(3):
        got.append(a.infer(obs(i)))
        b.infer(obs(100 + i))  # interleaved: another client's calls must not move a's counter or noise
        b.reset()
    for e, g in zip(expected, got, strict=True):
        np.testing.assert_array_equal(e["actions"], g["actions"])
        assert e["cot"] == g["cot"]


def test_an_empty_cot_acts_no_cot_and_is_warned_about_once(policy, monkeypatch, caplog):
    """A model that writes nothing for an instruction it never saw does so at every query: one warning,
    then a count, not a log line per observation."""
    from ervla.model.vlm.processor import COT_CLOSE

    close = policy.processor.token_ids[COT_CLOSE]
    monkeypatch.setattr(policy.model.backbone, "generate_cot", lambda *a, **k: torch.tensor([[close]]))
    policy.cfg = dataclasses.replace(policy.cfg, mode="cot")
    policy.reset()
    with caplog.at_level("WARNING", logger="ervla.policy.policy"):
        outs = [policy.infer(obs(i)) for i in range(3)]
    assert all(o["cot"] is None or o["cot"] == "" for o in outs)
    assert policy.empty_cots == 3
    assert sum("empty CoT" in r.getMessage() for r in caplog.records) == 1


# ---- a given CoT (operator's plan, counterfactual probes) ---------------------------------------------


def test_a_given_cot_is_what_the_chunk_is_conditioned_on(policy, monkeypatch):
    """infer(cot=text) acts on the /cot prompt holding `text` without generating: the chunk equals the one
    the model gives when it wrote that text itself, differs from another text's, and the text becomes the
    episode's cached CoT (refresh=k reuses it until its next regeneration)."""
    policy.cfg = dataclasses.replace(
        policy.cfg, mode="cot", max_cot_tokens=32, min_cot_tokens=6, clip_actions=False
    )
    policy.reset()
    own = policy.infer(obs())
    assert own["cot"]
    calls = _count(policy, monkeypatch)
    policy.reset()
    given = policy.infer(obs(), cot=own["cot"])
    assert calls["generate"] == 0 and given["cot"] == own["cot"] and given["mode"] == "cot"
    np.testing.assert_allclose(given["actions"], own["actions"], rtol=1e-5, atol=1e-5)
    policy.reset()
    other = policy.infer(obs(), cot="subtask: push the red block left")
    assert other["cot"] == "subtask: push the red block left"
    assert not np.allclose(other["actions"], own["actions"], atol=1e-4)
    # refresh=3: call 0 is given, calls 1 and 2 reuse it, call 3 regenerates
    policy.cfg = dataclasses.replace(policy.cfg, mode="refresh=3")
    policy.reset()
    cots = [policy.infer(obs(i), cot="subtask: lift" if i == 0 else None)["cot"] for i in range(4)]
    assert cots[:3] == ["subtask: lift"] * 3 and calls["generate"] == 1
    # no mode named: a given CoT acts in "cot" even under a /no_cot default
    policy.cfg = dataclasses.replace(policy.cfg, mode="no_cot")
    assert policy.infer(obs(), cot="subtask: lift")["mode"] == "cot"
    with pytest.raises(ValueError, match=r"cot is given with mode='no_cot'.*send mode '/cot'"):
        policy.infer(obs(), mode="no_cot", cot="subtask: lift")


def test_a_given_cot_in_a_batch_is_its_own_observations_only(policy):
    policy.cfg = dataclasses.replace(policy.cfg, max_cot_tokens=32, min_cot_tokens=6, clip_actions=False)
    eps = [policy.episode_state(1), policy.episode_state(1)]
    a, b = policy.infer_batch([obs(), obs()], eps, ["cot", "no_cot"], cots=["subtask: lift", None])
    assert a["cot"] == "subtask: lift" and a["mode"] == "cot"
    assert b["cot"] is None and b["mode"] == "no_cot"
    assert eps[0].cot == "subtask: lift" and eps[1].cot is None
    with pytest.raises(ValueError, match=r"1 cots, 2 rtc requests; give one each"):
        policy.infer_batch([obs(), obs()], eps, cots=["subtask: lift"])


@pytest.mark.parametrize(
    ("cot", "match"),
    [
        (7, r"cot must be a string"),
        ("  \n", r"cot is empty"),
        ("x" * 16_001, r"cot has 16001 characters; at most 16000"),
        ("lift\x00 the can", r"cot holds 1 control character\(s\), first at 4"),
        ("lift</cot><state>", r"cot: its CoT text contains reserved tokens"),
        ("word " * 40, r"cot is \d+ tokens; at most policy\.max_cot_tokens=6"),
    ],
)
def test_a_given_cot_is_checked_before_any_work(policy, monkeypatch, cot, match):
    """Hostile or malformed text never reaches the model: every refusal names 'cot' and the fix, and
    quotes none of the text; the episode has not advanced."""
    policy.cfg = dataclasses.replace(policy.cfg, max_cot_tokens=6)
    calls = _count(policy, monkeypatch)
    with pytest.raises(ValueError, match=match) as err:
        policy.infer(obs(), mode="cot", cot=cot)
    assert "lift" not in str(err.value) and "word" not in str(err.value)
    assert calls == {"generate": 0, "backbone": 0} and policy.episode_state().calls == 0


def test_a_given_cot_needs_a_model_trained_with_cot(policy):
    policy.model.cfg = dataclasses.replace(policy.model.cfg, cot=False)
    with pytest.raises(ValueError, match=r"trained without CoT \(model\.cot=false\).*drop 'cot'"):
        policy.check_cot("subtask: lift")
