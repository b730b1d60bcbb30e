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

The scheduler is here; the actor is :mod:`team_vla.eval.ray_worker`, the actors as the
scheduler sees them (counts, starts, replacements) :mod:`team_vla.eval.ray_pool`, joining a
cluster :mod:`team_vla.eval.ray_connection`. Ray is optional (``pip install 'team-vla[ray]'``);
nothing here imports it at module import.
"""

from __future__ import annotations

import collections
from typing import Any, Callable, Sequence

from team_vla.eval.interrupts import checkpoint
from team_vla.eval.ray_connection import import_ray
from team_vla.eval.ray_pool import POLL_S, RayOptions, WorkerStartError, _Pool, _Slot, actor_died_errors, describe
from team_vla.eval.ray_pool import free_resources, worker_count
from team_vla.eval.ray_worker import WorkerOutcome
from team_vla.eval.rollout import AbortRun, EpisodeResult
from team_vla.eval.store import EpisodeKey

#: an episode whose worker died this many times is stored as a failure (error ``WorkerDied``)
MAX_WORKER_DEATHS = 3


class EpisodeAborted(AbortRun, RuntimeError):
    """An actor's episode hit an :class:`AbortRun` error (e.g. the policy server is gone)."""


class WorkerError(Exception):
    """An episode's error raised in an actor, standing for that exception in the store.

    ``error_type`` is the original exception's class name (stored as ``error_type``).
    """

    def __init__(self, error_type: str, message: str) -> None:
        super().__init__(message)
        self.error_type = error_type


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
                    where = describe(slot.hello) if slot.hello else "a worker"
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
