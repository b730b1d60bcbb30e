"""Each finding of the hostile pass on ``POST /act`` (issue 31, item 4) as a test of its own.

The parser is tested directly; what only the running server shows (a 5xx, the 307, uvicorn's
own 400, expiry by time) against an in-process uvicorn on a free loopback port, serving the
tiny random OFT through the same app, protocol class and batcher as ``team-vla serve``.
"""

from __future__ import annotations

import json
import socket
import time
import tracemalloc
from typing import Any, Iterator

import json_numpy
import numpy as np
import pytest
import torch

from team_vla.compress.base import Compressor
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.serve import wire
from team_vla.serve.engine import Batcher, Engine, Sessions, held_bytes
from team_vla.serve.prepare import Preparer
from team_vla.serve.wire import RequestError, parse_request

from serve_helpers import post, serving

KEY = "libero_spatial_no_noops"
HOSTILE_DTYPES = ("(1000000000000,)u1", "(-1,)u1", "u1,,", "\ud800", "O", "U8", "V8", "M8", "<c16", "u1" * 20)


def _obs(seed: int = 0, size: int = 224) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "full_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "state": rng.normal(size=8),
        "instruction": f"pick up the bowl number {seed}",
    }


def _payload(size: int = 16, **changes: Any) -> dict[str, Any]:
    payload = json.loads(json_numpy.dumps(_obs(5, size)))
    payload.update(changes)
    return payload


def _parse(payload: Any) -> wire.ActRequest:
    body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    return parse_request(body, num_images=2, proprio_dim=8)


def _refused(payload: Any, field: str, status: int = 422) -> RequestError:
    with pytest.raises(RequestError) as info:
        _parse(payload)
    assert (info.value.field, info.value.status) == (field, status), info.value
    json.dumps(info.value.as_json(), ensure_ascii=False).encode("utf-8")  # writable as the app writes it
    return info.value


# ---------------------------------------------------------------------- 500s: dtypes numpy rejects
@pytest.mark.parametrize("field", ["full_image", "wrist_image", "state"])
@pytest.mark.parametrize("dtype", HOSTILE_DTYPES)
def test_a_dtype_numpy_rejects_is_a_422_naming_the_field(field: str, dtype: str) -> None:
    err = _refused(_payload(**{field: {"__numpy__": "AAAA", "dtype": dtype, "shape": [3]}}), field)
    assert "dtype" in err.message


def test_image_mode_sent_as_an_array_is_a_422() -> None:
    for value in (wire.encode_array(np.zeros(2, np.uint8)), ["prepared"], {"mode": "raw"}, 1):
        _refused(_payload(image_mode=value), "image_mode")


# ---------------------------------------------------------------------- the nested-list cap
def test_a_large_flat_list_is_refused_before_it_is_parsed_memory_bounded() -> None:
    """``[0] * 7_500_000`` (14 MiB, one '['): refused from its ',' count before ``json.loads``;
    the peak Python allocation stays under 1 MiB (the body itself is allocated before)."""
    body = json.dumps(_payload(full_image=[0] * 7_500_000)).encode()
    assert len(body) > 14 * 2**20 and body.count(b"[") < 10
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        _refused(body, "body", 413)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2**20, peak
    assert time.perf_counter() - t0 < 2.0  # two byte counts of 14 MiB; it took 10.7 s of worker time


def test_a_flat_list_under_the_body_cap_is_refused_by_its_shape_before_conversion() -> None:
    """1.2M elements (3.6 MB, under the 4 MiB list-body cap): the claimed shape (1200000,) is
    refused before any element is converted (no per-element arrays: the peak allocation
    is the parsed list itself, ~10 MB of pointers, not the 2.2 GB it cost)."""
    body = json.dumps(_payload(full_image=[0] * 1_200_000)).encode()
    assert len(body) < wire.MAX_LIST_BODY
    tracemalloc.start()
    try:
        err = _refused(body, "full_image")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "1200000" in err.message
    assert peak < 64 * 2**20, peak  # parsed list (9.6 MB) + the decoded copy (9.6 MB) + the body text


def test_list_images_hold_integers_only_and_keep_their_bounds() -> None:
    row = [[1, 2, 3]] * 4
    assert np.array_equal(_parse(_payload(full_image=[row] * 4)).images[0], np.array([row] * 4, np.uint8))
    for bad in ([[[True, 0, 1]] * 4] * 4, [[[1.0, 0, 1]] * 4] * 4, [[[1, 0, "1"]] * 4] * 4, [[[1, 0, 256]] * 4] * 4,
                [[[1, 0, -1]] * 4] * 4, [[[1, 0, 1]] * 4, [[1, 0, 1]] * 3], [[[1, 0, 1]] * 4, [1, 2, 3]],
                [[[[0]]]], [[]], [[[0] * 5]]):
        _refused(_payload(full_image=bad), "full_image")
    err = _refused(_payload(wrist_image=[[[False, True, True]]]), "wrist_image")
    assert "boolean" in err.message


# ---------------------------------------------------------------------- silent acceptance
@pytest.mark.parametrize(("key", "hint"), [("unorm_key", "unnorm_key"), ("epsiode", "episode"),
                                           ("foo", None), ("camera", None)])
def test_an_unknown_key_of_the_oft_payload_is_refused_naming_it(key: str, hint: str | None) -> None:
    err = _refused(_payload(**{key: "x"}), key)
    assert (f"did you mean {hint!r}" in err.message) if hint else "expected" in err.message


