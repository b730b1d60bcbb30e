"""The wire format of ``POST /act`` for the original OpenVLA, as its official ``deploy.py`` speaks it.

Facts from ``openvla/openvla`` ``vla-scripts/deploy.py`` (read, not copied):

* The route is ``POST /act``; the body is ``{"image": <uint8 array>, "instruction": str,
  "unnorm_key": str (optional)}`` with the array json-numpy encoded (the server calls
  ``json_numpy.patch()``), or the whole payload double-encoded as ``{"encoded": "<JSON
  text>"}`` and nothing else (``OpenVLAServer.predict_action``).
* The image goes through ``Image.fromarray(image).convert("RGB")``, so a grey (H, W), a
  grey + alpha (H, W, 2), an RGB (H, W, 3) or an RGBA (H, W, 4) uint8 frame is taken (the
  alpha dropped), then the HF processor (resize to 224 unless already so, normalise): no
  rotation, no JPEG, no 90 % crop (:func:`team_vla.models.prismatic.image.processor_frame`).
* The prompt is ``"In: What action should the robot take to {instruction.lower()}?\\nOut:"``
  (the ``v01`` system prompt is for OpenVLA v0.1 checkpoints, not served here).
* The answer is ``predict_action``'s un-normalised (7,) float64 action, written by the
  patched ``json.dumps``: one json-numpy object ``{"__numpy__": ..., "dtype": "<f8",
  "shape": [7]}``; for a double-encoded request, that JSON text as one JSON string. No
  gripper post-processing (that is the LIBERO eval's).
* ``unnorm_key`` absent: the official model accepts that only when its statistics hold one
  key; this server answers with its default key (``GET /info``'s ``default_unnorm_key``).

Where the official server answers anything it cannot read with the string ``"error"`` and
a 200, this one answers a 4xx naming the field (:class:`~team_vla.serve.wire.RequestError`),
including for a key the payload does not have (an OpenVLA-OFT payload, a misspelt
``unnorm_key``): a silently ignored key would be a silently wrong answer. Extensions as in
the OFT payload: ``episode``, ``reset``, ``image_mode``.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from PIL import Image

from team_vla.serve.wire import (
    EXTENSION_KEYS,
    IMAGE_KEYS,
    NUMPY_KEY,
    ActRequest,
    RequestError,
    decode_payload,
    encode_array,
    image_pixels,
    load_payload,
    read_extensions,
    read_instruction,
)

IMAGE_KEY = "image"
#: the official payload's keys
OFFICIAL_KEYS = (IMAGE_KEY, "instruction", "unnorm_key")
#: uint8 frame layouts ``Image.fromarray`` reads, by channel count (None: a 2-D grey frame)
_CHANNELS = {None: "grey", 2: "grey + alpha", 3: "RGB", 4: "RGBA"}
_OFT_KEYS = (*IMAGE_KEYS, "state")


def _check_keys(payload: dict[str, Any]) -> None:
    taken = (*OFFICIAL_KEYS, *EXTENSION_KEYS)
    for key in payload:
        if key in taken:
            continue
        if key in _OFT_KEYS:
            raise RequestError(key, f"this server serves the original OpenVLA: its payload is {{'image', "
                                    f"'instruction', 'unnorm_key'}} (the official OpenVLA deploy.py); {key!r} belongs "
                                    "to OpenVLA-OFT's payload (one agent-view 'image', no wrist image, no state)")
        raise RequestError(key, f"not a field of the OpenVLA payload: expected {list(OFFICIAL_KEYS)} "
                                f"(and this server's {list(EXTENSION_KEYS)})")


def rgb_frame(value: Any, field: str = IMAGE_KEY) -> np.ndarray:
    """The client's frame as the official server makes it: ``Image.fromarray(x).convert("RGB")``."""
    arr = image_pixels(value, field)
    channels = None if arr.ndim == 2 else (arr.shape[2] if arr.ndim == 3 else -1)
    if channels not in _CHANNELS:
        raise RequestError(field, f"shape {tuple(arr.shape)}: expected a uint8 frame (H, W) grey, (H, W, 2) grey + "
                                  "alpha, (H, W, 3) RGB or (H, W, 4) RGBA")
    if channels == 3:
        return arr
    return np.asarray(Image.fromarray(np.ascontiguousarray(arr)).convert("RGB"), dtype=np.uint8)


def parse_openvla_request(body: bytes) -> ActRequest:
    """Parse and validate one OpenVLA ``/act`` body (either encoding). Raises :class:`RequestError`."""
    payload, double = load_payload(body)
    _check_keys(payload)
    payload, array_key = decode_payload(payload)
    image = rgb_frame(payload.get(IMAGE_KEY))
    instruction = read_instruction(payload)
    ext = read_extensions(payload)
    return ActRequest((image,), np.zeros(0), instruction, ext.episode, ext.reset, ext.unnorm_key, double,
                      array_key or NUMPY_KEY, ext.image_mode)


def encode_action(action: np.ndarray, *, double_encoded: bool, key: str = NUMPY_KEY) -> Any:
    """The official answer: the (action_dim,) float64 action as one json-numpy object (a JSON
    string of it when the request was double-encoded)."""
    encoded = encode_array(np.asarray(action, dtype=np.float64).reshape(-1), key)
    return json.dumps(encoded) if double_encoded else encoded
