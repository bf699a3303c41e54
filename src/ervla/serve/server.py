"""A websocket policy server speaking openpi's protocol (openpi-client's WebsocketClientPolicy works).

Protocol, one connection:
  1. on connect the server sends the metadata map (msgpack, `msgpack_numpy` encoding): "protocol",
     "controls", the observation spec under "observation" (views, image_size and the accepted
     image_scale_range, state_dim, instruction_required), "action_horizon", "action_dim", "action_names",
     "control_hz", "embodiment" (and "embodiments": every one the checkpoint holds), "checkpoint"
     {"name", "sha256"}, "action_limits", "max_message_bytes";
  2. each binary frame from the client is a packed observation {"images": {view: (H, W, 3) uint8},
     "instruction": str, "state": (S,) number}; the reply is the packed policy output {"actions": (T, D)
     float32, "cot", "mode", "timing", "clipped": (D,) values clipped per dim, and from a model trained with
     the grasp goal "grasp_state": (S,) float32, the state it expects at its next gripper close} plus
     "server_timing" {"infer_ms", "prev_total_ms"} (as openpi's server). Optional request fields
     (`request_options`): "mode" ("/no_cot", "/cot", "refresh=k"; absent = the start-up mode; advertised
     under "modes") and "stream_cot" (true: a CoT generated for the request is first sent alone as
     {"cot": text}, as soon as it is written; without it every request gets exactly one reply, as an openpi
     client expects) and
     "rtc" (real-time chunking: {"prefix": (P, D) the previous chunk's actions from this step on, "delay":
     d}, checked by `policy.check_rtc`: P within the horizon, finite, d <= P; advertised under "rtc");
  3. a bad request gets one *text* frame holding JSON {"error": {"type", "field", "message"}} and the
     connection stays open for the next request (an openpi client raises it as RuntimeError, ours as
     `ServeError` with the field). Types: "RequestError" (the request is wrong; `field` names it),
     "NonFiniteActionError" (the model produced NaN/Inf: no actions are ever sent then), "RequestTimeout",
     and the policy's own exception name. Messages are bounded (`ServerLimits.max_error_chars`) and never
     quote client content beyond short key names, dtypes and shapes;
  4. ervla extension: the request {"__control__": "reset"} resets THIS connection's episode (CoT cache,
     refresh counter, noise generator) and is answered with {"reset": True, "server_timing": ...}; the
     metadata lists it under "controls", so a client can tell an ervla server from an openpi one. An
     optional "episode_seed" (an int in [0, 2**63)) gives the episode its own flow noise, as the in-process
     evaluator seeds each episode; without it every episode restarts the policy's seed.

Sessions: the model is shared; each connection gets its own episode state from `policy.new_session()`
(an `ErvlaPolicy` has it). A policy without `new_session` is shared as it is (one episode for all).
Batching (`BatchConfig`, `ervla.serve.batcher`): one thread runs the model; concurrent connections'
validated requests wait at most `wait_ms` for each other and are answered by one `infer_batch` pass (at
most `max_batch`), each on its own connection's episode and in its own mode; the reply's
`server_timing["batch"]` says how many shared its pass. Resets, and policies without `infer_batch`, run
alone, in order. Decoding, validation, encoding, error formatting and request logging run in worker
threads off the event loop, so a hostile request cannot delay `GET /healthz`.

Bounds (`ServerLimits`): websocket frame size (default sized for the advertised views and image size at
the largest accepted scale), a connection cap (HTTP 503 beyond it) and a per-address one (HTTP 429: one
machine cannot hold every slot), at most 16 TCP connections per address however far their handshakes
got (half-open handshakes cannot take the file descriptors), per-request and idle timeouts (a silent
client is closed after 60 s by default, freeing its slot), at most 2 queued frames per connection,
bounded error text. Access: bind
127.0.0.1 by default; with a token, the handshake needs "Authorization: Api-Key <token>" (what
openpi-client sends for `api_key=`), else 401. Refused and failed handshakes are logged one line each,
without a traceback, at most once per address per `handshake_log_s` (`ervla.serve.slots.HandshakeLog`);
websockets' own per-connection lines are DEBUG.

Images: with a recorded training size (H, W), each image side must be within `image_scale_range` times
it (default 0.5..2); the processor resizes what it accepts (at most `max_image_pixels`), so any size in
the range is fine. Without a recorded size, sides must be within [min_image_side, max_image_side]. With
recorded views the request must carry exactly those views; without, a session's first request fixes them.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import hmac
import http
import inspect
import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import websockets.asyncio.server as ws_server
from websockets.exceptions import ConnectionClosed

from ervla.policy.config import MAX_COT_CHARS
from ervla.policy.protocol import PolicyLike
from ervla.serve.batcher import BatchConfig, Batcher, Job, batch_item
from ervla.serve.slots import AddressSlots, HandshakeLog, address_of
from ervla_client import msgpack_numpy
from ervla_client.protocol import CONTROL_KEY, COT_KEY, MAX_MODE_CHARS, MODE_KEY, RTC_KEY, STREAM_COT_KEY

logger = logging.getLogger(__name__)

CONTROLS = ("reset",)  # control requests this server understands (advertised in the metadata)
PROTOCOL = "openpi-websocket/msgpack-numpy"  # advertised in the metadata
TOKEN_ENV = "ERVLA_SERVE_TOKEN"  # environment variable holding the shared token (`ervla serve`)


@dataclass(frozen=True)
class ServerLimits:
    """Resource bounds of one server; defaults fit one robot with a few cameras."""

    max_message_bytes: int | None = None  # frame cap; None = sized from the observation spec (see below)
    max_connections: int = 8  # concurrent connections; more get HTTP 503
    request_timeout_s: float = 60.0  # a request not answered in time gets a RequestTimeout error reply
    # close a connection silent this long (frees its slot): a robot asks every chunk, well under a second
    # apart, while a forgotten notebook kernel never asks again; None = never
    idle_timeout_s: float | None = 60.0
    # open connections one client address may hold (more get HTTP 429); None = no per-address cap
    max_connections_per_address: int | None = 2
    # TCP connections one address may have open, handshaking or not (more are closed at once): half-open
    # handshakes from one host cannot take the server's file descriptors; None = no cap
    max_sockets_per_address: int | None = 16
    handshake_log_s: float = 10.0  # a refused handshake is logged once per address per this many seconds
    max_error_chars: int = 400  # error replies and log lines are cut to this length
    max_views: int = 8  # camera views per request when the spec records none
    min_image_side: int = 16  # image side bounds when the spec records no training size
    max_image_side: int = 2048
    image_scale_range: tuple[float, float] = (0.5, 2.0)  # accepted side / training side
    max_instruction_chars: int = 2000  # instruction length cap
    max_state_dim: int = 256  # state width cap when the spec records none

    def message_bytes(self, spec: Any) -> int:
        """The frame cap: explicit, else views x (scaled training image) bytes + 256 KiB, else 8 MiB."""
        if self.max_message_bytes is not None:
            return int(self.max_message_bytes)
        views = getattr(spec, "views", None)
        size = getattr(spec, "image_size", None)
        if views and size:
            hi = self.image_scale_range[1]
            return int(len(views) * int(size[0] * hi) * int(size[1] * hi) * 3 + 256 * 1024)
        return 8 * 1024 * 1024


class RequestError(ValueError):
    """A request the server refuses; `field` names the offending key ("images.cam0", "state", ...)."""

    def __init__(self, field: str | None, message: str):
        super().__init__(message)
        self.field = field


def _name(key: Any) -> str:
    """A client-supplied key, safe to quote: at most 40 characters of its repr."""
    text = key if isinstance(key, str) else repr(key)
    return text if len(text) <= 40 else text[:37] + "..."


def _tname(x: Any) -> str:
    return type(x).__name__


def validate_observation(
    obs: Any, spec: Any = None, limits: ServerLimits = ServerLimits(), views: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """Check an observation against the policy's spec; returns it with `state` as a 1-D array.

    spec: an `ObservationSpec` (or None: only generic checks); views: the views to require when the
    spec records none (a session's first request fixes them). Raises RequestError naming the field,
    what was seen (type, dtype, shape; never the content) and what is expected. Extra keys pass through.
    """
    if not isinstance(obs, Mapping):
        raise RequestError(None, f"the request must be a map (observation dict), got {_tname(obs)}")
    missing = [k for k in ("images", "instruction", "state") if k not in obs]
    if missing:
        have = sorted(_name(k) for k in list(obs)[:10])
        raise RequestError(
            missing[0],
            f"observation has no {missing[0]!r} (missing {missing}, has {have}); send "
            '{"images": {view: (H, W, 3) uint8}, "instruction": str, "state": (S,) float}',
        )
    images = obs["images"]
    if not isinstance(images, Mapping) or not images:
        what = "an empty map" if isinstance(images, Mapping) else _tname(images)
        raise RequestError("images", f"'images' must be a non-empty map view -> (H, W, 3) uint8, got {what}")
    for view in images:
        if not isinstance(view, str):
            raise RequestError("images", f"image view names must be strings, got a {_tname(view)}")
    want = tuple(spec.views) if spec is not None and spec.views else views
    if want is not None:
        unknown = [v for v in images if v not in want]
        if unknown:
            raise RequestError(
                f"images.{_name(unknown[0])}",
                f"unknown camera view {_name(unknown[0])!r}; this policy takes exactly {list(want)}",
            )
        absent = [v for v in want if v not in images]
        if absent:
            raise RequestError(
                f"images.{absent[0]}", f"camera view {absent[0]!r} is missing; this policy takes {list(want)}"
            )
    elif len(images) > limits.max_views:
        raise RequestError("images", f"{len(images)} camera views; at most {limits.max_views} are accepted")
    size = tuple(spec.image_size) if spec is not None and spec.image_size else None
    lo_s, hi_s = limits.image_scale_range
    for view, img in images.items():
        field = f"images.{_name(view)}"
        if not isinstance(img, np.ndarray):
            raise RequestError(field, f"{field} must be a numpy (H, W, 3) uint8 array, got {_tname(img)}")
        if img.dtype != np.uint8:
            raise RequestError(field, f"{field} has dtype {img.dtype.str}, expected uint8 (0..255 RGB)")
        if img.ndim != 3 or img.shape[2] != 3:
            raise RequestError(field, f"{field} has shape {img.shape[:4]}, expected (H, W, 3)")
        h, w = img.shape[:2]
        if size is not None:
            if not (lo_s * size[0] <= h <= hi_s * size[0] and lo_s * size[1] <= w <= hi_s * size[1]):
                raise RequestError(
                    field,
                    f"{field} is {h}x{w}; the policy was trained on {size[0]}x{size[1]} and accepts "
                    f"{lo_s:g}..{hi_s:g} times that per side; resize on the robot",
                )
        elif not (limits.min_image_side <= min(h, w) and max(h, w) <= limits.max_image_side):
            raise RequestError(
                field,
                f"{field} is {h}x{w}; image sides must be in [{limits.min_image_side}, "
                f"{limits.max_image_side}] pixels",
            )
    instruction = obs["instruction"]
    if not isinstance(instruction, str):
        raise RequestError("instruction", f"'instruction' must be a string, got {_tname(instruction)}")
    if len(instruction) > limits.max_instruction_chars:
        raise RequestError(
            "instruction",
            f"'instruction' has {len(instruction)} characters; at most {limits.max_instruction_chars}",
        )
    if (spec is None or spec.instruction_required) and not instruction.strip():
        raise RequestError("instruction", "'instruction' is empty; this policy needs the task in words")
    state = obs["state"]
    if isinstance(state, list | tuple):
        if len(state) > limits.max_state_dim:
            raise RequestError("state", f"'state' list has {len(state)} entries; expected (S,) numbers")
        try:
            state = np.asarray(state, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise RequestError("state", "'state' list is not a flat list of numbers") from None
    if not isinstance(state, np.ndarray):
        raise RequestError("state", f"'state' must be a 1-D numeric array, got {_tname(state)}")
    if state.dtype.kind not in "iuf":
        raise RequestError("state", f"'state' has dtype {state.dtype.str}, expected a float or integer dtype")
    if state.ndim != 1:
        raise RequestError("state", f"'state' has shape {state.shape[:4]}, expected (S,)")
    expected = spec.state_dim if spec is not None else None
    if expected is not None and state.shape[0] != expected:
        raise RequestError("state", f"'state' has width {state.shape[0]}; this policy takes {expected}")
    if expected is None and state.shape[0] > limits.max_state_dim:
        raise RequestError("state", f"'state' has width {state.shape[0]}; at most {limits.max_state_dim}")
    # finite in float32, the dtype the model consumes (1e39 is finite in float64, inf in float32)
    with np.errstate(over="ignore", invalid="ignore"):
        bad = ~np.isfinite(state.astype(np.float32))
    if bad.any():
        dims = np.flatnonzero(bad)[:8].tolist()
        raise RequestError(
            "state",
            f"'state' is not finite in float32 at {int(bad.sum())} dim(s), first {dims}; send finite values",
        )
    return {**obs, "state": state}


def request_options(obs: Mapping[str, Any], policy: Any) -> tuple[str | None, bool]:
    """The request's reasoning mode (None = the server's start-up mode) and whether to stream the CoT.

    "mode": "/no_cot", "/cot", "refresh=k" (the slash is optional), checked by `policy.check_mode`, which
    refuses a CoT mode on a model trained without CoT by name; "stream_cot": a bool. RequestError naming
    the field otherwise; a policy without `check_mode` serves one mode and refuses both fields."""
    stream = obs.get(STREAM_COT_KEY)
    stream = False if stream is None else stream  # null = absent, as for "mode"
    if not isinstance(stream, bool | np.bool_):
        raise RequestError(STREAM_COT_KEY, f"'{STREAM_COT_KEY}' must be true or false, got {_tname(stream)}")
    mode = obs.get(MODE_KEY)
    check = getattr(policy, "check_mode", None)
    if (mode is not None or stream) and not callable(check):
        field = MODE_KEY if mode is not None else STREAM_COT_KEY
        raise RequestError(field, f"this policy serves one mode and writes no CoT; drop '{field}'")
    if mode is None:
        return None, bool(stream)
    if not isinstance(mode, str):
        raise RequestError(
            MODE_KEY, f"'{MODE_KEY}' must be a string ('/no_cot', '/cot' or 'refresh=k'), got {_tname(mode)}"
        )
    if len(mode) > MAX_MODE_CHARS:
        raise RequestError(
            MODE_KEY,
            f"'{MODE_KEY}' has {len(mode)} characters; at most {MAX_MODE_CHARS} ('/no_cot', '/cot', "
            "'refresh=k')",
        )
    try:
        return check(mode.removeprefix("/")), bool(stream)
    except ValueError as e:
        raise RequestError(MODE_KEY, str(e)) from None


def checked_field(obs: Mapping[str, Any], policy: Any, key: str, method: str, none_taken: str) -> Any:
    """The request field `key` as `policy.<method>` checks it (None = absent or null); RequestError naming
    `key` with the check's message, or `none_taken` for a policy without that check."""
    value = obs.get(key)
    if value is None:
        return None
    check = getattr(policy, method, None)
    if not callable(check):
        raise RequestError(key, none_taken)
    try:
        return check(value)
    except ValueError as e:
        raise RequestError(key, str(e)) from None


