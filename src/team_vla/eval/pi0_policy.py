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

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from team_vla.eval.compiled import compile_and_warm_up, compile_tag
from team_vla.eval.policy import (
    PolicyInfo,
    QueryResult,
    checkpoint_fingerprint,
    kept_tokens,
    layer_lengths,
    method_options,
    model_source,
    visual_tokens_in,
)
from team_vla.eval.protocol import ACTION_DIM, PolicyInput, check_chunk

__all__ = ["RANDOM_PI0_MODELS", "PI0_MODELS", "REPLAN_STEPS", "Pi0Policy", "build_pi0_policy", "pi0_action_transform"]

log = logging.getLogger(__name__)

#: ``--random-model`` names (random weights, nothing to download)
RANDOM_PI0_MODELS = ("pi0-tiny", "pi05-tiny")
#: ``--model`` names of this family
PI0_MODELS = ("pi0", "pi05")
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


def build_pi0_policy(
    *,
    suite: str,
    model: str | None = None,
    checkpoint: str | Path | None = None,
    random_model: str | None = None,
    method: str = "team",
    preset: str | None = None,
    options: dict[str, Any] | None = None,
    device: str = "cpu",
    dtype: str | None = None,
    model_seed: int = 0,
    tokenizer: str | Path | None = None,
    pi0_options: dict[str, Any] | None = None,
    compile: str | None = None,
    progress: Callable[[str], None] | None = None,
    buckets: Sequence[int] | None = None,
) -> Pi0Policy:
    """Load a pi0 / pi0.5 folder (or a random tiny one), attach the method, wrap it.

    ``method`` is any registered name with its ``options``; TEAM's ``preset`` defaults to the
    suite's own, with pi0's merge layer (9 of 18). ``pi0_options`` override the checkpoint's
    conventions (``delta_actions``, ``state_in_prompt``, ``prompt_state_dims``); the
    conventions in force are part of the model id, hence of the run key. ``compile``,
    ``progress`` and ``buckets``: as :func:`~team_vla.eval.policy.build_policy` (compiled and warmed up here).
    """
    import torch

    import team_vla
    from team_vla.models.pi0 import Pi0, Pi0Config

    folder = model_source(checkpoint, random_model, RANDOM_PI0_MODELS)
    checked = method_options(suite, method, preset, options)  # fails before the model loads
    if model is not None and model not in PI0_MODELS:
        raise ValueError(f"model must be one of {', '.join(PI0_MODELS)}, got {model!r}")
    dtypes = {"bfloat16": torch.bfloat16, "float32": torch.float32}
    if dtype is not None and dtype not in dtypes:
        raise ValueError(f"dtype for pi0 must be bfloat16 or float32, got {dtype!r}")
    if folder is not None:
        dtype = dtype or "bfloat16"
        net = Pi0.from_pretrained(folder, dtype=dtypes[dtype], device=device, tokenizer=tokenizer, **(pi0_options or {}))
        if model is not None and (model == "pi05") != net.config.is_pi05:
            raise ValueError(f"--model {model} but {folder} holds a {'pi0.5' if net.config.is_pi05 else 'pi0'} checkpoint")
        model_id = checkpoint_fingerprint(folder)
    else:
        assert random_model is not None
        dtype = dtype or "float32"
        config = Pi0Config.tiny(pi05=random_model.startswith("pi05"))
        net = Pi0.random(config, seed=model_seed, dtype=dtypes[dtype], device=device)
        if tokenizer is not None:
            from team_vla.models.pi0.tokenizer import Pi0Tokenizer

            net.tokenizer = Pi0Tokenizer(tokenizer, config.max_token_len)
        net.conventions = net.conventions.with_overrides(pi0_options)
        net.convention_overrides = dict(pi0_options or {})
        model_id = f"random:{random_model}:seed={model_seed}"
    if method == "team":
        preset = preset or suite
        config_obj: Any = net.team_preset(preset).replace(**dict(options or {}))
    else:
        config_obj = checked
    team_vla.compress(net, config_obj)
    config_dict = {} if config_obj is None else dataclasses.asdict(config_obj)
    if net.tokenizer is None:
        raise FileNotFoundError(net._tokenizer_error)
    if not hasattr(net.norm_stats, "mode"):
        raise FileNotFoundError(net._norm_stats_error)
    label = net.conventions.label(overridden=bool(net.convention_overrides))
    family = "pi05" if net.config.is_pi05 else "pi0"  # the run records which model it priced (report FLOPs)
    warm = compile_and_warm_up(net, compile, progress or log.info, buckets)
    info = PolicyInfo(f"{model_id}[{family};{label}]{compile_tag(compile)}", method, preset, config_dict, str(device),
                      dtype, compile)
    policy = Pi0Policy(net, info)
    policy.warmup = warm
    return policy
