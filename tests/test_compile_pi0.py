"""pi0's compiled forward (issue 18 step 3): the SigLIP tower + projector, each hook-free run of
prefix layers and one denoising step of the action expert, each ``torch.compile(fullgraph=True)``
(a graph break raises); compiled == eager (float32 rel. L2 within the reordered-sum bound, tests/bounds.py) with the same kept tokens
and layer widths, and a batch of 3 equals 3 singles under compile.

Every method pi0 takes is traced with dynamo's "eager" backend (tracing and guards, no code
generation: seconds; no method and TEAM in the default run, the rest slow); inductor compiles
C++ per graph (about 100 s for the tiny pi0's first query on this loaded 2-core CPU), so its
run is marked slow.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import pytest
import torch

import team_vla
from team_vla.compress.api import registry
from team_vla.graphs import compile_counters, eager_forward
from team_vla.models.pi0.config import Pi0Config
from team_vla.models.pi0.model import Pi0

from bounds import reordered_rel_l2

pytestmark = pytest.mark.usefixtures("one_torch_thread")

DEPTH = 2
TEXTS = ["pick up the black bowl and place it on the plate", "open the top drawer", "put the cream cheese in the bowl"]
#: methods that compare camera frames across queries: pi0 passes none (attaching them raises)
NEEDS_FRAMES = ("vla_cache", "specprune")
METHODS = sorted(n for n in registry() if n not in NEEDS_FRAMES)  # "none" included


def tiny_pi0() -> Pi0:
    tiny = Pi0Config.tiny()
    cfg = tiny.with_(vlm=dataclasses.replace(tiny.vlm, depth=DEPTH), expert=dataclasses.replace(tiny.expert, depth=DEPTH),
                     vision=dataclasses.replace(tiny.vision, num_hidden_layers=1))
    return Pi0.random(cfg, seed=0)


@functools.lru_cache(maxsize=None)
def compiled_pi0(backend: str) -> Pi0:
    """One compiled tiny pi0 per backend for the whole session (its traces are the slow part)."""
    return team_vla.compile(tiny_pi0(), backend=backend)


def attach(model: Pi0, name: str) -> None:
    """``name`` with its defaults fitted to the tiny depth, freshly reset (a random method's draws restart)."""
    options = registry()[name].options
    if name == "team":
        team_vla.compress(model, "libero_goal")  # TEAM merges at layer 1 of 2
    else:
        team_vla.compress(model, name if options is None else options().fit_to_depth(DEPTH))
    model.reset()


def inputs(model: Pi0, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A LIBERO-like query: two camera views (the third slot masked), task texts, state, noise."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    out = model.warmup_example(batch)
    out["images"] = torch.rand(batch, cfg.num_views, 3, s, s, generator=g) * 2 - 1
    out["tokens"], out["token_masks"], out["instruction_mask"] = model.tokenizer.encode(TEXTS[:batch])
    out["state"] = torch.randn(batch, cfg.action_dim, generator=g)
    out["noise"] = torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g)
    return out


def run(model: Pi0, query: dict[str, torch.Tensor]) -> dict[str, Any]:
    actions = model.sample_actions(**query)
    stats = model.last_stats
    return {"actions": actions, "kept": stats.kept_patches, "seq": stats.seq_len_per_layer}


#: pi0's actions pass the prefix's DEPTH layers once and the expert's DEPTH layers at each of the ten
#: Euler steps, each adding its own rounding; the widest sum runs over the largest bucket, 1024 keys
#: (bounds.py: 22 * 32 * 2**-24 = 4.2e-5)
REORDERED = reordered_rel_l2(DEPTH + 10 * DEPTH, 1024)


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def check_compiled_equals_eager(model: Pi0, name: str) -> None:
    attach(model, name)
    query = inputs(model, 1)
    with eager_forward(model):
        eager = run(model, query)
    attach(model, name)
    before = compile_counters()
    out = run(model, query)
    assert compile_counters()["graph_breaks"] == before["graph_breaks"] == 0
    assert rel_l2(out["actions"], eager["actions"]) <= REORDERED
    assert out["kept"] == eager["kept"] and out["seq"] == eager["seq"]
    names = {code.co_name for code in model._graphs._codes}
    assert {"vision", "denoise"} <= names  # the tower and the denoising step ran as graphs
    if name in ("none", "team"):
        runs = {(a, b) for a, b, _, _ in model._graphs.met}
        assert runs == ({(0, DEPTH)} if name == "none" else {(0, 1), (1, DEPTH)})  # TEAM: the merge splits the prefix


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=() if n in ("none", "team") else pytest.mark.slow) for n in METHODS]
)
def test_traced_compiled_equals_eager(name: str) -> None:
    check_compiled_equals_eager(compiled_pi0("eager"), name)


@pytest.mark.parametrize("name", [pytest.param("none", marks=pytest.mark.slow), "team"])
def test_compiled_batch_of_three_equals_three_singles(name: str) -> None:
    model = compiled_pi0("eager")
    attach(model, name)
    batch = inputs(model, 3)
    together = run(model, batch)
    singles = []
    for i in range(3):
        attach(model, name)
        singles.append(run(model, {k: v[i : i + 1] for k, v in batch.items()}))
    assert rel_l2(together["actions"], torch.cat([s["actions"] for s in singles])) <= REORDERED
    if name == "team":
        assert together["kept"] == [s["kept"][0] for s in singles]


def test_prefix_is_padded_to_the_bucket_and_that_changes_no_action() -> None:
    model = tiny_pi0()
    team_vla.compress(model, "libero_goal")
    query = inputs(model, 1)
    plain = run(model, query)
    model.buckets = (64, 128, 256, 512, 576, 1024)
    padded = model.sample_actions(**query)
    # float32 noise through ten Euler steps (masked keys change the attention's summation): 3.5e-6 measured
    assert rel_l2(padded, plain["actions"]) <= REORDERED
    assert model.last_stats.kept_patches == plain["kept"] and model.last_stats.seq_len_per_layer == plain["seq"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["none", "team"])
def test_inductor_compiled_equals_eager(name: str) -> None:
    model = compiled_pi0("inductor")
    assert model.compile_mode == "default"
    check_compiled_equals_eager(model, name)


@pytest.mark.slow
def test_warmup_compiles_every_rung_of_the_plan() -> None:
    model = team_vla.compile(tiny_pi0(), buckets=(560, 576), backend="eager")
    team_vla.compress(model, "libero_goal")
    seen: list[str] = []
    report = model.warmup(progress=seen.append)
    assert report["widths"] == [560, 576] and report["graphs"] >= 4  # 2 runs x 2 widths (+ tower, step)
    assert any("layers 1..1 at width 576" in s for s in seen)
