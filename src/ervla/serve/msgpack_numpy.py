"""The wire format (msgpack with openpi's numpy tags) lives in the torch-free client package, `ervla_client`
(clients/ervla-client): the server imports it from there, so server and robot share it by import, not by
copy. This name stays for code written against `ervla.serve.msgpack_numpy`."""

from __future__ import annotations

from ervla_client.msgpack_numpy import Packer, Unpacker, pack_array, packb, unpack_array, unpackb

__all__ = ["Packer", "Unpacker", "pack_array", "packb", "unpack_array", "unpackb"]
