"""One LIBERO episode under the official OpenVLA-OFT protocol.

seed -> reset -> fixed initial state -> 10 no-ops -> until success or ``max_steps`` policy
steps: query a chunk when the queue is empty, run it open loop, each action through the
gripper transform. Success is the env's ``done`` (the BDDL goal holds).
"""

from __future__ import annotations

import random
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

from team_vla.eval.interrupts import checkpoint
from team_vla.eval.policy import LayerLengths, Policy
from team_vla.eval.protocol import (
    AGENT_VIEW_KEY,
    NOOP_ACTION,
    NUM_NOOP_STEPS,
    gripper_transform,
    policy_input,
)

FrameSink = Callable[[np.ndarray], None]


@dataclass
class EpisodeResult:
    """What one episode produced (before it is stored)."""

    success: bool
    steps: int  # policy steps executed (the no-ops not counted)
    latencies_ms: list[float] = field(default_factory=list)  # one per query
    kept_stage1: list[float] = field(default_factory=list)  # one per query (when reported)
    kept_stage2: list[float] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)  # summed over queries
    layer_lengths: list[LayerLengths] = field(default_factory=list)  # one per query (when reported)
    visual_in: list[float] = field(default_factory=list)  # one per query (when reported)
    wall_s: float = 0.0

    @property
    def num_queries(self) -> int:
        return len(self.latencies_ms)


class AbortRun(Exception):
    """Mixin for errors that are not the episode's doing (a policy server that cannot be
    reached): the run stops and the episode is rerun on resume, instead of being stored as
    a failure."""


class EpisodeFailed(Exception):
    """An episode raised: ``cause`` is the error, ``result`` what the episode did until then.

    The official eval counts such an episode as a failure; the runner stores it so, with the
    error. Interruptions (KeyboardInterrupt, SystemExit) are never wrapped.
    """

    def __init__(self, result: EpisodeResult, cause: Exception) -> None:
        super().__init__(f"{type(cause).__name__}: {cause}")
        self.result, self.cause = result, cause


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (the policy side of an episode)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    try:
        import torch

        torch.manual_seed(seed)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def run_episode(
    env: Any,
    policy: Policy,
    instruction: str,
    init_state: np.ndarray,
    *,
    seed: int,
    max_steps: int,
    num_noops: int = NUM_NOOP_STEPS,
    open_loop_steps: int | None = None,
    on_frame: FrameSink | None = None,
) -> EpisodeResult:
    """Run one episode and return its outcome.

    Args:
        env: a LIBERO env (``seed``, ``reset``, ``set_init_state``, ``step``).
        policy: queried with the raw frames + raw state whenever the action queue is empty.
        instruction: the task's language (``TaskInfo.language``).
        init_state: one of the task's fixed initial states.
        seed: the episode's seed (env fixtures, numpy, torch, Python ``random``).
        max_steps: cap on policy steps after the no-ops (the suite's cap, or smaller).
        num_noops: warm-up steps with :data:`NOOP_ACTION` while objects settle.
        open_loop_steps: actions of each chunk to execute before re-querying (None: all).
        on_frame: receives the raw agent-view frame the policy saw at each step, and the
            last one (for videos).

    Raises:
        EpisodeFailed: the episode raised an ``Exception`` (it carries the partial result);
            KeyboardInterrupt and SystemExit (Ctrl-C, SIGTERM) and :class:`AbortRun` errors
            pass through unwrapped.
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if open_loop_steps is not None and open_loop_steps < 1:
        raise ValueError(f"open_loop_steps must be >= 1 or None, got {open_loop_steps}")

    result = EpisodeResult(success=False, steps=0)
    with _failures_kept(result):  # the result fills as it goes, so a failure keeps what happened
        from team_vla.eval.libero_env import reset_env

        seed_everything(seed)
        policy.reset()
        obs = reset_env(env, init_state, seed)
        checkpoint()
        for _ in range(num_noops):
            obs, _, _, _ = env.step(list(NOOP_ACTION))
            checkpoint()

        queue: deque[np.ndarray] = deque()
        transform = getattr(policy, "action_transform", gripper_transform)  # pi0: actions sent as predicted
        step_frames = bool(getattr(policy, "needs_step_frames", False))  # SpecPrune-VLA's per-step buffer
        observe_chunk = getattr(policy, "observe_chunk", None)
        while result.steps < max_steps:
            if on_frame is not None:
                on_frame(obs[AGENT_VIEW_KEY])
            if not queue:
                q = policy.query(policy_input(obs), instruction)
                checkpoint()
                chunk = q.actions if open_loop_steps is None else q.actions[:open_loop_steps]
                execute = observe_chunk(chunk) if observe_chunk is not None else None
                if execute is not None:  # the method re-plans after these (SpecPrune-VLA entering precise mode)
                    chunk = chunk[:execute]
                queue.extend(chunk)
                result.latencies_ms.append(q.latency_ms)
                if q.kept_stage1 is not None:
                    result.kept_stage1.append(q.kept_stage1)
                if q.kept_stage2 is not None:
                    result.kept_stage2.append(q.kept_stage2)
                if q.layer_lengths is not None:
                    result.layer_lengths.append(q.layer_lengths)
                if q.visual_in is not None:
                    result.visual_in.append(q.visual_in)
                for k, v in q.timings_ms.items():
                    result.timings_ms[k] = result.timings_ms.get(k, 0.0) + float(v)
            elif step_frames:
                policy.observe_frame(policy_input(obs))  # type: ignore[attr-defined]
            action = transform(queue.popleft())
            obs, _, done, _ = env.step(action.tolist())
            checkpoint()  # a Ctrl-C requested during the step stops here (the episode is rerun)
            result.steps += 1
            if done:
                result.success = True
                break
        if on_frame is not None:
            on_frame(obs[AGENT_VIEW_KEY])
    return result


@contextmanager
def _failures_kept(result: EpisodeResult) -> Iterator[None]:
    """Time the episode into ``result.wall_s``; an ``Exception`` of it becomes
    :class:`EpisodeFailed` carrying ``result`` (AbortRun and interruptions pass through)."""
    t0 = time.perf_counter()
    try:
        yield
    except AbortRun:
        raise
    except Exception as err:  # noqa: BLE001 - any error of the episode is its failure (official eval)
        result.wall_s = time.perf_counter() - t0
        raise EpisodeFailed(result, err) from err
    result.wall_s = time.perf_counter() - t0
