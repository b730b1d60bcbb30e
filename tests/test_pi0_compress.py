"""Compression on pi0: TEAM (stage 1 before layer 0, stage 2 at layer 9 of 18, text guides), and
methods that only read layout roles, attention or K/V running on pi0 unchanged."""

from __future__ import annotations

import pytest
import torch

import team_vla
from team_vla.compress import Compressor, Role, SequenceState, compressed
from team_vla.config import TeamConfig
from team_vla.models.pi0 import Pi0, Pi0Config
from team_vla.models.pi0.presets import team_preset

from test_pi0_model import assert_batch_equals_singles, make_inputs

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: temporal methods that read OFT's frames (extras["frames"]), which pi0's prefix does not pass
FRAME_METHODS = {"vla_cache", "specprune"}


@pytest.fixture(scope="module", params=[False, True], ids=["pi0", "pi05"])
def tiny(request: pytest.FixtureRequest) -> Pi0:
    return Pi0.random(Pi0Config.tiny(pi05=request.param), seed=4)


class KeepEveryOtherPatch(Compressor):
    """A layout-only method written without knowing pi0: drop odd patches of every view."""

    name = "every_other"

    def before_backbone(self, state: SequenceState) -> SequenceState:
        layout = state.layout
        return state.select(~layout.visual | (layout.patches % 2 == 0))


class DropLeastAttended(Compressor):
    """A FastV-like method: read layer 1's attention, keep the 64 most attended patches from layer 2."""

    name = "least_attended"
    attention_layers = frozenset({1})

    def after_attention(self, layer: int, probs: torch.Tensor, state: SequenceState) -> None:
        received = probs.float().mean(dim=(1, 2))  # (B, S) attention each key receives
        self._score = received.masked_fill(~state.layout.visual, float("-inf"))

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        if layer != 2:
            return state
        top = self._score.topk(64, dim=1).indices
        keep = ~state.layout.visual
        keep.scatter_(1, top, True)
        return state.select(keep)


class RecordKV(Compressor):
    """Rewrites nothing, but asks for every layer's K/V (VLA-Cache-style hook)."""

    name = "record_kv"

    def __init__(self, layers: int) -> None:
        super().__init__()
        self.kv_layers = frozenset(range(layers))
        self.seen: list[int] = []

    def transform_kv(self, layer, key, value, state):
        self.seen.append(layer)
        return key, value


def test_pi0_presets_merge_at_the_middle_layer() -> None:
    for name in TeamConfig.preset_names():
        cfg = team_preset(name)
        paper = TeamConfig.preset(name)
        assert cfg.merge_layer == 9
        assert (cfg.context_ratio, cfg.merge_budget, cfg.kernel_size, cfg.tau) == (
            paper.context_ratio, paper.merge_budget, paper.kernel_size, paper.tau
        )
    model = Pi0.random(Pi0Config.tiny(), seed=0)
    team_vla.compress(model, "libero_goal")  # a preset name resolves through the model
    assert model.compressor.config == team_preset("libero_goal")


def test_team_stages_on_pi0(tiny: Pi0) -> None:
    x = make_inputs(2, tiny.config, libero=True)
    with compressed(tiny, tiny.team_preset("libero_goal")), torch.inference_mode():
        cache = tiny.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"])
        stats = tiny.last_stats
    text = cache.full_layout.count(Role.BOS, Role.INSTRUCTION, Role.TEMPLATE).tolist()
    assert stats.visual_in == [512, 512]
    kept = [sum(v) for v in stats.visual_after_stage1]
    assert all(128 <= k < 512 for k in kept)  # context (u = 0.25: 128 of 512) plus anchors
    assert stats.visual_after_stage2 == [80, 80]
    lens = stats.seq_len_per_layer
    assert lens[:9] == [[k + t for k, t in zip(kept, text)]] * 9
    assert lens[9:] == [[80 + t for t in text]] * 9
    # the expert reads each layer's own K/V: stage-1 length before layer 9, merged length after
    for i, kv in enumerate(cache.kv):
        assert kv.valid.sum(1).tolist() == lens[i]
    assert torch.equal(cache.suffix_start, cache.full_layout.valid.sum(1))  # suffix positions unchanged


