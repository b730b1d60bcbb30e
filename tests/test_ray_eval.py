"""``team-vla eval --ray`` on a real local Ray cluster (2 CPUs) with real, capped LIBERO episodes.

One cluster for the module (Ray starts in seconds), bound to 127.0.0.1. Each real episode
costs env creation (~6 s, once per actor) + reset (~3.5 s) + 14 steps (~0.35 s each) on 2
cores, so the plan is libero_spatial task 0, 2 trials, 4 steps; the same two episodes are
run locally once (the reference) and compared with every Ray run, row for row and chunk
for chunk. The fault tests use real signals: SIGKILL of an actor's process (its pid is the
one the actor reports and the driver stores) and SIGKILL of a driver process.
"""

from __future__ import annotations

import functools
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # before `import ray`: a loopback-only cluster
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
# Ray's memory monitor kills workers when the whole machine is at 95 % memory, which other
# people's jobs on a shared machine can cause: the tests count deaths exactly, so it is off
os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import ray  # noqa: E402
from ray import cloudpickle  # noqa: E402

import team_vla  # noqa: E402
from team_vla.eval.distributed import EpisodeAborted, run_eval_ray  # noqa: E402
from team_vla.eval.ray_pool import RayOptions  # noqa: E402
from team_vla.eval.ray_worker import WorkerOutcome  # noqa: E402
from team_vla.eval.libero_env import TaskInfo  # noqa: E402
from team_vla.eval.policy import PolicyInfo, QueryResult  # noqa: E402
from team_vla.families import PolicySpec, build_policy  # noqa: E402
from team_vla.eval.protocol import (  # noqa: E402
    AGENT_VIEW_KEY,
    EEF_POS_KEY,
    EEF_QUAT_KEY,
    GRIPPER_QPOS_KEY,
    WRIST_VIEW_KEY,
    episode_seed,
)
from team_vla.eval.rollout import AbortRun  # noqa: E402
from team_vla.eval.runner import EvalPlan, run_eval  # noqa: E402
from team_vla.eval.store import EpisodeKey, ResultStore  # noqa: E402
from team_vla.serve.client import ServerUnavailable  # noqa: E402
from team_vla.serve.process import ServerProcess  # noqa: E402
from store_rows import episode_rows  # noqa: E402
from test_eval_errors import task  # noqa: E402,F401  (the fake task fixture)
from test_eval_libero_run import _wait_for  # noqa: E402

pytestmark = pytest.mark.libero
cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the fakes below travel to the actors by value

REPO = Path(__file__).resolve().parents[1]
PLAN = EvalPlan(suite="libero_spatial", tasks=(0,), trials=2, max_steps=4)


def _one_thread_policy() -> Any:
    """The tiny model with TEAM on one torch thread (the reference runs on one too: another
    thread count sums in another order, and actions then differ by ~1e-6, measured)."""
    import torch

    torch.set_num_threads(1)
    return build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="team"))


#: the local run's policy, built on each actor
MAKE_POLICY = _one_thread_policy
#: what identifies an episode's outcome (latency, wall time, host and pid describe the run)
SAME = (
    "run_key", "suite", "task_id", "task_name", "instruction", "trial", "seed", "status", "success", "steps",
    "max_steps", "num_queries", "kept_stage1_mean", "kept_stage2_mean", "method", "config_json", "model_id",
    "team_vla_version", "device", "dtype", "error_type", "error_message",
)


