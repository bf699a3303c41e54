"""Websocket policy server and thin client, wire-compatible with openpi-client (msgpack-numpy frames),
and the robot-side chunk executor (`ChunkExecutor`: broker, temporal ensembling, async re-query)."""

from ervla.serve.server import PolicyServer, RequestError, validate_observation
from ervla_client import ChunkExecutor, ServeError, WebsocketClientPolicy, policy_chunk_fn

__all__ = [
    "ChunkExecutor",
    "PolicyServer",
    "RequestError",
    "ServeError",
    "WebsocketClientPolicy",
    "policy_chunk_fn",
    "validate_observation",
]
