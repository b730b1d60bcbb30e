"""``build_policy(spec)``: the one way from a :class:`PolicySpec` to a policy, for every family.

The steps every family shares are here (the checks before anything loads, the model id
that keys a results store, the method attached and fitted to the backbone's depth, the
action statistics, the compile and warm-up); what differs between families comes from
their registry entry's hooks.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Callable

from team_vla.eval.compiled import compile_and_warm_up, compile_tag
from team_vla.eval.policy import PolicyInfo, checkpoint_fingerprint, fit_explicitly, method_options
from team_vla.compress.towers import towers_tag
from team_vla.families.spec import PolicySpec

log = logging.getLogger(__name__)

_TORCH_DTYPES = ("bfloat16", "float32", "float16")


def torch_dtype(name: str) -> Any:
    """The torch dtype called ``name`` (one of bfloat16, float32, float16)."""
    import torch

    if name not in _TORCH_DTYPES:
        raise ValueError(f"dtype must be one of {', '.join(_TORCH_DTYPES)}, got {name!r}")
    return getattr(torch, name)


def checked_folder(spec: PolicySpec) -> Path | None:
    """The spec's checkpoint folder (it must exist), or None for a random model."""
    if spec.checkpoint is None:
        return None
    folder = Path(spec.checkpoint).expanduser()
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint folder not found: {folder}")
    return folder


def load_model(spec: PolicySpec) -> tuple[Any, str]:
    """The spec's model (no method attached yet) and its id before the method's tags:
    ``<folder>@<fingerprint>`` or ``random:<name>:seed=S[:layers=N]``, then the family's tag."""
    entry = spec.entry
    folder = checked_folder(spec)
    dtype = torch_dtype(spec.resolved_dtype)
    if folder is not None:
        model = entry.load(folder, spec, dtype)
        model_id = checkpoint_fingerprint(folder)
    else:
        model = entry.random(spec, dtype)
        model_id = f"random:{spec.random_model}:seed={spec.model_seed}"
        if spec.layers is not None:
            model_id += f":layers={spec.layers}"
    return model, model_id + entry.model_tag(model)


def method_config(spec: PolicySpec, model: Any) -> tuple[Any, str | None]:
    """The method's options on this model (None: no method) and the TEAM preset they came from.

    TEAM starts from the family's transfer of the suite's (or ``spec.preset``'s) preset;
    every method's layers are then fitted to the model's depth, an option the user set never
    moved (:func:`~team_vla.eval.policy.fit_explicitly`)."""
    from team_vla.compress.api import backbone_depth

    opts = method_options(spec.suite, spec.method, spec.preset, spec.options)  # fails before any model loads
    preset = None
    if spec.method == "team":  # the family's own transfer of the paper's preset
        preset = spec.preset or spec.suite
        opts = spec.entry.team_preset(model, preset, dict(spec.options))
    if opts is None:
        return None, preset
    depth = backbone_depth(model)
    opts, changes = fit_explicitly(opts, depth, given=dict(spec.options))
    if changes:
        log.warning("method %s fitted to a %d-layer backbone: %s", spec.method, depth,
                    ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items()))
    return opts, preset


def statistics_key(spec: PolicySpec, model: Any) -> tuple[str | None, str]:
    """The action statistics key the policy un-normalises with, and the model id's tag for
    it ("" for the suite's own key: other statistics, other actions, another run)."""
    default = spec.entry.unnorm_key(model, spec.suite)
    if default is None:
        if spec.unnorm_key is not None:
            raise ValueError(f"--unnorm-key does not apply to the {spec.family} family: its folder carries one set "
                             "of action statistics")
        return None, ""
    key = spec.unnorm_key or default
    if hasattr(model, "resolve_unnorm_key"):
        model.resolve_unnorm_key(key)  # ValueError naming the available keys
    return key, ("" if key == default else f"[unnorm={key}]")


def build_policy(spec: PolicySpec, progress: Callable[[str], None] | None = None) -> Any:
    """Load (or build) the spec's model, attach its method, wrap it in its family's policy.

    The checks that need no model (suite, method, options, preset) run first. With
    ``spec.compile`` the model is compiled with the method attached and its graphs warmed up
    before this returns, each step told to ``progress`` (default: this module's logger); the
    mode joins the model id, hence the run key.
    """
    import team_vla

    method_options(spec.suite, spec.method, spec.preset, spec.options)  # a ValueError before the model loads
    model, model_id = load_model(spec)
    opts, preset = method_config(spec, model)
    team_vla.compress(model, opts, towers=spec.towers)
    model_id += towers_tag(spec.towers)
    config = {} if opts is None else dataclasses.asdict(opts)
    key, key_tag = statistics_key(spec, model)
    warm = compile_and_warm_up(model, spec.compile, progress or log.info, spec.buckets)
    info = PolicyInfo(model_id + key_tag + compile_tag(spec.compile), spec.method, preset, config, str(spec.device),
                      spec.resolved_dtype, spec.compile)
    policy = spec.entry.make_policy(model, key, info)
    policy.warmup = warm
    return policy
