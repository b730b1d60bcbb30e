"""Talk to a ``team-vla serve`` (or an official OpenVLA-OFT) policy server.

:class:`PolicyClient` needs only numpy and the standard library (a robot computer does not
need torch). :class:`RemotePolicy` puts it behind the evaluation's ``Policy`` interface,
so ``team-vla eval --server URL`` runs the simulation here and the model there.
"""

from __future__ import annotations

import http.client
import json
import time
import uuid
from typing import Any, Sequence
from urllib.parse import urlsplit

import numpy as np

from team_vla.eval.rollout import AbortRun
from team_vla.serve.wire import build_payload, decode_chunk

STATS_HEADER = "X-Team-Vla-Stats"


class ServerError(ValueError):
    """The server refused a request (status and its JSON error) or could not be reached."""

    def __init__(self, message: str, status: int | None = None, body: Any = None) -> None:
        super().__init__(message)
        self.status, self.body = status, body


class ServerUnavailable(ServerError, AbortRun):
    """The server could not be reached or said it cannot serve now (502/503/504): an
    evaluation stops and resumes later instead of storing the episode as a failure."""


#: statuses that mean "the server is not there now", not "this request is bad"
_UNAVAILABLE = frozenset({502, 503, 504})


class PolicyClient:
    """``act()`` posts one observation and returns the (K, action_dim) float64 chunk.

    Args:
        url: the server, e.g. ``http://127.0.0.1:8777``.
        token: bearer token when the server runs with ``--token-file``.
        timeout: seconds per request (connect + answer).
        double_encode: send the payload double-encoded under ``"encoded"`` (the official
            fallback for clients without json-numpy).
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 120.0, double_encode: bool = False) -> None:
        parts = urlsplit(url if "://" in url else f"http://{url}")
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"server url must look like http://HOST:PORT, got {url!r}")
        self.url = f"{parts.scheme}://{parts.netloc}"
        self._scheme, self._host, self._port = parts.scheme, parts.hostname, parts.port
        self.token, self.timeout, self.double_encode = token, timeout, double_encode
        self.last_stats: dict[str, Any] = {}

    # ------------------------------------------------------------------ HTTP
    def _request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, Any, dict[str, str]]:
        cls = http.client.HTTPSConnection if self._scheme == "https" else http.client.HTTPConnection
        conn = cls(self._host, self._port, timeout=self.timeout)
        headers = {"Content-Type": "application/json"} if body is not None else {}
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            conn.request(method, path, body=body, headers=headers)
            resp = conn.getresponse()
            raw = resp.read()
            status, resp_headers = resp.status, {k.lower(): v for k, v in resp.getheaders()}
        except (OSError, http.client.HTTPException) as e:
            raise ServerUnavailable(f"{method} {self.url}{path}: {type(e).__name__}: {e}") from e
        finally:
            conn.close()
        try:
            data = json.loads(raw) if raw else None
        except json.JSONDecodeError:
            data = raw.decode("utf-8", "replace")
        if status != 200:
            detail = data.get("error") if isinstance(data, dict) else data
            field = data.get("field") if isinstance(data, dict) else None
            where = f" ({field})" if field else ""
            error = ServerUnavailable if status in _UNAVAILABLE else ServerError
            raise error(f"{method} {self.url}{path}: HTTP {status}{where}: {detail}", status, data)
        return status, data, resp_headers

    def health(self) -> dict[str, Any]:
        return self._request("GET", "/health")[1]

    def info(self) -> dict[str, Any]:
        return self._request("GET", "/info")[1]

    def act(
        self,
        images: Sequence[np.ndarray],
        instruction: str,
        state: Any,
        episode: str | None = None,
        *,
        reset: bool = False,
        unnorm_key: str | None = None,
        image_mode: str | None = None,
    ) -> np.ndarray:
        """The action chunk for one observation (``images``: agent view, then wrist view).

        ``image_mode``: ``"prepared"`` (the official client's 224 x 224 frames, already
        rotated and resized), ``"raw"`` (frames as the LIBERO env renders them), or None (the
        server's ``--image-mode``). An episode's first request needs ``reset=True``: the server
        refuses (409) to continue an episode whose state it does not hold.
        """
        payload = build_payload(
            images, instruction, state, episode=episode, reset=reset, unnorm_key=unnorm_key,
            image_mode=image_mode, double_encode=self.double_encode,
        )
        _, data, headers = self._request("POST", "/act", json.dumps(payload).encode("utf-8"))
        stats = headers.get(STATS_HEADER.lower())
        self.last_stats = json.loads(stats) if stats else {}
        return decode_chunk(data)

    def act_openvla(self, image: np.ndarray, instruction: str, episode: str | None = None, *, reset: bool = False,
                    image_mode: str | None = None) -> np.ndarray:
        """The original OpenVLA's payload (``team-vla serve --model openvla``): one agent-view
        frame and the task; the answer, its one action, as a (1, action_dim) chunk."""
        from team_vla.serve.wire import decode_arrays, encode_array

        payload: dict[str, Any] = {"image": encode_array(np.asarray(image)), "instruction": instruction}
        payload.update({k: v for k, v in (("episode", episode), ("image_mode", image_mode)) if v is not None})
        if reset:
            payload["reset"] = True
        _, data, headers = self._request("POST", "/act", json.dumps(payload).encode("utf-8"))
        stats = headers.get(STATS_HEADER.lower())
        self.last_stats = json.loads(stats) if stats else {}
        return np.asarray(decode_arrays(data)[0], dtype=np.float64).reshape(1, -1)

    def observe(self, images: Sequence[np.ndarray], instruction: str, state: Any, episode: str, *,
                image_mode: str | None = None) -> None:
        """Post an executed env step's frames (no query at that step) to ``/observe``, for a
        served method that keeps a per-step buffer (``/info``'s ``needs_step_frames``);
        ``image_mode`` as for :meth:`act` (the same as the episode's queries)."""
        payload = build_payload(images, instruction, state, episode=episode, image_mode=image_mode,
                                double_encode=self.double_encode)
        self._request("POST", "/observe", json.dumps(payload).encode("utf-8"))


class RemotePolicy:
    """The evaluation's ``Policy`` interface over a :class:`PolicyClient`.

    Each ``reset()`` starts a new episode id; its first query carries ``"reset": true``, so
    the server resets the method's state for that episode only. The evaluation's frames are
    raw env frames, so every query says ``"image_mode": "raw"``.
    """

    def __init__(self, client: PolicyClient, unnorm_key: str | None, info: Any, needs_step_frames: bool = False) -> None:
        self.client, self.unnorm_key, self.info = client, unnorm_key, info
        self.episode: str | None = None
        self._first = True
        self._instruction = ""
        #: the served method reads every executed step's frames (SpecPrune-VLA): posted to /observe
        self.needs_step_frames = needs_step_frames

    def observe_frame(self, inputs: Any) -> None:
        """An executed env step without a query: its frames to the server's episode state."""
        if self.episode is not None:
            self.client.observe(inputs.images, self._instruction, inputs.proprio, self.episode, image_mode="raw")

    def observe_chunk(self, actions: Any) -> int | None:
        """The server ran the method's motion accounting on the chunk it answered; how many of
        its actions to execute (SpecPrune-VLA's re-plan), None for all."""
        execute = self.client.last_stats.get("execute")
        return None if execute is None else int(execute)

    def reset(self) -> None:
        self.episode = uuid.uuid4().hex
        self._first = True

    def query(self, inputs: Any, instruction: str) -> Any:
        from team_vla.eval.policy import QueryResult
        from team_vla.eval.protocol import check_chunk

        if self.episode is None:
            self.reset()
        t0 = time.perf_counter()
        chunk = self.client.act(
            inputs.images, instruction, inputs.proprio, self.episode, reset=self._first, unnorm_key=self.unnorm_key,
            image_mode="raw",
        )
        latency = (time.perf_counter() - t0) * 1e3
        self._first, self._instruction = False, instruction
        stats = self.client.last_stats
        timings = {k: float(v) for k, v in (stats.get("timings_ms") or {}).items()}
        return QueryResult(check_chunk(chunk), latency, stats.get("kept_stage1"), stats.get("kept_stage2"), timings,
                           _layer_lengths(stats.get("layer_lengths")), stats.get("visual_in"))


def _layer_lengths(value: Any) -> Any:
    """The server's ``[[seq...], [kv...], [mlp...]]`` as the tuples a ``QueryResult`` holds
    (None if absent or of another shape, e.g. from an older server)."""
    if not value or len(value) != 3:
        return None
    return tuple(tuple(int(x) for x in series) for series in value)


def suite_key(keys: Sequence[str], suite: str) -> str:
    """A suite's statistics key among the server's, as the official eval resolves it: the
    plain suite name if present, else ``<suite>_no_noops``."""
    for key in (suite, f"{suite}_no_noops"):
        if key in keys:
            return key
    raise ValueError(f"the server's model has no statistics for suite {suite!r} (keys {list(keys)}): pass --unnorm-key")


def remote_policy(url: str, *, suite: str, unnorm_key: str | None = None, token: str | None = None) -> RemotePolicy:
    """A :class:`RemotePolicy` for ``suite``, identified by the server's ``/info``.

    The run key is the served policy's (model, method, config): the same policy gives the
    same run whether it is served or local, so a served evaluation resumes a local one.
    """
    from team_vla.eval.policy import PolicyInfo
    from team_vla.eval.protocol import get_suite

    get_suite(suite)  # ValueError naming the suites
    client = PolicyClient(url, token=token)
    info = client.info()
    family = info.get("family", "oft")
    if family == "openvla":
        raise ValueError(f"the server at {url} serves the 'openvla' family (its own payload, one action per query); "
                         "eval --server drives OpenVLA-OFT and pi0 servers: run eval --model openvla here instead")
    if family in ("pi0", "pi05"):  # one set of statistics; the actions are sent as predicted (openpi)
        from team_vla.eval.pi0_policy import pi0_action_transform

        if unnorm_key is not None:
            raise ValueError(f"--unnorm-key: the server's {family} model has one set of action statistics")
        pinfo = PolicyInfo(info["model_id"], info["method"], info.get("preset"), dict(info.get("config") or {}),
                           str(info["device"]), str(info["dtype"]))
        remote = RemotePolicy(client, None, pinfo, needs_step_frames=bool(info.get("needs_step_frames", False)))
        remote.action_transform = pi0_action_transform  # type: ignore[attr-defined]
        return remote
    keys = list(info.get("unnorm_keys") or [])
    try:
        default: str | None = suite_key(keys, suite)
    except ValueError:
        if unnorm_key is None:
            raise
        default = None  # the given key is then always "another" key
    key = unnorm_key or default
    if key not in keys:
        raise ValueError(f"--unnorm-key {key!r}: the server's model has {keys}")
    model_id = info["model_id"] + (f"[unnorm={key}]" if key != default else "")
    pinfo = PolicyInfo(model_id, info["method"], info.get("preset"), dict(info.get("config") or {}),
                       str(info["device"]), str(info["dtype"]))
    return RemotePolicy(client, key, pinfo, needs_step_frames=bool(info.get("needs_step_frames", False)))
