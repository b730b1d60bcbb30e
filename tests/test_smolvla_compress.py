"""Compression on SmolVLA: every registered method on the 16-layer prefix through
``compress.loop.run_layers``, the expert reading each layer's compressed keys; TEAM's preset
(merge at layer 8, budgets scaled to 2 x 64 visual tokens)."""

from __future__ import annotations

import pytest
import torch

from team_vla.compress import Compressor, compressed
from team_vla.config import TeamConfig
from team_vla.models.smolvla import SmolVLA, SmolVLAConfig
from team_vla.models.smolvla.presets import team_preset

from test_smolvla_model import make_inputs, rel_l2, reorder_bound

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: the methods act on the prefix; two Euler steps exercise the expert as ten do, at a fifth of the cost
STEPS = 2
#: temporal methods that compare consecutive frames (extras["frames"]), which SmolVLA's prefix does not pass
FRAME_METHODS = {"vla_cache", "specprune"}
#: random / uniform keep 196 of 512 by default (TEAM's paper-average stage-1 count), which is
#: more than SmolVLA's 128: scaled to 128 it is 49, so the methods act here
SCALED_KEEP = 49
#: random draws each query's subset from one generator stream owned by the compressor, so a
#: batch's rows get other draws than the same samples queried one by one (by design)
BATCH_DEPENDENT = {"random"}


@pytest.fixture(scope="module")
def tiny() -> SmolVLA:
    return SmolVLA.random(SmolVLAConfig.tiny(), seed=5)


def method_specs(model: SmolVLA) -> dict[str, object]:
    """Each registered method at its defaults fitted to the depth (TEAM: the SmolVLA preset)."""
    from team_vla.compress.api import registry

    specs: dict[str, object] = {}
    for name, entry in registry().items():
        if name in FRAME_METHODS:
            continue
        options = entry.options
        if name == "team":
            specs[name] = model.team_preset("libero_goal")
        elif options is None:
            specs[name] = Compressor() if name == "none" else name
        else:
            spec = options(keep=SCALED_KEEP) if name in ("random", "uniform") else options()
            specs[name] = spec.fit_to_depth(model.num_backbone_layers) if hasattr(spec, "fit_to_depth") else spec
    return specs


def test_smolvla_presets_merge_at_the_middle_with_scaled_budgets(tiny: SmolVLA) -> None:
    expected = {"libero_spatial": 13, "libero_object": 33, "libero_goal": 20, "libero_10": 20}  # M x 128 / 512, half up
    for name in TeamConfig.preset_names():
        cfg, paper = team_preset(name), TeamConfig.preset(name)
        assert cfg.merge_layer == 8 and cfg.merge_budget == expected[name]
        assert (cfg.context_ratio, cfg.kernel_size, cfg.tau) == (paper.context_ratio, paper.kernel_size, paper.tau)
    with compressed(tiny, "libero_goal"):  # a preset name resolves through the model
        assert tiny.compressor.config == team_preset("libero_goal")


def test_team_stages_on_smolvla_and_the_expert_reads_the_compressed_keys(tiny: SmolVLA) -> None:
    x = make_inputs(tiny, 2)
    x.pop("noise")
    with compressed(tiny, tiny.team_preset("libero_goal")), torch.inference_mode():
        cache = tiny.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"], x["state"],
                                x["instruction_mask"])
        stats = tiny.last_stats
    from team_vla.compress import Role

    other = cache.full_layout.count(Role.INSTRUCTION, Role.TEMPLATE, Role.PROPRIO).tolist()
    assert stats.visual_in == [128, 128]
    kept = [sum(v) for v in stats.visual_after_stage1]
    assert all(32 <= k < 128 for k in kept)  # context (u = 0.25: 32 of 128) plus anchors
    assert stats.visual_after_stage2 == [20, 20]
    lens = stats.seq_len_per_layer
    assert lens[:8] == [[k + t for k, t in zip(kept, other)]] * 8
    assert lens[8:] == [[20 + t for t in other]] * 8
    for i, kv in enumerate(cache.kv):  # expert layer i attends over exactly prefix layer i's keys
        assert kv.valid.sum(1).tolist() == lens[i]
        if cache.cross[i] is not None:
            assert cache.cross[i].key.shape[2] == kv.key.shape[2]
    assert torch.equal(cache.suffix_start, cache.full_layout.valid.sum(1))  # action positions unchanged


