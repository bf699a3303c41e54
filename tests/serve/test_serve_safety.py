"""Robot-facing safety of `ervla serve`: a fuzzer, per-connection sessions, hostile requests vs /healthz,
the observation spec, access control, action clipping on an outlier-poisoned dataset."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from ervla.policy import NonFiniteActionError, ObservationSpec
from ervla.serve import PolicyServer, ServeError, WebsocketClientPolicy
from ervla.serve import msgpack_numpy as mnp
from ervla.serve.server import ServerLimits

STATE_DIM, VIEWS, SIZE = 8, ("cam0", "cam1"), (16, 16)
SPEC = ObservationSpec(state_dim=STATE_DIM, action_dim=7, views=VIEWS, image_size=SIZE, control_hz=10.0)


class Session:
    def __init__(self, parent: SpecStub) -> None:
        self.parent, self.calls = parent, 0

    def infer(self, obs):
        self.calls += 1
        if obs["instruction"] == "make nan":  # a model that blows up: the server must not send it
            return {"actions": np.full((4, 7), np.nan, np.float32)}
        base = np.asarray(obs["state"], np.float64)[:7] * 0.5 + sum(
            float(v.mean()) for v in obs["images"].values()
        )
        return {"actions": (base[None] * np.arange(1, 5)[:, None]).astype(np.float32), "calls": self.calls}

    def reset(self) -> None:
        self.calls = 0


class SpecStub:
    """A policy with an observation spec and per-session state (a call counter)."""

    observation = SPEC

    def new_session(self) -> Session:
        return Session(self)

    def infer(self, obs):  # pragma: no cover - the server uses sessions
        raise AssertionError("the server must use a session")

    def reset(self) -> None:  # pragma: no cover
        raise AssertionError("the server must reset the session")


def good_obs(seed: int = 0, size=SIZE) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {v: rng.integers(0, 256, (*size, 3), dtype=np.uint8) for v in VIEWS},
        "instruction": "stack the blocks",
        "state": rng.normal(size=STATE_DIM),
    }


def expected(obs: dict) -> np.ndarray:
    return Session(SpecStub()).infer(obs)["actions"]


@pytest.fixture(scope="module")
def server():
    with PolicyServer(SpecStub(), port=0, limits=ServerLimits(max_message_bytes=2 * 2**20)) as s:
        yield s


def healthz_ms(port: int) -> float:
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", "/healthz")
    assert conn.getresponse().status == 200
    conn.close()
    return (time.perf_counter() - t0) * 1e3


# ---- the fuzzer ------------------------------------------------------------------------------------------


def _nd(data: bytes, dtype: str, shape) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def malformed_messages(rng: np.random.Generator, n: int):
    """(category, frame) pairs: bytes or str frames a careless or hostile client might send."""
    base = good_obs(1)
    categories = [
        "random_bytes", "wrong_types", "missing_keys", "extra_keys", "bad_shapes", "bad_dtypes",
        "forged_header", "nonfinite_state", "huge_declared", "deep_nesting", "text_frame", "views",
    ]  # fmt: skip
    for i in range(n):
        cat = categories[i % len(categories)]
        k = int(rng.integers(0, 1 << 30))
        if cat == "random_bytes":
            yield cat, rng.bytes(int(rng.integers(0, 2000)))
        elif cat == "wrong_types":
            junk = [1, "x", None, True, 2.5, [1, 2], {"a": 1}, b"raw", np.float64(1.0)][k % 9]
            field = ["images", "instruction", "state", "root"][k % 4]
            msg = junk if field == "root" else {**base, field: junk}
            if field == "images" and k % 2:
                msg = {**base, "images": {"cam0": junk, "cam1": base["images"]["cam1"]}}
            yield cat, mnp.packb(msg)
        elif cat == "missing_keys":
            keep = [key for key in base if rng.random() < 0.5]
            msg = {key: base[key] for key in keep} if len(keep) < 3 else {}
            yield cat, mnp.packb(msg)
        elif cat == "extra_keys":  # extra keys pass; extra *views* do not
            yield (
                cat,
                mnp.packb({**base, "images": {**base["images"], f"cam{2 + k % 5}": base["images"]["cam0"]}}),
            )
        elif cat == "bad_shapes":
            shapes = [(16,), (16, 16), (16, 16, 4), (1, 1, 3), (0, 16, 3), (200, 16, 3), (16, 16, 3, 1)]
            img = np.zeros(shapes[k % len(shapes)], np.uint8)
            state = [np.zeros((2, 4)), np.zeros(3), np.zeros(STATE_DIM + 1), np.zeros(0)][k % 4]
            msg = (
                {**base, "images": {"cam0": img, "cam1": base["images"]["cam1"]}}
                if k % 2
                else {**base, "state": state}
            )
            yield cat, mnp.packb(msg)
        elif cat == "bad_dtypes":
            dt = ["<f4", "<i8", "|b1", "<c8", "<U3", "|S2", "<M8[s]", "<f2"][k % 8]
            arr = np.zeros((*SIZE, 3), dtype=dt) if k % 2 else np.zeros(STATE_DIM, dtype=dt)
            msg = (
                {**base, "images": {"cam0": arr, "cam1": base["images"]["cam1"]}}
                if k % 2
                else {**base, "state": arr}
            )
            yield cat, mnp.packb(msg)
        elif cat == "forged_header":
            forged = [
                _nd(b"\x80\x04N.", "|O", [1]),  # pickle
                _nd(b"\x00" * 7, "<f4", [2]),  # short data
                _nd(b"\x00" * 8, "<f4", [-2]),  # negative dim
                _nd(b"\x00" * 8, "not-a-dtype", [2]),
                _nd(b"\x00" * 8, "<f4", 2),  # shape not a list
                _nd(b"\x00" * 8, [1, 2], [2]),
                _nd(b"\x00" * 8, "V8", [1]),  # void
                {b"__npgeneric__": True, b"data": {"x": 1}, b"dtype": "<f8"},
                _nd(b"\x00" * 8, "<f4", [2**40, 2**40]),  # product overflows int64
            ]
            yield (
                cat,
                msgpack.packb(
                    {"images": base["images"] and {}, "instruction": "x", "state": forged[k % 9]},
                    default=mnp.pack_array,
                ),
            )
        elif cat == "nonfinite_state":
            val = [np.nan, np.inf, -np.inf, 1e39, -3.5e38, 1e300][k % 6]
            state = base["state"].copy()
            state[k % STATE_DIM] = val
            yield cat, mnp.packb({**base, "state": state})
        elif cat == "huge_declared":
            yield (
                cat,
                msgpack.packb(_nd(b"", "<f8", [2**31, 2**31]))[:-1] + b"\xdb\xff\xff\xff\xf0",
            )  # str32 of 4 GB
        elif cat == "deep_nesting":
            depth = int(rng.integers(100, 5000))
            yield cat, b"\x91" * depth + b"\xc0"
        elif cat == "text_frame":
            yield cat, json.dumps({"instruction": "x"}) if k % 2 else "\x00" * int(rng.integers(1, 500))
        else:  # views: renamed, single, 20 cameras, 1x1 images, far from the training size
            img = base["images"]["cam0"]
            variants = [
                {"front": img, "cam1": img},
                {"cam0": img},
                {f"c{j}": img for j in range(20)},
                {"cam0": np.zeros((1, 1, 3), np.uint8), "cam1": img},
                {"cam0": np.zeros((64, 64, 3), np.uint8), "cam1": img},
            ]
            yield cat, mnp.packb({**base, "images": variants[k % len(variants)]})


def test_fuzz_1000_malformed_messages_each_followed_by_a_correct_answer(server):
    rng = np.random.default_rng(0)
    good = good_obs(7)
    good_frame, want = mnp.packb(good), expected(good)
    seen: dict[str, int] = {}
    ws = connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None, legacy=True)
    mnp.unpackb(ws.recv())  # metadata
    for cat, frame in malformed_messages(rng, 1200):
        try:
            ws.send(frame)
            reply = ws.recv(timeout=10)
        except ConnectionClosed:  # a frame the server may drop the connection for: reconnect
            ws = connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None, legacy=True)
            mnp.unpackb(ws.recv())
            reply = None
        if reply is not None:
            if isinstance(reply, str):
                err = json.loads(reply)["error"]
                assert len(err["message"]) <= 400 and err["type"] in ("RequestError", "NonFiniteActionError")
            else:  # only "extra keys pass" may succeed; then the actions must be finite
                out = mnp.unpackb(reply)
                assert (
                    cat not in ("nonfinite_state", "forged_header", "views")
                    and np.isfinite(out["actions"]).all()
                )
        seen[cat] = seen.get(cat, 0) + 1
        ws.send(good_frame)  # after every malformed message a valid one is answered correctly
        out = mnp.unpackb(ws.recv(timeout=10))
        assert out["actions"].tobytes() == want.tobytes()
        if sum(seen.values()) % 100 == 0:  # abrupt disconnects: half a handshake, half a frame
            raw = socket.create_connection(("127.0.0.1", server.port))
            raw.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n")
            raw.close()
            half = connect(f"ws://127.0.0.1:{server.port}", compression=None, legacy=True)
            half.socket.sendall(b"\x82\xfe\xff\xff")  # a binary frame header promising 65535 bytes, then gone
            half.socket.close()
    ws.close()
    assert sum(seen.values()) >= 1000 and len(seen) == 12


def test_nan_in_is_an_error_out_and_a_nan_model_never_sends_actions(server):
    with WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as c:
        for bad in (np.nan, 1e39, 1e20 * 1e20):
            obs = good_obs()
            obs["state"][3] = bad
            with pytest.raises(ServeError, match="not finite in float32") as e:
                c.infer(obs)
            assert e.value.field == "state"
        obs = good_obs()
        obs["instruction"] = "make nan"
        with pytest.raises(ServeError, match="non-finite") as e:
            c.infer(obs)
        assert e.value.kind == NonFiniteActionError.__name__
        assert np.isfinite(c.infer(good_obs())["actions"]).all()


# ---- sessions ----------------------------------------------------------------------------------------


def test_two_clients_have_their_own_sessions_and_resets(server):
    with (
        WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as a,
        WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as b,
    ):
        assert [a.infer(good_obs())["calls"] for _ in range(3)] == [1, 2, 3]
        assert b.infer(good_obs())["calls"] == 1  # b does not see a's counter
        b.reset()
        assert a.infer(good_obs())["calls"] == 4  # b's reset did not reset a
        a.reset()
        assert a.infer(good_obs())["calls"] == 1 and b.infer(good_obs())["calls"] == 1


# ---- the spec, bounds and access ------------------------------------------------------------------------


def test_metadata_is_the_observation_spec_without_paths(server):
    with WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as c:
        meta = c.get_server_metadata()
    assert meta["observation"] == {
        "views": ["cam0", "cam1"],
        "image_size": [16, 16],
        "image_scale_range": [0.5, 2.0],
        "state_dim": STATE_DIM,
        "instruction_required": True,
    }
    assert meta["action_dim"] == 7 and meta["control_hz"] == 10.0 and meta["max_message_bytes"] == 2 * 2**20
    assert "/" not in json.dumps({k: v for k, v in meta.items() if k != "protocol"}, default=str)


@pytest.mark.parametrize(
    ("mutate", "field", "match"),
    [
        (lambda o: o["images"].pop("cam1"), "images.cam1", "missing"),
        (lambda o: o["images"].update(front=o["images"].pop("cam0")), "images.front", "unknown camera view"),
        (
            lambda o: o.update(state=np.zeros(STATE_DIM - 1)),
            "state",
            f"width {STATE_DIM - 1}.*takes {STATE_DIM}",
        ),
        (
            lambda o: o["images"].update(cam0=np.zeros((4, 16, 3), np.uint8)),
            "images.cam0",
            "trained on 16x16",
        ),
        (lambda o: o["images"].update(cam0=np.zeros((40, 16, 3), np.uint8)), "images.cam0", "0.5..2 times"),
        (lambda o: o.update(instruction="  "), "instruction", "empty"),
        (lambda o: o["images"].update({"x" * 10_000: o["images"]["cam0"]}), "images.xxx", "unknown"),
    ],
)
def test_requests_off_the_spec_are_refused_naming_the_field(server, mutate, field, match):
    obs = good_obs()
    mutate(obs)
    with WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as c:
        with pytest.raises(ServeError, match=match) as e:
            c.infer(obs)
        assert e.value.field.startswith(field) and len(str(e.value)) <= 400
        assert c.infer(good_obs(size=(24, 12)))["actions"].shape == (4, 7)  # within the scale range: served


def test_a_1mb_hostile_request_leaves_healthz_answering_within_a_second():
    spec_limits = ServerLimits(max_message_bytes=4 * 2**20)
    with PolicyServer(SpecStub(), port=0, limits=spec_limits) as srv:
        hostile = [
            mnp.packb({**good_obs(), "state": np.full(131_072, np.nan)}),  # 1 MiB of NaN state
            mnp.packb(
                {**good_obs(), "images": {"v" * 2**20: good_obs()["images"]["cam0"]}}
            ),  # 1 MiB view name
            mnp.packb({**good_obs(), "state": [0.5] * 2**17}),  # 131k-entry list
            mnp.packb({**good_obs(), "instruction": "go " * 350_000}),
            b"\x91" * 2**20,  # deep nesting
        ]
        latencies: list[float] = []
        stop = threading.Event()

        def probe() -> None:
            while not stop.is_set():
                latencies.append(healthz_ms(srv.port))

        t = threading.Thread(target=probe)
        t.start()
        try:
            with connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None, legacy=True) as ws:
                ws.recv()
                for _ in range(3):
                    for frame in hostile:
                        assert len(frame) >= 2**20
                        ws.send(frame)
                        reply = ws.recv(timeout=10)
                        assert isinstance(reply, str) and len(reply) < 1000  # a bounded error, no echo
        finally:
            stop.set()
            t.join()
        assert latencies and max(latencies) < 1000.0, f"/healthz took up to {max(latencies):.0f} ms"


def test_frames_over_the_cap_close_only_that_connection(server):
    with WebsocketClientPolicy("127.0.0.1", server.port, connect_timeout_s=5) as other:
        ws = connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None, legacy=True)
        ws.recv()
        ws.send(b"\x00" * (3 * 2**20))  # over the 2 MiB cap
        with pytest.raises(ConnectionClosed) as e:
            ws.recv(timeout=10)
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009
        assert other.infer(good_obs())["actions"].shape == (4, 7)


def test_default_frame_cap_is_sized_from_the_spec():
    assert ServerLimits().message_bytes(SPEC) == 2 * 32 * 32 * 3 + 256 * 1024


def test_connection_cap_answers_503():
    with PolicyServer(SpecStub(), port=0, limits=ServerLimits(max_connections=2)) as srv:
        held = [WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) for _ in range(2)]
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{srv.port}", legacy=True)
        assert e.value.response.status_code == 503
        assert healthz_ms(srv.port) < 1000  # health checks still answer
        held.pop().close()
        time.sleep(0.2)
        with WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c:
            assert c.infer(good_obs())["actions"].shape == (4, 7)
        for h in held:
            h.close()


def test_token_is_required_when_set_and_binds_loopback_by_default(monkeypatch):
    srv = PolicyServer(SpecStub(), port=0, token="s3cret")
    assert srv.host == "127.0.0.1"
    with srv:
        monkeypatch.delenv("ERVLA_SERVE_TOKEN", raising=False)
        with pytest.raises(InvalidStatus) as e:
            WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5)
        assert e.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5, api_key="wrong")
        with WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5, api_key="s3cret") as c:
            assert c.get_server_metadata()["auth"] == "api-key"
            assert c.infer(good_obs())["actions"].shape == (4, 7)
        monkeypatch.setenv("ERVLA_SERVE_TOKEN", "s3cret")
        with WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c:
            assert c.infer(good_obs())["actions"].shape == (4, 7)
        assert healthz_ms(srv.port) < 1000  # /healthz needs no token


# ---- a real tiny ERVLA: outlier-poisoned stats, CoT per session -------------------------------------------


@pytest.fixture(scope="module")
def tiny_parts(tiny_backbone_dir):
    torch = pytest.importorskip("torch")
    from ervla.model.config import tiny
    from ervla.model.ervla.model import ERVLA
    from ervla.model.vlm.backbone import VLMBackbone
    from ervla.model.vlm.processor import ErvlaProcessor, ProcessorConfig
    from ervla.model.vlm.tiny import tiny_backbone_cfg

    bcfg = tiny_backbone_cfg(tiny_backbone_dir, action_horizon=4)
    torch.manual_seed(0)
    model = ERVLA(tiny(backbone=bcfg), VLMBackbone.from_pretrained(bcfg).eval())
    with torch.no_grad():  # lift AdaLN-zero so the chunk depends on the observation
        for p in model.dit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return model, ErvlaProcessor.from_pretrained(tiny_backbone_dir, ProcessorConfig(), bcfg.action_horizon)


def poisoned_stats():
    """Stats of a synthetic dataset whose actions hold ONE corrupt value of 1e6 (z of the 3rd dim): it passes
    as valid data, and with Gaussian normalization the std of that dim becomes ~1e6 / sqrt(N)."""
    from ervla.data.stats import DatasetStats, RunningStats

    rng = np.random.default_rng(0)
    actions = rng.normal(0.0, 0.02, (3000, 7))
    actions[:, 6] = np.sign(rng.normal(size=3000))  # gripper -1 / +1
    actions[1234, 2] = 1e6
    feats = {}
    for key, x in (("action", actions), ("observation.state", rng.normal(size=(3000, STATE_DIM)))):
        rs = RunningStats(key, x.shape[1])
        rs.update(x)
        feats[key] = rs.result()
    return DatasetStats.build(feats)


def test_served_actions_stay_within_the_stored_bounds_with_an_outlier_poisoned_dataset(tiny_parts, tmp_path):
    from dataclasses import replace

    from ervla.policy import ErvlaPolicy, PolicyConfig

    model, processor = tiny_parts
    stats = poisoned_stats()
    ErvlaPolicy(model, processor, stats, cfg=PolicyConfig(seed=1)).save(tmp_path / "p")
    policy = ErvlaPolicy.load(tmp_path / "p")  # the bounds come back from policy.json
    unclipped = ErvlaPolicy.load(tmp_path / "p", cfg=replace(policy.cfg, clip_actions=False))
    lim = policy.action_limits
    assert stats["action"].max[2] == 1e6 and lim.high[2] < 0.2  # the outlier did not open the bound
    obs_list = [good_obs(i, size=(32, 32)) for i in range(4)]
    raw = np.concatenate([unclipped.infer(o)["actions"] for o in obs_list])
    assert np.abs(raw[:, 2]).max() > 10 * lim.high[2]  # without limits the robot would be sent this
    with (
        PolicyServer(policy, port=0) as srv,
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c,
    ):
        meta = c.get_server_metadata()
        low, high = np.float32(meta["action_limits"]["low"]), np.float32(meta["action_limits"]["high"])
        assert meta["action_limits"]["enabled"] and meta["action_limits"]["source"] == "stats"
        clipped_total = np.zeros(7, np.int64)
        for o in obs_list:
            out = c.infer(o)
            a = out["actions"]
            assert np.isfinite(a).all() and (a >= low).all() and (a <= high).all()
            clipped_total += out["clipped"]
        assert clipped_total[2] > 0 and clipped_total.sum() <= 4 * 4 * 7


def test_two_clients_do_not_see_each_others_cot_or_resets(tiny_parts):
    from ervla.policy import ErvlaPolicy, PolicyConfig

    model, processor = tiny_parts
    cfg = PolicyConfig(seed=2, mode="refresh=100", max_cot_tokens=4, min_cot_tokens=4)
    policy = ErvlaPolicy(model, processor, poisoned_stats(), cfg=cfg)
    oa, ob = good_obs(1, size=(32, 32)), good_obs(2, size=(32, 32))
    ob["instruction"] = "open the drawer"
    solo_a = policy.new_session()
    want_a = [solo_a.infer(oa) for _ in range(2)]  # what client A alone gets on its 1st and 2nd call
    want_b = policy.new_session().infer(ob)
    assert want_a[0]["cot"] != want_b["cot"]  # distinguishable, so a leak would show
    with (
        PolicyServer(policy, port=0) as srv,
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as a,
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as b,
    ):
        a1 = a.infer(oa)
        b1 = b.infer(ob)  # refresh=100: a shared cache would hand B A's CoT
        b.reset()  # must not reset A's counter, CoT or noise
        a2 = a.infer(oa)
    assert a1["cot"] == want_a[0]["cot"] and b1["cot"] == want_b["cot"] and a2["cot"] == a1["cot"]
    np.testing.assert_array_equal(b1["actions"], want_b["actions"])
    np.testing.assert_array_equal(a1["actions"], want_a[0]["actions"])
    np.testing.assert_array_equal(a2["actions"], want_a[1]["actions"])  # A's noise stream went on


# ---- slots: a cap per address, an idle timeout, a log a flood cannot fill ----------------------------------


def connect_from(source: str, port: int, **kw):
    """A websocket connection to 127.0.0.1:port from the loopback address `source` (127.0.0.2, ...)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5, source_address=(source, 0))
    return connect(f"ws://127.0.0.1:{port}", sock=sock, compression=None, max_size=None, **kw)


