"""The tensor-creation audit (issue 27): no registered method, on OpenVLA-OFT or pi0, makes a
tensor on another device than its input's that then takes part in the forward's device work.

Each method is attached and run on a tiny model under :class:`device_audit.DeviceAudit`, its
inputs marked as host tensors (as the processor makes them): the audit makes the input's
device read as ``meta``, so every ``x.device`` the code asks for is the foreign device a GPU
forward would see, and any factory call that names no device (or ``.cpu()``) makes a host
tensor. A host tensor with elements meeting a device tensor in one op is what raises on CUDA
("Expected all tensors to be on the same device"): the test fails on each such meeting, with
the source line. ``pytest -k "device and audit"`` selects these tests.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import team_vla
import team_vla.methods
from team_vla.compress.api import registry
from team_vla.models.pi0.config import Pi0Config
from team_vla.models.pi0.model import Pi0

from device_audit import DeviceAudit, audit
from methods_helpers import INSTRUCTIONS, frames, small_model

OFT_DEPTH = 4
PI0_DEPTH = 2
METHODS = sorted(team_vla.methods.available())  # every registered method, "none" included
#: methods that compare camera frames across queries: pi0 passes none (attaching them raises)
NEEDS_FRAMES = ("vla_cache", "specprune")


def _meetings(mode: DeviceAudit) -> list[str]:
    return sorted({str(f) for f in mode.findings if f.kind == "meeting"})


def _saw_the_forward(mode: DeviceAudit) -> None:
    """The audit did see the forward make tensors on the input's device (it is not blind)."""
    on_device = sum(n for (_, label), n in mode.factory_calls.items() if label == "input's device")
    assert on_device > 0, mode.factory_calls
    assert mode.moves.get(("to", "input's device"), 0) > 0, mode.moves  # the inputs were brought over


# ----------------------------------------------------------------------------- the audit itself
def test_device_audit_flags_a_default_device_arange_as_a_scatter_source() -> None:
    """temporal.py's pattern before the fix: ``torch.arange(n)`` (the CPU on a GPU) as the
    ``scatter_`` source into a tensor on the input's device; with ``device=`` it is clean."""
    x = torch.rand(2, 5)

    def rank(with_device: bool):
        def run(mode: DeviceAudit) -> None:
            order = torch.argsort(x, dim=1)
            src = torch.arange(5, device=order.device) if with_device else torch.arange(5)
            torch.empty_like(order).scatter_(1, order, src.expand_as(order))

        return run

    bad, good = audit(rank(False)), audit(rank(True))
    # outside team_vla's sources the audit records nothing (so tests' own setup never counts):
    assert bad.findings == [] and good.findings == []
    assert bad.factory_calls == {("arange", "no device (the default: CPU)"): 1}
    assert good.factory_calls == {("arange", "input's device"): 1}


def test_device_audit_catches_both_cuda_defects_of_the_temporal_methods(monkeypatch) -> None:
    """Run the library's own ``static_patches`` under the audit with the input's device foreign:
    a default-device ``arange`` meeting the device ``order`` is a meeting at temporal.py; a
    ``.cpu()`` tensor combined with a device mask (VLA-Cache's relevance) is one too."""
    from team_vla.methods import temporal, vla_cache

    cosine = torch.rand(2, 16)

    def run(mode: DeviceAudit) -> None:
        temporal.static_patches(cosine, 0.5, 4)
        vla_cache.reusable_positions(cosine > 0.5, (cosine > 0.9).cpu(), torch.arange(32).view(2, 16).to(cosine.device))

    mode = audit(run)
    meetings = _meetings(mode)
    assert any("vla_cache.py" in m and "__and__" in m for m in meetings), meetings  # static & ~relevant
    assert not any("temporal.py" in m for m in meetings), meetings  # static_patches names its device
    # the same helper, written as it was before this issue, is caught
    def old_static(c: torch.Tensor, threshold: float, cap: int) -> torch.Tensor:
        order = torch.argsort(c, dim=1, descending=True, stable=True)
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1]).expand_as(order))
        return (c >= threshold) & (rank < cap)

    old_static.__code__ = old_static.__code__.replace(co_filename=temporal.__file__)  # as if in temporal.py
    caught = audit(lambda mode: old_static(cosine, 0.5, 4))
    assert any("scatter_" in m for m in _meetings(caught)), caught.findings


