"""``team-vla serve`` for pi0 / pi0.5: our JSON payload, one chunk per query.

The request is OpenVLA-OFT's payload layout (``full_image``, ``wrist_image``, ``state``,
``instruction``, json-numpy or plain lists; the extensions ``episode``, ``reset``,
``image_mode``): the openpi websocket protocol is another payload (issue 31) on the same
seam (:mod:`team_vla.serve.payloads`). The answer is what the local policy executes per query
(:class:`~team_vla.eval.pi0_policy.Pi0Policy`: the first ``REPLAN_STEPS`` actions of the
chunk, sent as predicted), so ``team-vla eval --server`` equals a local pi0 run.

Image modes: ``raw`` (frames as the LIBERO env renders them: the model rotates them by 180
degrees and resizes them with padding to 224, as openpi's LIBERO client does) and
``prepared`` (frames the client already rotated and resized: only the model's own resize,
a no-op at 224 x 224). pi0 has one set of action statistics: a request's ``unnorm_key`` is
refused by name. The engine is the openpi protocol's (:class:`~team_vla.serve.pi0_engine.Pi0Engine`:
batched, each episode its method state and its noise generator seeded with ``--seed``): the
frames reach it as the model's 224 x 224 inputs, prepared here.
"""

from __future__ import annotations

import dataclasses

from typing import Any

import numpy as np
import torch

from team_vla.eval.pi0_policy import REPLAN_STEPS
from team_vla.serve.limits import DEFAULT_IMAGE_MODE
from team_vla.serve.prepare import Prepared
from team_vla.serve.wire import IMAGE_KEYS, IMAGE_MODES, ActRequest, RequestError, encode_chunk, parse_request

#: LIBERO's camera views as pi0 reads them (its third slot is masked)
VIEWS = 2
STATE_DIM = 8  # eef position, axis-angle, gripper qpos: the raw state the openpi client sends


class Pi0Preparer:
    """Parses a body into a :class:`Prepared` for pi0: the frames made the model's inputs
    (raw: rotated and resized with padding as openpi's client does; prepared: as sent)."""

    def __init__(self, model: Any, image_mode: str = DEFAULT_IMAGE_MODE, max_prompt_tokens: int = 1) -> None:
        if image_mode not in IMAGE_MODES:
            raise ValueError(f"image_mode must be one of {list(IMAGE_MODES)}, got {image_mode!r}")
        self.family = "pi05" if model.config.is_pi05 else "pi0"
        self.image_size = int(model.config.vision.image_size)
        self.image_mode = image_mode
        self.prompt_slots = int(model.config.max_token_len)

    def describe(self) -> dict[str, Any]:
        s = self.image_size
        modes = {
            "raw": "frames as the LIBERO env renders them: rotated 180 degrees and resized with padding to "
                   f"{s} x {s} here (openpi's LIBERO client)",
            "prepared": f"frames already rotated and resized to {s} x {s} by the client; only the model's resize runs",
        }
        payload = {"keys": [*IMAGE_KEYS[:VIEWS], "state", "instruction"],
                   "answer": f"the actions executed per query: the chunk's first {REPLAN_STEPS}, as json-numpy arrays "
                             "(a JSON string of them for a double-encoded request)"}
        return {"family": self.family, "payload": payload, "image_mode": self.image_mode, "image_modes": modes,
                "image_keys": list(IMAGE_KEYS[:VIEWS]), "image_size": s,
                "max_prompt_tokens": f"{self.prompt_slots} prompt slots; a longer prompt is truncated (openpi)"}

    def __call__(self, body: bytes) -> Prepared:
        req = parse_request(body, num_images=VIEWS, proprio_dim=STATE_DIM)
        if req.unnorm_key is not None:
            raise RequestError("unnorm_key", f"{self.family} has one set of action statistics (its checkpoint's "
                                             "assets): leave unnorm_key out")
        mode = req.image_mode or self.image_mode
        if mode == "prepared":
            for key, frame in zip(IMAGE_KEYS, req.images):
                if frame.shape[:2] != (self.image_size, self.image_size):
                    raise RequestError(key, f"shape {tuple(frame.shape)}: image_mode 'prepared' takes the client's "
                                            f"{self.image_size} x {self.image_size} x 3 frames; send env frames with "
                                            "\"image_mode\": \"raw\"")
        if mode == "raw":
            from team_vla.models.pi0.protocol import libero_frame

            req = dataclasses.replace(req, images=tuple(libero_frame(f, self.image_size) for f in req.images))
        return Prepared(req, torch.empty(0), 0, mode)

    def encode_answer(self, request: ActRequest, actions: Any) -> Any:
        """The actions the local policy executes per query: the chunk's first ``REPLAN_STEPS``."""
        return encode_chunk(np.asarray(actions)[:REPLAN_STEPS], double_encoded=request.double_encoded,
                            key=request.array_key)
