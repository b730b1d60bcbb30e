"""The wire format of ``POST /act``, as the official OpenVLA-OFT ``deploy.py`` speaks it.

Facts taken from the official server and the ``json-numpy`` library (our own code):

* A request is a JSON object with ``full_image``, ``wrist_image`` (uint8 H x W x 3),
  ``state`` (the raw robot state) and ``instruction`` (str). Arrays are encoded the
  ``json-numpy`` way: ``{"__numpy__": <base64 of the C-order bytes>, "dtype": "<f8",
  "shape": [...]}`` (every published json-numpy release, 1.0.1 to 2.1.1, uses that key;
  the older recipe key ``"__ndarray__"`` with the same fields is accepted too). Plain
  nested JSON lists are accepted as well.
* Or the whole payload is *double-encoded*: ``{"encoded": "<the payload as a JSON
  string>"}`` and nothing else, for clients without json-numpy.
* The answer is the action chunk as a list of ``NUM_ACTIONS_CHUNK`` arrays of
  ``ACTION_DIM`` floats, each json-numpy encoded; for a double-encoded request the same
  JSON text is sent back as one JSON string.

Extensions (ignored by the official client, which never sends them): ``episode`` (a str
or int id), ``reset`` (bool), ``unnorm_key`` (str) and ``image_mode`` (``"prepared"``: the
official client's 224 x 224 frames, already rotated and resized; ``"raw"``: frames as the
LIBERO env renders them). A key that is neither the payload's nor an extension is refused
(a misspelt ``"epsiode"`` would otherwise make every frame a fresh episode). Every
violation is a :class:`RequestError` naming the field, turned into a 4xx by the app.
"""

from __future__ import annotations

import base64
import binascii
import difflib
import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

NUMPY_KEY = "__numpy__"  # what json-numpy writes and reads
LEGACY_KEY = "__ndarray__"  # the older recipe's key, same fields; accepted on input
ENCODED_KEY = "encoded"
IMAGE_KEYS = ("full_image", "wrist_image")
MAX_EPISODE_ID = 128
MAX_INSTRUCTION = 2048
MAX_SIDE = 4096  # pixels per image side
MAX_INT_DIGITS = 40  # a JSON integer longer than this is refused (Python's int() limit is 4300)
#: a body whose arrays are nested JSON lists (not json-numpy) may be at most this big: such
#: text costs ~20x more to parse than its base64 (a 13.8 MiB one took 6 s)
MAX_LIST_BODY = 4 * 2**20
_LIST_BRACKETS = 4096  # more '[' or ',' than this: the body carries nested-list arrays
_MAX_LIST_AXES = 3
_MAX_CHANNELS = 4
IMAGE_MODES = ("prepared", "raw")
#: the official OFT payload's keys beside its camera views (``full_image``, ``wrist_image``)
OFT_KEYS = ("state", "instruction")
#: our keys beside the official payload's
EXTENSION_KEYS = ("episode", "reset", "unnorm_key", "image_mode")
#: dtypes an encoded array may carry (numbers and bools only: no objects, no strings)
_ALLOWED_KINDS = frozenset("biuf")
#: what a dtype text may look like before numpy is asked: a byte order and a type code or a
#: plain name (``"|u1"``, ``"<f8"``, ``"uint8"``, ``"float32"``, ``"bool"``, ``"?"``)
_DTYPE_TEXT = re.compile(r"[<>|=]?[A-Za-z?][A-Za-z0-9]{0,15}")
_MAX_DTYPE_TEXT = 16


def _printable(text: str) -> str:
    """``text`` with lone surrogates escaped, so that it can be written as UTF-8 JSON."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


class RequestError(ValueError):
    """A bad request: HTTP ``status``, the offending ``field`` and a message naming it."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        field, message = _printable(field), _printable(message)  # they may quote the client's text
        super().__init__(f"{field}: {message}")
        self.field, self.message, self.status = field, message, status

    def as_json(self) -> dict[str, Any]:
        return {"error": self.message, "field": self.field}


# ---------------------------------------------------------------------- arrays
def encode_array(arr: np.ndarray, key: str = NUMPY_KEY) -> dict[str, Any]:
    """``arr`` as a json-numpy object (little-endian descr such as ``"<f8"``, C-order bytes)."""
    a = np.ascontiguousarray(arr)
    return {key: base64.b64encode(a.tobytes()).decode("ascii"), "dtype": a.dtype.str, "shape": list(a.shape)}