# ----------------------------------------------------------------------------- OpenVLA-OFT
@pytest.fixture(scope="module")
def oft():
    return small_model(OFT_DEPTH)


def _oft_queries(model) -> list[dict[str, torch.Tensor]]:
    """Three queries of one episode: one instruction, new frames (the temporal methods act)."""
    out = []
    for seed in range(3):
        proc = model.processor([frames(seed)], [INSTRUCTIONS[0]])
        out.append(dict(input_ids=proc["input_ids"], pixel_values=proc["pixel_values"], proprio=torch.zeros(1, 8),
                        attention_mask=proc["attention_mask"], instruction_mask=proc["instruction_mask"]))
    return out


def _attach_oft(model, name: str) -> None:
    entry = registry()[name]
    if name == "team":
        team_vla.compress(model, "team", preset="libero_goal", merge_layer=2)
    elif entry.options is None:
        team_vla.compress(model, name)
    else:
        options = entry.options()
        team_vla.compress(model, options.fit_to_depth(OFT_DEPTH) if hasattr(options, "fit_to_depth") else options)
    model.reset()


@pytest.mark.parametrize("name", METHODS)
def test_device_audit_oft_forward_makes_nothing_off_the_input_device(oft, name: str) -> None:
    queries = _oft_queries(oft)

    def run(mode: DeviceAudit) -> None:
        _attach_oft(oft, name)
        for x in queries:
            mode.host(*x.values())
            oft.forward_tokens(**x)

    mode = audit(run)
    _saw_the_forward(mode)
    assert _meetings(mode) == []


# ----------------------------------------------------------------------------- pi0
@pytest.fixture(scope="module")
def pi0() -> Pi0:
    tiny = Pi0Config.tiny()
    cfg = tiny.with_(vlm=dataclasses.replace(tiny.vlm, depth=PI0_DEPTH),
                     expert=dataclasses.replace(tiny.expert, depth=PI0_DEPTH),
                     vision=dataclasses.replace(tiny.vision, num_hidden_layers=1))
    return Pi0.random(cfg, seed=0)


def _pi0_query(model: Pi0) -> dict[str, torch.Tensor]:
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    s = cfg.vision.image_size
    out = model.warmup_example(1)
    out["images"] = torch.rand(1, cfg.num_views, 3, s, s, generator=g) * 2 - 1
    out["tokens"], out["token_masks"], out["instruction_mask"] = model.tokenizer.encode(INSTRUCTIONS[:1])
    out["state"] = torch.randn(1, cfg.action_dim, generator=g)
    out["noise"] = torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=g)
    return out


@pytest.mark.parametrize("name", METHODS)
def test_device_audit_pi0_forward_makes_nothing_off_the_input_device(pi0: Pi0, name: str) -> None:
    options = registry()[name].options
    if name in NEEDS_FRAMES:
        with pytest.raises(ValueError, match="frames"):  # pi0 passes no frames: attaching says so
            team_vla.compress(pi0, name if options is None else options().fit_to_depth(PI0_DEPTH))
        return
    query = _pi0_query(pi0)

    def run(mode: DeviceAudit) -> None:
        if name == "team":
            team_vla.compress(pi0, "libero_goal")
        else:
            team_vla.compress(pi0, name if options is None else options().fit_to_depth(PI0_DEPTH))
        pi0.reset()
        mode.host(*query.values())
        pi0.sample_actions(**query)

    mode = audit(run)
    _saw_the_forward(mode)
    assert _meetings(mode) == []