def test_a_third_connection_from_one_address_is_refused_saying_why():
    with PolicyServer(SpecStub(), port=0, limits=ServerLimits(max_connections_per_address=2)) as srv:
        held = [WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) for _ in range(2)]
        with pytest.raises(InvalidStatus) as e:
            WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5)
        assert e.value.response.status_code == 429
        assert "127.0.0.1 already holds 2 connection(s)" in str(e.value)
        assert "--max-connections-per-address" in str(e.value)
        with connect_from("127.0.0.2", srv.port) as other:  # another machine still gets a slot
            assert mnp.unpackb(other.recv(timeout=5))["protocol"]
        held.pop().close()
        deadline = time.monotonic() + 5
        while True:  # the server frees the slot once it has seen the close
            try:
                with WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c:
                    assert c.infer(good_obs())["actions"].shape == (4, 7)
                break
            except InvalidStatus:
                assert time.monotonic() < deadline, "the closed connection's slot was not freed"
                time.sleep(0.05)
        held[0].close()


def test_an_idle_client_is_dropped_and_its_slot_freed():
    limits = ServerLimits(idle_timeout_s=0.3, max_connections_per_address=1)
    with PolicyServer(SpecStub(), port=0, limits=limits) as srv:
        idle = connect(f"ws://127.0.0.1:{srv.port}", compression=None, max_size=None, legacy=True)
        idle.recv(timeout=5)  # the metadata; then nothing (a forgotten notebook kernel)
        with pytest.raises(InvalidStatus):  # it holds its address's one slot
            connect(f"ws://127.0.0.1:{srv.port}", legacy=True)
        with pytest.raises(ConnectionClosed) as e:
            idle.recv(timeout=10)
        assert e.value.rcvd is not None and (e.value.rcvd.code, e.value.rcvd.reason) == (1000, "idle timeout")
        deadline = time.monotonic() + 5
        while True:
            try:
                with WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c:
                    assert c.infer(good_obs())["actions"].shape == (4, 7)  # a request in time is answered
                break
            except InvalidStatus:
                assert time.monotonic() < deadline, "the idle connection's slot was not freed"
                time.sleep(0.05)


