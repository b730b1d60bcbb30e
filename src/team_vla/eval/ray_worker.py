"""The Ray actor of ``team-vla eval --ray``: one policy, the suite's tasks and the LIBERO env
of its current task, running the episodes the scheduler (:mod:`team_vla.eval.distributed`)
sends it, as the local runner runs them."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from team_vla.eval.rollout import AbortRun, EpisodeResult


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