def test_an_instruction_of_invisible_characters_is_refused() -> None:
    for text in ("\x00", "\u200b", " \u200b\t", "\u2028", "\x00\x01"):
        _refused(_payload(instruction=text), "instruction")
    assert _parse(_payload(instruction="\u200bput the bowl")).instruction == "\u200bput the bowl"


def test_episode_5_and_episode_text_5_are_two_episodes() -> None:
    a, b = _parse(_payload(episode=5)), _parse(_payload(episode="5"))
    assert a.episode == 5 and b.episode == "5" and a.episode != b.episode
    _refused(_payload(episode=10 ** 200), "episode")
    _refused(_payload(episode=""), "episode")


# ---------------------------------------------------------------------- episode state: size and time
class NestedHolder(Compressor):
    """State held the way methods hold it: a dict of lists, a view of a larger tensor, an
    array and a tensor in a dataclass-like object, and one storage reached twice."""

    name = "nested-holder"

    def __init__(self) -> None:
        super().__init__()
        self.reset()

    def reset(self) -> None:
        self.cache: dict[str, Any] = {}

    def fill(self) -> None:
        big = torch.zeros(1000, dtype=torch.float32)  # 4000 bytes
        self.cache = {"kv": [torch.zeros(10, dtype=torch.float64), big[:10]], "again": big, "arr": np.zeros(50)}
        self.box = type("Box", (), {})()
        self.box.t = torch.zeros(5, dtype=torch.int16)


def test_episode_state_size_counts_everything_held() -> None:
    c = NestedHolder()
    c.fill()
    # 10 float64 (80) + the whole 1000-float32 storage once (4000) + 50 float64 (400) + 5 int16 (10)
    assert held_bytes(c) == 80 + 4000 + 400 + 10


@pytest.fixture(scope="module")
def tiny() -> OpenVLAOFT:
    return OpenVLAOFT.random(OFTConfig.tiny(), seed=0)


def test_episode_state_expires_by_time_without_a_request(tiny: OpenVLAOFT) -> None:
    """Five episodes with a 0.3 s idle bound: the idle batcher frees them all by ~0.3 s, with
    no further request (they were held until the next request with an id arrived)."""
    sessions = Sessions(NestedHolder(), ttl_s=0.3)
    batcher = Batcher(Engine(tiny, KEY, sessions), max_batch=4, max_wait_s=0.0)
    preparer = Preparer(tiny)
    batcher.start()
    try:
        for ep in range(5):
            body = json.dumps(_payload(224, episode=ep, reset=True)).encode()
            batcher.submit(preparer(body)).result(60)
        t0 = time.monotonic()
        while len(sessions) and time.monotonic() - t0 < 5:
            time.sleep(0.02)
        assert len(sessions) == 0 and sessions.expired == 5
        assert time.monotonic() - t0 < 1.5  # the bound is 0.3 s; the wake-up adds 10 ms
    finally:
        batcher.stop(10)


# ---------------------------------------------------------------------- the running server
@pytest.fixture(scope="module")
def server(tiny: OpenVLAOFT) -> Iterator[str]:
    """The app of ``team-vla serve`` on uvicorn in a thread (the tiny OFT, no method)."""
    from team_vla.serve.app import create_app

    batcher = Batcher(Engine(tiny, KEY), max_batch=4, max_wait_s=0.0)
    with serving(create_app(batcher, {"model": "tiny"}, Preparer(tiny), max_body=16 * 2**20)) as (hostport, errors):
        yield hostport
    assert not errors.records, [r.getMessage() for r in errors.records]


_post = post


def _good(hostport: str) -> None:
    status, answer, _ = _post(hostport, json_numpy.dumps(_obs(1)).encode())
    assert status == 200 and np.asarray(json_numpy.loads(json.dumps(answer))).shape == (8, 7)


def test_the_server_answers_each_finding_with_a_4xx_naming_its_field(server: str) -> None:
    cases = [(_payload(state={"__numpy__": "AAAA", "dtype": d, "shape": [3]}), "state") for d in HOSTILE_DTYPES[:4]]
    cases += [(_payload(image_mode=wire.encode_array(np.zeros(2, np.uint8))), "image_mode"),
              (_payload(full_image=[[[True, 0, 1]]]), "full_image"), (_payload(epsiode=1), "epsiode"),
              (_payload(instruction="\u200b"), "instruction")]
    for payload, field in cases:
        status, answer, _ = _post(server, json.dumps(payload).encode())
        assert 400 <= status < 500 and answer["field"] == field, (status, answer)
        _good(server)


def test_a_trailing_slash_is_a_404_that_echoes_no_host(server: str) -> None:
    status, answer, headers = _post(server, b"{}", "/act/", {"Host": "evil.example"})
    assert status == 404 and "location" not in headers and answer["field"] == "path", (status, headers)
    assert "evil" not in json.dumps(answer)
    status, answer, _ = _post(server, b"{}", "/health")
    assert status == 405 and answer["field"] == "method"


def test_uvicorns_own_400_is_our_json_error(server: str) -> None:
    host, port = server.split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: nope\r\n\r\n")
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400") and b"application/json" in head.lower(), reply
    assert json.loads(body)["field"] == "request"
    _good(server)