def handshake(port: int, token: str | None) -> bytes:
    auth = f"Authorization: Api-Key {token}\r\n" if token is not None else ""
    return (
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{auth}\r\n"
    ).encode()


def test_a_flood_of_bad_handshakes_writes_a_few_lines_and_no_traceback(caplog):
    """Before: one websockets line per refused handshake, and a traceback for each client that left
    before the metadata (~300 KB/s of log under a flood)."""
    import logging
    import struct

    caplog.set_level(logging.INFO)
    limits = ServerLimits(handshake_log_s=60.0)  # one window for the whole flood
    srv = PolicyServer(SpecStub(), port=0, token="s3cret", limits=limits).start()
    kinds = [
        handshake(srv.port, None),  # unauthenticated
        handshake(srv.port, "wrong"),
        b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",  # not a websocket request
        b"\x16\x03\x01\x00\xa5" + b"\x00" * 64,  # TLS to a plain port
        handshake(srv.port, "s3cret"),  # authenticated, then reset before the metadata
    ]
    n = 200
    try:
        caplog.clear()
        for i in range(n):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(kinds[i % len(kinds)])
            kind = i % len(kinds)
            if kind == 4:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST on close
            elif kind != 3:  # garbage gets no answer: just hang up
                assert s.recv(4096).startswith(b"HTTP/1.1 401")
            s.close()
        assert healthz_ms(srv.port) < 1000
    finally:
        srv.stop()
    # an authenticated client whose reset lands after its metadata went out is a session (opened, closed:
    # two lines, as every session), not a failed handshake; which way that race goes depends on timing
    records = [r for r in caplog.records if r.levelno >= logging.INFO and "listening" not in r.getMessage()
               and not r.getMessage().startswith("connection from")]  # fmt: skip
    assert not any(r.exc_info for r in caplog.records) and "Traceback" not in caplog.text
    assert len(records) <= 3, [r.getMessage() for r in records[:10]]
    first, *summary = [r.getMessage() for r in records]
    assert first.startswith("refused a handshake from 127.0.0.1: HTTP 401")
    counted = sum(int(m.split()[1]) for m in summary)
    assert 0.6 * n <= 1 + counted <= n  # 401s and 400s are counted; garbage and resets may close silently


