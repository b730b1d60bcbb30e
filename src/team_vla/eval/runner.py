"""An evaluation run: which episodes, in which shard, resumed from the results file.

Episodes are the pairs (task, trial) in task-major order; shard ``i/n`` takes every n-th
pair starting at i, so shards are disjoint, cover everything, and balance long and short
tasks. One env is built per task (as the official eval does) and reused for its trials.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from team_vla.eval.interrupts import checkpoint
from team_vla.eval.libero_env import TaskInfo, close_env, list_tasks, load_init_states, make_env, simulator_versions
from team_vla.eval.protocol import episode_seed, get_suite
from team_vla.eval.rollout import AbortRun, EpisodeFailed, EpisodeResult, run_episode
from team_vla.eval.store import EpisodeKey, ResultStore, RunSpec


@dataclass(frozen=True)
class EvalPlan:
    """What to run (validated by the CLI before anything heavy is loaded)."""

    suite: str
    tasks: tuple[int, ...]
    trials: int
    shard_index: int = 0
    shard_count: int = 1
    max_steps: int | None = None  # None: the suite's official cap
    seed: int = 7

    @property
    def step_cap(self) -> int:
        return self.max_steps if self.max_steps is not None else get_suite(self.suite).max_steps

    def episodes(self) -> list[EpisodeKey]:
        """This shard's episodes, task-major."""
        every = [EpisodeKey(t, k) for t in self.tasks for k in range(self.trials)]
        return [e for i, e in enumerate(every) if i % self.shard_count == self.shard_index]


@dataclass
class EvalOutcome:
    run_key: str
    total: int  # episodes in this shard
    skipped: int  # already finished before this invocation
    ran: int
    successes: int  # over all finished episodes of this shard
    errors: int = 0  # episodes of this invocation that raised (stored as failures)


def run_spec_for(plan: EvalPlan, info: Any, simulator: dict[str, str] | None = None) -> RunSpec:
    """The run's identity; ``simulator`` defaults to the installed simulator's versions."""
    return RunSpec(
        suite=plan.suite,
        method=info.method,
        config=info.config,
        model_id=info.model_id,
        max_steps=plan.step_cap,
        seed=plan.seed,
        preset=info.preset,
        simulator=simulator_versions() if simulator is None else simulator,
    )


