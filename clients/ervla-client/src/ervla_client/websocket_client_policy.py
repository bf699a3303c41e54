"""A thin synchronous websocket client with openpi-client's `WebsocketClientPolicy` interface.

    policy = WebsocketClientPolicy("localhost", 8000)
    out = policy.infer({"images": {...}, "instruction": "...", "state": state})   # out["actions"] (T, D)
    policy.reset()          # on an ervla server; a no-op on a server that does not advertise "reset"
    out = policy.infer({**obs, "mode": "/cot"}, on_cot=print)  # an ervla server: the CoT first, then this
Works against an ervla `PolicyServer` or an openpi `WebsocketPolicyServer`. Each connection is its own
session on an ervla server: `reset()` restarts only this client's episode. With a server token, pass
`api_key=` (or set $ERVLA_SERVE_TOKEN). A connection the server closed after its idle timeout is opened
again on the next request (a new session). Execute chunks with `ervla_client.executor.ChunkExecutor`.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable

from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from ervla_client import msgpack_numpy
from ervla_client.protocol import CONTROL_KEY, RTC_KEY, STREAM_COT_KEY

logger = logging.getLogger(__name__)


class ServeError(RuntimeError):
    """The server refused or failed a request; `field` names the offending observation key (or None)."""

    def __init__(self, message: str, field: str | None = None, kind: str | None = None):
        super().__init__(message)
        self.field = field
        self.kind = kind


class RefusedError(InvalidStatus):
    """The server answered the handshake with an HTTP error (401 token, 429 per-address cap, 503 full); the
    message says what the server said. An `InvalidStatus`, as openpi-client would raise."""

    def __str__(self) -> str:
        body = (self.response.body or b"").decode("utf-8", "replace").strip()
        return f"{super().__str__()}: {body[:300]}" if body else super().__str__()


class WebsocketClientPolicy:
    """`infer(obs) -> dict`, `reset()`, `get_server_metadata()` over one websocket connection."""

    def __init__(
        self,
        host: str = "localhost",
        port: int | None = 8000,
        connect_timeout_s: float | None = 60.0,  # retry a refused connection this long (None = forever)
        api_key: str
        | None = None,  # sent as "Authorization: Api-Key ..." (openpi's header); else $ERVLA_SERVE_TOKEN
    ):
        self._uri = host if host.startswith(("ws://", "wss://")) else f"ws://{host}"
        if port is not None:
            self._uri += f":{port}"
        api_key = api_key or os.environ.get("ERVLA_SERVE_TOKEN") or None
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._connect_timeout_s = connect_timeout_s
        self._ws, self._metadata = self._connect(connect_timeout_s)

    def _connect(self, timeout_s: float | None) -> tuple[ClientConnection, dict]:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        logger.info("waiting for server at %s", self._uri)
        while True:
            try:
                ws = connect(
                    self._uri, compression=None, max_size=None, additional_headers=self._headers, legacy=True
                )
                break
            except InvalidStatus as e:  # refused by the server, not absent: retrying would not help
                raise RefusedError(e.response) from None
            except (ConnectionRefusedError, TimeoutError, OSError) as e:
                if deadline is not None and time.monotonic() > deadline:
                    raise ConnectionError(
                        f"no policy server at {self._uri} after {timeout_s} s ({e}); start one with "
                        "`ervla serve --checkpoint PATH` or check host and port"
                    ) from e
                time.sleep(0.5)
        metadata = msgpack_numpy.unpackb(ws.recv())
        return ws, metadata

    def get_server_metadata(self) -> dict:
        return self._metadata

    def infer(self, obs: dict, on_cot: Callable[[str], None] | None = None, rtc: dict | None = None) -> dict:
        """Send one observation; returns the server's reply ("actions", "cot", "timing", "server_timing").

        On an ervla server obs may carry "mode" ("/no_cot", "/cot", "refresh=k"; see the metadata's
        "modes"). on_cot: ask the server to stream the CoT (obs gets "stream_cot": True) and call
        on_cot(text) as soon as it arrives, before the actions (only when a CoT is generated: every /cot
        request, every k-th refresh=k one). rtc: {"prefix": (P, D), "delay": d}, real-time chunking
        (sent as the observation's "rtc" field; `ChunkExecutor(mode="rtc")` passes it)."""
        if rtc is not None:
            obs = {**obs, RTC_KEY: rtc}
        if on_cot is None:
            return self._request(obs)
        return self._request({**obs, STREAM_COT_KEY: True}, on_cot)

    def reset(self, episode_seed: int | None = None) -> None:
        """Reset this session's episode (CoT cache, refresh counter, noise seed) on the server; a no-op if
        the server has no reset control (an openpi server). episode_seed (an int in [0, 2**63)) gives the
        episode its own flow noise, as an in-process evaluation seeds each episode; None restarts the
        server policy's seed, so every episode draws the same noise."""
        if "reset" in self._metadata.get("controls", ()):
            request: dict = {CONTROL_KEY: "reset"}
            if episode_seed is not None:
                request["episode_seed"] = int(episode_seed)
            self._request(request)

    def _request(self, payload: dict, on_cot: Callable[[str], None] | None = None) -> dict:
        frame = msgpack_numpy.packb(payload)
        try:
            self._ws.send(frame)
            response = self._ws.recv()
        except ConnectionClosed as e:
            if e.rcvd is None or e.rcvd.reason != "idle timeout":
                raise
            # an ervla server closes a connection silent past its idle timeout (ervla serve
            # --idle-timeout-s) to free the slot: a robot that paused that long connects again
            logger.warning(
                "the server closed this connection after its idle timeout; reconnecting (a new session: "
                "this episode's CoT cache and refresh counter start over)"
            )
            self._ws, self._metadata = self._connect(self._connect_timeout_s)
            self._ws.send(frame)
            response = self._ws.recv()
        reply = _decode(response)
        if on_cot is not None and isinstance(reply, dict) and "actions" not in reply and "cot" in reply:
            on_cot(reply["cot"])  # a streamed CoT: the reply (or its error) is the next frame
            reply = _decode(self._ws.recv())
        return reply

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> WebsocketClientPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _decode(response: bytes | str) -> dict:
    """A reply frame: the unpacked map, or the server's error text frame raised as `ServeError`."""
    if isinstance(response, str):
        try:
            err = json.loads(response)["error"]
        except (ValueError, KeyError, TypeError):
            raise ServeError(f"error in policy server:\n{response}") from None  # openpi's traceback text
        raise ServeError(err.get("message", response), field=err.get("field"), kind=err.get("type"))
    return msgpack_numpy.unpackb(response)
