"""Shared pieces of the compiled-forward tests: tiny models of both Prismatic families (one
used block per vision tower, a few decoder layers), every registered method fitted to them, and
the eager-vs-compiled comparison."""

from __future__ import annotations

import functools
from dataclasses import replace
from typing import Any

import numpy as np
import torch

import team_vla
from team_vla.compress.api import registry
from team_vla.graphs import eager_forward
from team_vla.models.openvla import OpenVLA, OpenVLAConfig
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

from bounds import reordered_rel_l2
from methods_helpers import INSTRUCTIONS, frames

DEPTH = 4
#: a coarse ladder: the tiny OFT prompt (~600 tokens) and every shortened sequence fit
BUCKETS = tuple(range(64, 1025, 64))
TEMPORAL = ("vla_cache", "specprune")
METHODS = sorted(registry())


def _tiny(config: Any, depth: int) -> Any:
    kwargs = tuple({**k, "depth": 2} for k in config.timm_kwargs)  # the fewest blocks a tower takes: fast traces
    return config.with_(text=replace(config.text, num_hidden_layers=depth), timm_kwargs=kwargs)


def tiny_oft(depth: int = DEPTH) -> OpenVLAOFT:
    return OpenVLAOFT.random(_tiny(OFTConfig.tiny(), depth), seed=0)


def tiny_openvla(depth: int = DEPTH) -> OpenVLA:
    return OpenVLA.random(_tiny(OpenVLAConfig.tiny(), depth), seed=0)


@functools.lru_cache(maxsize=None)
def compiled_tiny(family: str, backend: str) -> Any:
    """One compiled tiny model per family and backend for the whole test session (the traces
    of its towers are the slow part: every test file shares them)."""
    model = tiny_oft() if family == "oft" else tiny_openvla()
    return team_vla.compile(model, buckets=BUCKETS, backend=backend)


def attach(model: Any, name: str) -> None:
    """``name`` with its default options fitted to the tiny depth (TEAM: merge at layer 2)."""
    entry = registry()[name]
    if name == "team":
        team_vla.compress(model, "team", preset="libero_goal", merge_layer=DEPTH // 2)
    elif entry.options is None:
        team_vla.compress(model, name)
    else:
        options = entry.options()
        team_vla.compress(model, options.fit_to_depth(DEPTH) if hasattr(options, "fit_to_depth") else options)


def queries(model: Any, n: int, batch: int = 1, instruction: int = 0) -> list[dict]:
    """``n`` queries of one task (frames seeds 0..n-1) as ``forward_tokens`` inputs."""
    out = []
    for q in range(n):
        views = [frames(q + b) if isinstance(model, OpenVLAOFT) else frames(q + b)[:1] for b in range(batch)]
        texts = [INSTRUCTIONS[(instruction + b) % len(INSTRUCTIONS)] for b in range(batch)]
        inputs = dict(model.processor(views, texts))
        if isinstance(model, OpenVLAOFT):
            rng = np.random.default_rng(100 + q)
            raw = rng.uniform(-0.3, 0.3, (batch, 8))
            inputs["proprio"] = torch.from_numpy(model.normalize_proprio(raw, "libero_spatial_no_noops")).float()
        out.append(inputs)
    return out


def result(model: Any, inputs: dict) -> dict:
    """What must agree between eager and compiled: the actions (OFT's normalised actions,
    OpenVLA's greedy ids and step logits), the kept patches, the per-layer lengths."""
    out = model.forward_tokens(**inputs)
    stats = model.last_stats
    if isinstance(model, OpenVLAOFT):
        values = {"actions": out.normalized_actions.float()}
    else:
        values = {"ids": out.generated_ids, "actions": out.step_logits.float()}
    return {**values, "kept": stats.kept_patches, "seq": stats.seq_len_per_layer}


def episode(model: Any, name: str, inputs: list[dict], compiled: bool) -> list[dict]:
    """``name`` freshly attached, then the queries in order (one episode), eager or compiled."""
    attach(model, name)
    model.reset()
    if compiled:
        return [result(model, q) for q in inputs]
    with eager_forward(model):
        return [result(model, q) for q in inputs]


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


#: compiled vs eager float32: the same sums, fused and reordered by the backend, through DEPTH layers
#: and the head's 2 blocks, the widest over max(BUCKETS) keys (bounds.py: 6 * 32 * 2**-24 = 1.1e-5)
REORDERED = reordered_rel_l2(DEPTH + 2, max(BUCKETS))


def assert_same(compiled: list[dict], eager: list[dict], tol: float = REORDERED) -> None:
    for c, e in zip(compiled, eager):
        assert rel_l2(c["actions"], e["actions"]) <= tol
        if "ids" in e:
            assert torch.equal(c["ids"], e["ids"])
        assert c["kept"] == e["kept"]
        assert c["seq"] == e["seq"]