def test_keep_everything_equals_no_method_bit_for_bit(tiny: SmolVLA) -> None:
    x = make_inputs(tiny, 2)
    plain = tiny.sample_actions(**x, num_steps=STEPS)
    with compressed(tiny, TeamConfig.keep_all().replace(merge_layer=8)):
        assert torch.equal(tiny.sample_actions(**x, num_steps=STEPS), plain)
    with compressed(tiny, Compressor()):
        assert torch.equal(tiny.sample_actions(**x, num_steps=STEPS), plain)


def check_method(model: SmolVLA, name: str, spec: object, x: dict[str, torch.Tensor], plain: torch.Tensor) -> None:
    """``spec`` on ``model``: finite actions that differ from the full model's, the same twice
    after a reset, and a batch of 3 = 3 singles (same kept patches, actions to the float32
    reordering bound)."""
    with compressed(model, spec):
        a = model.sample_actions(**x, num_steps=STEPS)
        kept = model.last_stats.kept_patches
        model.reset()
        b = model.sample_actions(**x, num_steps=STEPS)
        assert torch.equal(a, b), name
        singles, outs = [], []
        for i in range(3):
            model.reset()
            outs.append(model.sample_actions(**{k: v[i : i + 1] for k, v in x.items()}, num_steps=STEPS))
            singles += model.last_stats.kept_patches
        if name not in BATCH_DEPENDENT:
            assert singles == kept, name
            for i, out in enumerate(outs):
                assert rel_l2(out, a[i : i + 1]) <= reorder_bound(model, STEPS), name
    assert bool(torch.isfinite(a).all()), name
    if name != "none":
        assert not torch.allclose(a, plain), f"{name} left the actions unchanged"


def test_every_registered_method_runs_on_smolvla(tiny: SmolVLA) -> None:
    """Each registered method once on a batch of 3 (the full checks of each: the slow test below;
    TEAM's in the default run)."""
    x = make_inputs(tiny, 3, seed=1)
    plain = tiny.sample_actions(**x, num_steps=STEPS)
    specs = method_specs(tiny)
    assert {"team", "none", "fastv", "tome", "sparsevlm", "efficientvla", "random", "uniform"} <= set(specs)
    for name, spec in specs.items():
        with compressed(tiny, spec):
            out = tiny.sample_actions(**x, num_steps=STEPS)
            assert tiny.last_stats.seq_len_per_layer, name
        assert out.shape == plain.shape and bool(torch.isfinite(out).all()), name
        assert torch.equal(out, plain) == (name == "none"), name


def test_team_on_smolvla_is_deterministic_and_batch_equals_singles(tiny: SmolVLA) -> None:
    x = make_inputs(tiny, 3, seed=1)
    check_method(tiny, "team", tiny.team_preset("libero_spatial"), x, tiny.sample_actions(**x, num_steps=STEPS))


@pytest.mark.slow
def test_every_registered_method_on_smolvla_is_deterministic_and_batch_equals_singles(tiny: SmolVLA) -> None:
    """Each method: the checks of :func:`check_method` (16 s for all at load ~10)."""
    x = make_inputs(tiny, 3, seed=1)
    plain = tiny.sample_actions(**x, num_steps=STEPS)
    for name, spec in method_specs(tiny).items():
        check_method(tiny, name, spec, x, plain)


def test_frame_methods_are_refused_with_a_reason(tiny: SmolVLA) -> None:
    for name in sorted(FRAME_METHODS):
        with pytest.raises(ValueError, match="frames of consecutive queries"):
            with compressed(tiny, name):
                pass
