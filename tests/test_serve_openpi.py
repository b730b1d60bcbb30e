"""``team-vla serve --random-model pi05-tiny`` (the openpi websocket protocol) as a real process,
driven by openpi's own published client (``openpi-client``, a test dependency).

One server process (with a token) serves the module. The local reference is the same
policy built in this process: each episode's noise generator starts from seed 0 there as on
the server, so an answer at batch 1 equals the local ``predict_action`` bit for bit.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from collections import deque
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest
import torch

from team_vla.eval import protocol as P
from team_vla.eval.pi0_policy import REPLAN_STEPS, Pi0Policy
from team_vla.families import PolicySpec, build_policy
from team_vla.serve.process import ServerProcess

from openpi_client import image_tools  # the [openpi] test extra (scripts/setup.sh installs it)
from openpi_client.websocket_client_policy import WebsocketClientPolicy

TOKEN = "openpi-test-token-0123456789"
SUITE = "libero_spatial"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    token_file = tmp_path_factory.mktemp("openpi") / "token"
    token_file.write_text(TOKEN)
    token_file.chmod(0o600)
    proc = ServerProcess("--random-model", "pi05-tiny", "--suite", SUITE, "--max-wait-ms", "0",
                         "--token-file", str(token_file))
    try:
        yield proc
    finally:
        assert proc.terminate() == 0
    assert "Traceback" not in "".join(proc.stderr)


@pytest.fixture(scope="module")
def local() -> Pi0Policy:
    return build_policy(PolicySpec(suite=SUITE, random_model="pi05-tiny", method="team"))


def _client(server: ServerProcess, api_key: str | None = TOKEN) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(server.url, api_key=api_key)


class LocalEpisode:
    """What the server does for one connection, in this process: seed 0 at the start."""

    def __init__(self, policy: Pi0Policy) -> None:
        self.policy = policy
        policy.reset()
        self.gen = torch.Generator().manual_seed(0)

    def act(self, frames: list[np.ndarray], prompt: str, state: np.ndarray, rotate: bool = False) -> np.ndarray:
        return self.policy.model.predict_action(frames, prompt, state, rotate=rotate, generator=self.gen)


def _prepared(frame: np.ndarray) -> np.ndarray:
    """openpi's LIBERO example's preparation of an env frame."""
    return image_tools.convert_to_uint8(image_tools.resize_with_pad(np.ascontiguousarray(frame[::-1, ::-1]), 224, 224))


def _element(seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    raw = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    return {"observation/image": _prepared(raw[0]), "observation/wrist_image": _prepared(raw[1]),
            "observation/state": rng.normal(size=8), "prompt": "put the black bowl on the plate", "raw": raw}


def _send(element: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in element.items() if k != "raw"}


# ---------------------------------------------------------------------- the published client
@pytest.mark.slow  # 35 s: a LIBERO env and 25 sim steps (the other tests here take ~15 s with the server start)
@pytest.mark.libero
def test_openpis_client_runs_a_capped_libero_episode_each_answer_a_local_predict_action(
        server: ServerProcess, local: Pi0Policy) -> None:
    """openpi's LIBERO example's loop (examples/libero/main.py: 10 dummy steps, frames rotated
    180 and resize_with_pad 224, uint8, the state from eef pos / axis-angle / gripper qpos,
    ``replan_steps`` 5 of each chunk), capped at 15 policy steps = 3 queries."""
    from team_vla.eval.libero_env import close_env, list_tasks, load_init_states, make_env, reset_env

    task = list_tasks(SUITE)[0]
    env = make_env(task)
    client = _client(server)
    reference = LocalEpisode(local)
    answers = 0
    try:
        obs = reset_env(env, load_init_states(task)[0], 0)
        plan: deque[np.ndarray] = deque()
        for t in range(10 + 15):
            if t < 10:
                obs, _, _, _ = env.step([0.0] * 6 + [-1.0])
                continue
            img, wrist = _prepared(obs[P.AGENT_VIEW_KEY]), _prepared(obs[P.WRIST_VIEW_KEY])
            if not plan:
                state = np.concatenate((obs[P.EEF_POS_KEY], P.quat2axisangle(obs[P.EEF_QUAT_KEY]),
                                        obs[P.GRIPPER_QPOS_KEY]))
                element = {"observation/image": img, "observation/wrist_image": wrist, "observation/state": state,
                           "prompt": str(task.language)}
                result = client.infer(element)
                chunk = result["actions"]
                expected = reference.act([img, wrist], task.language, state)
                assert chunk.shape == (10, 7) and chunk.dtype == np.float64
                assert np.array_equal(chunk, expected), np.abs(chunk - expected).max()
                assert result["server_timing"]["infer_ms"] > 0 and result["team_vla"]["batch_size"] == 1
                answers += 1
                plan.extend(chunk[:REPLAN_STEPS])
            obs, _, done, _ = env.step(plan.popleft().tolist())
            if done:
                break
    finally:
        close_env(env)
    assert answers == 3


def test_metadata_healthz_and_a_wrong_or_missing_api_key(server: ServerProcess) -> None:
    meta = _client(server).get_server_metadata()
    assert meta["protocol"] == "openpi" and meta["family"] == "pi05" and meta["method"] == "team"
    assert meta["action_horizon"] == 10 and meta["compile"] == "eager" and meta["auth"] is True
    assert meta["observation_keys"] == ["observation/image", "observation/wrist_image", "observation/state", "prompt"]
    with urllib.request.urlopen(server.http_url + "/healthz", timeout=10) as resp:  # no key needed, as openpi's
        assert resp.status == 200 and resp.read() == b"OK\n"
    import websockets

    for key in (None, "wrong-token-0123456789abcdef", TOKEN + "x"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as info:
            _client(server, api_key=key)
        assert info.value.response.status_code == 403
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(server.http_url + "/info", timeout=10)
    assert err.value.code == 401
    req = urllib.request.Request(server.http_url + "/info", headers={"Authorization": f"Api-Key {TOKEN}"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        assert json.loads(resp.read())["model"] == meta["model"]


def test_errors_are_one_text_frame_and_the_connection_stays_usable(server: ServerProcess, local: Pi0Policy) -> None:
    client = _client(server)
    reference = LocalEpisode(local)
    element = _element(1)
    frames = [element["observation/image"], element["observation/wrist_image"]]
    droid = {"observation/exterior_image_1_left": frames[0], "observation/wrist_image_left": frames[1],
             "observation/joint_position": np.zeros(7), "observation/gripper_position": np.zeros(1), "prompt": "x"}
    aloha = {"images": {"cam_high": frames[0]}, "state": np.zeros(14), "prompt": "x"}
    bad = [
        (droid, "DROID"), (aloha, "ALOHA"),
        ({**_send(element), "observation/state": np.zeros(7)}, "observation/state"),
        ({**_send(element), "observation/image": frames[0].astype(np.float32)}, "dtype must be uint8"),
        ({**_send(element), "observation/image": element["raw"][0]}, "image_mode 'prepared'"),
        ({**_send(element), "prompt": "\u200b"}, "prompt"),
        ({**_send(element), "promt": "x"}, "did you mean 'prompt'"),
    ]
    first = client.infer(_send(element))["actions"]
    assert np.array_equal(first, reference.act(frames, element["prompt"], element["observation/state"]))
    for obs, needle in bad:
        with pytest.raises(RuntimeError, match="Error in inference server") as info:
            client.infer(obs)
        assert needle in str(info.value) and "Traceback" not in str(info.value), str(info.value)
    # the same connection goes on: its episode's noise advanced by one query, as locally
    second = client.infer(_send(element))["actions"]
    assert np.array_equal(second, reference.act(frames, element["prompt"], element["observation/state"]))
    assert not np.array_equal(first, second)
    # "reset": true starts the episode over (seed 0 again); raw env frames as an explicit choice
    again = client.infer({**_send(element), "reset": True})["actions"]
    assert np.array_equal(again, first)
    raw = client.infer({**_send(element), "observation/image": element["raw"][0],
                        "observation/wrist_image": element["raw"][1], "image_mode": "raw"})["actions"]
    reference = LocalEpisode(local)
    reference.act(frames, element["prompt"], element["observation/state"])  # the reset frame's draw
    assert np.array_equal(raw, reference.act(element["raw"], element["prompt"], element["observation/state"],
                                             rotate=True))
