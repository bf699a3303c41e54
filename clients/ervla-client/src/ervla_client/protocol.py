"""What client and server agree on besides msgpack-numpy frames (openpi's protocol: the server sends its
metadata on connect, then one reply per request; errors travel as a text frame)."""

from __future__ import annotations

CONTROL_KEY = "__control__"  # key of a control request ({"__control__": "reset"})