# ---------------------------------------------------------------------- helpers
def _status(db: Path) -> list[tuple[int, str, int]]:
    return [(r["trial"], r["status"], r["attempts"]) for r in episode_rows(db)]


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for its parent counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _gone(pids: set[int], timeout: float) -> set[int]:
    """The pids still running after up to ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(_alive(p) for p in pids):
        time.sleep(0.2)
    return {p for p in pids if _alive(p)}


def _cluster_processes(session: str) -> set[int]:
    """Processes of this cluster: those naming its session folder, and all their descendants."""
    parents: dict[int, int] = {}
    roots: set[int] = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
        if session.encode() in cmdline:
            roots.add(int(entry.name))
    found, frontier = set(roots), set(roots)
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


class RecordingPolicy:
    """A local policy that keeps the chunks it answered, one list per episode."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.episodes: list[list[np.ndarray]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.policy.reset()
        self.episodes.append([])

    def query(self, inputs: Any, instruction: str) -> QueryResult:
        q = self.policy.query(inputs, instruction)
        self.episodes[-1].append(np.array(q.actions, copy=True))
        return q


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict[str, Any]], list[list[np.ndarray]]]:
    """The plan run locally, in this process (on one torch thread, as the actors): its rows
    and every chunk of each episode."""
    import torch

    db = tmp_path_factory.mktemp("local") / "local.sqlite"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = RecordingPolicy(MAKE_POLICY())
        with ResultStore(db) as store:
            outcome = run_eval(PLAN, policy, store, version=team_vla.__version__, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert outcome.ran == 2 and len(policy.episodes) == 2
    return episode_rows(db), policy.episodes


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """A local Ray cluster for the module: 2 CPUs, small object store, no dashboard; its address.

    After the module, every process of the cluster is gone (checked).
    """
    ray.init(
        num_cpus=2, object_store_memory=200 * 1024**2, include_dashboard=False, log_to_driver=False,
        logging_level=logging.WARNING,
    )
    address = ray.get_runtime_context().gcs_address
    session = Path(ray._private.worker._global_node.get_session_dir_path()).name
    assert address.startswith("127.0.0.1:"), address
    try:
        yield address
    finally:
        processes = _cluster_processes(session)
        ray.shutdown()
        left = _gone(processes, timeout=60)
        assert not left, f"Ray processes left running after shutdown: {sorted(left)}"


# ---------------------------------------------------------------------- real episodes
def test_ray_run_equals_a_local_run_and_a_killed_worker_loses_nothing(
    reference: tuple[list[dict[str, Any]], list[list[np.ndarray]]], cluster: str, tmp_path: Path
) -> None:
    ref_rows, ref_actions = reference
    db = tmp_path / "ray.sqlite"
    killed: dict[str, Any] = {}
    done = threading.Event()

    def kill_the_worker_of_trial_1() -> None:
        """SIGKILL the actor running trial 1, 3 s into its episode (env creation / reset)."""
        while not done.is_set():
            row = next((r for r in episode_rows(db) if r["trial"] == 1), None)
            if row is not None and row["status"] == "started":
                time.sleep(3.0)
                row = next(r for r in episode_rows(db) if r["trial"] == 1)
                killed["row"] = row
                if row["status"] == "started" and row["attempts"] == 1:
                    os.kill(row["pid"], signal.SIGKILL)
                    killed["pid"] = row["pid"]
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_the_worker_of_trial_1, daemon=True)
    killer.start()
    outcomes: dict[EpisodeKey, WorkerOutcome] = {}
    logs: list[str] = []
    try:
        with ResultStore(db) as store:
            outcome = run_eval_ray(
                PLAN, MAKE_POLICY, store, version=team_vla.__version__, options=RayOptions(workers=2),
                progress=False, log=logs.append, on_episode=outcomes.__setitem__,
            )
    finally:
        done.set()
        killer.join(30)
    assert "pid" in killed, f"trial 1 was not killed mid-episode: {killed.get('row')}"
    assert not _alive(killed["pid"])
    assert any(f"pid {killed['pid']}" in m and "died running task 0 trial 1" in m for m in logs), logs

    # every episode exactly once: trial 1 was rerun by another worker, nothing counted twice
    assert (outcome.total, outcome.ran, outcome.skipped, outcome.errors) == (2, 2, 0, 0)
    rows = episode_rows(db)
    assert [(r["trial"], r["status"], r["attempts"]) for r in rows] == [(0, "finished", 1), (1, "finished", 2)]
    assert rows[1]["pid"] != killed["pid"]
    assert set(outcomes) == {EpisodeKey(0, 0), EpisodeKey(0, 1)}

    # the same episodes as the local run: same seeds, same outcome, same actions bit for bit
    assert [{k: r[k] for k in SAME} for r in rows] == [{k: r[k] for k in SAME} for r in ref_rows]
    assert [r["seed"] for r in rows] == [episode_seed(7, "libero_spatial", 0, k) for k in (0, 1)]
    for trial in (0, 1):
        got = outcomes[EpisodeKey(0, trial)].actions
        assert len(got) == len(ref_actions[trial]) == 1  # 4 steps: one chunk of 8
        assert all(np.array_equal(a, b) for a, b in zip(got, ref_actions[trial], strict=True))
    assert 0 < rows[0]["kept_stage1_mean"] < 512  # TEAM ran on the actors

    # the driver stopped its actors on the way out
    assert not _gone({r["pid"] for r in rows}, timeout=30)