def test_the_client_connects_again_after_the_idle_timeout(caplog):
    """A robot that paused past the idle timeout gets its next chunk on a new connection (a new session)."""
    limits = ServerLimits(idle_timeout_s=0.2, max_connections_per_address=1)
    with (
        PolicyServer(SpecStub(), port=0, limits=limits) as srv,
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c,
    ):
        assert c.infer(good_obs())["calls"] == 1
        time.sleep(1.0)  # the pause: the server closes the connection after 0.2 s of it
        out = c.infer(good_obs())
        assert out["calls"] == 1 and out["actions"].tobytes() == expected(good_obs()).tobytes()
    assert "reconnecting (a new session" in caplog.text


def test_half_open_handshakes_from_one_address_cannot_take_the_sockets():
    """A slowloris host (handshakes begun, never finished) keeps at most max_sockets_per_address sockets;
    before, each held a file descriptor for the 10 s open timeout (~1000 of them stopped all accepts)."""
    import select

    with PolicyServer(SpecStub(), port=0, limits=ServerLimits(max_sockets_per_address=8)) as srv:
        socks = []
        for _ in range(40):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")  # and never the blank line that ends it
            socks.append(s)
        closed: set[int] = set()
        deadline = time.monotonic() + 5
        while len(closed) < 32 and time.monotonic() < deadline:
            readable, _, _ = select.select([s for i, s in enumerate(socks) if i not in closed], [], [], 0.5)
            for s in readable:
                try:
                    data = s.recv(1)
                except ConnectionResetError:
                    data = b""
                if data == b"":
                    closed.add(socks.index(s))
        try:
            assert len(closed) == 32  # all but 8 closed by the server at once, not after the open timeout
            with connect_from("127.0.0.2", srv.port) as robot:  # another host is served meanwhile
                robot.recv(timeout=5)
                robot.send(mnp.packb(good_obs()))
                assert mnp.unpackb(robot.recv(timeout=5))["actions"].shape == (4, 7)
        finally:
            for s in socks:
                s.close()
        deadline = time.monotonic() + 5
        while True:  # the attacker's address is served again once the server has seen its sockets close
            try:
                assert healthz_ms(srv.port) < 1000
                break
            except ConnectionResetError:
                assert time.monotonic() < deadline
                time.sleep(0.05)