def rtc_request(obs: Mapping[str, Any], policy: Any) -> Mapping[str, Any] | None:
    """The request's real-time-chunking field (None = absent or null), checked by `policy.check_rtc`;
    RequestError naming 'rtc' otherwise (a policy without `check_rtc` takes none)."""
    refusal = f"this policy takes no real-time chunking prefix; drop '{RTC_KEY}'"
    if checked_field(obs, policy, RTC_KEY, "check_rtc", refusal) is None:
        return None
    return obs[RTC_KEY]  # `infer` takes the request as sent; the check only refused what it cannot use


def cot_request(obs: Mapping[str, Any], policy: Any) -> str | None:
    """The request's given CoT (None = absent or null: the model writes its own), checked by
    `policy.check_cot`; RequestError naming 'cot' otherwise (a policy without `check_cot` takes none)."""
    return checked_field(
        obs, policy, COT_KEY, "check_cot", f"this policy acts on no given CoT; drop '{COT_KEY}'"
    )


def check_actions(out: Any) -> dict[str, Any]:
    """The policy's reply: a map whose "actions" is a finite numeric array as it will be sent."""
    from ervla.policy import NonFiniteActionError

    if not isinstance(out, Mapping) or "actions" not in out:
        raise RuntimeError(f"the policy returned {_tname(out)} without 'actions'")
    actions = out["actions"]
    if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu":
        raise RuntimeError(f"the policy returned actions of type {_tname(actions)}; expected a float array")
    if not np.isfinite(actions).all():  # in the dtype it is sent in
        raise NonFiniteActionError("the policy produced non-finite actions; none are sent")
    return dict(out)