def _progress(total: int, initial: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(
        total=total, initial=initial, unit="ep", desc="episodes", disable=not enabled, file=sys.stderr,
        dynamic_ncols=True, mininterval=0.5,
    )


class RunTally:
    """What a shard has finished, shown on its progress bar with the running success rate:
    the run's earlier finished episodes in the store, plus each one this call stores (the
    local runner and the Ray driver count the same way)."""

    def __init__(self, store: ResultStore, run_key: str, wanted: list[EpisodeKey], todo: list[EpisodeKey],
                 progress: bool) -> None:
        wanted_set = set(wanted)
        prior = [bool(r["success"]) for r in store.episodes(run_key, status="finished")
                 if EpisodeKey(r["task_id"], r["trial"]) in wanted_set]
        self.successes, self.finished, self.ran = sum(prior), len(prior), 0
        self.bar = _progress(len(wanted), len(wanted) - len(todo), progress)
        self._show()

    def _show(self) -> None:
        if self.finished:
            self.bar.set_postfix_str(
                f"success {self.successes}/{self.finished} = {100 * self.successes / self.finished:.1f}%"
            )

    def record(self, stored: bool, success: bool) -> None:
        """One episode done: ``stored`` False when another process had finished it already."""
        if stored:
            self.ran += 1
            self.finished += 1
            self.successes += int(success)
        self.bar.update(1)
        self._show()

    def close(self) -> None:
        self.bar.close()


def run_header(run: RunSpec, plan: EvalPlan, info: Any, wanted: list[EpisodeKey], todo: list[EpisodeKey]) -> str:
    """The line a run starts with: its key, what it evaluates and how much is left."""
    return (
        f"run {run.key}: {plan.suite}, method {info.method}, model {info.model_id}, max_steps {run.max_steps}; "
        f"{len(wanted)} episode(s) in this shard, {len(wanted) - len(todo)} already finished"
    )


def store_result(store: ResultStore, run_key: str, e: EpisodeKey, result: EpisodeResult,
                 error: BaseException | None, video_path: str | None = None) -> bool:
    """``store.mark_finished`` with everything an episode's result carries; False if another
    process had finished it already."""
    return store.mark_finished(
        run_key, task_id=e.task_id, trial=e.trial, success=result.success, steps=result.steps,
        latencies_ms=result.latencies_ms, kept_stage1=result.kept_stage1, kept_stage2=result.kept_stage2,
        timings_ms=result.timings_ms, wall_s=result.wall_s, video_path=video_path, error=error,
        layer_lengths=result.layer_lengths, visual_in=result.visual_in,
    )


def run_eval(
    plan: EvalPlan,
    policy: Any,
    store: ResultStore,
    *,
    version: str,
    video_dir: Path | None = None,
    video_all: bool = False,
    progress: bool = True,
    env_factory: Callable[[TaskInfo], Any] = make_env,
    tasks: Sequence[TaskInfo] | None = None,
    log: Callable[[str], None] | None = None,
    simulator: dict[str, str] | None = None,
) -> EvalOutcome:
    """Run the plan's unfinished episodes with ``policy`` and store each as it ends.

    An episode that raises (the env, the policy, the model) is stored as a failure with its
    error, as the official eval counts it, and its env is rebuilt for the next episode; a
    Ctrl-C / SIGTERM / SIGKILL, or an :class:`AbortRun` error (the policy server is gone),
    stops the run and leaves the episode to be rerun.
    """
    info = policy.info
    run = run_spec_for(plan, info, simulator)
    store.ensure_run(run, version)
    wanted = plan.episodes()
    done = store.finished(run.key)
    todo = [e for e in wanted if e not in done]
    if log is not None:
        log(run_header(run, plan, info, wanted, todo))
    task_list = list(tasks) if tasks is not None else list_tasks(plan.suite)
    tally = RunTally(store, run.key, wanted, todo, progress)
    errors = 0
    try:
        by_task: dict[int, list[EpisodeKey]] = {}
        for e in todo:
            by_task.setdefault(e.task_id, []).append(e)
        for task_id, episodes in by_task.items():
            task = task_list[task_id]
            init_states = load_init_states(task)
            env = None
            try:
                for e in episodes:
                    seed = episode_seed(plan.seed, plan.suite, e.task_id, e.trial)
                    if not store.mark_started(
                        run, task_id=e.task_id, task_name=task.name, instruction=task.language, trial=e.trial,
                        seed=seed, version=version, device=info.device, dtype=info.dtype,
                    ):
                        continue  # another process finished it meanwhile
                    video = None
                    if video_dir is not None:
                        from team_vla.eval.video import EpisodeVideo

                        video = EpisodeVideo(video_dir, plan.suite, e.task_id, e.trial, task.name, run.key)
                    error: Exception | None = None
                    try:
                        if env is None:
                            env = env_factory(task)
                            checkpoint()
                        result = run_episode(
                            env, policy, task.language, init_states[e.trial], seed=seed,
                            max_steps=run.max_steps, on_frame=video,
                        )
                    except EpisodeFailed as failed:
                        result, error = failed.result, failed.cause
                    except AbortRun:  # not the episode's doing: stop, the episode is rerun on resume
                        if video is not None:
                            video.abort()
                        raise
                    except Exception as err:  # noqa: BLE001 - env creation failed: this episode's failure
                        result, error = EpisodeResult(success=False, steps=0), err
                    except BaseException:
                        if video is not None:
                            video.abort()
                        raise
                    if error is not None:
                        errors += 1
                        if log is not None:
                            log(f"episode task {e.task_id} trial {e.trial} failed with {type(error).__name__}: {error}")
                        if env is not None:  # its state is unknown now: the next episode gets a new one
                            close_env(env)
                            env = None
                    video_path = video.finish(result.success, keep=video_all or not result.success) if video else None
                    stored = store_result(store, run.key, e, result, error, video_path)
                    tally.record(stored, result.success and error is None)
                    checkpoint()  # between episodes: nothing is lost
            finally:
                if env is not None:
                    close_env(env)
    finally:
        tally.close()
    return EvalOutcome(run.key, len(wanted), len(wanted) - len(todo), tally.ran, tally.successes, errors)
