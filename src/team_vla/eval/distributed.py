"""``team-vla eval --ray``: the same evaluation run by Ray actors, one driver writing one store.

The driver plans exactly as :func:`team_vla.eval.runner.run_eval` does (same run key, same
per-episode seeds, same resume rule) and is the only writer of the results file: it marks
an episode ``started`` when it sends it to an actor and ``finished`` when the actor's
result comes back, so "every episode exactly once" and resume hold as in a local run.

Each actor (:class:`EpisodeWorker`) builds its policy once (a model on its own CPU/GPU, or
a :class:`~team_vla.serve.client.PolicyClient` to a served one) and keeps the LIBERO env
of its current task between episodes; the driver prefers to send an actor more trials of
the task whose env it holds.

Faults:

* an actor that dies mid-episode (killed, out of memory, its node lost: ``RayActorError``,
  ``WorkerCrashedError``, ``OutOfMemoryError``, ``NodeDiedError``) is replaced by a new
  actor and its episode is sent again (its ``attempts`` goes up); an episode that took
  its worker down :data:`MAX_WORKER_DEATHS` times is stored as a failure (``WorkerDied``);
* an episode that raises inside the actor is a failure stored with its error, as locally;
* an :class:`~team_vla.eval.rollout.AbortRun` in an actor (the policy server is gone) and
  Ctrl-C / SIGTERM stop the run; the episodes in flight stay ``started`` and are rerun
  when the same command is run again, as is everything a killed driver left.

Ray is optional (``pip install 'team-vla[ray]'``); nothing here imports it at module import.
"""

from __future__ import annotations

import collections
import logging
import os
import re
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from team_vla.eval.interrupts import checkpoint
from team_vla.eval.rollout import AbortRun, EpisodeResult
from team_vla.eval.store import EpisodeKey

RAY_INSTALL_HINT = "pip install 'team-vla[ray]' (or: pip install 'ray>=2.40,<3')"
#: an episode whose worker died this many times is stored as a failure (error ``WorkerDied``)
MAX_WORKER_DEATHS = 3
#: object store of a local cluster started by ``--ray`` (results are a few kB per episode)
LOCAL_OBJECT_STORE_MB = 256
#: seconds between two looks at Ctrl-C while waiting for workers
POLL_S = 0.5
#: How long the driver waits for one worker's resources to become free before it says none
#: can start: an actor of a run that just ended (a Ctrl-C, the previous shard) gives its CPU
#: back to Ray's resource view a moment after its process is gone.
FREE_WAIT_S = 30.0


class RayUnavailable(RuntimeError):
    """Ray is not installed (or does not import); the message says how to install it."""


class RayConnectError(RuntimeError):
    """``--ray auto|ADDRESS`` found no cluster there, or one this process cannot join; the
    message is one line saying what the address means and what to do."""


class EpisodeAborted(AbortRun, RuntimeError):
    """An actor's episode hit an :class:`AbortRun` error (e.g. the policy server is gone)."""


class WorkerError(Exception):
    """An episode's error raised in an actor, standing for that exception in the store.

    ``error_type`` is the original exception's class name (stored as ``error_type``).
    """

    def __init__(self, error_type: str, message: str) -> None:
        super().__init__(message)
        self.error_type = error_type


class WorkerStartError(RuntimeError):
    """An actor could not be started (its ``__init__`` raised, or it disagrees with the others)."""


#: set before ``import ray``: a local cluster then binds 127.0.0.1 only (Ray's own switch,
#: the single-machine mode it uses on macOS and Windows), instead of the machine's address
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray(loopback: bool = False) -> Any:
    """The ``ray`` module, or :class:`RayUnavailable` saying how to install it.

    ``loopback``: a local cluster started by this process will listen on 127.0.0.1 only
    (takes effect when Ray is first imported; a value already in the environment is kept).
    """
    if loopback and "ray" not in sys.modules:
        os.environ.setdefault(LOOPBACK_ENV, "0")
    try:
        import ray
    except ImportError as err:
        raise RayUnavailable(f"--ray needs Ray, which is not installed ({err}): {RAY_INSTALL_HINT}") from err
    return ray


