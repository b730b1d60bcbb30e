"""A real ``team-vla serve`` process on a free 127.0.0.1 port, with the tiny random model.

Each server start costs a few seconds (torch import + model build); one server serves most
tests of this module, every request loop is bounded in count and carries a timeout.
"""

from __future__ import annotations

import http.client
import json
import signal
import socket
import statistics
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import json_numpy
import numpy as np
import pytest

from team_vla.eval.policy import OFTPolicy
from team_vla.families import PolicySpec, build_policy
from team_vla.models.prismatic.image import official_client_frame
from team_vla.serve import PolicyClient, ServerError
from team_vla.serve.process import ServerProcess
from team_vla.serve.wire import encode_array

KEY = "libero_spatial_no_noops"
#: served vs in-process float32 actions: another batch or compile reorders sums (tests/bounds.py gives
#: under 1e-5 relative for the tiny model's depth), atol on O(1) actions
TOL = dict(rtol=1e-5, atol=1e-5)


def _raw(seed: int, side: int = 256) -> dict[str, Any]:
    """An observation as the LIBERO env gives it (raw camera frames)."""
    rng = np.random.default_rng(seed)
    return {
        "full_image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (side, side, 3), dtype=np.uint8),
        "state": rng.normal(size=8),
        "instruction": f"put the bowl number {seed} on the plate",
    }


def _official(raw: dict[str, Any]) -> dict[str, Any]:
    """What the official client posts for that observation: its ``prepare_observation``
    (rotate 180, JPEG round trip, Lanczos resize to 224), plus the instruction."""
    return {**raw, "full_image": official_client_frame(raw["full_image"]),
            "wrist_image": official_client_frame(raw["wrist_image"])}


def _conn(url: str, timeout: float = 60) -> http.client.HTTPConnection:
    host, port = url.removeprefix("http://").split(":")
    return http.client.HTTPConnection(host, int(port), timeout=timeout)


def _post(url: str, body: bytes, headers: dict[str, str] | None = None, path: str = "/act") -> tuple[int, Any]:
    """A bare HTTP POST, as an official client (requests + json-numpy) would make it."""
    status, answer, _ = _post_full(url, body, headers, path)
    return status, answer


def _post_full(url: str, body: bytes, headers: dict[str, str] | None = None,
               path: str = "/act") -> tuple[int, Any, dict[str, str]]:
    conn = _conn(url)
    try:
        conn.request("POST", path, body=body, headers={"Content-Type": "application/json", **(headers or {})})
        resp = conn.getresponse()
        return resp.status, json_numpy.loads(resp.read()), {k.lower(): v for k, v in resp.getheaders()}
    finally:
        conn.close()