def error_reply(exc: BaseException, max_chars: int = 400) -> str:
    """The JSON text frame sent for a failed request (message cut to `max_chars`)."""
    field = exc.field if isinstance(exc, RequestError) else None
    kind = "RequestError" if isinstance(exc, RequestError) else type(exc).__name__
    if isinstance(exc, TimeoutError):
        kind = "RequestTimeout"
    message = str(exc)
    if len(message) > max_chars:
        message = message[: max_chars - 3] + "..."
    return json.dumps({"error": {"type": kind, "field": field, "message": message}})


class _DebugChatter(logging.LoggerAdapter):
    """websockets' own per-connection INFO lines ("connection open", "connection rejected (401 ...)") at
    DEBUG: one per connection, they let a flood write the log; `HandshakeLog` reports refusals instead."""

    def log(self, level: int, msg: object, *args: Any, **kwargs: Any) -> None:
        super().log(logging.DEBUG if level == logging.INFO else level, msg, *args, **kwargs)


MAX_EPISODE_SEED = 2**63 - 1  # a reset's episode_seed: a non-negative int64


def episode_seed(request: Mapping[str, Any]) -> int | None:
    """The optional "episode_seed" of a reset request: a non-negative int below 2**63 (a bool, float,
    string or anything else is refused naming the field), or None when absent."""
    seed = request.get("episode_seed")
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        got = f"a {_tname(seed)}"  # the type only: client content is never quoted back
    elif not 0 <= int(seed) <= MAX_EPISODE_SEED:
        got = "an int out of that range"
    else:
        return int(seed)
    raise RequestError("episode_seed", f"episode_seed must be an int in [0, 2**63) (the episode's own flow "
                                       f"noise), got {got}")  # fmt: skip