@pytest.mark.slow  # ~50 s (a served model, a cluster, a killed driver); the killed-worker resume above stays in the default run
def test_a_killed_driver_resumes_with_workers_querying_a_served_model(
    reference: tuple[list[dict[str, Any]], list[list[np.ndarray]]], cluster: str, tmp_path: Path
) -> None:
    ref_rows, _ = reference
    db = tmp_path / "served.sqlite"
    env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
    env["PYTHONPATH"] = str(REPO / "src") + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    server = ServerProcess("--random-model", "tiny", "--method", "team")
    driver: subprocess.Popen[str] | None = None
    try:
        cmd = [sys.executable, "-m", "team_vla.cli", "eval", "--suite", "libero_spatial", "--server", server.url,
               "--tasks", "0", "--trials", "2", "--max-steps", "4", "--db", str(db), "--no-progress",
               "--ray", cluster, "--workers", "1"]
        driver = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # SIGKILL the driver while its worker runs trial 1: trial 0 is stored, trial 1 left 'started'
        _wait_for("trial 0 to finish", lambda: _status(db) == [(0, "finished", 1), (1, "started", 1)], driver, 300)
        time.sleep(2.0)
        driver.send_signal(signal.SIGKILL)
        driver.communicate(timeout=60)
        assert driver.returncode == -signal.SIGKILL
        assert _status(db) == [(0, "finished", 1), (1, "started", 1)]
        orphan = episode_rows(db)[1]["pid"]  # the dead driver's actor: Ray ends it with its owner
        assert not _gone({orphan}, timeout=60), "the killed driver's actor is still running"

        # the same command again: trial 0 is kept, trial 1 is rerun, the run completes
        rerun = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=400)
        assert rerun.returncode == 0, rerun.stderr[-3000:]
        assert "ran 1, 1 already done" in rerun.stdout
        health = server_health(server.url)
    finally:
        if driver is not None and driver.poll() is None:
            driver.kill()
            driver.communicate(timeout=30)
        assert server.terminate() == 0
    rows = episode_rows(db)
    assert [(r["trial"], r["status"], r["attempts"]) for r in rows] == [(0, "finished", 1), (1, "finished", 2)]
    # served through Ray workers = local: same run key, seeds, outcomes and kept tokens
    assert [{k: r[k] for k in SAME} for r in rows] == [{k: r[k] for k in SAME} for r in ref_rows]
    assert health["answered"] >= 2 and health["episodes"] >= 2


def server_health(url: str) -> dict[str, Any]:
    from team_vla.serve.client import PolicyClient

    return PolicyClient(url).health()


# ---------------------------------------------------------------------- errors (fake env, real actors)
def _obs(trial: int) -> dict[str, Any]:
    frame = np.zeros((256, 256, 3), dtype=np.uint8)
    return {AGENT_VIEW_KEY: frame, WRIST_VIEW_KEY: frame, EEF_POS_KEY: np.array([float(trial), 0.0, 0.0]),
            EEF_QUAT_KEY: np.array([0.0, 0.0, 0.0, 1.0]), GRIPPER_QPOS_KEY: np.zeros(2)}


class FakeEnv:
    """Succeeds after 3 policy steps; the trial (its initial state's first value) is the state's x."""

    def __init__(self, task: Any) -> None:
        self.steps, self.trial = 0, -1

    def seed(self, seed: int) -> None:
        pass

    def reset(self) -> dict[str, Any]:
        return _obs(self.trial)

    def set_init_state(self, state: np.ndarray) -> dict[str, Any]:
        self.steps, self.trial = 0, int(state[0])
        return _obs(self.trial)

    def step(self, action: list[float]) -> tuple[dict[str, Any], float, bool, dict]:
        self.steps += 1
        return _obs(self.trial), 0.0, self.steps >= 10 + 3, {}

    def close(self) -> None:
        pass


