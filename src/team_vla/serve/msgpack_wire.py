"""openpi's msgpack framing of numpy arrays, read defensively (our own code).

Facts from ``openpi-client`` 0.1.2 ``msgpack_numpy.py`` (read, not copied): a frame is one
msgpack value; an array is the map ``{b"__ndarray__": True, b"data": <bin: C-order bytes>,
b"dtype": <str: numpy's descr, e.g. "<f4" or "|u1">, b"shape": <array of ints>}``, a numpy
scalar ``{b"__npgeneric__": True, b"data": <the value>, b"dtype": <str>}``; the keys are msgpack
bin (Python bytes), the observation's own keys str.

Where openpi's decoder calls ``np.ndarray(buffer=data, dtype=np.dtype(client_text),
shape=client_shape)`` (any dtype numpy parses, objects and structured types included; any
shape that fits in the buffer, a buffer of the wrong size read in part), this one admits
numbers and bools only (:func:`~team_vla.serve.wire.parse_dtype`), checks that the data holds
exactly the shape's bytes, bounds the shape's axes and the nesting, refuses msgpack
extension types, and names the field of every violation (:class:`RequestError`).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from team_vla.serve.wire import RequestError, parse_dtype

NDARRAY = b"__ndarray__"
NPGENERIC = b"__npgeneric__"
_ARRAY_KEYS = frozenset({NDARRAY, b"data", b"dtype", b"shape"})
_GENERIC_KEYS = frozenset({NPGENERIC, b"data", b"dtype"})
MAX_AXES = 8
MAX_DEPTH = 16  # maps and arrays inside one another in an observation
MAX_ITEMS = 4096  # entries of one msgpack map or array (an array's bytes travel as one bin)


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"cannot send an array of dtype {obj.dtype} (numbers and bools only)")
        a = np.ascontiguousarray(obj)
        return {NDARRAY: True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": list(a.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in "biuf":
            raise TypeError(f"cannot send a numpy scalar of dtype {obj.dtype}")
        return {NPGENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__}")


def pack(value: Any) -> bytes:
    """``value`` as one frame, arrays and numpy scalars in openpi's maps (its client reads it)."""
    return msgpack.packb(value, default=_pack_default, use_bin_type=True)


def unpack(frame: bytes, max_bytes: int) -> Any:
    """One client frame as Python values with numpy arrays; :class:`RequestError` (field
    ``frame``, or the key path of the offending value) for anything else."""
    if len(frame) > max_bytes:
        raise RequestError("frame", f"{len(frame)} bytes is over the limit of {max_bytes} bytes", status=413)
    try:
        value = msgpack.unpackb(frame, raw=False, strict_map_key=True, use_list=True,
                                max_array_len=MAX_ITEMS, max_map_len=MAX_ITEMS, max_ext_len=0,
                                ext_hook=_no_ext, timestamp=0)
    except RequestError:
        raise
    except msgpack.ExtraData as e:
        raise RequestError("frame", "more than one msgpack value in the frame") from e
    except RecursionError as e:
        raise RequestError("frame", "msgpack nested too deeply") from e
    except (ValueError, msgpack.UnpackException) as e:  # malformed, truncated, over a limit, non-str keys
        raise RequestError("frame", f"not a valid msgpack value ({_short(e)})") from e
    return _arrays(value, "frame", 0)


def _no_ext(code: int, data: bytes) -> Any:
    raise RequestError("frame", f"msgpack extension type {code} is not part of the protocol")


def _short(e: Exception) -> str:
    return str(e)[:120] or type(e).__name__


def _name(key: Any) -> str:
    return key if isinstance(key, str) else repr(key)


def _arrays(value: Any, field: str, depth: int) -> Any:
    """``value`` with openpi's array and scalar maps decoded (checked), nesting bounded."""
    if depth > MAX_DEPTH:
        raise RequestError(field, f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, dict):
        if NDARRAY in value:
            return _ndarray(value, field)
        if NPGENERIC in value:
            return _npgeneric(value, field)
        return {k: _arrays(v, _name(k) if field == "frame" else f"{field}.{_name(k)}", depth + 1)
                for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v, field, depth + 1) for v in value]
    return value


def _ndarray(obj: dict, field: str) -> np.ndarray:
    extra = set(obj) - _ARRAY_KEYS
    if extra:
        raise RequestError(field, f"an encoded array holds {sorted(map(repr, _ARRAY_KEYS))}, not {sorted(map(repr, extra))}")
    data, dtype_text, shape = obj.get(b"data"), obj.get(b"dtype"), obj.get(b"shape")
    if obj[NDARRAY] is not True or not isinstance(data, bytes) or not isinstance(dtype_text, str) \
            or not isinstance(shape, list):
        raise RequestError(field, "an encoded array needs __ndarray__ true, data (bin), dtype (str) and shape (array)")
    dtype = parse_dtype(dtype_text, field)
    if len(shape) > MAX_AXES or not all(type(n) is int and n >= 0 for n in shape):
        raise RequestError(field, f"shape must be at most {MAX_AXES} non-negative ints, got {shape!r}"[:200])
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise RequestError(field, f"array data holds {len(data)} bytes, shape {shape} of {dtype_text} needs {expected}")
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as e:  # e.g. [0, 2**62]: zero bytes, but no such array
        raise RequestError(field, f"shape {shape} is not a possible array ({_short(e)})") from e


def _npgeneric(obj: dict, field: str) -> np.generic:
    extra = set(obj) - _GENERIC_KEYS
    data, dtype_text = obj.get(b"data"), obj.get(b"dtype")
    if extra or obj[NPGENERIC] is not True or not isinstance(dtype_text, str) \
            or not isinstance(data, (bool, int, float)):
        raise RequestError(field, "an encoded numpy scalar needs __npgeneric__ true, data (a number) and dtype (str)")
    dtype = parse_dtype(dtype_text, field)
    if dtype.kind == "b" and isinstance(data, bool):
        return np.bool_(data)
    if dtype.kind in "iu" and type(data) is int and np.iinfo(dtype).min <= data <= np.iinfo(dtype).max:
        return dtype.type(data)
    if dtype.kind == "f" and type(data) in (int, float):
        with np.errstate(over="ignore"):
            return dtype.type(data)
    raise RequestError(field, f"{data!r} is not a {dtype} value"[:160])
