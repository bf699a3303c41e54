"""The robot-side chunk executor (broker, temporal ensembling, async re-query) lives in the torch-free
client package, `ervla_client.executor` (clients/ervla-client); this name stays for code written against
`ervla.serve.executor`."""

from __future__ import annotations

from ervla_client.executor import EXEC_MODES, ChunkExecutor, ExecMode, as_chunk, policy_chunk_fn

__all__ = ["EXEC_MODES", "ChunkExecutor", "ExecMode", "as_chunk", "policy_chunk_fn"]
