"""Reasoning on request (issue 30 item 1): one served checkpoint answers /no_cot, /cot or refresh=k per
request ("mode" field), returns the CoT with the actions and, when asked ("stream_cot"), streams it first;
per-connection CoT caches stay isolated and the openpi-style client is unaffected."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from websockets.sync.client import connect

from ervla.serve import PolicyServer, ServeError, WebsocketClientPolicy
from ervla.serve import msgpack_numpy as mnp

torch = pytest.importorskip("torch")

STATE_DIM = 8


def make_obs(seed: int, instruction: str = "stack the blocks") -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {v: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for v in ("cam0", "cam1")},
        "instruction": instruction,
        "state": rng.normal(size=STATE_DIM),
    }


def make_stats():
    from ervla.data.stats import DatasetStats, RunningStats

    rng = np.random.default_rng(0)
    feats = {}
    for key, width in (("action", 7), ("observation.state", STATE_DIM)):
        rs = RunningStats(key, width)
        rs.update(rng.normal(size=(500, width)))
        feats[key] = rs.result()
    return DatasetStats.build(feats)


def build_model(tiny_backbone_dir, cot: bool):
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    bcfg = tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=bcfg, cot=cot), VLMBackbone.from_pretrained(bcfg).eval())
    with torch.no_grad():  # lift AdaLN-zero so the chunk depends on the observation (and the CoT)
        for p in model.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model


@pytest.fixture(scope="module")
def policy(tiny_backbone_dir):
    """A CoT-trained tiny checkpoint served with the start-up mode /no_cot (the default of requests)."""
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.policy import ErvlaPolicy, PolicyConfig

    model = build_model(tiny_backbone_dir, cot=True)
    processor = ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(), 4)
    cfg = PolicyConfig(seed=3, mode="no_cot", max_cot_tokens=4, min_cot_tokens=4)
    return ErvlaPolicy(model, processor, make_stats(), cfg=cfg)


def client(port: int) -> WebsocketClientPolicy:
    return WebsocketClientPolicy("127.0.0.1", port, connect_timeout_s=5)


def test_one_server_two_clients_each_get_their_own_mode_and_cot(policy):
    oa, ob = make_obs(1), make_obs(2, "open the drawer")
    want_a = policy.new_session().infer(oa, mode="cot")
    want_b = policy.new_session().infer(ob)
    assert want_a["cot"] and want_b["cot"] is None
    with PolicyServer(policy, port=0) as srv, client(srv.port) as a, client(srv.port) as b:
        meta = a.get_server_metadata()
        assert meta["modes"]["supported"] == ["no_cot", "cot", "refresh=k"]
        assert meta["modes"]["default"] == "no_cot" and meta["modes"]["max_cot_tokens"] == 4
        for _ in range(2):  # interleaved: a shared mode would hand one client the other's
            ra = a.infer({**oa, "mode": "/cot"})
            rb = b.infer({**ob, "mode": "/no_cot"})
            assert ra["mode"] == "cot" and ra["cot"] == want_a["cot"]
            assert rb["mode"] == "no_cot" and rb["cot"] is None
        rd = b.infer(ob)  # no field: the server's start-up mode
        assert rd["mode"] == "no_cot" and rd["cot"] is None
    np.testing.assert_array_equal(ra["actions"].shape, want_a["actions"].shape)
    assert policy.cfg.mode == "no_cot"  # a request's mode never touched the shared policy


def test_refresh_k_counters_and_caches_stay_per_connection(policy):
    """refresh=2 on both connections, interleaved: A's CoT is generated on its calls 0 and 2 (streamed
    then) and reused on call 1 whatever B does; B never sees A's CoT."""
    a_obs = [make_obs(3 + i) for i in range(3)]
    b_obs = make_obs(2, "open the drawer")
    solo = policy.new_session()
    want_a = [solo.infer(o, mode="refresh=2") for o in a_obs]
    want_b = policy.new_session().infer(b_obs, mode="refresh=2")
    assert want_a[1]["cot"] == want_a[0]["cot"]  # reused on call 1
    assert want_b["cot"] != want_a[0]["cot"]  # distinguishable, so a leak would show
    fresh_a: list[int] = []
    with PolicyServer(policy, port=0) as srv, client(srv.port) as a, client(srv.port) as b:
        got_a = []
        for i, o in enumerate(a_obs):
            got_a.append(a.infer({**o, "mode": "refresh=2"}, on_cot=lambda t, i=i: fresh_a.append(i)))
            rb = b.infer({**b_obs, "mode": "refresh=2"})  # would advance a shared counter
            assert rb["cot"] == want_b["cot"]
    assert fresh_a == [0, 2]  # A's own counter: generated on its calls 0 and 2 only
    for got, want in zip(got_a, want_a, strict=True):
        assert got["cot"] == want["cot"]
        np.testing.assert_array_equal(got["actions"], want["actions"])