class ScriptedPolicy:
    """At the listed trials: SIGKILLs its own process, raises, or (while the flag file
    exists) fails as an unreachable policy server does; every query waits while ``hold`` exists."""

    info = PolicyInfo("fake:model", "none", None, {}, "cpu", "float32")

    def __init__(
        self, kill: frozenset[int], raise_: frozenset[int], abort: frozenset[int], flag: str, hold: str | None = None
    ) -> None:
        self.kill, self.raise_, self.abort, self.flag, self.hold = kill, raise_, abort, flag, hold

    def reset(self) -> None:
        pass

    def query(self, inputs: Any, instruction: str) -> QueryResult:
        trial = int(inputs.proprio[0])
        end = time.monotonic() + 60
        while self.hold is not None and os.path.exists(self.hold) and time.monotonic() < end:
            time.sleep(0.05)  # an episode in progress, until the test lets it go
        if trial in self.kill:
            os.kill(os.getpid(), signal.SIGKILL)
        if trial in self.raise_:
            raise RuntimeError("the model produced NaNs")
        if trial in self.abort and os.path.exists(self.flag):
            raise ServerUnavailable("POST http://127.0.0.1:1/act: ConnectionRefusedError")
        return QueryResult(np.zeros((8, 7)), 1.0, None, None, {})


def test_episode_errors_in_actors_are_stored_failures_and_an_abort_stops_the_run(
    cluster: str, tmp_path: Path, task: TaskInfo
) -> None:
    """One actor, trials in order: 0 kills its worker (a death cap of 1: stored as WorkerDied),
    1 raises (stored with its error), 2 succeeds, 3 finds the policy server gone (the run
    stops, 3 stays 'started'); the rerun finishes 3 only."""
    db, flag, logs = tmp_path / "r.sqlite", tmp_path / "server-down", []
    flag.touch()
    policy = functools.partial(ScriptedPolicy, frozenset({0}), frozenset({1}), frozenset({3}), str(flag))
    plan = EvalPlan(suite="libero_spatial", tasks=(0,), trials=4)

    def run() -> Any:
        with ResultStore(db) as store:
            return run_eval_ray(
                plan, policy, store, version=team_vla.__version__, options=RayOptions(workers=1), progress=False,
                log=logs.append, env_factory=FakeEnv, tasks=[task], max_worker_deaths=1,
            )

    with pytest.raises(EpisodeAborted, match="ServerUnavailable: POST http://127.0.0.1:1/act") as raised:
        run()
    assert isinstance(raised.value, AbortRun)
    assert _status(db) == [(0, "finished", 1), (1, "finished", 1), (2, "finished", 1), (3, "started", 1)]
    rows = episode_rows(db)
    assert (rows[0]["success"], rows[0]["error_type"]) == (0, "WorkerDied")
    assert "its Ray worker died 1 times (ActorDiedError" in rows[0]["error_message"]
    assert sum("died running task 0 trial 0" in m for m in logs) == 1
    assert (rows[1]["success"], rows[1]["error_type"], rows[1]["error_message"]) == (
        0, "RuntimeError", "the model produced NaNs"
    )
    assert (rows[2]["success"], rows[2]["error_type"]) == (1, None)
    assert rows[1]["pid"] != rows[0]["pid"]  # a new actor took over after the death

    flag.unlink()  # the server is back: the same run resumes and finishes that episode only
    outcome = run()
    assert (outcome.total, outcome.skipped, outcome.ran, outcome.successes) == (4, 3, 1, 2)
    assert _status(db)[3] == (3, "finished", 2) and episode_rows(db)[3]["success"] == 1


class TaggedPolicy(ScriptedPolicy):
    """Succeeds like ScriptedPolicy, and notes in ``folder`` which "server" answered each trial;
    its first answer waits (60 s at most) until the other tag has answered too, so the actor
    that starts first cannot run every episode before the second one is up."""

    def __init__(self, tag: str, other: str, folder: str) -> None:
        super().__init__(frozenset(), frozenset(), frozenset(), os.path.join(folder, "no"))
        self.tag, self.other, self.folder = tag, other, folder

    def query(self, inputs: Any, instruction: str) -> QueryResult:
        with open(os.path.join(self.folder, self.tag), "a") as f:
            f.write(f"{int(inputs.proprio[0])}\n")
        end = time.monotonic() + 60
        while not os.path.exists(os.path.join(self.folder, self.other)) and time.monotonic() < end:
            time.sleep(0.05)
        return super().query(inputs, instruction)


