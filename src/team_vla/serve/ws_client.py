"""``team-vla eval --server ws://HOST:PORT``: any server that speaks the openpi websocket
protocol (openpi's own ``WebsocketPolicyServer``, ``team-vla serve --model pi0|pi05``, other
pi0 engines) behind the rollout's ``Policy`` interface, on our LIBERO harness.

The client side of openpi's LIBERO example (``examples/libero/main.py``, read, not
copied): the env frames rotated 180 degrees and ``resize_with_pad`` to 224 (uint8), the
state ``eef_pos | axis-angle | gripper_qpos``, the task text as ``prompt``; of each answered
chunk ``replan_steps`` (5) actions are executed, as predicted (no gripper transform). Our own
websocket client and msgpack codec (the ``websockets`` library, which openpi's client uses
too): an error text frame from the server raises :class:`OpenpiServerError`.

Each episode is a new connection: openpi's protocol has no episodes, so a server that keeps
per-episode state (ours: one episode per connection) starts it fresh, and one that keeps
none is unaffected.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from team_vla.eval.pi0_policy import REPLAN_STEPS, pi0_action_transform
from team_vla.eval.policy import PolicyInfo, QueryResult
from team_vla.eval.protocol import check_chunk
from team_vla.models.pi0.protocol import resize_with_pad

IMAGE_SIZE = 224
MAX_ANSWER_BYTES = 64 * 2**20


class OpenpiServerError(RuntimeError):
    """The server answered an observation with an error text frame (or no answer)."""


def libero_element(inputs: Any, instruction: str, size: int = IMAGE_SIZE) -> dict[str, Any]:
    """The observation openpi's LIBERO example sends for one env step."""
    def prepared(frame: np.ndarray) -> np.ndarray:
        return resize_with_pad(np.ascontiguousarray(np.asarray(frame)[::-1, ::-1]), size, size).astype(np.uint8)

    return {"observation/image": prepared(inputs.agent_frame), "observation/wrist_image": prepared(inputs.wrist_frame),
            "observation/state": np.asarray(inputs.proprio, dtype=np.float64), "prompt": str(instruction)}


class OpenpiRemotePolicy:
    """The rollout's ``Policy`` over an openpi-protocol server at ``url`` (``ws://...``)."""

    action_transform = staticmethod(pi0_action_transform)

    def __init__(self, url: str, api_key: str | None = None, replan_steps: int = REPLAN_STEPS,
                 timeout_s: float = 600.0) -> None:
        self.url, self.api_key, self.replan_steps, self.timeout_s = url, api_key, replan_steps, timeout_s
        self._conn: Any = None
        self.metadata = self._connect()
        self.info = policy_info(self.metadata, url)
        self.image_size = int(self.metadata.get("image_size", IMAGE_SIZE)) if isinstance(
            self.metadata.get("image_size"), int) else IMAGE_SIZE

    def _connect(self) -> dict[str, Any]:
        from websockets.sync.client import connect

        from team_vla.serve.msgpack_wire import unpack

        self.close()
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            # entered as a context (websockets 17 deprecates a bare connect()); closed by close()
            self._conn = connect(self.url, compression=None, max_size=MAX_ANSWER_BYTES, additional_headers=headers,
                                 open_timeout=60).__enter__()
            first = self._conn.recv(timeout=60)
        except Exception as e:
            raise OpenpiServerError(f"{self.url}: cannot connect ({e})") from e
        if not isinstance(first, bytes):
            raise OpenpiServerError(f"{self.url}: the server's first frame is text, not msgpack metadata: {first[:200]}")
        metadata = unpack(first, MAX_ANSWER_BYTES)
        if not isinstance(metadata, dict):
            raise OpenpiServerError(f"{self.url}: the metadata frame is a {type(metadata).__name__}, not a map")
        return metadata

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def reset(self) -> None:
        """A new episode: a new connection (its server-side state starts fresh)."""
        self._connect()

    def query(self, inputs: Any, instruction: str) -> QueryResult:
        from team_vla.serve.msgpack_wire import pack, unpack

        if self._conn is None:
            self._connect()
        t0 = time.perf_counter()
        self._conn.send(pack(libero_element(inputs, instruction, self.image_size)))
        reply = self._conn.recv(timeout=self.timeout_s)
        latency = (time.perf_counter() - t0) * 1e3
        if isinstance(reply, str):
            raise OpenpiServerError(f"the server at {self.url} refused the observation: {reply[:500]}")
        answer = unpack(reply, MAX_ANSWER_BYTES)
        if not isinstance(answer, dict) or "actions" not in answer:
            raise OpenpiServerError(f"the server at {self.url} answered without 'actions': {str(answer)[:200]}")
        chunk = check_chunk(np.asarray(answer["actions"], dtype=np.float64)[: self.replan_steps])
        stats = answer.get("team_vla") if isinstance(answer.get("team_vla"), dict) else {}
        timings = {k: float(v) for k, v in (stats.get("timings_ms") or {}).items()}
        from team_vla.serve.client import _layer_lengths

        return QueryResult(chunk, latency, stats.get("kept_stage1"), stats.get("kept_stage2"), timings,
                           _layer_lengths(stats.get("layer_lengths")), stats.get("visual_in"))


def policy_info(metadata: dict[str, Any], url: str) -> PolicyInfo:
    """The served policy's identity for the run key: what the metadata names (ours: the model
    id, method, config, compile mode), else the server's address (openpi's server sends
    whatever metadata its policy was given, often nothing)."""
    def text(key: str, default: str) -> str:
        value = metadata.get(key)
        return value if isinstance(value, str) and value else default

    config = metadata.get("method_config")
    preset = metadata.get("preset") if isinstance(metadata.get("preset"), str) else None
    return PolicyInfo(text("model", f"openpi-server:{url}"), text("method", "unknown"), preset,
                      dict(config) if isinstance(config, dict) else {}, text("device", "remote"),
                      text("dtype", "unknown"), metadata.get("compile") if metadata.get("compile") not in (None, "eager")
                      else None)