def test_a_model_trained_without_cot_refuses_cot_by_name_and_bad_modes_are_bounded_errors(
    tiny_backbone_dir,
):
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.policy import ErvlaPolicy, PolicyConfig

    model = build_model(tiny_backbone_dir, cot=False)
    processor = ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(), 4)
    plain = ErvlaPolicy(model, processor, make_stats(), cfg=PolicyConfig(seed=0))
    obs = make_obs(5)
    with PolicyServer(plain, port=0) as srv, client(srv.port) as c:
        assert c.get_server_metadata()["modes"]["supported"] == ["no_cot"]
        with pytest.raises(ServeError, match=r"model\.cot=false") as e:
            c.infer({**obs, "mode": "/cot"})
        assert e.value.field == "mode" and e.value.kind == "RequestError"
        for bad, match in (
            ("refresh=3", "model.cot=false"),
            ("x" * 100_000, "at most"),
            (7, "string"),
            ("refresh=0", "refresh=k"),
            ("refresh=\u00b2", "refresh=k"),  # a unicode digit: str.isdigit says yes, int() says no
            ("cot\x00", "refresh=k"),
        ):
            with pytest.raises(ServeError, match=match) as e:
                c.infer({**obs, "mode": bad})
            assert e.value.field == "mode" and len(str(e.value)) <= 400
        with pytest.raises(ServeError, match="true or false") as e:
            c.infer({**obs, "stream_cot": "yes"})
        assert e.value.field == "stream_cot"
        out = c.infer({**obs, "mode": None, "stream_cot": None})  # null = absent: the default, one reply
        assert out["mode"] == "no_cot"
        out = c.infer({**obs, "mode": "no_cot"})  # the connection still answers
        assert out["actions"].shape == (4, 7) and out["cot"] is None


def test_policy_mode_with_a_unicode_digit_is_refused_naming_the_field():
    from ervla.policy import PolicyConfig

    for mode in ("refresh=\u00b2", "refresh=\u0663"):  # superscript two; Arabic-Indic three
        with pytest.raises(ValueError, match=r"policy\.mode="):
            PolicyConfig(mode=mode)


def test_the_openpi_style_client_gets_exactly_one_reply_per_request(policy):
    obs = make_obs(7)
    with PolicyServer(policy, port=0) as srv:
        with connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None) as ws:
            mnp.unpackb(ws.recv())  # metadata
            for request in (obs, {**obs, "mode": "cot"}):  # one reply, whatever the mode
                ws.send(mnp.packb(request))
                reply = mnp.unpackb(ws.recv())
                assert reply["actions"].shape == (4, 7)
            ws.send(mnp.packb(obs))  # nothing was left queued: the next reply is this request's
            assert mnp.unpackb(ws.recv())["cot"] is None
        with client(srv.port) as c:  # the openpi interface, unchanged
            assert c.infer(obs)["actions"].shape == (4, 7)


def test_a_streamed_cot_arrives_before_the_actions_are_computed(policy, monkeypatch):
    """The actions step waits until the client holds the CoT frame: it came as soon as it was generated."""
    obs = make_obs(8)
    seen = threading.Event()
    predict = policy.model.predict
    waited: list[bool] = []

    def gated_predict(*args, **kwargs):
        waited.append(seen.wait(10))  # False (after 10 s) if the CoT frame was held back
        return predict(*args, **kwargs)

    want = policy.new_session().infer(obs, mode="cot")
    monkeypatch.setattr(policy.model, "predict", gated_predict)
    with PolicyServer(policy, port=0) as srv:
        with connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None) as ws:
            mnp.unpackb(ws.recv())
            ws.send(mnp.packb({**obs, "mode": "cot", "stream_cot": True}))
            first = mnp.unpackb(ws.recv())
            seen.set()
            final = mnp.unpackb(ws.recv())
        assert first == {"cot": want["cot"]} and "actions" not in first
        assert final["cot"] == want["cot"] and final["actions"].shape == (4, 7)
        assert waited == [True]
        seen.clear()  # the client helper: on_cot is called with the text before infer returns
        events: list[str] = []
        with client(srv.port) as c:
            out = c.infer({**obs, "mode": "cot"}, on_cot=lambda text: (events.append(text), seen.set()))
        assert events == [want["cot"]] and out["cot"] == want["cot"]
        seen.set()
        with client(srv.port) as c:  # /no_cot streams nothing: one reply, no CoT frame
            events.clear()
            out = c.infer({**obs, "mode": "no_cot"}, on_cot=events.append)
        assert events == [] and out["cot"] is None


