"""``team-vla eval --server ws://...``: our LIBERO harness against openpi's own
``WebsocketPolicyServer`` (``openpi-server``, a test dependency) wrapping our local pi0
policy, equal to a local ``team-vla eval --random-model pi0-tiny`` run, episode for episode.

openpi's server knows no episodes. The wrapper below does, per connection (our client opens
one per episode), what the local rollout does at an episode's start: it seeds the process's
RNGs with that episode's seed (``seed_everything``) and resets the policy; then each
observation is the local ``Pi0Policy.query`` on the frames openpi's client prepared. Each
process (the server, each eval) is its own, as users run them.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla.eval import protocol as P

from store_rows import episode_rows
from test_serve_eval_libero import SAME

pytestmark = [pytest.mark.libero, pytest.mark.slow]  # two evals of two real LIBERO episodes, ~2-3 min on 2 cores
REPO = Path(__file__).resolve().parents[1]
SUITE, SEED, TRIALS, STEPS = "libero_spatial", 7, 2, 10

#: openpi's WebsocketPolicyServer around our local pi0 policy, seeded per episode (connection)
SERVER = """
import os, sys
import numpy as np
from openpi_server import WebsocketPolicyServer
from openpi_client import base_policy
from team_vla.families import PolicySpec, build_policy
from team_vla.eval.rollout import seed_everything

seeds = [int(s) for s in os.environ["TEAM_VLA_TEST_SEEDS"].split(",")]
policy = build_policy(PolicySpec(suite="libero_spatial", random_model="pi0-tiny", method="team"))

class Wrapped(base_policy.BasePolicy):
    starting = False
    def infer(self, obs):
        if self.starting:  # the episode's first observation: what run_episode does at its start
            seed_everything(seeds.pop(0))
            policy.reset()
            self.starting = False
        frames = [obs["observation/image"], obs["observation/wrist_image"]]
        actions = policy.model.predict_action(frames, obs["prompt"], obs["observation/state"], rotate=False)
        return {"actions": actions}

wrapped = Wrapped()

class Server(WebsocketPolicyServer):
    async def _handler(self, websocket):
        wrapped.starting = True
        await super()._handler(websocket)

server = Server(wrapped, host="127.0.0.1", port=int(sys.argv[1]), metadata={"model": policy.info.model_id,
                "method": policy.info.method, "method_config": policy.info.config, "preset": policy.info.preset,
                "device": policy.info.device, "dtype": policy.info.dtype})
print("serving", flush=True)
server.serve_forever()
"""

#: ``team-vla eval`` in a fresh process, saving every chunk the policy answered (local or served)
DRIVER = """
import os, sys
import numpy as np
from team_vla import cli
from team_vla.eval.pi0_policy import Pi0Policy
from team_vla.serve.ws_client import OpenpiRemotePolicy

chunks = []
def recording(real):
    def query(self, inputs, instruction):
        result = real(self, inputs, instruction)
        chunks.append(result.actions.copy())
        np.save(os.environ["TEAM_VLA_TEST_ACTIONS"], np.stack(chunks))
        return result
    return query
for cls in (Pi0Policy, OpenpiRemotePolicy):
    cls.query = recording(cls.query)
sys.exit(cli.main(sys.argv[1:]))
"""


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
    env["PYTHONPATH"] = str(REPO / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return {**env, **extra}


def _eval(tmp_path: Path, name: str, *args: str) -> tuple[np.ndarray, list[dict[str, Any]]]:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    db = tmp_path / f"{name}.sqlite"
    proc = subprocess.run(
        [sys.executable, str(driver), "eval", "--suite", SUITE, "--tasks", "0", "--trials", str(TRIALS), "--seed",
         str(SEED), "--max-steps", str(STEPS), "--no-progress", "--db", str(db), *args],
        env=_env(TEAM_VLA_TEST_ACTIONS=str(tmp_path / f"{name}.npy")), cwd=tmp_path, capture_output=True, text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return np.load(tmp_path / f"{name}.npy"), episode_rows(db)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_eval_against_openpis_own_server_equals_a_local_run_episode_for_episode(tmp_path: Path) -> None:
    seeds = [P.episode_seed(SEED, SUITE, 0, trial) for trial in range(TRIALS)]
    (tmp_path / "server.py").write_text(SERVER)
    port = _free_port()
    server = subprocess.Popen([sys.executable, str(tmp_path / "server.py"), str(port)],
                              env=_env(TEAM_VLA_TEST_SEEDS=",".join(map(str, seeds))), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None and "serving" in server.stdout.readline()
        deadline = time.monotonic() + 60
        import urllib.request

        while True:  # openpi's /healthz once the socket listens
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as resp:
                    assert resp.read() == b"OK\n"
                break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None
                time.sleep(0.2)
        served_actions, served_rows = _eval(tmp_path, "served", "--server", f"ws://127.0.0.1:{port}")
    finally:
        server.terminate()
        _, err = server.communicate(timeout=30)
    local_actions, local_rows = _eval(tmp_path, "local", "--random-model", "pi0-tiny", "--method", "team")

    queries = -(-STEPS // 5)  # 5 actions executed per query (replan_steps)
    assert served_actions.shape == local_actions.shape == (TRIALS * queries, 5, 7)
    assert np.array_equal(served_actions, local_actions)  # every chunk of both episodes, bit for bit
    assert len(served_rows) == len(local_rows) == TRIALS
    for served, local in zip(served_rows, local_rows):
        assert served["status"] == "finished" and served["steps"] == STEPS and served["num_queries"] == queries
        # the run is identified by what the server's metadata names: here the local policy's own
        assert {k: served[k] for k in SAME if k not in ("kept_stage1_mean", "kept_stage2_mean")} == \
            {k: local[k] for k in SAME if k not in ("kept_stage1_mean", "kept_stage2_mean")}
    assert not re.search(r"Traceback", err), err[-2000:]
