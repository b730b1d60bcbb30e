"""``team-vla eval --server URL``: a real capped LIBERO episode here, the model in a served process.

One real MuJoCo episode per run (about 20-40 s each on 2 cores), so one test. Each eval
runs in its own process, as a user runs it (and so that no earlier test's EGL state can
break the simulator).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla.serve.client import PolicyClient
from team_vla.serve.process import ServerProcess

from store_rows import episode_rows

pytestmark = pytest.mark.libero
REPO = Path(__file__).resolve().parents[1]

#: what identifies an episode's outcome (latency and wall-time columns measure the transport)
SAME = (
    "run_key", "suite", "task_id", "task_name", "instruction", "trial", "seed", "status", "success", "steps",
    "max_steps", "num_queries", "kept_stage1_mean", "kept_stage2_mean", "method", "config_json", "model_id",
    "team_vla_version", "device",
)


#: runs ``team-vla eval`` in a fresh process (its own EGL/MuJoCo state), saving every chunk
#: the policy answered (served or local) to ``TEAM_VLA_TEST_ACTIONS`` as it goes
DRIVER = """
import os, sys
import numpy as np
from team_vla import cli
from team_vla.eval.policy import OFTPolicy
from team_vla.serve.client import RemotePolicy

chunks = []
def recording(real):
    def query(self, inputs, instruction):
        result = real(self, inputs, instruction)
        chunks.append(result.actions.copy())
        np.save(os.environ["TEAM_VLA_TEST_ACTIONS"], np.stack(chunks))
        return result
    return query
for cls in (OFTPolicy, RemotePolicy):
    cls.query = recording(cls.query)
sys.exit(cli.main(sys.argv[1:]))
"""


def _eval(tmp_path: Path, name: str, *args: str, max_steps: int = 16) -> tuple[np.ndarray, dict[str, Any], str]:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
    env["PYTHONPATH"] = str(REPO / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["TEAM_VLA_TEST_ACTIONS"] = str(tmp_path / f"{name}.npy")
    db = tmp_path / f"{name}.sqlite"
    proc = subprocess.run(
        [sys.executable, str(driver), "eval", "--suite", "libero_spatial", "--tasks", "0", "--trials", "1",
         "--max-steps", str(max_steps), "--no-progress", "--db", str(db), *args],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (row,) = episode_rows(db)
    return np.load(tmp_path / f"{name}.npy"), row, proc.stdout


def test_eval_against_a_served_model_equals_a_local_run(tmp_path: Path) -> None:
    server = ServerProcess("--random-model", "tiny", "--method", "team")
    try:
        served_actions, served_row, served_out = _eval(tmp_path, "served", "--server", server.url)
        health = PolicyClient(server.url).health()
    finally:
        assert server.terminate() == 0
    local_actions, local_row, local_out = _eval(tmp_path, "local", "--random-model", "tiny", "--method", "team")
    assert "libero_spatial: 0/1 successful" in served_out and "libero_spatial: 0/1 successful" in local_out

    # same seed, same actions: every chunk of the episode, bit for bit
    assert served_actions.shape == local_actions.shape == (2, 8, 7)
    assert np.array_equal(served_actions, local_actions)
    assert health["answered"] == 2 and health["episodes"] == 1  # one episode id, reset at its start

    assert {k: served_row[k] for k in SAME} == {k: local_row[k] for k in SAME}
    assert served_row["status"] == "finished" and served_row["steps"] == 16 and served_row["num_queries"] == 2
    assert 0 < served_row["kept_stage1_mean"] < 512 and served_row["latency_mean_ms"] > 0


@pytest.mark.slow  # two real LIBERO episodes (served + local); CI's slow pass runs it
def test_specprune_served_takes_every_steps_frames_and_equals_a_local_run(tmp_path: Path) -> None:
    """SpecPrune compares a query with an env-step frame 1-5 steps back: the served eval posts
    every executed step's frames to /observe, so the second query prunes as a local run does."""
    server = ServerProcess("--random-model", "tiny", "--method", "specprune")
    try:
        assert PolicyClient(server.url).info()["needs_step_frames"] is True
        served_actions, served_row, _ = _eval(tmp_path, "served", "--server", server.url, max_steps=9)
        health = PolicyClient(server.url).health()
    finally:
        assert server.terminate() == 0
    local_actions, local_row, _ = _eval(tmp_path, "local", "--random-model", "tiny", "--method", "specprune",
                                        max_steps=9)
    assert served_row["error_type"] is None and local_row["error_type"] is None, served_row["error_message"]
    assert served_row["num_queries"] == local_row["num_queries"] >= 2 and health["answered"] == served_row["num_queries"]
    assert np.array_equal(served_actions, local_actions)
    assert {k: served_row[k] for k in SAME} == {k: local_row[k] for k in SAME}  # kept tokens included
