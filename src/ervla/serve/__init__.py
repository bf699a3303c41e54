"""Websocket policy server and thin client, wire-compatible with openpi-client (msgpack-numpy frames),
and the robot-side chunk executor (`ChunkExecutor`: broker, temporal ensembling, async re-query)."""

from ervla.serve.client import ServeError, WebsocketClientPolicy
from ervla.serve.executor import ChunkExecutor, policy_chunk_fn
from ervla.serve.server import PolicyServer, RequestError, validate_observation

__all__ = [
    "ChunkExecutor",
    "PolicyServer",
    "RequestError",
    "ServeError",
    "WebsocketClientPolicy",
    "policy_chunk_fn",
    "validate_observation",
]
