"""pi0 / pi0.5 behind the rollout's :class:`~team_vla.eval.policy.Policy` interface.

The openpi LIBERO client differs from the OpenVLA-OFT harness in three places, all kept here:

* images: the raw env frames rotated 180 degrees and ``resize_with_pad`` to 224, no JPEG
  and no centre crop (``Pi0.predict_action``);
* **5 actions executed per query** (``replan_steps=5``): :meth:`Pi0Policy.query` returns
  the first 5 actions of each chunk, so the rollout re-queries after 5 steps;
* the gripper is sent **as predicted** (no binarisation, no sign flip):
  :attr:`Pi0Policy.action_transform` replaces the OFT gripper transform in the rollout.

Suites, seeds, initial states, the 10 no-op steps and step caps are the same in both
harnesses (``pi0-libero.md``), so the rest of the evaluation (store, report) is shared.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from team_vla.eval.policy import PolicyInfo, QueryResult, kept_tokens, layer_lengths, visual_tokens_in
from team_vla.eval.protocol import ACTION_DIM, PolicyInput, check_chunk

__all__ = ["REPLAN_STEPS", "Pi0Policy", "pi0_action_transform"]
#: openpi's LIBERO client executes this many actions of each chunk, then re-queries
REPLAN_STEPS = 5


def pi0_action_transform(action: np.ndarray) -> np.ndarray:
    """openpi sends the predicted action to ``env.step`` unchanged (gripper -1 = open)."""
    a = np.array(action, dtype=np.float64).reshape(-1)
    if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be {ACTION_DIM} finite values, got {np.asarray(action).tolist()}")
    return a


class Pi0Policy:
    """A ``Pi0`` model with the openpi LIBERO client's chunking and action handling."""

    action_transform = staticmethod(pi0_action_transform)

    def __init__(self, model: Any, info: PolicyInfo, replan_steps: int = REPLAN_STEPS) -> None:
        self.model, self.info, self.replan_steps = model, info, replan_steps
        self.warmup: dict[str, Any] | None = None  # the compiled model's warm-up (None: eager)

    def reset(self) -> None:
        self.model.reset()

    def query(self, inputs: PolicyInput, instruction: str) -> QueryResult:
        t0 = time.perf_counter()
        actions = self.model.predict_action(inputs.images, instruction, inputs.proprio)
        latency = (time.perf_counter() - t0) * 1e3
        stats = getattr(self.model, "last_stats", None)
        s1, s2 = kept_tokens(stats)
        timings = dict(getattr(stats, "timings_ms", {}) or {})
        return QueryResult(check_chunk(actions[: self.replan_steps]), latency, s1, s2, timings, layer_lengths(stats),
                           visual_tokens_in(stats))
