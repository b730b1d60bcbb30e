"""The openpi websocket protocol's observation and answer for a LIBERO pi0 / pi0.5.

Facts from ``openpi-client`` 0.1.2 / ``openpi-server`` 0.1.0 and openpi's LIBERO example
(read, not copied): on connect the server sends one msgpack frame of metadata; then each
client frame is a msgpack observation and each server frame the msgpack answer; an error
is a text frame (the client raises it). The LIBERO example's observation:

* ``observation/image``, ``observation/wrist_image``: uint8 224 x 224 x 3, the env's agent
  and wrist frames rotated 180 degrees and ``resize_with_pad`` to 224
  (``image_tools.convert_to_uint8(image_tools.resize_with_pad(img, 224, 224))``);
* ``observation/state``: (8,) eef position, axis-angle, gripper qpos;
* ``prompt``: the task text.

The answer: ``{"actions": (H, 7) float64, "server_timing": {"infer_ms", "prev_total_ms"}}``;
the client executes ``replan_steps`` (5) of each chunk. Ours adds ``"team_vla"`` (kept
tokens, batch size, forward time), which openpi's client passes through unread.

Extensions (openpi's client sends none): ``reset`` (bool: start this connection's episode
over; the first frame of a connection always starts one) and ``image_mode`` (``"prepared"``,
the default: the frames as that client prepares them; ``"raw"``: the env's frames, rotated
and resized here). Another layout (DROID's, ALOHA's keys) or an unknown key is refused
naming what the served model takes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from team_vla.serve.msgpack_wire import unpack
from team_vla.serve.wire import IMAGE_MODES, ActRequest, RequestError, check_keys, image_pixels, read_instruction

IMAGE_KEY = "observation/image"
WRIST_KEY = "observation/wrist_image"
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
LIBERO_KEYS = (IMAGE_KEY, WRIST_KEY, STATE_KEY, PROMPT_KEY)
EXTENSION_KEYS = ("reset", "image_mode")
STATE_DIM = 8
#: keys of openpi's other examples: a model trained on those robots takes them, this one does not
OTHER_LAYOUTS = {
    "DROID": ("observation/exterior_image_1_left", "observation/wrist_image_left", "observation/joint_position",
              "observation/gripper_position"),
    "ALOHA": ("images", "state"),
}


def describe_inputs(image_size: int) -> str:
    return (f"openpi's LIBERO observation: {IMAGE_KEY!r} and {WRIST_KEY!r} (uint8 {image_size} x {image_size} x 3, "
            f"rotated 180 degrees and resize_with_pad as openpi's client prepares them), {STATE_KEY!r} "
            f"({STATE_DIM} numbers), {PROMPT_KEY!r} (the task text)")


def _check_layout(obs: dict[str, Any], image_size: int) -> None:
    for robot, keys in OTHER_LAYOUTS.items():
        for key in obs:
            if key in keys:
                raise RequestError(key, f"{key!r} belongs to openpi's {robot} example; this server's model takes "
                                        f"{describe_inputs(image_size)}")


def _frame(value: Any, field: str, mode: str, size: int) -> np.ndarray:
    from team_vla.models.pi0.protocol import libero_frame

    arr = image_pixels(value, field)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise RequestError(field, f"shape must be (H, W, 3) uint8, got {tuple(arr.shape)}")
    square = arr.shape[:2] == (size, size)
    if mode == "prepared":
        if not square:
            raise RequestError(field, f"shape {tuple(arr.shape)}: image_mode 'prepared' (openpi's client's frames, "
                                      f"rotated and resize_with_pad) takes {size} x {size} x 3; for frames as the env "
                                      "renders them send \"image_mode\": \"raw\"")
        return np.array(arr, copy=True)  # a writable copy (a decoded frame views the message's bytes)
    if square:
        raise RequestError(field, f"shape {tuple(arr.shape)}: a {size} x {size} frame is what openpi's client sends "
                                  "after rotating and resizing; image_mode 'raw' would rotate it again")
    return libero_frame(arr, size, rotate=True)


def _state(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise RequestError(STATE_KEY, f"dtype must be a number type, got {value.dtype}")
        arr = value.astype(np.float64)
    elif isinstance(value, list) and all(type(x) in (int, float) for x in value):
        arr = np.asarray(value, dtype=np.float64)
    else:
        got = "missing" if value is None else type(value).__name__
        raise RequestError(STATE_KEY, f"expected {STATE_DIM} numbers (eef position 3, axis-angle 3, gripper qpos 2), "
                                      f"got {got}")
    if arr.shape != (STATE_DIM,):
        raise RequestError(STATE_KEY, f"shape must be ({STATE_DIM},), got {tuple(arr.shape)} (LIBERO: eef position 3, "
                                      "axis-angle 3, gripper qpos 2)")
    if not np.all(np.isfinite(arr)):
        raise RequestError(STATE_KEY, f"values must be finite, got {arr.tolist()}")
    return arr


def parse_observation(frame: bytes, *, image_size: int, max_bytes: int, default_mode: str = "prepared") -> ActRequest:
    """One client frame -> a validated request whose frames are the model's 224 x 224 inputs
    (already rotated: the engine calls ``predict_action(rotate=False)``). Raises :class:`RequestError`."""
    obs = unpack(frame, max_bytes)
    if not isinstance(obs, dict):
        raise RequestError("frame", f"expected a msgpack map (the observation), got {type(obs).__name__}")
    for key in obs:
        if not isinstance(key, str):
            raise RequestError("frame", f"observation keys are str, got the bin key {key!r}"[:120])
    _check_layout(obs, image_size)
    check_keys(obs, (*LIBERO_KEYS, *EXTENSION_KEYS), "openpi LIBERO")
    mode = obs.get("image_mode", default_mode)
    if not isinstance(mode, str) or mode not in IMAGE_MODES:
        raise RequestError("image_mode", f"expected one of {list(IMAGE_MODES)}, got {mode!r}"[:160])
    reset = obs.get("reset", False)
    if not isinstance(reset, (bool, np.bool_)):
        raise RequestError("reset", f"expected true or false, got {reset!r}"[:120])
    images = tuple(_frame(obs.get(key), key, mode, image_size) for key in (IMAGE_KEY, WRIST_KEY))
    state = _state(obs.get(STATE_KEY))
    prompt = obs.get(PROMPT_KEY)
    try:
        prompt = read_instruction({"instruction": prompt})
    except RequestError as e:
        raise RequestError(PROMPT_KEY, e.message) from e
    return ActRequest(images, state, prompt, reset=bool(reset), image_mode=mode)
