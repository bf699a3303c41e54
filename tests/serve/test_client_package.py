"""ervla-client (clients/ervla-client) installs on a robot computer without torch, and the server shares
its wire format with it by import, not by copy (issue 25 item 3)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CLIENT = ROOT / "clients" / "ervla-client"
ALLOWED = {"numpy", "msgpack", "websockets", "ervla_client"}  # besides the standard library


def test_the_client_imports_only_numpy_msgpack_and_websockets():
    found = set()
    for path in sorted((CLIENT / "src" / "ervla_client").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.add(node.module.split(".")[0])
    assert found - ALLOWED - set(sys.stdlib_module_names) == set()
    deps = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert sorted(d.split(">")[0].split("=")[0] for d in deps) == ["msgpack", "numpy", "websockets"]


def test_importing_the_client_loads_neither_torch_nor_ervla():
    code = (
        "import sys, ervla_client, ervla_client.executor, ervla_client.websocket_client_policy\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'ervla', 'transformers'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_libero_plus_driver_starts_as_a_file_with_the_client_on_its_path():
    """plus_client.py runs as a file in LIBERO-Plus's own environment: its imports at start (numpy and the
    client package, nothing else of ervla) resolve with the environment plus.run_client gives it."""
    from ervla.eval.libero import plus, plus_client

    env = plus.client_env()
    assert env["PYTHONPATH"].split(os.pathsep)[0] == str((CLIENT / "src").resolve())
    out = subprocess.run([sys.executable, plus_client.__file__, "--help"], env=env, capture_output=True,
                         text=True, check=True, cwd=CLIENT)  # fmt: skip
    assert "--suite" in out.stdout


def test_the_server_speaks_the_clients_wire_format_by_import():
    import ervla_client
    from ervla.eval.libero import plus_client
    from ervla.serve import msgpack_numpy, server

    assert msgpack_numpy.packb is ervla_client.msgpack_numpy.packb
    assert server.msgpack_numpy is ervla_client.msgpack_numpy
    assert server.CONTROL_KEY is ervla_client.CONTROL_KEY
    assert plus_client.WebsocketClientPolicy is ervla_client.WebsocketClientPolicy  # no copy of its own
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.int64(3)}
    y = ervla_client.msgpack_numpy.unpackb(msgpack_numpy.packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["s"] == 3 and y["s"].dtype == np.int64