def test_a_cot_written_after_its_request_timed_out_never_precedes_the_next_reply(policy, monkeypatch):
    """The CoT of a request that timed out (generated after its RequestTimeout was sent) is dropped: sent,
    it would be read as the next request's first frame."""
    from ervla.serve.server import ServerLimits

    obs = make_obs(9)
    release, late_done = threading.Event(), threading.Event()
    generate, predict = policy.generate_cot, policy.model.predict

    def slow_generate(sample):
        release.wait(10)  # held until the client has its timeout error
        return generate(sample)

    def predict_then_signal(*args, **kwargs):
        out = predict(*args, **kwargs)
        late_done.set()  # the late worker is past its CoT (pushed or dropped) and its actions
        return out

    monkeypatch.setattr(policy, "generate_cot", slow_generate)
    monkeypatch.setattr(policy.model, "predict", predict_then_signal)
    with (
        PolicyServer(policy, port=0, limits=ServerLimits(request_timeout_s=2.0)) as srv,
        connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None) as ws,
    ):
        mnp.unpackb(ws.recv())
        ws.send(mnp.packb({**obs, "mode": "cot", "stream_cot": True}))
        assert "RequestTimeout" in ws.recv()  # a text frame: the error
        release.set()  # now the CoT is written and the late worker runs on
        assert late_done.wait(30)
        ws.send(mnp.packb({"__control__": "reset"}))  # no inference: answered at once
        reply = mnp.unpackb(ws.recv())
    assert reply.get("reset") is True and "cot" not in reply  # this request's reply, not the stale CoT


def test_a_policy_without_modes_refuses_the_fields_by_name():
    class OneMode:
        def infer(self, obs):
            return {"actions": np.zeros((4, 7), np.float32)}

        def reset(self) -> None:
            pass

    obs = make_obs(0)
    with PolicyServer(OneMode(), port=0) as srv, client(srv.port) as c:
        assert "modes" not in c.get_server_metadata()
        for extra, field in (({"mode": "cot"}, "mode"), ({"stream_cot": True}, "stream_cot")):
            with pytest.raises(ServeError, match="one mode") as e:
                c.infer({**obs, **extra})
            assert e.value.field == field
        assert c.infer(obs)["actions"].shape == (4, 7)


def test_a_served_given_cot_is_acted_on_per_connection_and_bad_ones_are_bounded_errors(policy):
    """ "cot": the operator's text replaces the CoT the model would write, on this connection only: the
    reply equals the in-process `infer(cot=...)`, another connection still writes its own, the text is
    never quoted back in an error, and the connection answers after every refusal."""
    obs = make_obs(9)
    text = "lift"  # within the fixture's max_cot_tokens=4
    want = policy.new_session().infer(obs, cot=text)
    own = policy.new_session().infer(obs, mode="cot")
    assert want["cot"] == text and own["cot"] != text
    with PolicyServer(policy, port=0) as srv, client(srv.port) as a, client(srv.port) as b:
        meta = a.get_server_metadata()
        assert meta["given_cot"] == {"field": "cot", "max_chars": 16_000, "max_tokens": 4}
        got = a.infer({**obs, "cot": text})  # no mode: acts in /cot on the given text
        assert got["mode"] == "cot" and got["cot"] == text
        np.testing.assert_array_equal(got["actions"], want["actions"])
        assert b.infer({**obs, "mode": "/cot"})["cot"] == own["cot"]  # B's CoT is its model's own
        for bad, match in (
            (7, "must be a string"),
            ("", "cot is empty"),
            ("x" * 17_000, "17000 characters; at most 16000"),
            ("grasp</cot>secret", "reserved tokens"),
            ("grasp\x07secret", "control character"),
            ("one two three four five six seven", r"tokens; at most policy\.max_cot_tokens=4"),
        ):
            with pytest.raises(ServeError, match=match) as e:
                a.infer({**obs, "cot": bad})
            assert e.value.field == "cot" and e.value.kind == "RequestError"
            assert "secret" not in str(e.value) and len(str(e.value)) <= 400
        with pytest.raises(ServeError, match=r"mode='no_cot'.*send mode '/cot'"):
            a.infer({**obs, "mode": "/no_cot", "cot": "lift"})
        assert a.infer(obs)["cot"] is None  # the connection still answers, in the start-up mode


def test_a_model_trained_without_cot_refuses_a_given_cot_by_name(tiny_backbone_dir):
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.policy import ErvlaPolicy, PolicyConfig

    model = build_model(tiny_backbone_dir, cot=False)
    processor = ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(), 4)
    plain = ErvlaPolicy(model, processor, make_stats(), cfg=PolicyConfig(seed=0))
    with PolicyServer(plain, port=0) as srv, client(srv.port) as c:
        assert "given_cot" not in c.get_server_metadata()
        with pytest.raises(ServeError, match=r"model\.cot=false") as e:
            c.infer({**make_obs(5), "cot": "subtask: lift"})
        assert e.value.field == "cot"
