"""msgpack with numpy arrays, wire-compatible with openpi-client's `msgpack_numpy`.

An array travels as the map {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}
and a numpy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}, so an openpi client
and an ervla server (or the reverse) understand each other. Nothing is ever pickled: object, void
(structured) and other non-plain dtypes are refused on both ends.
"""

from __future__ import annotations

import functools
from typing import Any

import msgpack
import numpy as np

# dtype kinds that are plain bytes + dtype string: bool, ints, uints, floats, complex, bytes, unicode,
# datetime and timedelta. "O" (object) would need pickle and "V" (void / structured) has no safe string form.
_PLAIN_KINDS = frozenset("biufcSUmM")


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind not in _PLAIN_KINDS or dtype.hasobject:
        raise ValueError(
            f"{where}: numpy dtype {dtype!r} (kind {dtype.kind!r}) cannot be sent; only plain numeric, bool "
            "and string dtypes are supported (object and structured arrays would need pickle) - convert it, "
            "e.g. with np.asarray(x, dtype=np.float32)"
        )


def pack_array(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars -> tagged maps; anything else is an error."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "pack")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "pack")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot msgpack a {type(obj).__module__}.{type(obj).__qualname__}; send numpy arrays, numbers, "
        "strings, bytes, lists and dicts"
    )


def unpack_array(obj: dict) -> Any:
    """msgpack `object_hook`: tagged maps -> numpy arrays / scalars; other maps are returned as they are."""
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype, "unpack")
        shape = tuple(obj[b"shape"])
        data = obj[b"data"]
        expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(data) != expected:
            raise ValueError(
                f"unpack: ndarray of shape {shape} and dtype {dtype.str} needs {expected} bytes, "
                f"got {len(data)}"
            )
        # copy: a writable array that owns its memory, not a read-only view of the message buffer
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if b"__npgeneric__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype, "unpack")
        return dtype.type(obj[b"data"])
    return obj


Packer = functools.partial(msgpack.Packer, default=pack_array)
packb = functools.partial(msgpack.packb, default=pack_array)
Unpacker = functools.partial(msgpack.Unpacker, object_hook=unpack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)
