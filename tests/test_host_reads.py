"""The eager forward reads the device only where it must (issue 18, item 1).

A read is any call of ``Tensor.item``, ``Tensor.tolist``, ``Tensor.__bool__``,
``Tensor.nonzero`` or ``Tensor.cpu`` during one ``predict_action`` (on CUDA each is a stall
of the whole stream, and none can sit inside a captured graph). Every registered method has
its count here; a method that reads more than the bucket choice and the actions says where
and why in its docstring. The lazy statistics hold the same values as reading the device
at every layer did, and every host count a layout carries equals the device's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

import team_vla
from team_vla.bench.host_reads import counting_reads
from team_vla.compress import loop
from team_vla.compress.api import registry
from team_vla.compress.layout import HostCounts, TokenLayout

from bounds import reordered_rel_l2
from methods_helpers import INSTRUCTIONS, batch_inputs, frames, single, small_model

DEPTH = 8
#: host reads of one predict_action on the DEPTH-layer tiny model (third query of an episode)
READS = {
    "none": 1,  # the actions
    "team": 2,  # stage 1's kept counts (the new width), the actions
    "random": 2,  # the kept counts, the actions
    "uniform": 2,
    "fastv": 2,
    "efficientvla": 2,
    "tome": 25,  # per merge layer: the kept counts, the packed visual width, its stats (see tome.py)
    "sparsevlm": 28,  # per pruning layer: counts, recycling clusters per sample (see sparsevlm.py)
    "vla_cache": 6,  # the reusable positions to the host, the extended key set's padding (see vla_cache.py)
    "specprune": 11,  # the static/dynamic stages' host-side selection (see specprune.py)
}
TEMPORAL = ("vla_cache", "specprune")



def _params(default: tuple[str, ...]) -> list:
    """Every method; those outside ``default`` marked slow (the default run's time budget)."""
    return [pytest.param(n, marks=() if n in default else pytest.mark.slow) for n in sorted(READS)]


def _attach(model: Any, name: str) -> None:
    entry = registry()[name]
    if name == "team":
        team_vla.compress(model, "team", preset="libero_goal", merge_layer=4)
    elif entry.options is None:
        team_vla.compress(model, name)
    else:
        options = entry.options()
        team_vla.compress(model, options.fit_to_depth(DEPTH) if hasattr(options, "fit_to_depth") else options)


@pytest.fixture(scope="module")
def model():
    return small_model(DEPTH)


def test_every_registered_method_has_its_read_count() -> None:
    assert set(registry()) <= set(READS), f"add the host-read count of {set(registry()) - set(READS)}"


@pytest.mark.parametrize("name", sorted(READS))
def test_one_predict_action_reads_the_device_only_where_it_must(model, name: str) -> None:
    _attach(model, name)
    model.reset()
    prop = np.zeros(8)
    for seed in (0, 1) if name in TEMPORAL else (0,):  # temporal methods compare with earlier queries
        model.predict_action(frames(seed), INSTRUCTIONS[0], prop, "libero_spatial_no_noops")
    with counting_reads() as counts:
        model.predict_action(frames(2), INSTRUCTIONS[0], prop, "libero_spatial_no_noops")
    assert sum(counts.values()) == READS[name], dict(counts)
    stats = model.last_stats
    assert len(stats.seq_len_per_layer) == DEPTH and stats.visual_in == [512]  # readable after the forward


def test_oft_team_reads_at_most_twice() -> None:
    assert READS["team"] <= 2 and READS["none"] <= 2


@pytest.mark.parametrize("name", _params(("none", "team", "tome", "vla_cache")))
def test_lazy_statistics_equal_reading_the_device_at_every_layer(model, name: str, monkeypatch) -> None:
    """Run the batch of 3 twice: as built (host counts, device tensors converted at the end),
    and with every per-layer length read from the device on the spot while checking that each
    layout's host counts equal the device's: the statistics must be identical."""
    inputs = batch_inputs(model, 3)
    if name in TEMPORAL:  # one episode per compressor: one sample
        inputs = single(inputs, 0)

    def run() -> dict:
        _attach(model, name)
        model.reset()
        for _ in range(2 if name in TEMPORAL else 1):
            out = model.forward_tokens(**inputs)
        stats = model.last_stats.as_dict()
        stats.pop("timings_ms")
        stats["kept_patches"] = model.last_stats.kept_patches
        return {"stats": stats, "actions": out.normalized_actions}

    lazy = run()
    seen = []

    def eager_lengths(layout: TokenLayout) -> list[int]:
        if layout.host is not None:
            assert layout.host == HostCounts.of(layout.roles, layout.readout), "stale host counts"
        seen.append(layout)
        return layout.lengths().tolist()

    monkeypatch.setattr(loop, "layer_lengths", eager_lengths)
    from team_vla.models.prismatic import backbone

    monkeypatch.setattr(backbone, "layer_lengths", eager_lengths)
    eager = run()
    assert seen, "the loop never asked for lengths"
    assert eager["stats"] == lazy["stats"]
    assert torch.equal(eager["actions"], lazy["actions"])


# ---------------------------------------------------------------------------- buckets
#: a fine ladder for the check (the default ladder is docs/history.md's choice)
LADDER = tuple(range(16, 1025, 16))
#: the 6 layers of ``model6`` and the action head's 2 blocks, the widest sum over max(LADDER) keys
PADDING_REL_L2 = reordered_rel_l2(6 + 2, max(LADDER))


def _kept(out: Any) -> list[list[tuple[int, int, int]]]:
    """Per sample, (role, view, patch) of every real position of the final sequence."""
    lay = out.layout
    return [
        list(zip(lay.roles[b][lay.valid[b]].tolist(), lay.views[b][lay.valid[b]].tolist(),
                 lay.patches[b][lay.valid[b]].tolist()))
        for b in range(lay.batch_size)
    ]


@pytest.fixture(scope="module")
def model6():
    return small_model(6)


@pytest.mark.parametrize("name", _params(("none", "team", "tome")))
def test_padding_to_buckets_changes_no_action_and_no_kept_set(model6, name: str) -> None:
    """Batch 3 and batch 1: the forward padded to the ladder (prompt and every shortened
    sequence) gives the unpadded forward's actions and kept tokens. The actions differ by
    float32 rounding alone: the masked attention over up to max(LADDER) keys sums in another
    order than the unmasked one, through the 6 layers and the head's 2 blocks (bounds.py:
    8 * sqrt(1024) * 2**-24 = 1.5e-5; measured 1.08e-6 on an AVX512-BF16 EPYC, where the
    old bound 1e-6, taken from another CPU, failed)."""
    inputs = batch_inputs(model6, 3)
    cases = [single(inputs, 0)] if name in TEMPORAL else [inputs, single(inputs, 1)]
    for x in cases:
        results = []
        for buckets in (None, LADDER):
            model6.buckets = buckets
            _attach(model6, name)
            model6.reset()
            for _ in range(2 if name in TEMPORAL else 1):
                out = model6.forward_tokens(**x)
            results.append(out)
        model6.buckets = None
        plain, padded = results
        a, b = plain.normalized_actions, padded.normalized_actions
        assert float((a - b).norm() / a.norm()) <= PADDING_REL_L2, name
        assert _kept(plain) == _kept(padded)
        width = padded.final_hidden_states.shape[1]
        if name not in ("vla_cache", "sparsevlm"):  # see their docstrings: they keep their own widths
            assert width in LADDER, (name, width)


def test_buckets_are_checked() -> None:
    model = small_model(2)
    for bad in ((), (16, 8), (0, 16), (16.0,), "abc"):
        with pytest.raises(ValueError, match="buckets must be"):
            model.buckets = bad
    model.buckets = [16, 32]
    assert model.buckets == (16, 32)


def test_openvla_team_with_read_out_guides_reads_twice_more_than_no_method() -> None:
    """OpenVLA's TEAM ranks by the text and the read-out (merge_guides="readout"): stage 2 now
    takes the guides' width from the host counts. Measured on this model: 32 reads with no
    method (most of them the greedy decode's), 34 with TEAM (stage 1's kept counts and one
    ``__bool__`` more); 35 before, when stage 2 read the guide count from the device."""
    import dataclasses

    from team_vla.models.openvla import OpenVLA, OpenVLAConfig

    cfg = OpenVLAConfig.tiny()
    model = OpenVLA.random(cfg.with_(text=dataclasses.replace(cfg.text, num_hidden_layers=4)), seed=0)
    image = frames(0)[0]

    def reads(method: str | None) -> int:
        team_vla.compress(model, method)
        model.predict_action(image, INSTRUCTIONS[0], "libero_goal_no_noops")
        with counting_reads() as counts:
            model.predict_action(image, INSTRUCTIONS[0], "libero_goal_no_noops")
        return sum(counts.values())

    assert model.team_preset("libero_goal").merge_guides == "readout"
    assert reads("libero_goal") <= reads(None) + 2
