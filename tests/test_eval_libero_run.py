"""Real LIBERO simulation: the observation/action path, a CLI episode, and kill + resume.

These run real MuJoCo episodes (env creation ~8 s, each reset ~8 s, each step ~0.2-0.4 s on
2 CPU cores), so episodes are capped with ``--max-steps`` and trials kept to 1-2.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

import team_vla
from team_vla import cli
from team_vla.eval import protocol as P
from team_vla.eval.libero_env import close_env, list_tasks, load_init_states, make_env
from team_vla.eval.policy import QueryResult, fit_to_depth
from team_vla.eval.rollout import run_episode
from store_rows import episode_rows

pytestmark = pytest.mark.libero

REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- observations and actions
class SpyPolicy:
    """Keeps every input it is queried with; answers with a known chunk."""

    GRIPPER = [0.93, 0.02, 0.6, 0.4, 1.0, 0.0, 0.75, 0.1]  # -> -1, +1, -1, +1, -1, +1, -1, +1

    def __init__(self) -> None:
        self.inputs: list[P.PolicyInput] = []

    def reset(self) -> None:
        pass

    def query(self, inputs: P.PolicyInput, instruction: str) -> QueryResult:
        self.inputs.append(inputs)
        chunk = np.zeros((8, 7))
        chunk[:, 2] = 0.001 * np.arange(1, 9)  # tiny upward motion, recognisable in the env log
        chunk[:, 6] = self.GRIPPER
        return QueryResult(chunk, latency_ms=1.0)


def _frame_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return float(d.mean()), float((d.max(axis=-1) > 8).mean())


def test_observations_and_actions_follow_the_protocol_on_real_frames(golden_dir: Path) -> None:
    """libero_spatial task 0, initial state 0, env seed 0, after the 10 no-ops: the frames and
    state the policy gets are the ones the official pipeline rendered for the golden file."""
    from team_vla.models.prismatic.image import libero_pipeline

    golden = np.load(golden_dir / "preprocess_tf.npz")
    task = list_tasks("libero_spatial")[0]
    env = make_env(task)
    sent: list[list[float]] = []
    real_step = env.step

    def spy_step(action: Any) -> Any:
        sent.append(list(action))
        return real_step(action)

    env.step = spy_step
    policy = SpyPolicy()
    try:
        result = run_episode(env, policy, task.language, load_init_states(task)[0], seed=0, max_steps=10)
    finally:
        close_env(env)

    # what reached env.step: 10 no-ops, then the chunk with the gripper transform applied
    assert len(sent) == 20 and result.steps == 10 and len(policy.inputs) == 2
    assert sent[:10] == [list(P.NOOP_ACTION)] * 10
    executed = np.array(sent[10:18])
    np.testing.assert_allclose(executed[:, 2], 0.001 * np.arange(1, 9))
    assert executed[:, 6].tolist() == [-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0]
    assert all(isinstance(a, list) and len(a) == 7 for a in sent)

    first = policy.inputs[0]
    for name, frame in (("agentview", first.agent_frame), ("wrist", first.wrist_frame)):
        assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
        assert frame.std() > 10 and frame.min() < 60 and frame.max() > 180  # a real scene, full range
        ref = golden[f"libero_spatial_{name}_input"]  # the official pipeline's input: rotated 180
        mean, far = _frame_distance(P.upright(frame), ref)
        assert mean < 0.5 and far < 0.005, (name, mean, far)
        unrotated_mean, _ = _frame_distance(frame, ref)
        assert unrotated_mean > 10 * max(mean, 0.1), "the raw env frame must be upside down"
        # the model's processor turns the raw frame into the official 224 x 224 crop
        seen = libero_pipeline(frame)
        assert seen.shape == (224, 224, 3) and seen.dtype == np.uint8
        mean, far = _frame_distance(seen, golden[f"libero_spatial_{name}_cropped"])
        assert mean < 1.0 and far < 0.01, (name, mean, far)

    state = golden["libero_spatial_state"]  # eef pos (3), eef quat xyzw (4), gripper qpos (2)
    expected = np.concatenate([state[:3], P.quat2axisangle(state[3:7]), state[7:9]])
    assert first.proprio.shape == (8,) and first.proprio.dtype == np.float64
    np.testing.assert_allclose(first.proprio, expected, atol=1e-6)  # the golden state is float32 (ulp 6e-8 at 1)
    # the second query sees the robot after the 8 executed actions
    assert not np.allclose(policy.inputs[1].proprio, first.proprio)


# ---------------------------------------------------------------------- the CLI, end to end
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "team_vla.cli", *args]


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}


def test_cli_runs_a_real_episode_with_team_and_stores_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db, videos = tmp_path / "results.sqlite", tmp_path / "videos"
    proc = subprocess.run(
        _cli("eval", "--suite", "libero_spatial", "--random-model", "tiny", "--method", "team", "--tasks", "0",
             "--trials", "1", "--max-steps", "16", "--db", str(db), "--video-dir", str(videos)),
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "libero_spatial: 0/1 successful" in proc.stdout
    assert "success 0/1" in proc.stderr  # the progress bar's running success rate

    (row,) = episode_rows(db)
    task = list_tasks("libero_spatial")[0]
    assert row["status"] == "finished" and row["attempts"] == 1
    assert (row["suite"], row["task_id"], row["task_name"], row["trial"]) == ("libero_spatial", 0, task.name, 0)
    assert row["instruction"] == task.language
    assert row["seed"] == P.episode_seed(7, "libero_spatial", 0, 0)
    assert row["success"] == 0 and row["steps"] == 16 and row["max_steps"] == 16
    assert row["num_queries"] == 2  # 16 steps in chunks of 8, open loop
    lat = json.loads(row["latencies_ms"])
    assert len(lat) == 2 and all(x > 0 for x in lat)
    assert row["latency_mean_ms"] == pytest.approx(np.mean(lat), abs=1e-2)
    assert row["latency_p50_ms"] == pytest.approx(np.percentile(lat, 50), abs=1e-2)
    assert row["latency_p90_ms"] == pytest.approx(np.percentile(lat, 90), abs=1e-2)
    # TEAM kept fewer than the 512 visual tokens in stage 1 and merged to M = 50 in stage 2
    assert 0 < row["kept_stage1_mean"] < 512 and row["kept_stage2_mean"] == 50
    expected_cfg = dataclasses.asdict(fit_to_depth(team_vla.TeamConfig.preset("libero_spatial"), 2))
    assert row["method"] == "team" and json.loads(row["config_json"]) == expected_cfg
    assert row["model_id"] == "random:tiny:seed=0" and row["team_vla_version"] == team_vla.__version__
    assert row["started_at"] < row["finished_at"] and row["device"] == "cpu"
    assert set(json.loads(row["timings_ms"])) >= {"vision", "backbone"}

    # the failed episode's agent view as MP4: one frame per step plus the last
    import imageio.v2 as imageio

    (video,) = sorted(videos.glob("*.mp4"))
    assert row["video_path"] == str(video) and video.name.endswith("_failure.mp4")
    frames = imageio.mimread(str(video))
    assert len(frames) == 17 and frames[0].shape == (256, 256, 3)

    # the report reads it back
    capsys.readouterr()
    assert cli.main(["report", "--db", str(db), "--json"]) == 0
    (run,) = json.loads(capsys.readouterr().out)["runs"]
    assert run["method"] == "team" and run["preset"] == "libero_spatial" and run["max_steps"] == 16
    assert run["suite_total"]["episodes"] == 1 and run["suite_total"]["success_rate"] == 0.0
    assert run["suite_total"]["latency_ms"]["count"] == 2
    assert cli.main(["report", "--db", str(db)]) == 0
    table = capsys.readouterr().out
    assert "method=team (libero_spatial)" in table and task.name[:20] in table


def _wait_for(what: str, cond: Callable[[], bool], proc: subprocess.Popen[str], timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"eval exited ({proc.returncode}) before {what}: {err[-3000:]}")
        time.sleep(0.2)
    proc.kill()
    pytest.fail(f"timed out waiting for {what}")


@pytest.fixture
def processes() -> Any:
    """Popen objects a test starts; any still running at the end are killed (no orphans)."""
    started: list[subprocess.Popen[str]] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
            p.communicate(timeout=30)


def test_killed_eval_resumes_without_losing_or_repeating_episodes(tmp_path: Path, processes: list[Any]) -> None:
    db = tmp_path / "results.sqlite"
    cmd = _cli("eval", "--suite", "libero_spatial", "--random-model", "tiny", "--method", "none", "--tasks", "0",
               "--trials", "2", "--max-steps", "8", "--db", str(db), "--no-progress")

    def start() -> subprocess.Popen[str]:
        p = subprocess.Popen(cmd, cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        processes.append(p)
        return p

    def status() -> list[tuple[int, str, int]]:
        return [(r["trial"], r["status"], r["attempts"]) for r in episode_rows(db)]

    # 1) Ctrl-C (SIGINT) while trial 1 runs: trial 0 is stored, trial 1 is left 'started'
    proc = start()
    _wait_for("trial 0 to finish", lambda: status() == [(0, "finished", 1), (1, "started", 1)], proc, 300)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    assert status() == [(0, "finished", 1), (1, "started", 1)]
    first_row = episode_rows(db)[0]

    # 2) SIGKILL in the middle of the rerun of trial 1: nothing can be cleaned up
    proc = start()
    _wait_for("the rerun of trial 1", lambda: (1, "started", 2) in status(), proc, 300)
    time.sleep(3.0)  # inside the episode (env creation / reset), not between two
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert status() == [(0, "finished", 1), (1, "started", 2)]

    # 3) the same command again completes the run: every episode exactly once
    proc = start()
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, err[-3000:]
    assert "ran 1, 1 already done" in out
    rows = episode_rows(db)
    assert [(r["trial"], r["status"], r["attempts"]) for r in rows] == [(0, "finished", 1), (1, "finished", 3)]
    assert rows[0] == first_row  # the finished episode was not touched by the reruns
    assert len({r["run_key"] for r in rows}) == 1
    assert all(r["steps"] == 8 and r["num_queries"] == 1 and r["kept_stage1_mean"] == 512 for r in rows)