def parse_dtype(text: str, field: str) -> np.dtype:
    """The number dtype ``text`` names (``"|u1"``, ``"<f8"``, ``"bool"``...), or a
    :class:`RequestError` naming the field. ``np.dtype`` raises TypeError, ValueError,
    SyntaxError or UnicodeEncodeError on hostile text (``"(-1,)u1"``, ``"u1,,"``, ``"\\ud800"``)
    and builds a subarray type from ``"(1000000000000,)u1"``: only short plain names are asked."""
    if len(text) > _MAX_DTYPE_TEXT or not _DTYPE_TEXT.fullmatch(text):
        raise RequestError(field, f"dtype {_printable(text[:40])!r} is not a number type (expected e.g. '|u1' or '<f8')")
    try:
        dtype = np.dtype(text)
    except (TypeError, ValueError, SyntaxError, UnicodeError) as e:
        raise RequestError(field, f"unknown dtype {text!r}") from e
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise RequestError(field, f"dtype {text!r} is not a number type (expected e.g. '|u1' or '<f8')")
    return dtype


def _decode_array(obj: dict[str, Any], field: str, key: str) -> np.ndarray:
    data, dtype_text, shape = obj.get(key), obj.get("dtype"), obj.get("shape")
    if not isinstance(data, str) or not isinstance(dtype_text, str) or not isinstance(shape, list):
        raise RequestError(field, f"an encoded array needs {key!r} (base64 str), 'dtype' (str) and 'shape' (list)")
    dtype = parse_dtype(dtype_text, field)
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape) or len(shape) > 8:
        raise RequestError(field, f"shape must be a list of at most 8 non-negative ints, got {shape!r}")
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as e:
        raise RequestError(field, "array data is not valid base64") from e
    expected = math.prod(shape) * dtype.itemsize
    if len(raw) != expected:
        raise RequestError(field, f"array data holds {len(raw)} bytes, shape {shape} of {dtype_text} needs {expected}")
    try:
        return np.frombuffer(raw, dtype=dtype).reshape(shape)
    except ValueError as e:  # e.g. [0, 2**62]: zero bytes, but no such array
        raise RequestError(field, f"shape {shape} is not a possible array ({e})") from e


def decode_arrays(value: Any, field: str = "body") -> tuple[Any, str | None]:
    """Replace every encoded array in a parsed JSON value by a numpy array.

    Returns ``(value, key)`` where ``key`` is the array key the client used (to answer in
    kind), or None if it sent no encoded array.
    """
    used: list[str] = []

    def walk(v: Any, name: str) -> Any:
        if isinstance(v, dict):
            for key in (NUMPY_KEY, LEGACY_KEY):
                if key in v:
                    used.append(key)
                    return _decode_array(v, name, key)
            return {k: walk(x, k if name == "body" else f"{name}.{k}") for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x, name) for x in v]
        return v

    out = walk(value, field)
    return out, (used[0] if used else None)


# ---------------------------------------------------------------------- requests
class _LongInt:
    """A JSON integer of more than :data:`MAX_INT_DIGITS` digits, kept as its length only, so
    the field that holds it can refuse it by name (``int()`` of 5,000 digits raises)."""

    def __init__(self, digits: str) -> None:
        self.digits = len(digits.lstrip("-"))

    def __repr__(self) -> str:
        return f"<an integer of {self.digits} digits>"


def _parse_int(text: str) -> int | _LongInt:
    return int(text) if len(text) <= MAX_INT_DIGITS else _LongInt(text)


def _loads(text: str | bytes) -> Any:
    return json.loads(text, parse_int=_parse_int)


