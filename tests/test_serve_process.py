"""A real ``team-vla serve`` process on a free 127.0.0.1 port, with the tiny random model.

Each server start costs a few seconds (torch import + model build); every request loop
here is bounded in count and carries a timeout.
"""

from __future__ import annotations

import http.client
import json
import threading
import time
from pathlib import Path
from typing import Any, Iterator

import json_numpy
import numpy as np
import pytest

from team_vla.eval.policy import OFTPolicy, build_policy
from team_vla.serve import PolicyClient, ServerError
from team_vla.serve.process import ServerProcess
from team_vla.serve.wire import encode_array

KEY = "libero_spatial_no_noops"
TOL = dict(rtol=1e-5, atol=1e-5)


def _obs(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "full_image": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
        "state": rng.normal(size=8),
        "instruction": f"put the bowl number {seed} on the plate",
    }


def _post(url: str, body: bytes, headers: dict[str, str] | None = None, path: str = "/act") -> tuple[int, Any]:
    """A bare HTTP POST, as an official client (requests + json-numpy) would make it."""
    host, port = url.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    try:
        conn.request("POST", path, body=body, headers={"Content-Type": "application/json", **(headers or {})})
        resp = conn.getresponse()
        return resp.status, json_numpy.loads(resp.read())
    finally:
        conn.close()


@pytest.fixture(scope="module")
def reference() -> OFTPolicy:
    """The same policy as the served one, in this process."""
    return build_policy(suite="libero_spatial", random_model="tiny", method="team")


def _direct(policy: OFTPolicy, obs: dict[str, Any]) -> np.ndarray:
    policy.reset()  # a request without an episode id is the first frame of a fresh episode
    return policy.model.predict_action(
        [obs["full_image"], obs["wrist_image"]], obs["instruction"], obs["state"], unnorm_key=KEY
    )


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    proc = ServerProcess("--random-model", "tiny", "--max-body-mb", "1", "--max-wait-ms", "0")
    try:
        yield proc
    finally:
        assert proc.terminate() == 0


def test_official_payload_in_both_encodings_returns_predict_action(server: ServerProcess, reference: OFTPolicy) -> None:
    obs = _obs(1)
    expected = _direct(reference, obs)
    status, plain = _post(server.url, json_numpy.dumps(obs).encode())
    assert status == 200 and isinstance(plain, list) and len(plain) == 8  # one (7,) array per step
    assert np.array_equal(np.asarray(plain), expected)
    status, text = _post(server.url, json.dumps({"encoded": json_numpy.dumps(obs)}).encode())
    assert status == 200 and isinstance(text, str)  # double-encoded in, double-encoded out
    assert np.array_equal(np.asarray(json_numpy.loads(text)), expected)
    client = PolicyClient(server.url, timeout=60)
    got = client.act([obs["full_image"], obs["wrist_image"]], obs["instruction"], obs["state"])
    assert np.array_equal(got, expected) and client.last_stats["batch_size"] == 1
    assert client.last_stats["kept_stage1"] == reference.model.last_stats.visual_after_stage1[0][0] + \
        reference.model.last_stats.visual_after_stage1[0][1]
    ref_stats = reference.model.last_stats  # the per-layer lengths the report prices FLOPs from travel too
    assert client.last_stats["layer_lengths"] == [[r[0] for r in ref_stats.seq_len_per_layer],
                                                   [r[0] for r in ref_stats.kv_len_per_layer],
                                                   [r[0] for r in ref_stats.mlp_len_per_layer]]
    assert client.last_stats["visual_in"] == ref_stats.visual_in[0] == 512
    info = client.info()
    assert (info["method"], info["model_id"], info["num_images"], info["chunk"]) == ("team", "random:tiny:seed=0", 2, 8)
    assert KEY in info["unnorm_keys"] and info["auth"] is False


def _good(server: ServerProcess, reference: OFTPolicy, seed: int) -> None:
    obs = _obs(seed)
    status, chunk = _post(server.url, json_numpy.dumps(obs).encode())
    assert status == 200
    assert np.array_equal(np.asarray(chunk), _direct(reference, obs))


def _payload(**changes: Any) -> bytes:
    payload = json.loads(json_numpy.dumps(_obs(7)))
    for k, v in changes.items():
        if v is None:
            payload.pop(k)
        else:
            payload[k] = v
    return json.dumps(payload).encode()