def _slow_upload(url: str, token: str | None = None) -> socket.socket:
    """A connection that sent its request head and the start of a 100 kB body, then stalls."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    auth = f"Authorization: Bearer {token}\r\n".encode() if token else b""
    s.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\n" + auth + b"Content-Length: 100000\r\n\r\n{\"instruction\": ")
    return s


def _act(url: str, obs: dict[str, Any], **extra: Any) -> tuple[int, Any]:
    return _post(url, json_numpy.dumps({**obs, **extra}).encode())


@pytest.fixture(scope="module")
def reference() -> OFTPolicy:
    """The same policy as the served one, in this process."""
    return build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="team"))


def _direct(policy: OFTPolicy, obs: dict[str, Any]) -> np.ndarray:
    policy.reset()  # a request without an episode id is the first frame of a fresh episode
    return policy.model.predict_action(
        [obs["full_image"], obs["wrist_image"]], obs["instruction"], obs["state"], unnorm_key=KEY
    )


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    proc = ServerProcess("--random-model", "tiny", "--max-body-mb", "5", "--max-wait-ms", "0",
                         "--max-prompt-tokens", "64", "--header-timeout-s", "1", "--body-timeout-s", "2")
    try:
        yield proc
    finally:
        assert proc.terminate() == 0
    assert "Traceback" not in "".join(proc.stderr)  # hang-ups and bad requests log one line, not tracebacks


# ---------------------------------------------------------------------- item 1: the official client's images
def test_the_official_clients_frames_get_the_official_servers_model_input(
    server: ServerProcess, reference: OFTPolicy
) -> None:
    """The official client sends frames it already rotated and resized; the server only
    crops and normalises them (as the official server does), so the model input equals
    that of the raw frame through the whole LIBERO pipeline: the answers are equal bit for bit.
    Raw frames, declared raw, still equal ``predict_action``."""
    raw = _raw(1)
    expected = _direct(reference, raw)
    status, plain = _act(server.url, _official(raw))  # default mode: prepared, as the official server
    assert status == 200 and isinstance(plain, list) and len(plain) == 8  # one (7,) array per step
    assert np.array_equal(np.asarray(plain), expected)
    status, text = _post(server.url, json.dumps({"encoded": json_numpy.dumps(_official(raw))}).encode())
    assert status == 200 and isinstance(text, str)  # double-encoded in, double-encoded out
    assert np.array_equal(np.asarray(json_numpy.loads(text)), expected)
    status, chunk = _act(server.url, raw, image_mode="raw")
    assert status == 200 and np.array_equal(np.asarray(chunk), expected)
    client = PolicyClient(server.url, timeout=60)
    got = client.act([raw["full_image"], raw["wrist_image"]], raw["instruction"], raw["state"], image_mode="raw")
    assert np.array_equal(got, expected) and client.last_stats["batch_size"] == 1
    ref_stats = reference.model.last_stats  # the per-layer lengths the report prices FLOPs from travel too
    assert client.last_stats["kept_stage1"] == ref_stats.visual_after_stage1[0][0] + ref_stats.visual_after_stage1[0][1]
    assert client.last_stats["layer_lengths"] == [[r[0] for r in ref_stats.seq_len_per_layer],
                                                   [r[0] for r in ref_stats.kv_len_per_layer],
                                                   [r[0] for r in ref_stats.mlp_len_per_layer]]
    assert client.last_stats["visual_in"] == ref_stats.visual_in[0] == 512
    info = client.info()
    assert (info["method"], info["model_id"], info["num_images"], info["chunk"]) == ("team", "random:tiny:seed=0", 2, 8)
    assert KEY in info["unnorm_keys"] and info["auth"] is False
    assert info["image_mode"] == "prepared" and set(info["image_modes"]) == {"prepared", "raw"}
    assert info["image_size"] == 224 and info["max_prompt_tokens"] == 64


def test_a_frame_whose_size_contradicts_its_mode_is_refused(server: ServerProcess) -> None:
    raw = _raw(2)
    status, answer = _act(server.url, raw)  # raw env frames sent as if prepared
    assert status == 422 and answer["field"] == "full_image" and "image_mode" in answer["error"], answer
    status, answer = _act(server.url, _official(raw), image_mode="raw")  # would be rotated twice
    assert status == 422 and answer["field"] == "full_image" and "rotat" in answer["error"], answer
    status, answer = _act(server.url, _official(raw), image_mode="upside-down")
    assert status == 422 and answer["field"] == "image_mode", answer


def test_a_client_of_another_layout_hears_what_the_model_takes(server: ServerProcess) -> None:
    prepared = _official(_raw(3))
    aloha = {"full_image": prepared["full_image"], "left_wrist_image": prepared["wrist_image"],
             "right_wrist_image": prepared["wrist_image"], "state": np.zeros(14), "instruction": "fold the towel"}
    status, answer = _act(server.url, aloha)
    assert status == 422 and answer["field"] == "left_wrist_image", answer
    assert "full_image and wrist_image" in answer["error"] and "8-dim state" in answer["error"]
    status, answer = _act(server.url, {**prepared, "state": np.zeros(14)})
    assert status == 422 and answer["field"] == "state" and "8-dim" in answer["error"], answer


# ---------------------------------------------------------------------- item 2: TCP_NODELAY
def test_a_reused_connection_answers_without_a_delayed_ack_stall(server: ServerProcess) -> None:
    """Nagle's algorithm against the client's delayed ACK cost ~40 ms on every request after
    the first on a keep-alive connection; with TCP_NODELAY the second request is as fast."""
    conn = _conn(server.url, timeout=10)
    times = []
    try:
        for _ in range(6):
            t0 = time.perf_counter()
            conn.request("GET", "/health")
            resp = conn.getresponse()
            assert resp.status == 200 and json.loads(resp.read())["status"] == "ok"
            times.append(time.perf_counter() - t0)
    finally:
        conn.close()
    assert min(times[1:]) < 0.025, times  # every request after the first paid >= 40 ms before


# ---------------------------------------------------------------------- item 6: client errors are 4xx
def _payload(**changes: Any) -> bytes:
    payload = json.loads(json_numpy.dumps(_official(_raw(7))))
    for k, v in changes.items():
        if v is None:
            payload.pop(k)
        else:
            payload[k] = v
    return json.dumps(payload).encode()


def _raw_json(text: str) -> bytes:
    """The payload with ``text`` spliced in as raw JSON (for what json.dumps cannot write)."""
    return _payload()[:-1] + b", " + text.encode() + b"}"


BAD = {
    "malformed JSON": (b'{"instruction": "pick', 400, "body"),
    "missing instruction": (_payload(instruction=None), 422, "instruction"),
    "missing wrist image": (_payload(wrist_image=None), 422, "wrist_image"),
    "missing state": (_payload(state=None), 422, "state"),
    "image of the wrong shape": (_payload(full_image=encode_array(np.zeros((224, 224), np.uint8))), 422, "full_image"),
    "image of the wrong dtype": (_payload(wrist_image=encode_array(np.zeros((8, 8, 3), np.float64))), 422, "wrist_image"),
    "non-finite state": (_payload(state=encode_array(np.array([0.1] * 7 + [np.inf]))), 422, "state"),
    "NaN state as a JSON number": (_payload(state=[0.0] * 7 + [float("nan")]), 422, "state"),
    "unknown unnorm key": (_payload(unnorm_key="bridge_orig"), 422, "unnorm_key"),
    "oversized body": (b'{"pad": "' + b"x" * (5_300_000) + b'"}', 413, "body"),
    "double-encoded with extra keys": (json.dumps({"encoded": "{}", "state": [0]}).encode(), 422, "encoded"),
    # these five answered 500 before
    "impossible json-numpy shape": (
        _payload(full_image={"__numpy__": "", "dtype": "|u1", "shape": [0, 2**62, 3]}), 422, "full_image"),
    "5,000-digit episode number": (_raw_json('"episode": ' + "9" * 5000), 422, "episode"),
    "lone surrogate in the instruction": (_raw_json('"instruction": "pick up \\ud800"'), 422, "instruction"),
    "lone surrogate in the episode id": (_raw_json('"episode": "ep-\\udfff"'), 422, "episode"),
    "5,000-digit state value": (_raw_json('"state": [' + "1" * 5000 + ", 0, 0, 0, 0, 0, 0, 0]"), 422, "state"),
    # the instruction's token limit (--max-prompt-tokens 64)
    "instruction over the token limit": (_payload(instruction="pick up the bowl " * 40), 422, "instruction"),
    # nested-list arrays are capped (parsing them costs ~20x their base64)
    "nested-list body over its cap": (
        json.dumps({"full_image": np.zeros((700, 700, 3), np.uint8).tolist(), "instruction": "x"}).encode(),
        413, "body"),
}


@pytest.fixture(scope="module")
def good(reference: OFTPolicy) -> tuple[bytes, np.ndarray]:
    """One good request (as the official client sends it) and its expected answer."""
    raw = _raw(100)
    return json_numpy.dumps(_official(raw)).encode(), _direct(reference, raw)


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_request_gets_its_4xx_and_the_next_good_one_succeeds(
    case: str, server: ServerProcess, good: tuple[bytes, np.ndarray]
) -> None:
    body, status, field = BAD[case]
    got_status, answer = _post(server.url, body)
    assert got_status == status, (case, answer)
    assert isinstance(answer, dict) and answer["field"] == field and answer["error"], answer
    assert "Traceback" not in json.dumps(answer)
    if case == "instruction over the token limit":
        assert "tokens" in answer["error"] and "64" in answer["error"]
    status, chunk = _post(server.url, good[0])
    assert status == 200 and np.array_equal(np.asarray(chunk), good[1])


# ---------------------------------------------------------------------- item 3: episode state never lost silently
def test_an_episode_without_state_must_say_reset(server: ServerProcess) -> None:
    obs = _official(_raw(20))
    status, answer = _act(server.url, obs, episode="never-started")
    assert status == 409 and answer["field"] == "episode" and "reset" in answer["error"], answer
    assert _act(server.url, obs, episode="started", reset=True)[0] == 200
    assert _act(server.url, obs, episode="started")[0] == 200  # its state is held: it continues


# ---------------------------------------------------------------------- item 5: stalls and slow sockets
def test_health_answers_while_a_large_request_is_parsed(server: ServerProcess) -> None:
    """A 3.6 MB nested-list request (raw 360 x 360 frames) is parsed and prepared off the event
    loop: /health probes meanwhile answer within 100 ms (before, the loop froze for seconds)."""
    rng = np.random.default_rng(5)
    big = {"full_image": rng.integers(0, 256, (360, 360, 3)).tolist(),
           "wrist_image": rng.integers(0, 256, (360, 360, 3)).tolist(),
           "state": [0.0] * 8, "instruction": "stack the blocks", "image_mode": "raw"}
    body = json.dumps(big).encode()
    assert 3_000_000 < len(body) < 4 * 2**20
    result: dict[str, Any] = {}

    def send() -> None:
        result["status"] = _post(server.url, body)[0]

    sender = threading.Thread(target=send)
    probe = _conn(server.url, timeout=10)
    latencies = []
    try:
        sender.start()
        time.sleep(0.05)
        while sender.is_alive() and len(latencies) < 200:
            t0 = time.perf_counter()
            probe.request("GET", "/health")
            assert probe.getresponse().read()
            latencies.append(time.perf_counter() - t0)
    finally:
        sender.join(60)
        probe.close()
    assert result["status"] == 200
    assert len(latencies) >= 5, latencies  # the probes kept being answered while the request was worked on
    assert statistics.median(latencies) < 0.1 and max(latencies) < 1.0, latencies


def test_idle_and_slow_sockets_are_closed(server: ServerProcess) -> None:
    """--header-timeout-s 1: a silent connection and one that trickles its head are closed;
    --body-timeout-s 2: a body that stops arriving gets a 408."""
    host, port = server.url.removeprefix("http://").split(":")
    t0 = time.monotonic()
    silent = socket.create_connection((host, int(port)), timeout=10)
    slow_head = socket.create_connection((host, int(port)), timeout=10)
    slow_body = socket.create_connection((host, int(port)), timeout=10)
    try:
        slow_head.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\n")
        slow_body.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                          b"Content-Length: 1000\r\n\r\n{\"instruction\": ")
        assert silent.recv(100) == b""  # closed by the server
        assert slow_head.recv(100) == b""
        assert time.monotonic() - t0 < 6
        answer = b""
        while chunk := slow_body.recv(4096):  # the server closes the connection after its answer
            answer += chunk
        assert answer.startswith(b"HTTP/1.1 408"), answer
        assert b'"field":"body"' in answer
        assert time.monotonic() - t0 < 8
    finally:
        for s in (silent, slow_head, slow_body):
            s.close()


def test_a_client_hang_up_is_one_log_line(server: ServerProcess) -> None:
    host, port = server.url.removeprefix("http://").split(":")
    before = len(server.stderr)
    s = socket.create_connection((host, int(port)), timeout=10)
    s.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Length: 5000\r\n\r\n{\"instr")
    time.sleep(0.2)
    s.close()
    deadline = time.monotonic() + 10
    while not any("hung up" in line for line in server.stderr[before:]):
        assert time.monotonic() < deadline, server.stderr[before:]
        time.sleep(0.05)
    time.sleep(0.2)
    new = server.stderr[before:]
    assert len(new) == 1 and "Traceback" not in new[0], new


# ---------------------------------------------------------------------- item 3: bounded by bytes and idle time
def test_episode_state_is_bounded_by_bytes_and_idle_time_and_a_second_signal_exits_at_once() -> None:
    """VLA-Cache holds ~1.9 MiB per tiny episode: with --state-mb 5 the oldest are evicted
    (and say so when they come back); with --state-ttl-s 1.5 an idle episode expires.
    Then (the same process, to save a start): a slow upload holds the 120 s drain after
    SIGTERM, and a second SIGTERM exits at once (status 1)."""
    proc = ServerProcess("--random-model", "tiny", "--method", "vla_cache", "--state-mb", "5",
                         "--state-ttl-s", "1.5", "--max-wait-ms", "0", "--drain-s", "120", "--body-timeout-s", "120")
    stalled = None
    try:
        client = PolicyClient(proc.url, timeout=60)
        obs = _official(_raw(30))
        frames = [obs["full_image"], obs["wrist_image"]]
        for ep in "abcd":
            client.act(frames, obs["instruction"], obs["state"], ep, reset=True)
        health = client.health()
        assert 0 < health["state_bytes"] <= 5 * 2**20 and health["episodes_evicted"] >= 1, health
        assert health["episodes"] == 4 - health["episodes_evicted"]
        with pytest.raises(ServerError) as info:
            client.act(frames, obs["instruction"], obs["state"], "a")
        assert info.value.status == 409 and "evicted" in info.value.body["error"], info.value.body
        client.act(frames, obs["instruction"], obs["state"], "d")  # the newest is held
        time.sleep(2.0)
        with pytest.raises(ServerError) as info:
            client.act(frames, obs["instruction"], obs["state"], "d")
        assert info.value.status == 409 and "idle" in info.value.body["error"], info.value.body
        assert client.health()["episodes_expired"] >= 1

        stalled = _slow_upload(proc.url)
        time.sleep(0.3)
        t0 = time.monotonic()
        proc.proc.send_signal(signal.SIGTERM)
        time.sleep(1.0)
        assert proc.proc.poll() is None  # draining: waits for the slow upload
        proc.proc.send_signal(signal.SIGTERM)
        assert proc.proc.wait(10) == 1 and time.monotonic() - t0 < 6
        assert any("second signal" in line for line in proc.stderr)
    finally:
        if stalled is not None:
            stalled.close()
        proc.kill()


# ---------------------------------------------------------------------- auth
def test_auth_on(tmp_path: Path, reference: OFTPolicy) -> None:
    token = "s3cret-token-0123456789"
    (tmp_path / "token").write_text(token + "\n")
    (tmp_path / "token").chmod(0o600)
    proc = ServerProcess("--random-model", "tiny", "--token-file", str(tmp_path / "token"), "--drain-s", "2",
                         "--body-timeout-s", "120", token=token)
    stalled = None
    try:
        raw = _raw(3)
        body = json_numpy.dumps(_official(raw)).encode()
        for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": f"Basic {token}"},
                        {"Authorization": f"Bearer {token}x"}):
            status, answer = _post(proc.url, body, headers)
            assert status == 401 and answer["field"] == "Authorization", (headers, answer)
        with pytest.raises(ServerError) as info:
            PolicyClient(proc.url).info()  # everything but /health needs it
        assert info.value.status == 401
        assert PolicyClient(proc.url).health() == {"status": "ok"}  # a liveness probe learns nothing else
        status, chunk = _post(proc.url, body, {"Authorization": f"Bearer {token}"})
        assert status == 200 and np.array_equal(np.asarray(chunk), _direct(reference, raw))
        client = PolicyClient(proc.url, token=token)
        assert client.info()["auth"] is True and client.health()["answered"] == 1

        # then (the same process, to save a start): with --drain-s 2 a stalled upload cannot hold SIGTERM's drain
        stalled = _slow_upload(proc.url, token)
        time.sleep(0.3)
        t0 = time.monotonic()
        assert proc.terminate(timeout=30) == 0
        assert time.monotonic() - t0 < 12
    finally:
        if stalled is not None:
            stalled.close()
        proc.kill()


# ---------------------------------------------------------------------- item 4 and shutdown
def test_queue_bound_abandoned_requests_and_sigterm(reference: OFTPolicy) -> None:
    """--max-queue 3 with a 4 s batch window: a request whose client hangs up while queued is
    dropped, never computed; three robots' requests fill the queue, a fourth gets a 503 with
    Retry-After; SIGTERM then answers the three, batched together, each with its own chunk."""
    proc = ServerProcess("--random-model", "tiny", "--max-batch", "8", "--max-wait-ms", "4000", "--max-queue", "3")
    monitor = PolicyClient(proc.url, timeout=10)

    def wait_for(what: Any, label: str) -> None:
        deadline = time.monotonic() + 30
        while not what(monitor.health()):
            assert time.monotonic() < deadline, label
            time.sleep(0.05)

    observations = [_raw(200 + i) for i in range(3)]
    answers: dict[int, Any] = {}

    def robot(i: int) -> None:
        client = PolicyClient(proc.url, timeout=120)
        o = observations[i]
        try:
            chunk = client.act([o["full_image"], o["wrist_image"]], o["instruction"], o["state"], f"robot-{i}",
                               reset=True, image_mode="raw")
            answers[i] = (chunk, client.last_stats)
        except Exception as e:  # noqa: BLE001 - recorded and asserted on below
            answers[i] = e

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(3)]
    try:
        host, port = proc.url.removeprefix("http://").split(":")
        quitter = socket.create_connection((host, int(port)), timeout=10)
        body = json_numpy.dumps(_official(_raw(199))).encode()
        quitter.sendall(b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
                        + str(len(body)).encode() + b"\r\n\r\n" + body)
        wait_for(lambda h: h["pending"] == 1, "the first request never reached the batcher")
        quitter.close()
        wait_for(lambda h: h["pending"] == 0, "the abandoned request stayed queued")
        for t in threads:
            t.start()
        wait_for(lambda h: h["pending"] == 3, "the three requests never reached the batcher")
        status, answer, headers = _post_full(proc.url, body)
        assert status == 503 and int(headers["retry-after"]) >= 1 and "--max-queue" in answer["error"], answer
        health = monitor.health()
        assert health["refused_queue_full"] == 1 and health["answered"] == 0
        code = proc.terminate()
        for t in threads:
            t.join(timeout=120)
    finally:
        proc.kill()
    assert code == 0 and any("stopped" in line for line in proc.stderr), proc.stderr
    for i, o in enumerate(observations):
        assert not isinstance(answers[i], Exception), answers[i]
        chunk, stats = answers[i]
        assert stats["batch_size"] == 3  # the abandoned request was not in the forward
        np.testing.assert_allclose(chunk, _direct(reference, o), **TOL)
    with pytest.raises(ServerError):
        PolicyClient(proc.url, timeout=5).health()  # gone: new requests are refused