def test_team_is_deterministic_and_batch_equals_singles(tiny: Pi0) -> None:
    x = make_inputs(3, tiny.config, libero=True)
    with compressed(tiny, tiny.team_preset("libero_spatial")):
        a = tiny.sample_actions(**x)
        tiny.reset()
        b = tiny.sample_actions(**x)
        kept = tiny.last_stats.kept_patches
        singles = []
        for i in range(3):
            tiny.sample_actions(**{k: v[i : i + 1] for k, v in x.items()})
            singles += tiny.last_stats.kept_patches
        assert singles == kept
        assert_batch_equals_singles(tiny, x)
    assert torch.equal(a, b)
    assert not torch.allclose(a, tiny.sample_actions(**x))  # it changes the model's output


def test_team_needs_instruction_tokens(tiny: Pi0) -> None:
    x = make_inputs(1, tiny.config, libero=True)
    x["tokens"][:] = 0
    x["tokens"][0, :2] = torch.tensor([2, 108])  # BOS + "\n": no task text
    x["token_masks"] = x["tokens"] != 0
    with compressed(tiny, tiny.team_preset("libero_goal")), pytest.raises(ValueError, match="instruction_mask"):
        tiny.sample_actions(**x)


def test_layout_only_methods_run_unchanged(tiny: Pi0) -> None:
    x = make_inputs(2, tiny.config, libero=True)
    plain = tiny.sample_actions(**x)
    with compressed(tiny, KeepEveryOtherPatch()):
        every_other = tiny.sample_actions(**x)
        assert tiny.last_stats.seq_len_per_layer[0] == [256 + 8, 256 + 11]
    with compressed(tiny, DropLeastAttended()):
        attended = tiny.sample_actions(**x)
        lens = tiny.last_stats.seq_len_per_layer
        assert lens[1] == [512 + 8, 512 + 11] and lens[2] == [64 + 8, 64 + 11]
    recorder = RecordKV(tiny.num_backbone_layers)
    with compressed(tiny, recorder):
        recorded = tiny.sample_actions(**x)
    assert recorder.seen == list(range(tiny.num_backbone_layers))
    assert torch.equal(recorded, plain)
    for out in (every_other, attended):
        assert out.shape == plain.shape and bool(torch.isfinite(out).all()) and not torch.allclose(out, plain)


def test_every_registered_method_runs_on_pi0(tiny: Pi0) -> None:
    """Each method in the registry (``team_vla.methods`` where present; TEAM and the identity
    otherwise) at its defaults, fitted to the depth as the eval does."""
    try:
        from team_vla.compress.api import registry  # added by the methods branch

        entries = {name: e.options for name, e in registry().items()}
    except ImportError:
        entries = {"team": TeamConfig, "none": None}
    x = make_inputs(2, tiny.config, libero=True)
    plain = tiny.sample_actions(**x)
    ran = []
    for name, options in entries.items():
        if name == "team":
            spec = tiny.team_preset("libero_goal")
        elif options is None:
            spec = Compressor() if name == "none" else name
        else:
            spec = options()
            spec = spec.fit_to_depth(tiny.num_backbone_layers) if hasattr(spec, "fit_to_depth") else spec
        if name in FRAME_METHODS:  # they compare the frames of consecutive queries: refused on pi0 when attached
            with pytest.raises(ValueError, match="frames of consecutive queries.*pi0 does not"):
                with compressed(tiny, spec):
                    pass
            continue
        with compressed(tiny, spec):
            out = tiny.sample_actions(**x)
        assert out.shape == plain.shape and bool(torch.isfinite(out).all()), name
        ran.append(name)
    assert {"team", "none"} <= set(ran)