def reset_with_seed(policy: Any, seed: int | None) -> None:
    """policy.reset(), handing over the episode seed when the policy takes one (as the evaluator does)."""
    if seed is not None and "episode_seed" in inspect.signature(policy.reset).parameters:
        policy.reset(episode_seed=seed)
    else:
        policy.reset()


class _Session:
    """One connection's state: its policy session, the views it fixed, its last round trip time."""

    def __init__(self, policy: Any, peer: str) -> None:
        maker = getattr(policy, "new_session", None)
        self.policy = maker() if callable(maker) else policy  # own episode state when the policy has it
        self.peer = peer
        self.views: tuple[str, ...] | None = None
        self.prev_total_ms: float | None = None


class PolicyServer:
    """Serve one policy over websockets: `PolicyServer(policy, host, port, metadata).serve_forever()`.

    port=0 binds a free port; `start()` serves from a background thread (tests) and `stop()` ends it.
    spec: the policy's `ObservationSpec` (default: `policy.observation` when it has one).
    batch: how concurrent connections' requests share one forward pass (`BatchConfig`, None = its
    defaults: at most `max_batch`, waiting at most `wait_ms` for them; max_batch=1: one at a time).
    token: require "Authorization: Api-Key <token>" at the handshake (None = no authentication).
    """

    def __init__(
        self,
        policy: PolicyLike,
        host: str = "127.0.0.1",
        port: int = 8000,
        metadata: Mapping[str, Any] | None = None,
        spec: Any = None,
        limits: ServerLimits = ServerLimits(),
        token: str | None = None,
        batch: BatchConfig | None = None,
    ):
        self.policy = policy
        self.host = host
        self.port = port  # the bound port once serving (differs from the argument for port=0)
        self.spec = spec if spec is not None else getattr(policy, "observation", None)
        self.limits = limits
        self.max_message_bytes = limits.message_bytes(self.spec)
        self._token = token or None
        if not callable(getattr(policy, "new_session", None)):
            logger.warning("%s has no new_session(): all connections share one episode state", _tname(policy))
        self.metadata = {
            "protocol": PROTOCOL,
            "controls": list(CONTROLS),
            "max_message_bytes": self.max_message_bytes,
            "auth": "api-key" if self._token else None,
            **self._spec_metadata(),
            **self._mode_metadata(),
            **self._rtc_metadata(),
            **self._cot_metadata(),
            **(metadata or {}),
        }
        msgpack_numpy.packb(self.metadata)  # fail now, not at the first connection
        self.batch = batch or BatchConfig()  # how concurrent requests share a forward pass
        self._batcher: Batcher | None = None  # the model's thread, while serving
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None  # request workers, while serving
        self._active = 0  # open connections (event-loop thread only)
        self._slots = AddressSlots()  # open connections per client address (event-loop thread only)
        self._sockets = AddressSlots()  # TCP connections per client address, handshaking or open (same)
        self._handshakes = HandshakeLog(logger, every_s=limits.handshake_log_s)
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: ws_server.Server | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _spec_metadata(self) -> dict[str, Any]:
        spec = self.spec
        if spec is None:
            return {}
        obs = {
            "views": None if spec.views is None else list(spec.views),
            "image_size": None if spec.image_size is None else list(spec.image_size),
            "image_scale_range": list(self.limits.image_scale_range),
            "state_dim": spec.state_dim,
            "instruction_required": spec.instruction_required,
        }
        meta: dict[str, Any] = {
            "observation": obs,
            "action_dim": spec.action_dim,
            "action_names": None if spec.action_names is None else list(spec.action_names),
            "control_hz": spec.control_hz,
            "embodiment": spec.embodiment,
        }
        names = getattr(self.policy, "embodiment_names", None)
        if names is not None:  # what else the checkpoint can act as (ervla serve --embodiment NAME)
            meta["embodiments"] = list(names)
        limits = getattr(self.policy, "action_limits", None)
        clip = getattr(getattr(self.policy, "cfg", None), "clip_actions", False)
        if limits is not None:
            meta["action_limits"] = {**limits.to_dict(), "enabled": bool(clip)}
        return meta

    def _mode_metadata(self) -> dict[str, Any]:
        """The reasoning modes a request may ask for ("mode" field) and the default (the start-up mode)."""
        supported = getattr(self.policy, "supported_modes", None)
        if supported is None:  # one mode, no per-request field
            return {}
        cfg = getattr(self.policy, "cfg", None)
        return {
            "modes": {
                "field": MODE_KEY,
                "supported": list(supported),
                "default": getattr(cfg, "mode", "no_cot"),
                "max_cot_tokens": getattr(cfg, "max_cot_tokens", None),
                "stream_field": STREAM_COT_KEY,
            }
        }

    def _rtc_metadata(self) -> dict[str, Any]:
        """The real-time-chunking field a request may carry ("rtc"), for a policy that checks it."""
        if not callable(getattr(self.policy, "check_rtc", None)):
            return {}
        horizon = getattr(getattr(getattr(self.policy, "model", None), "cfg", None), "horizon", None)
        return {"rtc": {"field": RTC_KEY, "keys": ["prefix", "delay"], "max_prefix": horizon}}

    def _cot_metadata(self) -> dict[str, Any]:
        """The given-CoT field a request may carry ("cot"), for a policy trained with CoT that checks it."""
        model_cfg = getattr(getattr(self.policy, "model", None), "cfg", None)
        if not callable(getattr(self.policy, "check_cot", None)) or not getattr(model_cfg, "cot", False):
            return {}
        cfg = getattr(self.policy, "cfg", None)
        return {
            "given_cot": {
                "field": COT_KEY,
                "max_chars": MAX_COT_CHARS,
                "max_tokens": getattr(cfg, "max_cot_tokens", None),
            }
        }

    # ---- running -----------------------------------------------------------------------------------

    def serve_forever(self) -> None:
        """Block serving until interrupted (or `stop()` from another thread)."""
        asyncio.run(self._run())

    async def _run(self) -> None:
        self._loop = asyncio.get_running_loop()
        # the request workers (decode, validate, wait for the model, encode): two per connection (one whose
        # request timed out waits up to a second more), so a batch never waits for a thread; the model's own
        self._pool = concurrent.futures.ThreadPoolExecutor(
            2 * self.limits.max_connections + 2, thread_name_prefix="ervla-request"
        )
        self._batcher = Batcher(self.batch, lambda: self._active)
        try:
            await self._serve()
        finally:
            self._batcher.close()
            self._pool.shutdown(wait=False, cancel_futures=True)

    async def _serve(self) -> None:
        async with ws_server.serve(
            self._handler,
            self.host,
            self.port,
            compression=None,  # images compress poorly; latency matters more
            max_size=self.max_message_bytes,  # frames beyond it close the connection (code 1009)
            max_queue=2,  # frames buffered per connection: memory <= connections x 2 x max_size
            open_timeout=10,
            process_request=self._process_request,
            process_response=self._process_response,
            logger=_DebugChatter(logging.getLogger("websockets.server")),
            create_connection=self._connection_class(),
        ) as server:
            self._server = server
            self.port = next(iter(server.sockets)).getsockname()[1]
            logger.info("policy server listening on ws://%s:%d", self.host, self.port)
            self._ready.set()
            flusher = asyncio.create_task(self._flush_handshake_log())
            try:
                await server.serve_forever()
            finally:
                flusher.cancel()
                self._handshakes.flush()

    def _connection_class(self) -> type[ws_server.ServerConnection]:
        """websockets' connection, counted per address from the TCP accept on: one over the socket cap is
        closed before it costs more than its accept (a slowloris host holding half-open handshakes)."""
        outer = self

        class Counted(ws_server.ServerConnection):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                super().connection_made(transport)
                peer = transport.get_extra_info("peername")
                self._ervla_address = str(peer[0]) if isinstance(peer, tuple) and peer else "?"
                outer._sockets.take(self._ervla_address)
                cap = outer.limits.max_sockets_per_address
                if cap is not None and outer._sockets.held(self._ervla_address) > cap:
                    outer._handshakes.note(self._ervla_address, f"over {cap} sockets from one address")
                    transport.abort()  # connection_lost follows and gives the count back

            def connection_lost(self, exc: Exception | None) -> None:
                outer._sockets.give_back(self._ervla_address)
                super().connection_lost(exc)

        return Counted

    async def _flush_handshake_log(self) -> None:
        while True:  # the counted refusals of each window are written when it ends, not at the next one
            await asyncio.sleep(self.limits.handshake_log_s / 4)
            self._handshakes.tick()

    def start(self, timeout_s: float = 10.0) -> PolicyServer:
        """Serve from a daemon thread; returns once the port is bound (self.port is then the real one)."""
        if self._thread is not None:
            raise RuntimeError("PolicyServer.start() called twice")

        def target() -> None:
            try:
                self.serve_forever()
            except BaseException as e:  # reported by start() / stop()
                self._error = e
                self._ready.set()

        self._thread = threading.Thread(target=target, name="ervla-policy-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"policy server did not bind {self.host}:{self.port} within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start on {self.host}:{self.port}") from self._error
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Close the server (and its connections) and join the thread started by `start()`."""
        if self._loop is not None and self._server is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._server.close)
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> PolicyServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- handshake -----------------------------------------------------------------------------------

    def _process_request(self, connection: ws_server.ServerConnection, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._token is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self._token}".encode()):
                return connection.respond(
                    http.HTTPStatus.UNAUTHORIZED, "missing or wrong 'Authorization: Api-Key <token>'\n"
                )
        if self._active >= self.limits.max_connections:
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"server full ({self.limits.max_connections} connections); retry later\n",
            )
        address = address_of(connection)
        if self._over_address_cap(address):
            return connection.respond(http.HTTPStatus.TOO_MANY_REQUESTS, self._address_cap_text(address))
        return None  # continue with the websocket handshake

    def _process_response(self, connection: ws_server.ServerConnection, request: Any, response: Any) -> None:
        # every refusal passes here, ours (401, 429, 503) and websockets' (400, 426, ...), /healthz excepted
        if response.status_code != http.HTTPStatus.SWITCHING_PROTOCOLS and request.path != "/healthz":
            self._handshakes.note(
                address_of(connection), f"HTTP {response.status_code} {response.reason_phrase}"
            )

    def _over_address_cap(self, address: str) -> bool:
        cap = self.limits.max_connections_per_address
        return cap is not None and self._slots.held(address) >= cap

    def _address_cap_text(self, address: str) -> str:
        return (
            f"{address} already holds {self._slots.held(address)} connection(s), this server's cap per "
            "address (ervla serve --max-connections-per-address); close an idle client (a forgotten "
            "notebook kernel?) or wait for the idle timeout, then retry\n"
        )

    # ---- one connection -------------------------------------------------------------------------------

    async def _handler(self, ws: ws_server.ServerConnection) -> None:
        address = address_of(ws)
        if self._active >= self.limits.max_connections:  # two handshakes raced past _process_request
            self._handshakes.note(address, "server full")
            await ws.close(1013, "server full; retry later")
            return
        if self._over_address_cap(address):  # the same race, from one address
            self._handshakes.note(address, "per-address cap")
            await ws.close(1013, self._address_cap_text(address)[:120])
            return
        self._active += 1
        self._slots.take(address)
        peer = str(ws.remote_address)
        opened = False
        try:
            session = await asyncio.to_thread(_Session, self.policy, peer)
            try:
                await ws.send(msgpack_numpy.packb(self.metadata))
            except ConnectionClosed:  # gone before the metadata: a failed handshake, not a traceback
                self._handshakes.note(address, "closed before the metadata was sent")
                return
            logger.info("connection from %s", peer)
            opened = True
            while True:
                try:
                    message = await asyncio.wait_for(ws.recv(), self.limits.idle_timeout_s)
                except TimeoutError:
                    logger.info(
                        "closing the connection from %s: no request for %g s (idle timeout)",
                        peer,
                        self.limits.idle_timeout_s,
                    )
                    await ws.close(1000, "idle timeout")
                    break
                except ConnectionClosed:
                    break
                t0 = time.perf_counter()
                cancelled = threading.Event()
                early: list[concurrent.futures.Future] = []  # frames sent before the reply (a CoT)
                gate = threading.Lock()
                push = functools.partial(self._push, ws, cancelled, gate, early)
                try:
                    work = functools.partial(self._answer, session, message, t0, cancelled, push)
                    frame = await asyncio.wait_for(
                        asyncio.get_running_loop().run_in_executor(self._pool, work),
                        self.limits.request_timeout_s,
                    )
                except TimeoutError:
                    with (
                        gate
                    ):  # a CoT generated after this point is not sent: it would precede the next reply
                        cancelled.set()  # the worker skips inference if it has not started yet
                    frame = error_reply(
                        TimeoutError(
                            f"no answer within {self.limits.request_timeout_s:g} s; the server is busy"
                        )
                    )
                try:
                    for sent in early:  # this request's early frames go out before its reply
                        await asyncio.wrap_future(sent)
                    await ws.send(frame)
                except ConnectionClosed:
                    break
                session.prev_total_ms = (time.perf_counter() - t0) * 1e3
        finally:
            self._active -= 1
            self._slots.give_back(address)
            if opened:
                logger.info("connection from %s closed", peer)

    def _push(
        self,
        ws: ws_server.ServerConnection,
        cancelled: threading.Event,
        gate: threading.Lock,
        early: list[concurrent.futures.Future],
        reply: Mapping[str, Any],
    ) -> None:
        """The model thread: send `reply` now, ahead of the request's reply (which waits for it)."""
        frame = msgpack_numpy.packb(dict(reply))
        with gate:
            # at most one early frame per request: a batch that failed and is answered again one request at
            # a time generates the same (greedy) CoT twice
            if not cancelled.is_set() and not early and self._loop is not None:
                early.append(asyncio.run_coroutine_threadsafe(ws.send(frame), self._loop))

    def _answer(
        self,
        session: _Session,
        message: bytes | str,
        t0: float,
        cancelled: threading.Event,
        push: Callable[[Mapping[str, Any]], None] | None = None,
    ) -> bytes | str:
        """Worker thread: decode, validate, infer, encode; any failure becomes a bounded error frame.
        push: sends a frame ahead of the reply (a streamed CoT)."""
        try:
            reply, batch = self._reply(session, message, t0, cancelled, push)
            reply["server_timing"] = {
                "infer_ms": (time.perf_counter() - t0) * 1e3,
                "batch": batch,  # requests answered by the forward pass that answered this one
                **({"prev_total_ms": session.prev_total_ms} if session.prev_total_ms is not None else {}),
            }
            return msgpack_numpy.packb(reply)
        except Exception as e:  # the request failed, the server does not
            frame = error_reply(e, self.limits.max_error_chars)
            if isinstance(e, ValueError | TimeoutError):  # a bad observation: the message says it all
                logger.warning("request from %s refused: %s", session.peer, frame)
            else:
                logger.error("request from %s failed: %s", session.peer, frame, exc_info=True)
            return frame

    def _reply(
        self,
        session: _Session,
        message: bytes | str,
        t0: float,
        cancelled: threading.Event,
        push: Callable[[Mapping[str, Any]], None] | None = None,
    ) -> tuple[dict[str, Any], int]:
        """The reply to `message` and the size of the forward pass that answered it."""
        if isinstance(message, str):
            raise RequestError(None, "text frames are not requests; send a msgpack-numpy packed binary frame")
        try:
            request = msgpack_numpy.unpackb(message)
        except Exception as e:
            raise RequestError(None, f"the request is not valid msgpack-numpy ({_tname(e)})") from None
        if isinstance(request, Mapping) and CONTROL_KEY in request:
            control = request[CONTROL_KEY]
            if control != "reset":
                raise RequestError(
                    CONTROL_KEY, f"unknown control {_name(control)}; supported: {list(CONTROLS)}"
                )
            reset = functools.partial(reset_with_seed, session.policy, episode_seed(request))
            self._model(t0, Job(reset, cancelled=cancelled))  # in order with its inference
            return {"reset": True}, 1
        obs = validate_observation(request, self.spec, self.limits, session.views)
        mode, stream = request_options(obs, session.policy)
        on_cot = (lambda text: push({"cot": text})) if stream and push is not None else None
        if mode is None and not stream:  # the start-up mode, called as any policy is (openpi's contract)
            infer = functools.partial(session.policy.infer, obs)
        else:  # mode and CoT live in this session's episode state, never in the shared policy
            infer = functools.partial(session.policy.infer, obs, mode=mode, on_cot=on_cot)
        cot = cot_request(obs, session.policy)
        if cot is not None:  # the client's CoT: the policy acts on it instead of writing one
            infer = functools.partial(infer, cot=cot)
        rtc = rtc_request(obs, session.policy)
        if rtc is not None:  # the committed prefix of this connection's previous chunk
            infer = functools.partial(infer, rtc=rtc)
        # infer_batch takes no rtc prefix: such a request runs alone
        item = batch_item(session.policy, obs, mode, on_cot, cot) if rtc is None else None
        out, batch = self._model(t0, Job(infer, item, cancelled))
        out = check_actions(out)
        if session.views is None and (self.spec is None or not self.spec.views):
            session.views = tuple(obs["images"])  # the first served request fixes this session's cameras
        return out, batch

    def _model(self, t0: float, job: Job) -> tuple[Any, int]:
        """Worker thread: run `job` on the model's thread (batched with other connections' requests where
        it can be) and wait for it. At the request's deadline the handler sets `job.cancelled` (under the
        request's gate, so no streamed CoT follows its error reply) and a job still queued never runs;
        this wait ends a second later (the handler's reply goes first), or as soon as the job is dropped."""
        if (job.cancelled is not None and job.cancelled.is_set()) or self._batcher is None:
            raise TimeoutError("the request timed out while waiting for the model")
        future = self._batcher.submit(job)
        left = t0 + self.limits.request_timeout_s - time.perf_counter()
        try:
            return future.result(timeout=max(0.0, left) + 1.0)
        except (TimeoutError, concurrent.futures.CancelledError):
            future.cancel()  # fails once it runs: its result is then dropped
            raise TimeoutError("the request timed out while waiting for the model") from None