def test_the_handshake_log_is_bounded_however_many_addresses_flood():
    import logging

    from ervla.serve.slots import HandshakeLog

    lines: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    log = logging.getLogger("test.handshakes")
    log.addHandler(Collect())
    log.propagate = False
    now = [0.0]
    hl = HandshakeLog(log, every_s=10.0, max_lines=20, clock=lambda: now[0])
    for _ in range(5):
        for a in range(1000):  # 1000 addresses, 5 refusals each, in one window
            hl.note(f"10.0.{a // 256}.{a % 256}", "HTTP 401 Unauthorized")
    assert len(lines) == 20  # one line for each of the first 20 addresses, the rest counted
    now[0] = 10.0
    hl.tick()  # the window ends: the 20 busiest addresses by name, one line for all the others
    assert len(lines) == 20 + 20 + 1
    counted = sum(int(m.split()[1]) for m in lines[20:])
    assert 20 + counted == 5000 and "from 980 other address(es)" in lines[-1]
    hl.note("10.0.0.1", "HTTP 401 Unauthorized")  # a new window: the address has a line again
    assert lines[-1].startswith("refused a handshake from 10.0.0.1")


def test_a_reset_with_an_episode_seed_gives_that_episode_its_own_noise(tiny_parts):
    """Through the server every episode restarted the policy's seed (the same flow noise in every LIBERO-Plus
    episode); a reset's episode_seed now seeds the episode as the in-process evaluator does."""
    from ervla.policy import ErvlaPolicy, PolicyConfig

    model, processor = tiny_parts
    policy = ErvlaPolicy(model, processor, poisoned_stats(), cfg=PolicyConfig(seed=2, mode="no_cot"))
    obs = good_obs(1, size=(32, 32))

    def local(seed):
        s = policy.new_session()
        s.reset(episode_seed=seed)
        return s.infer(obs)["actions"]

    with (
        PolicyServer(policy, port=0) as srv,
        WebsocketClientPolicy("127.0.0.1", srv.port, connect_timeout_s=5) as c,
    ):
        got = {}
        for seed in (5, 6, None, 5):
            c.reset(episode_seed=seed)
            got.setdefault(seed, []).append(c.infer(obs)["actions"])
        for bad, why in ((True, "a bool"), (-1, "an int out of"), (2**63, "an int out of"),
                         ("3", "a str"), (1.5, "a float")):  # fmt: skip
            with pytest.raises(ServeError, match=f"episode_seed must be an int.*got {why}") as e:
                c._request({"__control__": "reset", "episode_seed": bad})
            assert e.value.field == "episode_seed"
    np.testing.assert_array_equal(got[5][0], local(5))
    np.testing.assert_array_equal(got[5][1], got[5][0])  # the same seed, the same episode
    np.testing.assert_array_equal(got[6][0], local(6))
    np.testing.assert_array_equal(got[None][0], local(None))  # no seed: the policy's own, as before
    assert not np.array_equal(got[5][0], got[6][0]) and not np.array_equal(got[5][0], got[None][0])
