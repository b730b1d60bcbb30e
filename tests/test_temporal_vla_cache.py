"""VLA-Cache on the real OFT forward (8-layer tiny random model, real token geometry): nothing
reusable is the plain model bit for bit; the very same input twice reuses exactly a
recompute's keys/values; a changed robot state makes them stale (bidirectional attention);
the schedule's maths; reset, batch refusal, per-row state in serve's RowwiseCompressor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import team_vla
from team_vla.flops.oft import oft_analytic_flops, trace_flops
from team_vla.compress.base import Compressor, SequenceState
from team_vla.methods.temporal import patch_cosine, static_patches
from team_vla.methods.vla_cache import (
    VLACacheCompressor,
    VLACacheOptions,
    layer_reuse_ratios,
    removal_counts,
    reusable_positions,
)
from team_vla.compress.wrappers.rows import RowwiseCompressor

from methods_helpers import INSTRUCTIONS, batch_inputs, frames, single, small_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OPTIONS = VLACacheOptions(reuse_layers=(2, 4, 6), relevance_layer=4)
UNNORM = "libero_spatial_no_noops"


class KVRecorder(Compressor):
    """The plain model, recording every layer's keys/values (a full recompute's)."""

    def __init__(self, depth: int) -> None:
        super().__init__()
        self.kv_layers = frozenset(range(depth))
        self.kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def transform_kv(self, layer, key, value, state):
        self.kv[layer] = (key.clone(), value.clone())
        return key, value


class RecordingCache(VLACacheCompressor):
    """VLA-Cache that also keeps the keys/values each layer attended to."""

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self.used: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def transform_kv(self, layer, key, value, state):
        out = super().transform_kv(layer, key, value, state)
        self.used[layer] = (out[0].clone(), out[1].clone())
        return out


@pytest.fixture(scope="module")
def model():
    return small_model(8)


def inputs(model, frame_seed: int = 0, proprio_seed: int = 100, instruction: str = INSTRUCTIONS[0]) -> dict:
    proc = model.processor([frames(frame_seed)], [instruction])
    raw = np.random.default_rng(proprio_seed).uniform(-0.3, 0.3, 8)
    prop = torch.from_numpy(model.normalize_proprio(raw, UNNORM)[None]).float()
    return dict(input_ids=proc["input_ids"], pixel_values=proc["pixel_values"], proprio=prop,
                instruction_mask=proc["instruction_mask"])


def plain(model, x: dict):
    team_vla.compress(model, None)
    out = model.forward_tokens(**x)
    return out


def recompute_kv(model, x: dict) -> dict[int, tuple[torch.Tensor, torch.Tensor]]:
    rec = KVRecorder(model.num_backbone_layers)
    model.compressor = rec
    model.forward_tokens(**x)
    return rec.kv


def test_nothing_reusable_is_the_plain_model_bit_for_bit(model) -> None:
    a, b = inputs(model, frame_seed=0), inputs(model, frame_seed=1)  # every patch changes
    full_a, full_b = plain(model, a), plain(model, b)
    team_vla.compress(model, OPTIONS)
    first = model.forward_tokens(**a)
    assert model.last_stats.info == {"fresh": True}
    second = model.forward_tokens(**b)
    info = model.last_stats.info
    assert info["fresh"] is False and info["static"] == [0, 0] and info["reusable"] == 0
    assert model.last_stats.kv_reused_per_layer == [[0]] * 8
    assert torch.equal(first.normalized_actions, full_a.normalized_actions)
    assert torch.equal(second.normalized_actions, full_b.normalized_actions)
    assert torch.equal(second.final_hidden_states, full_b.final_hidden_states)


def test_the_same_input_twice_reuses_exactly_a_recomputes_keys_and_values(model) -> None:
    x = inputs(model)
    ref = recompute_kv(model, x)
    full = plain(model, x)
    cache = RecordingCache(OPTIONS)
    model.compressor = cache
    model.forward_tokens(**x)  # first query: full, fills the cache
    out = model.forward_tokens(**x)
    stats = model.last_stats
    removed = {int(k): n for k, n in stats.info["removed_at"].items()}
    assert sorted(removed) and set(removed) <= {2, 4, 6}
    reused = [row[0] for row in stats.kv_reused_per_layer]
    assert reused[:2] == [0, 0]  # layers 0 and 1 always compute every token
    expected, count = [], 0
    for layer in range(8):
        count = removed.get(layer, count)
        expected.append(count)
    assert reused == expected and max(reused) > 0
    assert [row[0] for row in stats.kv_len_per_layer] == [full.final_hidden_states.shape[1]] * 8  # all keys, always
    for layer in range(8):
        if reused[layer] == 0:
            continue
        pos = cache._reusable[: reused[layer]]
        k, v = cache.used[layer]
        assert torch.equal(k[:, :, pos], ref[layer][0][:, :, pos]), layer
        assert torch.equal(v[:, :, pos], ref[layer][1][:, :, pos]), layer
    # the output is the full model's up to float rounding (fewer query rows in the matmuls: reordered
    # float32 sums, tests/bounds.py: 8 layers + head at ~600 keys is 1.5e-5 rel.; rtol 1e-4 for small entries)
    torch.testing.assert_close(out.normalized_actions, full.normalized_actions, rtol=1e-4, atol=1e-5)


def test_a_changed_robot_state_makes_reused_keys_stale_beyond_layer_0(model) -> None:
    """Bidirectional attention: layer-0 K/V of a patch depend on its embedding and position only
    (exact whatever else changed); from layer 1 on they depend on every token, the proprio too."""
    x1, x2 = inputs(model, proprio_seed=100), inputs(model, proprio_seed=101)
    ref1, ref2 = recompute_kv(model, x1), recompute_kv(model, x2)
    visual = torch.arange(1, 513)
    assert torch.equal(ref1[0][0][:, :, visual], ref2[0][0][:, :, visual])
    assert not torch.allclose(ref1[1][0][:, :, visual], ref2[1][0][:, :, visual])
    cache = RecordingCache(OPTIONS)
    model.compressor = cache
    model.forward_tokens(**x1)
    model.forward_tokens(**x2)
    reused = [row[0] for row in model.last_stats.kv_reused_per_layer]
    layer = next(i for i, n in enumerate(reused) if n)
    pos = cache._reusable[: reused[layer]]
    k, _ = cache.used[layer]
    assert torch.equal(k[:, :, pos], ref1[layer][0][:, :, pos])  # the previous query's, bit for bit
    assert not torch.allclose(k[:, :, pos], ref2[layer][0][:, :, pos], atol=1e-4)  # not what a recompute gives (a changed frame moves keys by O(1e-2), rounding by 1e-6)


def test_reset_and_a_new_prompt_start_a_fresh_full_query(model) -> None:
    x = inputs(model)
    full = plain(model, x)
    team_vla.compress(model, OPTIONS)
    model.forward_tokens(**x)
    model.forward_tokens(**x)
    assert model.compressor.holds_episode_state and model.last_stats.info["fresh"] is False
    held = model.last_stats.state_bytes[0]
    cfg = model.config.text
    cache_bytes = 2 * cfg.num_hidden_layers * cfg.num_key_value_heads * full.final_hidden_states.shape[1] * cfg.head_dim * 4
    assert cache_bytes < held < cache_bytes + 10**6  # the cache, two uint8 frames, maps and the prompt
    model.reset()
    assert not model.compressor.holds_episode_state
    out = model.forward_tokens(**x)
    assert model.last_stats.info == {"fresh": True}
    assert torch.equal(out.normalized_actions, full.normalized_actions)
    model.forward_tokens(**inputs(model, instruction=INSTRUCTIONS[1]))  # another task: not reused
    assert model.last_stats.info == {"fresh": True}


def test_a_forward_that_failed_midway_is_not_reused(model) -> None:
    x = inputs(model)
    team_vla.compress(model, OPTIONS)
    model.forward_tokens(**x)
    c = model.compressor
    broken = c.after_attention

    def fail(layer, probs, state):
        if layer == 3:
            raise RuntimeError("interrupted")
        broken(layer, probs, state)

    c.after_attention = fail
    with pytest.raises(RuntimeError, match="interrupted"):
        model.forward_tokens(**x)
    c.after_attention = broken
    model.forward_tokens(**x)
    assert model.last_stats.info == {"fresh": True}


def test_batch_above_one_is_refused_with_a_clear_error(model) -> None:
    team_vla.compress(model, OPTIONS)
    with pytest.raises(ValueError, match="one episode's state.*batch size 2.*RowwiseCompressor"):
        model.forward_tokens(**batch_inputs(model, 2))


def test_rowwise_gives_each_episode_of_a_batch_its_own_cache(model) -> None:
    """Two episodes stepping together (different prompt lengths: padded keys) equal each alone."""
    steps = [batch_inputs(model, 2), batch_inputs(model, 2)]
    steps[1]["proprio"] = steps[1]["proprio"] + 0.05
    rows = [VLACacheCompressor(OPTIONS), VLACacheCompressor(OPTIONS)]
    model.compressor = RowwiseCompressor(rows)
    batched = []
    for x in steps:
        batched.append(model.forward_tokens(**x).normalized_actions)
        reused_batch = model.last_stats.kv_reused_per_layer
    assert [len(r) for r in reused_batch] == [2] * 8
    for b in range(2):
        alone = VLACacheCompressor(OPTIONS)
        model.compressor = alone
        for step, x in enumerate(steps):
            out = model.forward_tokens(**single(x, b)).normalized_actions
            torch.testing.assert_close(batched[step][b : b + 1], out, rtol=1e-4, atol=1e-5)  # batch vs single: reordered float32 sums (tests/bounds.py: well under 1e-5 rel. for these depths); rtol 10x for the smallest entries
        assert [r[0] for r in model.last_stats.kv_reused_per_layer] == [r[b] for r in reused_batch]
        assert max(r[b] for r in reused_batch) > 0


class FrameProbe(Compressor):
    """The plain model, recording the frames the forward handed it."""

    def __init__(self, needs_frames: bool) -> None:
        super().__init__()
        self.needs_frames = needs_frames
        self.seen: object = "not called"

    def before_backbone(self, state: SequenceState) -> SequenceState:
        self.seen = state.extras.get("frames")
        return state


def test_frames_are_recovered_only_for_a_method_that_reads_them(model) -> None:
    x = inputs(model)
    quiet, reader = FrameProbe(False), FrameProbe(True)
    for probe in (quiet, reader):
        model.compressor = probe
        model.forward_tokens(**x)
    assert quiet.seen is None
    assert isinstance(reader.seen, torch.Tensor) and reader.seen.shape[:2] == (1, model.config.num_images)
    assert float(reader.seen.min()) >= 0.0 and float(reader.seen.max()) <= 255.0
    assert RowwiseCompressor([FrameProbe(False), VLACacheCompressor(OPTIONS)]).needs_frames


def test_the_shipped_alias_compares_the_frame_with_itself(model) -> None:
    a, b = inputs(model, frame_seed=0), inputs(model, frame_seed=1)
    team_vla.compress(model, OPTIONS.replace(compare_to="current"))
    model.forward_tokens(**a)
    model.forward_tokens(**b)
    assert model.last_stats.info["static"] == [150, 150]  # every (non-black) patch is "static"


def test_flops_price_attention_over_every_cached_key(model) -> None:
    x = inputs(model)
    team_vla.compress(model, OPTIONS)
    model.forward_tokens(**x)
    model.forward_tokens(**x)
    st = model.last_stats
    seq, keys = [r[0] for r in st.seq_len_per_layer], [r[0] for r in st.kv_len_per_layer]
    assert seq != keys
    priced = trace_flops(model, st.seq_len_per_layer, kv_len_per_layer=st.kv_len_per_layer)
    assert priced.total == oft_analytic_flops(model, seq, keys).total
    queries_only = trace_flops(model, st.seq_len_per_layer)
    d = model.config.text.hidden_size
    assert priced.total - queries_only.total == pytest.approx(sum(4.0 * n * (k - n) * d for n, k in zip(seq, keys)))


# ----------------------------------------------------------------------------- pure steps
def test_schedule_is_in_0_1_and_smoothing_never_raises_a_ratio() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        e = rng.uniform(0, 6, 32).tolist()
        raw = layer_reuse_ratios(e, smoothing=1.0)  # smoothing 1 = no damping
        r = layer_reuse_ratios(e)
        assert all(0.0 <= v <= 1.0 + 1e-12 for v in r)
        assert all(a <= b + 1e-12 for a, b in zip(r, raw))
        assert r[0] == raw[0]
    assert layer_reuse_ratios([1.0, 3.0, 2.0]) == pytest.approx([1.0, 0.0, 0.55 * 0.5], abs=1e-9)


def test_removal_is_a_running_maximum_at_the_reuse_layers() -> None:
    ratios = [0.0] * 12
    ratios[2], ratios[6], ratios[9], ratios[11] = 0.5, 0.3, 0.8, 0.0
    assert removal_counts(ratios, (2, 6, 9, 11), 100) == {2: 50, 9: 80}
    assert removal_counts(ratios, (2, 6, 9, 11), 0) == {}
    assert removal_counts([0.0] * 12, (2, 6), 7) == {2: 1}  # k >= 1 whenever R is not empty


def test_reusable_set_is_static_minus_relevant_in_position_order() -> None:
    cur = torch.zeros(2, 3, 28, 28)
    cur[:, :, :14, :] = 200.0
    prev = cur.clone()
    prev[0, :, :14, :14] = torch.arange(14.0).view(1, 1, 14) * 10  # view 0, patch 0 changed
    cos = patch_cosine(cur, prev, grid=2)
    assert cos.shape == (2, 4) and float(cos[0, 0]) < 0.996 and float(cos[0, 1]) == pytest.approx(1.0)
    assert float(cos[0, 2]) == 0.0  # black patches: 0 / (0 + 1e-8)
    static = static_patches(cos, 0.996, cap=150)
    assert static.tolist() == [[False, True, False, False], [True, True, False, False]]
    assert static_patches(cos, 0.996, cap=1).sum(dim=1).tolist() == [1, 1]
    relevant = torch.tensor([[False, False, False, False], [True, False, False, False]])
    positions = torch.tensor([[1, 2, 3, 4], [5, 6, 7, 8]])
    assert reusable_positions(static, relevant, positions).tolist() == [2, 6]


def test_options_are_checked_and_fitted() -> None:
    with pytest.raises(ValueError, match="compare_to"):
        VLACacheOptions(compare_to="next")
    with pytest.raises(ValueError, match="reuse_layers"):
        VLACacheOptions(reuse_layers=(6, 2))
    fitted = VLACacheOptions().fit_to_depth(2)
    assert fitted.reuse_layers == (1,) and fitted.relevance_layer == 1
    with pytest.raises(ValueError, match=r"reuse_layers must be in \[1, 7\]"):
        VLACacheCompressor(VLACacheOptions(reuse_layers=(0, 2), relevance_layer=3)).check_model(8)