BAD = {
    "malformed JSON": (b'{"instruction": "pick', 400, "body"),
    "missing instruction": (_payload(instruction=None), 422, "instruction"),
    "missing wrist image": (_payload(wrist_image=None), 422, "wrist_image"),
    "missing state": (_payload(state=None), 422, "state"),
    "image of the wrong shape": (_payload(full_image=encode_array(np.zeros((128, 128), np.uint8))), 422, "full_image"),
    "image of the wrong dtype": (_payload(wrist_image=encode_array(np.zeros((8, 8, 3), np.float64))), 422, "wrist_image"),
    "non-finite state": (_payload(state=encode_array(np.array([0.1] * 7 + [np.inf]))), 422, "state"),
    "NaN state as a JSON number": (_payload(state=[0.0] * 7 + [float("nan")]), 422, "state"),
    "unknown unnorm key": (_payload(unnorm_key="bridge_orig"), 422, "unnorm_key"),
    "oversized body": (b'{"pad": "' + b"x" * (1_100_000) + b'"}', 413, "body"),
    "double-encoded with extra keys": (json.dumps({"encoded": "{}", "state": [0]}).encode(), 422, "encoded"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_request_gets_its_4xx_and_the_next_good_one_succeeds(
    case: str, server: ServerProcess, reference: OFTPolicy
) -> None:
    body, status, field = BAD[case]
    got_status, answer = _post(server.url, body)
    assert got_status == status, (case, answer)
    assert isinstance(answer, dict) and answer["field"] == field and answer["error"], answer
    assert "Traceback" not in json.dumps(answer)
    _good(server, reference, seed=100 + list(BAD).index(case))


def test_auth_on(tmp_path: Path, reference: OFTPolicy) -> None:
    token = "s3cret-token-0123456789"
    (tmp_path / "token").write_text(token + "\n")
    proc = ServerProcess("--random-model", "tiny", "--token-file", str(tmp_path / "token"), token=token)
    try:
        body = json_numpy.dumps(_obs(3)).encode()
        for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": f"Basic {token}"},
                        {"Authorization": f"Bearer {token}x"}):
            status, answer = _post(proc.url, body, headers)
            assert status == 401 and answer["field"] == "Authorization", (headers, answer)
        with pytest.raises(ServerError) as info:
            PolicyClient(proc.url).health()  # every endpoint needs it
        assert info.value.status == 401
        status, chunk = _post(proc.url, body, {"Authorization": f"Bearer {token}"})
        assert status == 200 and np.array_equal(np.asarray(chunk), _direct(reference, _obs(3)))
        client = PolicyClient(proc.url, token=token)
        assert client.info()["auth"] is True and client.health()["status"] == "ok"
    finally:
        assert proc.terminate() == 0


def test_sigterm_answers_every_request_in_flight(reference: OFTPolicy) -> None:
    """Three robots' requests wait in the batcher (4 s window) when SIGTERM arrives: all three
    are answered, batched together, each with its own chunk; then the process exits 0."""
    proc = ServerProcess("--random-model", "tiny", "--max-batch", "8", "--max-wait-ms", "4000")
    observations = [_obs(200 + i) for i in range(3)]
    answers: dict[int, Any] = {}

    def robot(i: int) -> None:
        client = PolicyClient(proc.url, timeout=120)
        o = observations[i]
        try:
            chunk = client.act([o["full_image"], o["wrist_image"]], o["instruction"], o["state"], f"robot-{i}")
            answers[i] = (chunk, client.last_stats)
        except Exception as e:  # noqa: BLE001 - recorded and asserted on below
            answers[i] = e

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(3)]
    try:
        for t in threads:
            t.start()
        monitor = PolicyClient(proc.url, timeout=10)
        deadline = time.monotonic() + 30
        while monitor.health()["pending"] < 3:
            assert time.monotonic() < deadline, "the three requests never reached the batcher"
            time.sleep(0.05)
        code = proc.terminate()
        for t in threads:
            t.join(timeout=120)
    finally:
        proc.kill()
    assert code == 0 and any("stopped" in line for line in proc.stderr), proc.stderr
    for i, o in enumerate(observations):
        assert not isinstance(answers[i], Exception), answers[i]
        chunk, stats = answers[i]
        assert stats["batch_size"] == 3
        np.testing.assert_allclose(chunk, _direct(reference, o), **TOL)
    with pytest.raises(ServerError):
        PolicyClient(proc.url, timeout=5).health()  # gone: new requests are refused
