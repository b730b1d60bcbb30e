"""The scheduler's actors for ``team-vla eval --ray``: how many fit the cluster, starting and
replacing them, and the check that they all evaluate one policy on one simulator."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from team_vla.eval.ray_worker import EpisodeWorker, WorkerHello

#: seconds between two looks at Ctrl-C while waiting for workers
POLL_S = 0.5
#: How long the driver waits for one worker's resources to become free before it says none
#: can start: an actor of a run that just ended (a Ctrl-C, the previous shard) gives its CPU
#: back to Ray's resource view a moment after its process is gone.
FREE_WAIT_S = 30.0


class WorkerStartError(RuntimeError):
    """An actor could not be started (its ``__init__`` raised, or it disagrees with the others)."""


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


def describe(hello: WorkerHello) -> str:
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
            raise WorkerStartError(f"{describe(hello)} has team-vla {hello.version}, the driver {version}")
        ref = self.reference
        if ref is not None:
            for what, mine, theirs in (
                ("policy", ref.info, hello.info),
                ("simulator versions", ref.simulator, hello.simulator),
                ("tasks", ref.tasks, hello.tasks),
            ):
                if mine != theirs:
                    raise WorkerStartError(
                        f"{describe(hello)} has other {what} than {describe(ref)}: {theirs!r} vs {mine!r}"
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
