"""The backbone loop follows the compressor contract of ``team_vla.compress.base``."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.layout import Role
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.models.prismatic.backbone import RMSNorm, key_padding_masks, rope_cos_sin
from team_vla.models.prismatic.config import TEMPLATE_SUFFIX


@pytest.fixture(scope="module")
def tiny() -> OpenVLAOFT:
    return OpenVLAOFT.random(OFTConfig.tiny(), seed=0)


def _inputs(batch: int = 1, seed: int = 0, lengths: tuple[int, ...] | None = None):
    g = torch.Generator().manual_seed(seed)
    lengths = lengths or (8,) * batch
    prompts = [[1, *torch.randint(100, 31000, (n,), generator=g).tolist(), *TEMPLATE_SUFFIX] for n in lengths]
    t = max(len(p) for p in prompts)
    ids = torch.full((batch, t), 32000)
    mask = torch.zeros((batch, t), dtype=torch.long)
    for i, p in enumerate(prompts):
        ids[i, : len(p)], mask[i, : len(p)] = torch.tensor(p), 1
    return ids, torch.randn(batch, 12, 224, 224, generator=g), torch.rand(batch, 8, generator=g), mask


class Recorder(Compressor):
    """Logs every hook; asks for attention of layer 1 and K/V of layer 0."""

    attention_layers = frozenset({1})
    kv_layers = frozenset({0})

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []
        self.probs: Tensor | None = None

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self.calls.append(("begin", state.hidden.shape[1], "pixel_values" in state.extras))

    def before_backbone(self, state: SequenceState) -> SequenceState:
        self.calls.append(("before_backbone",))
        return state

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        self.calls.append(("before_layer", layer))
        return state

    def transform_kv(self, layer: int, key: Tensor, value: Tensor, state: SequenceState) -> tuple[Tensor, Tensor]:
        self.calls.append(("transform_kv", layer, tuple(key.shape)))
        return key, value

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        self.calls.append(("after_attention", layer, tuple(probs.shape)))
        self.probs = probs

    def end(self, state: SequenceState) -> None:
        self.calls.append(("end",))


class DropVisual(Compressor):
    """Keeps every ``stride``-th visual token of each view (length-dependent offset) at ``layer``."""

    def __init__(self, layer: int | None, stride: int = 4) -> None:
        super().__init__()
        self.layer, self.stride = layer, stride

    def _drop(self, state: SequenceState) -> SequenceState:
        lay = state.layout
        offset = lay.lengths()[:, None] % self.stride  # per sample, and the same in a single call
        keep = ~lay.visual | ((lay.patches + offset) % self.stride == 0)
        return state.select(keep)

    def before_backbone(self, state: SequenceState) -> SequenceState:
        return self._drop(state) if self.layer is None else state

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        return self._drop(state) if layer == self.layer else state


def test_hook_order_and_shapes(tiny: OpenVLAOFT) -> None:
    ids, pv, pr, _ = _inputs()
    base = tiny.forward_tokens(ids, pv, pr)
    rec = Recorder()
    tiny.compressor = rec
    try:
        out = tiny.forward_tokens(ids, pv, pr)
    finally:
        tiny.compressor = Compressor()
    s, h, hd = 584, 4, 32
    assert rec.calls == [
        ("begin", s, True),
        ("before_backbone",),
        ("before_layer", 0),
        ("transform_kv", 0, (1, h, s, hd)),
        ("before_layer", 1),
        ("after_attention", 1, (1, h, s, s)),
        ("end",),
    ]
    # a float32 softmax row of s <= 600 terms sums to 1 within sqrt(s) * 2**-24 = 1.5e-6
    torch.testing.assert_close(rec.probs.sum(-1), torch.ones(1, h, s), rtol=0, atol=1e-5)
    # the explicit-softmax layer gives the SDPA result (reordered float32 sums of 2 layers, tests/bounds.py: 6e-6)
    torch.testing.assert_close(out.final_hidden_states, base.final_hidden_states, rtol=1e-5, atol=1e-5)
    assert tiny.last_stats is rec.stats
    assert rec.stats.resolve().seq_len_per_layer == [[s], [s]]
    assert rec.stats.resolve().visual_in == [512]


def test_identity_compressor_is_bit_identical(tiny: OpenVLAOFT) -> None:
    ids, pv, pr, _ = _inputs(seed=3)
    a = tiny.forward_tokens(ids, pv, pr)

    class KVIdentity(Compressor):
        kv_layers = frozenset({0, 1})

    tiny.compressor = KVIdentity()
    try:
        b = tiny.forward_tokens(ids, pv, pr)
    finally:
        tiny.compressor = Compressor()
    assert torch.equal(a.final_hidden_states, b.final_hidden_states)


def test_explicit_attention_with_padding_matches_sdpa(tiny: OpenVLAOFT) -> None:
    ids, pv, pr, mask = _inputs(batch=2, seed=4, lengths=(3, 12))
    a = tiny.forward_tokens(ids, pv, pr, attention_mask=mask)

    class AllProbs(Compressor):
        attention_layers = frozenset({0, 1})

        def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
            pad = ~state.layout.valid
            assert float(probs[0][..., pad[0]].abs().max()) == 0.0  # padded keys get no weight

    tiny.compressor = AllProbs()
    try:
        b = tiny.forward_tokens(ids, pv, pr, attention_mask=mask)
    finally:
        tiny.compressor = Compressor()
    torch.testing.assert_close(a.normalized_actions, b.normalized_actions, rtol=1e-5, atol=1e-5)  # reordered sums, tests/bounds.py


@pytest.mark.parametrize("layer", [None, 1])
def test_pruning_hooks_shrink_the_sequence_and_keep_the_readout(tiny: OpenVLAOFT, layer: int | None) -> None:
    ids, pv, pr, mask = _inputs(batch=3, seed=5, lengths=(2, 9, 5))
    tiny.compressor = DropVisual(layer)
    try:
        batch = tiny.forward_tokens(ids, pv, pr, attention_mask=mask)
        stats = tiny.last_stats
        singles = [tiny.forward_tokens(ids[i : i + 1, : int(mask[i].sum())], pv[i : i + 1], pr[i : i + 1]) for i in range(3)]
    finally:
        tiny.compressor = Compressor()
    full = [n + 6 + 513 + 57 for n in (2, 9, 5)]
    pruned = [n - 384 for n in full]
    assert stats.seq_len_per_layer == ([pruned, pruned] if layer is None else [full, pruned])
    assert batch.layout.count(Role.VISUAL).tolist() == [128] * 3
    assert batch.layout.readout_count.tolist() == [56] * 3
    for i, one in enumerate(singles):  # keep sets differ per sample; batch == singles (reordered sums, tests/bounds.py)
        torch.testing.assert_close(batch.normalized_actions[i], one.normalized_actions[0], rtol=1e-5, atol=1e-5)
    uncompressed = tiny.forward_tokens(ids, pv, pr, attention_mask=mask)
    assert not torch.allclose(uncompressed.normalized_actions, batch.normalized_actions)


def test_compressor_that_breaks_the_readout_is_an_error(tiny: OpenVLAOFT) -> None:
    class DropAction(Compressor):
        def before_backbone(self, state: SequenceState) -> SequenceState:
            return state.select(~state.layout.mask(Role.ACTION))

    ids, pv, pr, _ = _inputs()
    tiny.compressor = DropAction()
    try:
        with pytest.raises(ValueError, match="read-out"):
            tiny.forward_tokens(ids, pv, pr)
    finally:
        tiny.compressor = Compressor()


def test_transform_kv_must_keep_shapes(tiny: OpenVLAOFT) -> None:
    class Shrink(Compressor):
        kv_layers = frozenset({0})

        def transform_kv(self, layer, key, value, state):
            return key[:, :, :-1], value[:, :, :-1]

    ids, pv, pr, _ = _inputs()
    tiny.compressor = Shrink()
    try:
        with pytest.raises(ValueError, match="transform_kv"):
            tiny.forward_tokens(ids, pv, pr)
    finally:
        tiny.compressor = Compressor()


def test_compressor_setter_checks_the_model(tiny: OpenVLAOFT) -> None:
    class NeedsDeep(Compressor):
        def check_model(self, num_layers: int) -> None:
            if num_layers < 16:
                raise ValueError(f"merge_layer 16 needs >= 17 layers, got {num_layers}")

    with pytest.raises(ValueError, match="got 2"):
        tiny.compressor = NeedsDeep()
    with pytest.raises(ValueError, match="Compressor"):
        tiny.compressor = object()  # type: ignore[assignment]
    assert type(tiny.compressor) is Compressor


def test_attention_is_bidirectional(tiny: OpenVLAOFT) -> None:
    ids, pv, pr, _ = _inputs(seed=7)
    a = tiny.forward_tokens(ids, pv, pr)
    ids2 = ids.clone()
    ids2[0, -2] = 4242  # a late prompt token changes the BOS position's output
    b = tiny.forward_tokens(ids2, pv, pr)
    assert (a.final_hidden_states[0, 0] - b.final_hidden_states[0, 0]).abs().max() > 1e-4


def test_timings_and_layer_profile(tiny: OpenVLAOFT) -> None:
    ids, pv, pr, _ = _inputs()
    tiny.profile_layers = True
    try:
        tiny.forward_tokens(ids, pv, pr)
    finally:
        tiny.profile_layers = False
    t = tiny.last_stats.timings_ms
    assert {"vision", "projector", "backbone", "head", "backbone.layer00", "backbone.layer01"} <= set(t)
    assert all(v >= 0 for v in t.values())
    assert t["backbone"] >= t["backbone.layer00"] + t["backbone.layer01"]


def test_rope_and_rmsnorm_numerics() -> None:
    pos = torch.tensor([[0, 1, 5, 600]])
    cos, sin = rope_cos_sin(pos, 8, 10000.0, torch.bfloat16)
    assert cos.dtype == torch.bfloat16 and cos.shape == (1, 4, 8)
    inv = 1.0 / (10000.0 ** (torch.arange(0, 8, 2).double() / 8))
    ang = pos.double()[..., None] * inv
    ref = torch.cat([ang, ang], -1)
    torch.testing.assert_close(cos.double(), ref.cos(), rtol=0, atol=8e-3)  # bf16 rounding of float32 cos
    torch.testing.assert_close(rope_cos_sin(pos, 8, 10000.0, torch.float32)[1].double(), ref.sin(), rtol=0, atol=1e-5)  # float32 angles: 600 * 1 exact, 600 * 0.1 rounded by 60 * 2**-24 = 3.6e-6
    norm = RMSNorm(4, 1e-6).to(torch.bfloat16)
    x = torch.tensor([[3.0, 4.0, 0.0, 0.0]], dtype=torch.bfloat16)
    y = norm(x)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y.float(), torch.tensor([[1.2, 1.6, 0.0, 0.0]]), rtol=1e-2, atol=1e-2)  # bf16 output: 2**-8 relative of 1.6 = 6e-3
    assert key_padding_masks(torch.ones(2, 5, dtype=torch.bool), torch.float32) == (None, None)
    b, add = key_padding_masks(torch.tensor([[True, True, False]]), torch.float32)
    assert b.tolist() == [[[[True, True, False]]]] and add[0, 0, 0, 2] == torch.finfo(torch.float32).min