def test_workers_take_the_policy_servers_in_turn(cluster: str, tmp_path: Path, task: TaskInfo) -> None:
    """`--server A --server B --workers 2`: one factory per server, one server per actor, one run."""
    factories = [functools.partial(TaggedPolicy, tag, other, str(tmp_path)) for tag, other in (("a", "b"), ("b", "a"))]
    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        outcome = run_eval_ray(EvalPlan(suite="libero_spatial", tasks=(0,), trials=6), factories, store,
                               version=team_vla.__version__, options=RayOptions(workers=2), progress=False,
                               env_factory=FakeEnv, tasks=[task])
    assert (outcome.ran, outcome.successes) == (6, 6)
    answered = {tag: (tmp_path / tag).read_text().split() for tag in ("a", "b")}
    assert answered["a"] and answered["b"]  # both servers were used
    rows = episode_rows(db)
    pids = {tag: {r["pid"] for r in rows if str(r["trial"]) in trials} for tag, trials in answered.items()}
    assert len(pids["a"]) == len(pids["b"]) == 1 and pids["a"] != pids["b"]  # each actor kept its own server


def test_ctrl_c_on_the_driver_leaves_the_episode_in_flight_to_be_rerun(
    cluster: str, tmp_path: Path, task: TaskInfo
) -> None:
    from team_vla.eval.interrupts import deferred_interrupts

    db, hold = tmp_path / "r.sqlite", tmp_path / "hold"
    hold.touch()
    policy = functools.partial(ScriptedPolicy, frozenset(), frozenset(), frozenset(), str(tmp_path / "no"), str(hold))
    plan = EvalPlan(suite="libero_spatial", tasks=(0,), trials=1)

    def run() -> Any:
        with ResultStore(db) as store, deferred_interrupts():  # as `team-vla eval --ray` runs it
            return run_eval_ray(plan, policy, store, version=team_vla.__version__, options=RayOptions(workers=1),
                                progress=False, env_factory=FakeEnv, tasks=[task])

    def ctrl_c_once_the_episode_runs() -> None:
        end = time.monotonic() + 120
        while _status(db) != [(0, "started", 1)] and time.monotonic() < end:
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=ctrl_c_once_the_episode_runs, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run()
    assert _status(db) == [(0, "started", 1)]
    actor = episode_rows(db)[0]["pid"]
    assert not _gone({actor}, timeout=30), "the interrupted driver left its actor running"
    hold.unlink()
    outcome = run()  # the same command again
    assert (outcome.ran, outcome.successes) == (1, 1) and _status(db) == [(0, "finished", 2)]
    assert time.monotonic() - t0 < 120


@pytest.mark.slow  # an actor importing torch and building the tiny OpenVLA: CI's slow pass runs it
def test_eval_ray_runs_the_original_openvla_as_a_local_run(cluster: str, tmp_path: Path, task: TaskInfo) -> None:
    """``eval --model openvla --ray``: the actors build the original OpenVLA (they used to build
    an OFT policy, for which 'openvla-tiny' is no model); the stored episode equals a local one."""
    from team_vla import cli
    from team_vla.cli.eval_ray import policy_factory

    args = cli.build_parser().parse_args(["eval", "--suite", "libero_spatial", "--model", "openvla", "--random-model",
                                          "openvla-tiny", "--method", "fastv", "--ray", "--db", str(tmp_path / "r.db")])
    cli.validate_eval_args(args)
    plan = EvalPlan(suite="libero_spatial", tasks=(0,), trials=1, max_steps=3)
    with ResultStore(tmp_path / "ray.sqlite") as store:
        outcome = run_eval_ray(plan, policy_factory(args, "libero_spatial"), store, version=team_vla.__version__,
                               options=RayOptions(workers=1), progress=False, env_factory=FakeEnv, tasks=[task])
    assert outcome.ran == 1
    local = build_policy(PolicySpec(family="openvla", suite="libero_spatial", random_model="openvla-tiny", method="fastv"))
    with ResultStore(tmp_path / "local.sqlite") as store:
        run_eval(plan, local, store, version=team_vla.__version__, progress=False, env_factory=FakeEnv, tasks=[task])
    (ray_row,), (local_row,) = episode_rows(tmp_path / "ray.sqlite"), episode_rows(tmp_path / "local.sqlite")
    assert ray_row["pid"] != os.getpid() and ray_row["model_id"].endswith("[openvla]")
    assert ray_row["status"] == "finished" and ray_row["num_queries"] == 3  # one action per query
    assert {k: ray_row[k] for k in SAME} == {k: local_row[k] for k in SAME}