# ---------------------------------------------------------------------- the actor
@dataclass(frozen=True)
class WorkerHello:
    """What an actor says once it is ready: where it runs and what it evaluates."""

    host: str
    pid: int
    info: Any  # the policy's PolicyInfo (part of the run key)
    simulator: dict[str, str]  # the actor's simulator versions (part of the run key)
    tasks: tuple[tuple[str, str], ...]  # (name, instruction) per task of the suite
    version: str  # team_vla.__version__ on the actor


@dataclass
class WorkerOutcome:
    """One episode as an actor ran it (the driver stores it)."""

    result: EpisodeResult | None
    error_type: str | None = None
    error_message: str | None = None
    aborted: str | None = None  # an AbortRun's "Type: message": the run stops, the episode is rerun
    actions: list[np.ndarray] = field(default_factory=list)  # every chunk the policy answered


class _RecordingPolicy:
    """The actor's policy with every answered chunk kept (returned with the episode)."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self.chunks: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:  # info, action_transform, ...
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.policy.reset()

    def query(self, inputs: Any, instruction: str) -> Any:
        q = self.policy.query(inputs, instruction)
        self.chunks.append(np.array(q.actions, copy=True))
        return q


class EpisodeWorker:
    """A Ray actor's state: its policy, the suite's tasks and the env of its current task.

    ``make_policy`` is called once, here, on the actor's node (a model loaded on the GPU
    Ray gave it, or a client of a served policy).
    """

    def __init__(
        self,
        suite: str,
        make_policy: Callable[[], Any],
        env_factory: Callable[[Any], Any] | None = None,
        tasks: Sequence[Any] | None = None,
    ) -> None:
        from team_vla.eval.libero_env import list_tasks, make_env

        self.suite = suite
        self.tasks = list(tasks) if tasks is not None else list_tasks(suite)
        self.env_factory = env_factory or make_env
        self.policy = make_policy()
        self.env: Any = None
        self.env_task: int | None = None
        self._init_states: dict[int, np.ndarray] = {}

    def hello(self) -> WorkerHello:
        import team_vla
        from team_vla.eval.libero_env import simulator_versions

        return WorkerHello(
            host=socket.gethostname(),
            pid=os.getpid(),
            info=self.policy.info,
            simulator=simulator_versions(),
            tasks=tuple((t.name, t.language) for t in self.tasks),
            version=team_vla.__version__,
        )

    def _close_env(self) -> None:
        from team_vla.eval.libero_env import close_env

        if self.env is not None:
            close_env(self.env)
        self.env, self.env_task = None, None

    def run(self, task_id: int, trial: int, seed: int, max_steps: int) -> WorkerOutcome:
        """One episode, as the local runner runs it (an error is the episode's failure)."""
        from team_vla.eval.libero_env import load_init_states
        from team_vla.eval.rollout import EpisodeFailed, run_episode

        task = self.tasks[task_id]
        if task_id not in self._init_states:  # an error here stops the run, as locally
            self._init_states[task_id] = load_init_states(task)
        policy = _RecordingPolicy(self.policy)
        error: Exception | None = None
        try:
            if self.env_task != task_id:
                self._close_env()
                self.env, self.env_task = self.env_factory(task), task_id
            result = run_episode(
                self.env, policy, task.language, self._init_states[task_id][trial], seed=seed, max_steps=max_steps
            )
        except EpisodeFailed as failed:
            result, error = failed.result, failed.cause
        except AbortRun as err:
            return WorkerOutcome(None, aborted=f"{type(err).__name__}: {err}", actions=policy.chunks)
        except Exception as err:  # noqa: BLE001 - env creation failed: this episode's failure
            result, error = EpisodeResult(success=False, steps=0), err
        if error is not None:
            self._close_env()  # its state is unknown now: the next episode gets a new one
            return WorkerOutcome(
                result, type(error).__name__, (str(error) or repr(error))[:2000], actions=policy.chunks
            )
        return WorkerOutcome(result, actions=policy.chunks)

    def close(self) -> None:
        self._close_env()


# ---------------------------------------------------------------------- the driver
@dataclass(frozen=True)
class RayOptions:
    """How many actors, each asking Ray for these resources."""

    workers: int | None = None  # None: as many as the cluster's resources hold
    cpus_per_worker: float = 1.0
    gpus_per_worker: float = 0.0

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if not self.cpus_per_worker > 0:
            raise ValueError(f"cpus_per_worker must be > 0, got {self.cpus_per_worker}")
        if not self.gpus_per_worker >= 0:
            raise ValueError(f"gpus_per_worker must be >= 0, got {self.gpus_per_worker}")


def worker_count(
    options: RayOptions, resources: dict[str, float], episodes: int, free: dict[str, float] | None = None
) -> int:
    """Actors to start: ``options.workers`` or what the cluster holds, at most one per episode
    (actors beyond what fits wait for resources; the run goes on with those that started).

    Raises ValueError when not even one actor fits the cluster's resources, or, with ``free``
    (``ray.available_resources()``), when none fits what other jobs leave free: its actors
    would wait without a word.
    """
    cpus, gpus = float(resources.get("CPU", 0.0)), float(resources.get("GPU", 0.0))
    if options.cpus_per_worker > cpus or options.gpus_per_worker > gpus:
        raise ValueError(
            f"one worker asks for {options.cpus_per_worker:g} CPU and {options.gpus_per_worker:g} GPU; "
            f"the Ray cluster has {cpus:g} CPU and {gpus:g} GPU in all"
        )
    if free is not None:
        free_cpus, free_gpus = float(free.get("CPU", 0.0)), float(free.get("GPU", 0.0))
        if options.cpus_per_worker > free_cpus or options.gpus_per_worker > free_gpus:
            flag = f"--workers {options.workers}" if options.workers is not None else "--ray"
            raise ValueError(
                f"{flag}: no Ray worker can start now: one asks for {options.cpus_per_worker:g} CPU and "
                f"{options.gpus_per_worker:g} GPU, the cluster has {free_cpus:g} of {cpus:g} CPU and {free_gpus:g} of "
                f"{gpus:g} GPU free (other jobs hold the rest); wait for them, or lower --cpus-per-worker / "
                "--gpus-per-worker"
            )
    fits = int(cpus // options.cpus_per_worker)
    if options.gpus_per_worker > 0:
        fits = min(fits, int(gpus // options.gpus_per_worker))
    n = options.workers if options.workers is not None else max(1, fits)
    return max(1, min(n, episodes))


def free_resources(ray: Any, options: RayOptions, wait_s: float | None = None) -> dict[str, float]:
    """``ray.available_resources()`` once one worker fits in it, or as it is after ``wait_s``
    (default :data:`FREE_WAIT_S`): the actors of a run that just ended give their resources
    back a moment after their processes are gone, so one reading would refuse a rerun
    started right after a Ctrl-C."""
    wait_s = FREE_WAIT_S if wait_s is None else wait_s

    def fits(free: dict[str, float]) -> bool:
        cpus, gpus = float(free.get("CPU", 0.0)), float(free.get("GPU", 0.0))
        return options.cpus_per_worker <= cpus and options.gpus_per_worker <= gpus

    free = ray.available_resources()
    if fits(free):
        return free
    end = time.monotonic() + wait_s
    while not fits(free) and time.monotonic() < end:
        time.sleep(POLL_S)
        free = ray.available_resources()
    return free


@dataclass(eq=False)
class _Slot:
    """One actor as the driver sees it."""

    actor: Any
    hello: WorkerHello | None = None
    busy: bool = False
    task_id: int | None = None  # the task whose env it holds (the last one it ran)


class _Pending:
    """Episodes to send, task-major; an actor gets more of its own task when there are."""

    def __init__(self, episodes: Sequence[EpisodeKey]) -> None:
        self.by_task: dict[int, collections.deque[EpisodeKey]] = {}
        for e in episodes:
            self.by_task.setdefault(e.task_id, collections.deque()).append(e)

    def __len__(self) -> int:
        return sum(len(q) for q in self.by_task.values())

    def take(self, prefer_task: int | None) -> EpisodeKey | None:
        if prefer_task is not None and self.by_task.get(prefer_task):
            return self.by_task[prefer_task].popleft()
        for q in self.by_task.values():
            if q:
                return q.popleft()
        return None

    def put_back(self, e: EpisodeKey) -> None:
        self.by_task.setdefault(e.task_id, collections.deque()).appendleft(e)


def _describe(hello: WorkerHello) -> str:
    return f"worker pid {hello.pid} on {hello.host}"


class _Pool:
    """The actors: start, replace a dead one, check that they all evaluate the same thing."""

    def __init__(
        self, ray: Any, suite: str, make_policy: Callable[[], Any] | Sequence[Callable[[], Any]], options: RayOptions,
        limit: int, worker_args: tuple[Any, ...] = (),
    ) -> None:
        self.ray = ray
        self.worker_args = worker_args  # (env_factory, tasks) for tests
        self.limit = limit  # actors started in all, replacements included
        self.started = 0
        self.suite = suite
        # one factory, or one per policy server: actors take them in turn (replacements too)
        self.factories = list(make_policy) if isinstance(make_policy, (list, tuple)) else [make_policy]
        if not self.factories:
            raise ValueError("make_policy: expected a policy factory or a non-empty list of them")
        self.actor_class = ray.remote(EpisodeWorker).options(
            num_cpus=options.cpus_per_worker, num_gpus=options.gpus_per_worker, max_restarts=0, max_task_retries=0
        )
        self.slots: list[_Slot] = []
        self.hello_refs: dict[Any, _Slot] = {}
        self.reference: WorkerHello | None = None

    def start(self) -> _Slot:
        if self.started >= self.limit:
            raise WorkerStartError(f"Ray workers keep dying ({self.started} started in all): stopping")
        make_policy = self.factories[self.started % len(self.factories)]
        self.started += 1
        slot = _Slot(self.actor_class.remote(self.suite, make_policy, *self.worker_args))
        self.slots.append(slot)
        self.hello_refs[slot.actor.hello.remote()] = slot
        return slot

    def remove(self, slot: _Slot) -> None:
        if slot in self.slots:
            self.slots.remove(slot)
        for ref, s in list(self.hello_refs.items()):
            if s is slot:
                del self.hello_refs[ref]
        try:
            self.ray.kill(slot.actor, no_restart=True)
        except Exception:  # noqa: BLE001 - an actor that is gone already
            pass

    def accept(self, slot: _Slot, hello: WorkerHello, version: str) -> None:
        """Record an actor's hello; WorkerStartError if it would evaluate something else."""
        if hello.version != version:
            raise WorkerStartError(f"{_describe(hello)} has team-vla {hello.version}, the driver {version}")
        ref = self.reference
        if ref is not None:
            for what, mine, theirs in (
                ("policy", ref.info, hello.info),
                ("simulator versions", ref.simulator, hello.simulator),
                ("tasks", ref.tasks, hello.tasks),
            ):
                if mine != theirs:
                    raise WorkerStartError(
                        f"{_describe(hello)} has other {what} than {_describe(ref)}: {theirs!r} vs {mine!r}"
                    )
        else:
            self.reference = hello
        slot.hello = hello

    def idle(self) -> list[_Slot]:
        return [s for s in self.slots if s.hello is not None and not s.busy]

    def close(self) -> None:
        for slot in list(self.slots):
            self.remove(slot)


#: Ray's errors for "the process (or its node) running the task is gone", not the episode's doing
_DEATHS = (
    "RayActorError",  # ActorDiedError, ActorUnavailableError
    "WorkerCrashedError",
    "OutOfMemoryError",  # Ray's memory monitor killed the worker (the node ran low on memory)
    "NodeDiedError",
    "LocalRayletDiedError",
)


def actor_died_errors(ray: Any) -> tuple[type[BaseException], ...]:
    """The exceptions after which an episode is sent to another actor (those this Ray has)."""
    return tuple(getattr(ray.exceptions, name) for name in _DEATHS if hasattr(ray.exceptions, name))


def run_eval_ray(
    plan: Any,
    make_policy: Callable[[], Any] | Sequence[Callable[[], Any]],
    store: Any,
    *,
    version: str,
    options: RayOptions = RayOptions(),
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    on_episode: Callable[[EpisodeKey, WorkerOutcome], None] | None = None,
    env_factory: Callable[[Any], Any] | None = None,
    tasks: Sequence[Any] | None = None,
    max_worker_deaths: int = MAX_WORKER_DEATHS,
) -> Any:
    """Run the plan's unfinished episodes on Ray actors; store each as it comes back.

    Ray must be initialised (:func:`connect`). ``make_policy`` is a picklable callable
    that builds the policy on an actor, or a list of them (one per policy server): actors
    take them in turn, and every actor must report the same policy. ``on_episode(key,
    outcome)`` is called after each episode is stored (the outcome carries the answered
    action chunks). ``env_factory`` and
    ``tasks`` replace LIBERO's on the actors (tests), as in ``run_eval``; an episode whose
    worker died ``max_worker_deaths`` times is stored as a ``WorkerDied`` failure. Returns the
    :class:`~team_vla.eval.runner.EvalOutcome`, as :func:`~team_vla.eval.runner.run_eval`.
    """
    from team_vla.eval.protocol import episode_seed
    from team_vla.eval.runner import EvalOutcome, RunTally, run_header, run_spec_for, store_result

    ray = import_ray()
    say = log or (lambda msg: None)
    wanted = plan.episodes()
    n = worker_count(options, ray.cluster_resources(), len(wanted), free=free_resources(ray, options))
    if max_worker_deaths < 1:
        raise ValueError(f"max_worker_deaths must be >= 1, got {max_worker_deaths}")
    pool = _Pool(
        ray, plan.suite, make_policy, options, limit=4 * n + max_worker_deaths, worker_args=(env_factory, tasks)
    )
    died = actor_died_errors(ray)
    deaths: collections.Counter[EpisodeKey] = collections.Counter()
    tally: RunTally | None = None
    try:
        for _ in range(n):
            pool.start()
        # the first hello gives the run's identity (policy + the workers' simulator)
        while pool.reference is None:
            _handle_hello(pool, ray, died, version, say, block=True)
        info = pool.reference.info
        run = run_spec_for(plan, info, pool.reference.simulator)
        store.ensure_run(run, version)
        done = store.finished(run.key)
        todo = [e for e in wanted if e not in done]
        say(f"{run_header(run, plan, info, wanted, todo)}; {min(n, len(todo))} Ray worker(s)")
        for slot in pool.slots[max(1, len(todo)):]:  # more actors than episodes left
            pool.remove(slot)
        tally = RunTally(store, run.key, wanted, todo, progress)
        pending = _Pending(todo)
        in_flight: dict[Any, tuple[_Slot, EpisodeKey]] = {}
        errors = 0
        names = pool.reference.tasks
        while len(pending) or in_flight:
            for slot in pool.idle():
                e = pending.take(slot.task_id)
                if e is None:
                    break
                seed = episode_seed(plan.seed, plan.suite, e.task_id, e.trial)
                name, instruction = names[e.task_id]
                assert slot.hello is not None
                if not store.mark_started(
                    run, task_id=e.task_id, task_name=name, instruction=instruction, trial=e.trial, seed=seed,
                    version=version, device=info.device, dtype=info.dtype, host=slot.hello.host, pid=slot.hello.pid,
                ):
                    continue  # another process finished it meanwhile
                ref = slot.actor.run.remote(e.task_id, e.trial, seed, run.max_steps)
                in_flight[ref] = (slot, e)
                slot.busy, slot.task_id = True, e.task_id
            if not in_flight and not pool.hello_refs:
                if len(pending):
                    raise WorkerStartError("no Ray worker is left to run the remaining episodes")
                break
            ready, _ = ray.wait(list(in_flight) + list(pool.hello_refs), num_returns=1, timeout=POLL_S)
            checkpoint()  # Ctrl-C / SIGTERM: stop here; episodes in flight stay 'started'
            for ref in ready:
                if ref in pool.hello_refs:
                    _handle_hello(pool, ray, died, version, say, block=False, ref=ref)
                    continue
                slot, e = in_flight.pop(ref)
                slot.busy = False
                try:
                    outcome: WorkerOutcome = ray.get(ref)
                except died as err:
                    deaths[e] += 1
                    where = _describe(slot.hello) if slot.hello else "a worker"
                    say(f"{where} died running task {e.task_id} trial {e.trial} ({type(err).__name__}); replacing it")
                    pool.remove(slot)
                    if deaths[e] < max_worker_deaths:
                        pending.put_back(e)
                    if len(pending):
                        pool.start()  # a replacement, on whatever node Ray finds room
                    if deaths[e] < max_worker_deaths:
                        continue
                    first_line = (str(err).strip().splitlines() or [type(err).__name__])[0]
                    outcome = WorkerOutcome(
                        EpisodeResult(success=False, steps=0), "WorkerDied",
                        f"its Ray worker died {deaths[e]} times ({type(err).__name__}: {first_line})",
                    )
                if outcome.aborted is not None:
                    raise EpisodeAborted(outcome.aborted)
                assert outcome.result is not None
                result = outcome.result
                error = None
                if outcome.error_type is not None:
                    error = WorkerError(outcome.error_type, outcome.error_message or "")
                if error is not None:
                    errors += 1
                    say(f"episode task {e.task_id} trial {e.trial} failed with {outcome.error_type}: {error}")
                stored = store_result(store, run.key, e, result, error)
                if on_episode is not None:
                    on_episode(e, outcome)
                tally.record(stored, result.success and error is None)
        return EvalOutcome(run.key, len(wanted), len(wanted) - len(todo), tally.ran, tally.successes, errors)
    finally:
        if tally is not None:
            tally.close()
        pool.close()


def _handle_hello(
    pool: _Pool, ray: Any, died: tuple[type[BaseException], ...], version: str, say: Callable[[str], None],
    *, block: bool, ref: Any = None,
) -> None:
    """Take one actor's hello (waiting for one if ``block``); replace an actor that died starting."""
    if ref is None:
        if not pool.hello_refs:
            raise WorkerStartError("no Ray worker could be started")
        ready, _ = ray.wait(list(pool.hello_refs), num_returns=1, timeout=POLL_S if block else 0)
        checkpoint()
        if not ready:
            return
        ref = ready[0]
    slot = pool.hello_refs.pop(ref)
    try:
        hello = ray.get(ref)
    except died as err:
        if getattr(err, "actor_init_failed", False):  # its __init__ raised: the same on every actor
            cause = str(err).strip().splitlines()
            last = cause[-1] if cause else type(err).__name__
            raise WorkerStartError(f"a Ray worker could not start: {last}") from err
        say(f"a Ray worker died while starting ({type(err).__name__}); starting another")
        pool.remove(slot)
        pool.start()
        return
    pool.accept(slot, hello, version)


# ---------------------------------------------------------------------- connecting
def connect(ray: Any, address: str | None) -> bool:
    """Initialise Ray unless it is already; returns True if this call did (then shut it down).

    ``address`` None or ``"local"``: start a local cluster on this machine (no dashboard,
    a small object store, no usage statistics sent; on 127.0.0.1 only when Ray was
    imported with ``import_ray(loopback=True)``); ``"auto"``: the cluster this
    machine belongs to (``ray start``); otherwise ``HOST:PORT`` of a head node or a
    ``ray://HOST:10001`` client address.

    Raises :class:`RayConnectError` (one line: what the address means, what to do) when no
    cluster is there or it runs another Ray or Python version; a head node's address is
    probed first, since Ray itself waits minutes for one that does not answer.
    """
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls of our own making
    common: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address in (None, "local"):
        ray.init(include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_MB * 1024**2, **common)
        return True
    if address != "auto":
        probe_head(address)
    elif os.environ.get("RAY_ADDRESS", "") not in ("", "auto", "local"):  # what 'auto' then joins
        probe_head(os.environ["RAY_ADDRESS"], flag="--ray auto ($RAY_ADDRESS)")
    try:
        ray.init(address=address, **common)
    except ConnectionError as err:
        raise RayConnectError(_connection_message(address, err)) from err
    except RuntimeError as err:
        if "version" not in str(err).lower():
            raise
        raise RayConnectError(version_mismatch_message(address, str(err))) from err
    return True


#: what to do when ``--ray auto`` or ``--ray ADDRESS`` finds no cluster
_START_HINT = (
    "start one with `ray start --head` (then --ray auto on that machine, or --ray HEAD:6379 from another), "
    "or use plain --ray for a local cluster of this run"
)


def split_address(address: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[V6]:PORT`` or ``ray://HOST:PORT`` -> (host, port); ValueError otherwise."""
    m = re.fullmatch(r"(?:ray://)?(\[[0-9A-Fa-f:.]+\]|[^:/\[\]\s]+):(\d{1,5})", address.strip())
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise ValueError(
            f"--ray {address!r}: expected nothing (a local cluster), 'auto' or a head node's HOST:PORT "
            "(e.g. 10.0.0.5:6379; ray://HOST:10001 for Ray Client)"
        )
    return m.group(1).strip("[]"), int(m.group(2))


def probe_head(address: str, timeout_s: float = 5.0, flag: str = "--ray") -> None:
    """RayConnectError unless something accepts a TCP connection at ``address`` within ``timeout_s``."""
    try:
        host, port = split_address(address)
    except ValueError as err:
        raise RayConnectError(str(err).replace("--ray", flag, 1)) from None
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except socket.gaierror as err:
        raise RayConnectError(f"{flag} {address}: host {host!r} is not known ({err.strerror}); {_START_HINT}") from err
    except OSError as err:
        why = err.strerror or (f"no answer in {timeout_s:g} s" if isinstance(err, TimeoutError) else type(err).__name__)
        raise RayConnectError(f"{flag} {address}: no Ray head node answers at {host}:{port} ({why}); {_START_HINT}") from err


def _connection_message(address: str, err: BaseException) -> str:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    if address == "auto" and "Could not find any running Ray instance" in first:
        return (
            "--ray auto: no Ray cluster runs on this machine ('auto' joins the cluster that `ray start` started "
            f"here, or the one $RAY_ADDRESS names); {_START_HINT}"
        )
    return f"--ray {address}: cannot join the Ray cluster there: {first}"


def version_mismatch_message(address: str, text: str) -> str:
    """Ray's several-line "Version mismatch" error as one line saying what to install."""
    m = re.search(
        r"cluster was started with:\s*Ray: (\S+)\s*Python: (\S+).*?was started with:\s*Ray: (\S+)\s*Python: (\S+)",
        text, re.S,
    )
    if m is None:
        return f"--ray {address}: " + " ".join(text.split())
    ray_c, py_c, ray_here, py_here = m.groups()
    return (
        f"--ray {address}: the cluster runs Ray {ray_c} on Python {py_c}, this process Ray {ray_here} on Python "
        f"{py_here}; both sides need the same: pip install 'ray=={ray_c}' here (in Python {py_c}), or start the "
        "cluster from this environment"
    )