def _text(value: str, field: str) -> str:
    """``value`` if it is valid Unicode (a lone surrogate such as ``"\\ud800"`` is not)."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as e:
        raise RequestError(field, f"not valid Unicode text (character {e.start} is a lone surrogate)") from e
    return value


@dataclass(frozen=True)
class ActRequest:
    """One validated ``/act`` request."""

    images: tuple[np.ndarray, ...]  # uint8 (H, W, 3), in IMAGE_KEYS order
    state: np.ndarray  # float64 (proprio_dim,)
    instruction: str
    episode: str | int | None = None  # an int id and its digits as a str are two episodes
    reset: bool = False
    unnorm_key: str | None = None
    double_encoded: bool = False
    array_key: str = NUMPY_KEY  # answer with the key the client used
    image_mode: str | None = None  # None: the server's default mode
    observe: bool = False  # ``POST /observe``: an executed env step's frames, no action wanted


def image_pixels(value: Any, field: str) -> np.ndarray:
    """A uint8 array from an encoded array or nested lists of 0..255 (any number of axes:
    each payload checks its own layout), each side at most :data:`MAX_SIDE`."""
    if value is None:
        raise RequestError(field, "missing (a uint8 H x W x 3 camera frame)")
    if isinstance(value, np.ndarray):
        arr = value
        if arr.dtype != np.uint8:
            raise RequestError(field, f"dtype must be uint8 (raw 0..255 pixels), got {arr.dtype}")
    elif isinstance(value, list):
        arr = _list_image(value, field)
    else:
        raise RequestError(field, f"expected an encoded uint8 array or nested lists, got {type(value).__name__}")
    if arr.ndim >= 2 and not (1 <= arr.shape[0] <= MAX_SIDE and 1 <= arr.shape[1] <= MAX_SIDE):
        raise RequestError(field, f"height and width must be in 1..{MAX_SIDE}, got {tuple(arr.shape)}")
    return arr


def _list_shape(value: list, field: str) -> tuple[int, ...]:
    """The shape nested lists claim (their first elements, down to a non-list), checked
    against the bounds before anything is converted: at most 3 axes, height and width in
    1..MAX_SIDE, channels at most 4."""
    shape, v = [], value
    while isinstance(v, list):
        shape.append(len(v))
        if len(shape) > _MAX_LIST_AXES:
            raise RequestError(field, f"nested lists deeper than {_MAX_LIST_AXES} axes (an image is H x W x 3)")
        if not v:
            break
        v = v[0]
    bounds = (MAX_SIDE, MAX_SIDE, _MAX_CHANNELS)
    if any(not 1 <= n <= bound for n, bound in zip(shape, bounds)):
        raise RequestError(field, f"nested lists of shape {tuple(shape)}: height and width must be in 1..{MAX_SIDE}, "
                                  f"channels in 1..{_MAX_CHANNELS}")
    return tuple(shape)


def _list_image(value: list, field: str) -> np.ndarray:
    """A uint8 array from nested lists of JSON integers in 0..255, its shape bounded before any
    conversion and every element's type checked: JSON ``true``/``false`` (Python bools) and
    floats are refused, not turned into pixels 1/0."""
    shape = _list_shape(value, field)

    def rows(v: list, depth: int) -> None:  # rectangular, lists above the leaves, ints at them
        if len(v) != shape[depth]:
            raise RequestError(field, f"nested lists must form a rectangular array of shape {shape}: axis {depth} "
                                      f"has a length {len(v)}")
        if depth + 1 < len(shape):
            for x in v:
                if not isinstance(x, list):
                    raise RequestError(field, f"nested lists must form a rectangular array of shape {shape}: found "
                                              f"a {type(x).__name__} at axis {depth + 1}")
                rows(x, depth + 1)
        elif not all(type(x) is int and 0 <= x <= 255 for x in v):
            bad = next(x for x in v if not (type(x) is int and 0 <= x <= 255))
            what = "a JSON boolean" if isinstance(bad, bool) else f"{type(bad).__name__} {bad!r}"[:60]
            raise RequestError(field, f"a list image must hold integers in 0..255, found {what}")

    rows(value, 0)
    return np.asarray(value, dtype=np.uint8)


def _image(value: Any, field: str) -> np.ndarray:
    arr = image_pixels(value, field)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise RequestError(field, f"shape must be (H, W, 3), got {tuple(arr.shape)}")
    return arr


def _state(value: Any, dim: int) -> np.ndarray:
    field = "state"
    if value is None:
        raise RequestError(field, f"missing (the raw robot state, {dim} floats)")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise RequestError(field, f"dtype must be a float type, got {value.dtype}")
        arr = value.astype(np.float64)
    elif isinstance(value, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        arr = np.asarray(value, dtype=np.float64)
    else:
        raise RequestError(field, f"expected {dim} numbers (encoded array or list), got {type(value).__name__}")
    arr = arr.reshape(-1) if arr.ndim == 2 and arr.shape[0] == 1 else arr
    if arr.shape != (dim,):
        raise RequestError(field, f"shape must be ({dim},), got {tuple(arr.shape)}: the served model takes a "
                                  f"{dim}-dim state" + (" (LIBERO: eef position 3, axis-angle 3, gripper qpos 2)" if dim == 8 else ""))
    if not np.all(np.isfinite(arr)):
        raise RequestError(field, f"values must be finite, got {arr.tolist()}")
    return arr


def _check_layout(payload: dict[str, Any], num_images: int, proprio_dim: int) -> None:
    """Camera keys this model does not take (ALOHA's ``left_wrist_image``, ...) are a 422 naming
    what it takes: the official server would feed every key holding "wrist" to the model."""
    taken = IMAGE_KEYS[:num_images]
    for key in payload:
        if key not in taken and key not in EXTENSION_KEYS and ("image" in key or "wrist" in key):
            raise RequestError(key, f"this server's model takes {num_images} camera view(s), "
                                    f"{' and '.join(taken)}, and a {proprio_dim}-dim state; it has no {key!r} "
                                    "(a payload of another robot layout, e.g. ALOHA's, needs a model trained on it)")


def check_keys(payload: dict[str, Any], allowed: tuple[str, ...], payload_name: str) -> None:
    """Every key of ``payload`` is one of ``allowed``: an unknown key is a 422 naming it (a
    misspelt ``"epsiode"`` or ``"unorm_key"`` ignored would be a silently wrong answer), with
    the closest known key as a hint."""
    for key in payload:
        if key not in allowed:
            close = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise RequestError(key, f"not a field of the {payload_name} payload{hint}: expected {list(allowed)}")


def _check_list_body(body: bytes) -> None:
    """A big body of nested-list arrays is refused before it is parsed: its '[' count or, for
    one flat list (``[0] * 7_500_000`` has one '['), its ',' count gives it away (a json-numpy
    body has a handful of each: its arrays are base64 strings)."""
    if len(body) > MAX_LIST_BODY and (body.count(b"[") > _LIST_BRACKETS or body.count(b",") > _LIST_BRACKETS):
        raise RequestError("body", f"{len(body)} bytes of nested-list arrays: such bodies are limited to "
                                   f"{MAX_LIST_BODY} bytes; send the arrays json-numpy encoded", status=413)


def load_payload(body: bytes) -> tuple[dict[str, Any], bool]:
    """The JSON object a body carries (unwrapped when double-encoded) and whether it was.
    Raises :class:`RequestError` (400 for what is not JSON, 422 for a wrong envelope)."""
    _check_list_body(body)
    try:
        payload = _loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RequestError("body", f"malformed JSON ({e})", status=400) from e
    except RecursionError as e:
        raise RequestError("body", "JSON nested too deeply", status=400) from e
    if not isinstance(payload, dict):
        raise RequestError("body", f"expected a JSON object, got {type(payload).__name__}", status=400)
    double = ENCODED_KEY in payload
    if double:
        if len(payload) != 1:
            others = sorted(k for k in payload if k != ENCODED_KEY)
            raise RequestError(ENCODED_KEY, f"a double-encoded payload holds only 'encoded', got also {others}")
        inner = payload[ENCODED_KEY]
        if not isinstance(inner, str):
            raise RequestError(ENCODED_KEY, f"expected the payload as a JSON string, got {type(inner).__name__}")
        _check_list_body(_text(inner, ENCODED_KEY).encode("utf-8"))
        try:
            payload = _loads(inner)
        except json.JSONDecodeError as e:
            raise RequestError(ENCODED_KEY, f"malformed JSON inside 'encoded' ({e})", status=400) from e
        except RecursionError as e:
            raise RequestError(ENCODED_KEY, "JSON nested too deeply", status=400) from e
        if not isinstance(payload, dict):
            raise RequestError(ENCODED_KEY, f"expected a JSON object inside, got {type(payload).__name__}")
    for key in payload:
        _text(key, "body")
    return payload, double


def decode_payload(payload: dict[str, Any]) -> tuple[dict[str, Any], str | None]:
    """:func:`decode_arrays` on a whole payload (a 400 when nested too deeply)."""
    try:
        return decode_arrays(payload)
    except RecursionError as e:
        raise RequestError("body", "JSON nested too deeply", status=400) from e


def has_visible_text(text: str) -> bool:
    """Whether ``text`` holds a character that shows: ``"\\x00"``, ``"\\u200b"`` (zero width)
    or spaces alone are no task (Python's ``isprintable`` is false for control and format
    characters, ``isspace`` true for every space)."""
    return any(ch.isprintable() and not ch.isspace() for ch in text)


def read_instruction(payload: dict[str, Any]) -> str:
    instruction = payload.get("instruction")
    if isinstance(instruction, str) and instruction.strip() and not has_visible_text(instruction):
        raise RequestError("instruction", "holds only control, format (zero-width) or space characters: expected "
                                          "a task text")
    if not isinstance(instruction, str) or not instruction.strip():
        got = "missing" if instruction is None else f"got {type(instruction).__name__} {instruction!r}"[:80]
        raise RequestError("instruction", f"expected a non-empty task text (str); {got}")
    if len(_text(instruction, "instruction")) > MAX_INSTRUCTION:
        raise RequestError("instruction", f"at most {MAX_INSTRUCTION} characters, got {len(instruction)}")
    return instruction


@dataclass(frozen=True)
class Extensions:
    """The keys of ours beside an official payload (:data:`EXTENSION_KEYS`), checked."""

    episode: str | int | None
    reset: bool
    unnorm_key: str | None
    image_mode: str | None


def read_extensions(payload: dict[str, Any]) -> Extensions:
    episode = payload.get("episode")
    if episode is not None:
        if isinstance(episode, _LongInt):
            raise RequestError("episode", f"an integer of {episode.digits} digits; an id has 1..{MAX_EPISODE_ID} characters")
        if isinstance(episode, bool) or not isinstance(episode, (str, int)):
            raise RequestError("episode", f"expected a str or int id, got {type(episode).__name__}")
        # an int id stays an int: episode 5 and episode "5" are two episodes (their state apart)
        length = len(_text(episode, "episode")) if isinstance(episode, str) else len(str(episode))
        if not 1 <= length <= MAX_EPISODE_ID:
            raise RequestError("episode", f"id must have 1..{MAX_EPISODE_ID} characters, got {length}")
    reset = payload.get("reset", False)
    if not isinstance(reset, bool):
        raise RequestError("reset", f"expected true or false, got {reset!r}"[:120])
    unnorm_key = payload.get("unnorm_key")
    if unnorm_key is not None and not isinstance(unnorm_key, str):
        raise RequestError("unnorm_key", f"expected a str, got {type(unnorm_key).__name__}")
    if unnorm_key is not None:
        _text(unnorm_key, "unnorm_key")
    image_mode = payload.get("image_mode")
    if image_mode is not None and (not isinstance(image_mode, str) or image_mode not in IMAGE_MODES):
        raise RequestError("image_mode", f"expected one of {list(IMAGE_MODES)}, got {image_mode!r}"[:160])
    return Extensions(episode, reset, unnorm_key, image_mode)


def parse_request(body: bytes, *, num_images: int, proprio_dim: int) -> ActRequest:
    """Parse and validate one ``/act`` body (either encoding). Raises :class:`RequestError`."""
    payload, double = load_payload(body)
    _check_layout(payload, num_images, proprio_dim)
    check_keys(payload, (*IMAGE_KEYS[:num_images], *OFT_KEYS, *EXTENSION_KEYS), "OpenVLA-OFT")
    payload, array_key = decode_payload(payload)
    images = tuple(_image(payload.get(k), k) for k in IMAGE_KEYS[:num_images])
    instruction = read_instruction(payload)
    state = _state(payload.get("state"), proprio_dim)
    ext = read_extensions(payload)
    return ActRequest(images, state, instruction, ext.episode, ext.reset, ext.unnorm_key, double,
                      array_key or NUMPY_KEY, ext.image_mode)


# ---------------------------------------------------------------------- requests (client side)
def build_payload(
    images: Any,
    instruction: str,
    state: Any,
    *,
    episode: str | None = None,
    reset: bool = False,
    unnorm_key: str | None = None,
    image_mode: str | None = None,
    double_encode: bool = False,
) -> dict[str, Any]:
    """The JSON object a client posts (arrays json-numpy encoded; optionally double-encoded)."""
    views = list(images)
    if not 1 <= len(views) <= len(IMAGE_KEYS):
        raise ValueError(f"images: 1..{len(IMAGE_KEYS)} views ({', '.join(IMAGE_KEYS)}), got {len(views)}")
    payload: dict[str, Any] = {key: encode_array(np.asarray(frame)) for key, frame in zip(IMAGE_KEYS, views)}
    payload["state"] = encode_array(np.asarray(state, dtype=np.float64))
    payload["instruction"] = instruction
    if episode is not None:
        payload["episode"] = episode
    if reset:
        payload["reset"] = True
    if unnorm_key is not None:
        payload["unnorm_key"] = unnorm_key
    if image_mode is not None:
        payload["image_mode"] = image_mode
    if double_encode:
        return {ENCODED_KEY: json.dumps(payload)}
    return payload


# ---------------------------------------------------------------------- responses
def encode_chunk(chunk: np.ndarray, *, double_encoded: bool, key: str = NUMPY_KEY) -> Any:
    """The official answer: a list of per-step action arrays (a JSON string when double-encoded)."""
    rows = [encode_array(np.asarray(row, dtype=np.float64), key) for row in np.asarray(chunk)]
    return json.dumps(rows) if double_encoded else rows


def decode_chunk(value: Any) -> np.ndarray:
    """The chunk from an ``/act`` answer (either encoding) as a float64 (K, action_dim) array
    (an original OpenVLA server's one action: (action_dim,))."""
    if isinstance(value, str):
        value = json.loads(value)
    rows, _ = decode_arrays(value, "response")
    return np.asarray(rows, dtype=np.float64)
