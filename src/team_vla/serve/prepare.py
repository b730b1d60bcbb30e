"""One ``/act`` body -> a validated request with its pixel values and prompt length.

This is the per-request work that does not need the model's forward: JSON parsing, array
decoding, the image pipeline and tokenization. The app runs it on a worker pool, off the
event loop (one large body must not freeze other clients) and beside the batcher's forward
(so a batch's images are ready when it runs, instead of being prepared one by one inside it).

Image modes (``image_mode`` per request, ``--image-mode`` for the default):

* ``prepared`` (default, the official server's semantics): the frame is what the official
  client's ``prepare_observation`` sends, already rotated by 180 degrees, JPEG round-tripped
  and resized to 224 x 224; only the centre crop and normalisation run here, as in the
  official server. A frame of another size is refused (it is not what that client sends).
* ``raw``: the frame as the LIBERO env renders it; the whole LIBERO pipeline runs (rotate,
  JPEG, resize, crop), exactly as ``OpenVLAOFT.predict_action`` takes frames. A frame that is
  already 224 x 224 is refused (that is a prepared frame: it would be rotated twice).

The original OpenVLA (``team-vla serve --model openvla``) takes its own payload
(:mod:`team_vla.serve.openvla_wire`: ``image``, ``instruction``, ``unnorm_key``) and answers one
action; its ``prepared`` mode is what its official ``deploy.py`` server does: the client's
frame of any size through the HF processor alone (resize to 224 unless already so,
normalise); ``raw`` is the LIBERO eval's pipeline, as ``OpenVLA.predict_action`` by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from team_vla.models.openvla.config import OpenVLAConfig
from team_vla.serve.limits import DEFAULT_IMAGE_MODE, DEFAULT_MAX_PROMPT_TOKENS
from team_vla.serve.openvla_wire import IMAGE_KEY, OFFICIAL_KEYS, encode_action, parse_openvla_request
from team_vla.serve.wire import IMAGE_KEYS, IMAGE_MODES, ActRequest, RequestError, encode_chunk, parse_request

_PATCH = 14  # both towers' patch size


@dataclass(frozen=True)
class Prepared:
    """A validated request, ready for a forward."""

    request: ActRequest
    pixel_values: torch.Tensor  # (6 * V, S, S) float32, as the processor makes them
    prompt_tokens: int
    image_mode: str


def model_family(model: Any) -> str:
    """``"openvla"`` for the original OpenVLA (its payload, one action), else ``"oft"``."""
    return "openvla" if isinstance(model.config, OpenVLAConfig) else "oft"


def prompt_token_room(config: Any) -> int:
    """Prompt tokens (after BOS) that fit the model's positions beside the visual, proprio,
    action and stop tokens (OFT), or beside the visual tokens and the decode steps (OpenVLA)."""
    side = int(config.image_sizes[0]) // _PATCH
    visual = int(config.num_images) * side * side
    if isinstance(config, OpenVLAConfig):  # the first action token reads the prompt's last position
        fixed = 1 + visual + int(config.action_dim) - 1
    else:
        fixed = 1 + visual + 1 + int(config.num_readout) + 1
    return int(config.text.max_position_embeddings) - fixed


class Preparer:
    """Turns a body into a :class:`Prepared` for one model (thread-safe: no shared state)."""

    def __init__(self, model: Any, image_mode: str = DEFAULT_IMAGE_MODE,
                 max_prompt_tokens: int = DEFAULT_MAX_PROMPT_TOKENS) -> None:
        if image_mode not in IMAGE_MODES:
            raise ValueError(f"image_mode must be one of {list(IMAGE_MODES)}, got {image_mode!r}")
        room = prompt_token_room(model.config)
        if not 1 <= max_prompt_tokens <= room:
            raise ValueError(f"max_prompt_tokens must be in 1..{room} (the model's positions), got {max_prompt_tokens}")
        self.processor = model.processor
        self.family = model_family(model)
        self.num_images = int(model.config.num_images)
        self.proprio_dim = 0 if self.family == "openvla" else int(model.config.proprio_dim)
        self.image_size = int(self.processor.image_size)
        self.image_mode = image_mode
        self.max_prompt_tokens = max_prompt_tokens

    def describe(self) -> dict[str, Any]:
        """What ``/info`` says about the inputs taken."""
        s = self.image_size
        if self.family == "openvla":
            modes = {
                "prepared": f"the official OpenVLA server's: the client's frame of any size (grey, RGB or RGBA) "
                            f"through the processor alone (resized to {s} x {s} unless already so, normalised)",
                "raw": f"frames as the LIBERO env renders them (not {s} x {s}); the server runs the LIBERO eval's "
                       "pipeline (rotate, JPEG round trip, resize, 90 % centre crop)",
            }
            keys = [IMAGE_KEY]
            payload = {"keys": list(OFFICIAL_KEYS), "answer": "the un-normalised action: one json-numpy array "
                       "(a JSON string of it for a double-encoded request)"}
        else:
            modes = {
                "prepared": f"the official client's frames: rotated 180 degrees, JPEG round trip, resized to "
                            f"{s} x {s}; the server centre-crops and normalises",
                "raw": f"frames as the LIBERO env renders them (not {s} x {s}); the server runs the whole LIBERO "
                       "pipeline",
            }
            keys = list(IMAGE_KEYS[: self.num_images])
            payload = {"keys": [*keys, "state", "instruction"], "answer": "the action chunk: a list of json-numpy "
                       "arrays (a JSON string of it for a double-encoded request)"}
        return {"family": self.family, "payload": payload, "image_mode": self.image_mode, "image_modes": modes,
                "image_keys": keys, "image_size": s, "max_prompt_tokens": self.max_prompt_tokens}

    def __call__(self, body: bytes) -> Prepared:
        openvla = self.family == "openvla"
        if openvla:
            req = parse_openvla_request(body)
        else:
            req = parse_request(body, num_images=self.num_images, proprio_dim=self.proprio_dim)
        mode = req.image_mode or self.image_mode
        self._check_sizes(req, mode)
        tokens = len(self.processor.tokenize(req.instruction).input_ids) - 1  # BOS aside
        if tokens > self.max_prompt_tokens:
            raise RequestError("instruction", f"the prompt makes {tokens} tokens; this server takes at most "
                                              f"{self.max_prompt_tokens} (--max-prompt-tokens)")
        pipeline = "libero" if mode == "raw" else ("processor" if openvla else "prepared")
        pixels = self.processor.encode_images([list(req.images)], pipeline=pipeline)[0]
        return Prepared(req, pixels, tokens, mode)

    def encode_answer(self, request: ActRequest, actions: Any) -> Any:
        """The JSON an answered request gets, in its family's and its client's encoding."""
        if self.family == "openvla":
            return encode_action(actions[0], double_encoded=request.double_encoded, key=request.array_key)
        return encode_chunk(actions, double_encoded=request.double_encoded, key=request.array_key)

    def _check_sizes(self, req: ActRequest, mode: str) -> None:
        s = self.image_size
        keys = (IMAGE_KEY,) if self.family == "openvla" else IMAGE_KEYS
        for key, frame in zip(keys, req.images):
            square = frame.shape[:2] == (s, s)
            if mode == "prepared" and not square and self.family == "oft":
                raise RequestError(key, f"shape {tuple(frame.shape)}: image_mode 'prepared' (the official client's "
                                        f"frames, rotated and resized) takes {s} x {s} x 3; for frames as the env "
                                        "renders them send \"image_mode\": \"raw\"")
            if mode == "raw" and square:
                raise RequestError(key, f"shape {tuple(frame.shape)}: a {s} x {s} frame is what the official client "
                                        "sends after rotating and resizing; image_mode 'raw' would rotate it again. "
                                        "Send it with \"image_mode\": \"prepared\"")
