"""ervla-client: what a robot computer needs to drive an `ervla serve` policy server (or an openpi one),
with numpy, msgpack and websockets only, no torch:

    from ervla_client import ChunkExecutor, WebsocketClientPolicy

    policy = WebsocketClientPolicy("localhost", 8000)
    ex = ChunkExecutor(lambda obs: policy.infer(obs)["actions"], mode="broker", execute_steps=5)

The server imports its wire format from here (`msgpack_numpy`, `protocol`), so the two cannot drift.
"""

from __future__ import annotations

from ervla_client import msgpack_numpy
from ervla_client.executor import EXEC_MODES, ChunkExecutor, policy_chunk_fn
from ervla_client.protocol import CONTROL_KEY
from ervla_client.websocket_client_policy import ServeError, WebsocketClientPolicy

__version__ = "0.1.0"
__all__ = [
    "CONTROL_KEY",
    "EXEC_MODES",
    "ChunkExecutor",
    "ServeError",
    "WebsocketClientPolicy",
    "msgpack_numpy",
    "policy_chunk_fn",
]
