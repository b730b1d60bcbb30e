"""SpecPrune-VLA: the static stage and the dynamic stage each on a constructed case with a known
answer (hand-made states and attention), the velocity switch on a synthetic action history,
and the real OFT forward (unrelated frames: the plain model bit for bit; batch refusal)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import team_vla
from team_vla.compress.base import SequenceState
from team_vla.compress.layout import Role, TokenLayout
from team_vla.methods.specprune import (
    COARSE,
    PRECISE,
    SpecPruneCompressor,
    SpecPruneOptions,
    dynamic_keep,
    dynamic_update,
    reference_prev_t,
    velocity_switch,
)

from methods_helpers import INSTRUCTIONS, batch_inputs, frames, kept_visual_ids, segments, small_model

pytestmark = pytest.mark.usefixtures("one_torch_thread")

GRID, PATCH = 4, 14


def frame_pair(changed: dict[int, list[int]], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, 2, 3, 56, 56) frames A and B: B = A except the listed patches of each view."""
    rng = np.random.default_rng(seed)
    a = torch.from_numpy(rng.integers(1, 256, (1, 2, 3, GRID * PATCH, GRID * PATCH))).float()
    b = a.clone()
    for view, patches in changed.items():
        for p in patches:
            r, c = divmod(p, GRID)
            b[0, view, :, r * PATCH : (r + 1) * PATCH, c * PATCH : (c + 1) * PATCH] = torch.from_numpy(
                rng.integers(1, 256, (3, PATCH, PATCH))
            ).float()
    return a, b


def state_with(frame: torch.Tensor, template: int = 12, instruction: int = 6, actions: int = 4) -> SequenceState:
    layout = TokenLayout.from_segments([segments(2, GRID, template, instruction, actions)], GRID)
    s = layout.seq_len
    hidden = torch.randn(1, s, 8, generator=torch.Generator().manual_seed(0))
    return SequenceState(hidden, torch.arange(s)[None], layout, extras={"frames": frame})


def attention_to(state: SequenceState, scores: dict[tuple[int, int], float]) -> torch.Tensor:
    """(1, 1, S, S) probabilities: every row puts ``scores[(view, patch)]`` on that patch's key."""
    lay = state.layout
    probs = torch.zeros(1, 1, lay.seq_len, lay.seq_len)
    for slot in range(lay.seq_len):
        key = (int(lay.views[0, slot]), int(lay.patches[0, slot]))
        if key in scores:
            probs[0, 0, :, slot] = scores[key]
    return probs


def ids(state: SequenceState, view: int) -> list[int]:
    return sorted(p for v, p in kept_visual_ids(state) if v == view)


def test_static_stage_keeps_moving_patches_and_the_attention_protected_ones() -> None:
    a, b = frame_pair({0: [0, 1], 1: [5]})
    opts = SpecPruneOptions(protect_coarse=(1, 1), reference="query")  # the previous query's frame
    c = SpecPruneCompressor(opts)
    c.check_model(4)
    first = state_with(a)
    c.begin(first)
    c.end(first)  # the first query compares the frame with itself: all 32 patches static
    assert c.stats.resolve().info["static"] == [16, 16]
    s0 = state_with(b)
    c.begin(s0)
    assert c.stats.resolve().info["static"] == [14, 15] and c.attention_layers == {0, 1}
    layer0 = {(0, 7): 0.9, (0, 3): 0.8, (0, 12): 0.7, (1, 9): 0.9, (1, 2): 0.8, (1, 14): 0.7}
    c.after_attention(0, attention_to(s0, layer0), s0)
    s1 = c.before_layer(1, s0)
    # non-static + top 3k (k = 1) per view by layer-0 attention
    assert ids(s1, 0) == [0, 1, 3, 7, 12] and ids(s1, 1) == [2, 5, 9, 14]
    non_visual = s0.layout.mask(Role.BOS, Role.PROPRIO, Role.TEMPLATE, Role.INSTRUCTION, Role.ACTION, Role.STOP)
    assert int((~s1.layout.visual & s1.layout.valid).sum()) == int(non_visual.sum())  # BOS and all others kept
    assert torch.equal(s1.position_ids[0][s1.layout.roles[0] == int(Role.BOS)], torch.tensor([0]))
    layer1 = {(0, 12): 0.9, (0, 7): 0.1, (1, 2): 0.9, (1, 14): 0.5}
    c.after_attention(1, attention_to(s1, layer1), s1)
    s2 = c.before_layer(2, s1)
    # from layer 2: non-static + top k of layer 0 + top k of layer 1 (ids of real patches)
    assert ids(s2, 0) == [0, 1, 7, 12] and ids(s2, 1) == [2, 5, 9]
    lay = s2.layout
    vis = lay.visual[0]
    assert torch.equal(s2.position_ids[0][vis], 1 + lay.views[0][vis] * 16 + lay.patches[0][vis])  # original ids
    assert c.stats.resolve().visual_after_stage1 == [[5, 4]] and c.stats.resolve().visual_after_stage2 == [7]
    assert c.before_layer(3, s2) is s2


def test_prompt_rows_of_layers_0_and_1_follow_the_code() -> None:
    """Layer 0 reads prompt tokens [9:-1], layer 1 [10:]: attention from other rows changes nothing."""
    a, b = frame_pair({0: [0], 1: [0]})
    c = SpecPruneCompressor(SpecPruneOptions(protect_coarse=(1, 1), reference="query"))
    c.check_model(4)
    c.begin(state_with(a))
    c.end(state_with(a))
    s0 = state_with(b)
    c.begin(s0)
    prompt = torch.nonzero(s0.layout.mask(Role.TEMPLATE, Role.INSTRUCTION)[0]).flatten()
    probs = torch.zeros(1, 1, s0.layout.seq_len, s0.layout.seq_len)
    slot = {(int(v), int(p)): i for i, (v, p) in enumerate(zip(s0.layout.views[0], s0.layout.patches[0]))}
    probs[0, 0, prompt[9:-1], slot[(0, 4)]] = 1.0  # the rows layer 0 reads prefer patch 4 ...
    probs[0, 0, prompt[:9], slot[(0, 8)]] = 50.0  # ... the template rows and
    probs[0, 0, prompt[-1], slot[(0, 8)]] = 50.0  # the last prompt token prefer patch 8
    c.after_attention(0, probs, s0)
    assert bool(c._protect0[0, 4]) and not bool(c._protect0[0, 8])


def test_unrelated_frames_prune_nothing_and_are_the_plain_model_bit_for_bit() -> None:
    model = small_model(4)
    # frame seeds 0 and 5: no patch pair reaches cosine 0.986 (bright random blocks are alike up to 0.98)
    proc = [model.processor([frames(s)], [INSTRUCTIONS[0]]) for s in (0, 5)]
    prop = torch.zeros(1, 8)
    team_vla.compress(model, None)
    full = model.forward_tokens(proc[1]["input_ids"], proc[1]["pixel_values"], prop)
    team_vla.compress(model, SpecPruneOptions(reference="query"))  # two queries, no env steps between
    first = model.forward_tokens(proc[0]["input_ids"], proc[0]["pixel_values"], prop)
    assert model.last_stats.info["static"] == [200, 200]  # first query: the frame against itself
    assert model.last_stats.seq_len_per_layer[1][0] < model.last_stats.seq_len_per_layer[0][0]
    assert first.normalized_actions.shape == full.normalized_actions.shape
    out = model.forward_tokens(proc[1]["input_ids"], proc[1]["pixel_values"], prop)
    assert model.last_stats.info["static"] == [0, 0] and model.compressor.attention_layers == frozenset()
    assert torch.equal(out.normalized_actions, full.normalized_actions)
    assert model.last_stats.state_bytes == [2 * 3 * 224 * 224 + 24]  # two uint8 frames + the summed motion
    model.reset()
    model.forward_tokens(proc[1]["input_ids"], proc[1]["pixel_values"], prop)
    assert model.last_stats.info["static"] == [200, 200]  # after reset: a first query again
    with pytest.raises(ValueError, match="one episode's state.*batch size 2"):
        model.forward_tokens(**batch_inputs(model, 2))


# ----------------------------------------------------------------------------- dynamic stage
def test_dynamic_update_weights_by_rank() -> None:
    s = dynamic_update(torch.zeros(3), torch.tensor([0.1, 0.5, 0.3]), layer=0, depth=32, decay=0.2)
    assert s.tolist() == pytest.approx([0.02, 2.0, 1.01])
    s = dynamic_update(s, torch.tensor([0.5, 0.1, 0.3]), layer=1, depth=32, decay=0.2)
    assert s.tolist() == pytest.approx([0.02 + 0.2 * (10 - 0.02), 2.0 + 0.2 * (0.1 - 2.0), 1.01 + 0.2 * (5.05 - 1.01)])


def test_dynamic_keep_protects_non_visual_and_stops_at_the_floor() -> None:
    visual = torch.tensor([True] * 6 + [False] * 4)
    scores = torch.tensor([5.0, 1.0, 4.0, 2.0, 6.0, 3.0, -1.0, -1.0, -1.0, -1.0])
    keep, bound = dynamic_keep(scores, visual, 0.8, floor=3)
    assert keep.tolist() == [True, False, True, False, True, True] + [True] * 4 and not bound
    keep, bound = dynamic_keep(scores, visual, 0.8, floor=9)
    assert keep.tolist() == [True, False, True, True, True, True] + [True] * 4 and bound
    keep, _ = dynamic_keep(scores, visual, 1.0, floor=0)
    assert bool(keep.all())  # ratio 1 is the identity


def test_dynamic_stage_ranks_each_camera_alone_and_cuts_after_its_layers() -> None:
    """Real token geometry, nothing static (black frames): only the dynamic stage acts. The
    code's rule (modeling_llama.py L1207-1267): after a scoring layer each camera's patches are
    ranked among themselves, w = linspace(10, 0.1, 256) by rank x sigmoid(10 (L - l)),
    s = 0 + 0.2 w; after a prune layer has run, the top max(floor(0.8 n), 60 + P + 58) stay."""
    layout = TokenLayout.from_segments([segments(2, 16, 12, 16, 57)], 16)
    s = layout.seq_len  # 1 + 512 + 1 + 28 + 57 + 1 = 600
    state = SequenceState(torch.zeros(1, s, 8), torch.arange(s)[None], layout,
                          extras={"frames": torch.zeros(1, 2, 3, 224, 224)})
    opts = SpecPruneOptions(dynamic=True, dynamic_score_layers=(0,), dynamic_prune_layers=(3, 5))
    c = SpecPruneCompressor(opts)
    c.check_model(8)
    c.begin(state)
    assert c.stats.resolve().info["static"] == [0, 0] and c.attention_layers == {0}
    probs = torch.zeros(1, 1, s, s)
    # agent view (positions 1..256) gets far more attention than the wrist view (257..512); within
    # each view a later patch gets more: a joint ranking would keep the whole agent view
    probs[0, 0, :, 1:257] = 1000.0 + torch.arange(256, dtype=torch.float32)
    probs[0, 0, :, 257:513] = torch.arange(256, dtype=torch.float32)
    c.after_attention(0, probs, state)
    rank = 255 - torch.arange(256)  # patch p of a view has rank 255 - p in it
    w = torch.linspace(10, 0.1, 256)[rank] * torch.sigmoid(torch.tensor(10.0 * (8 - 0)))
    torch.testing.assert_close(c._scores[1:257], 0.2 * w)
    torch.testing.assert_close(c._scores[257:513], 0.2 * w)
    # the cut follows layer 3: before layers 1..3 nothing, before layer 4 the cut
    assert all(c.before_layer(layer, state) is state for layer in (1, 2, 3))
    cut = c.before_layer(4, state)
    n = int(0.8 * s)  # 480 > 60 + 28 + 58
    per_view = (n - (s - 512)) // 2  # 392 visual tokens kept: the best 196 of each camera
    assert cut.layout.seq_len == n and per_view == 196
    vis_pos = cut.position_ids[0][cut.layout.visual[0]]
    assert vis_pos.tolist() == list(range(257 - per_view, 257)) + list(range(513 - per_view, 513))
    assert c.before_layer(5, cut) is cut
    again = c.before_layer(6, cut)
    assert again.layout.seq_len == max(int(0.8 * n), 60 + 28 + 58)
    # a floor that binds stops the stage after its first cut
    c = SpecPruneCompressor(opts.replace(dynamic_min_visual=480))
    c.check_model(8)
    c.begin(state)
    c.after_attention(0, probs, state)
    cut = c.before_layer(4, state)
    assert cut.layout.seq_len == 480 + 28 + 58 and c.before_layer(6, cut) is cut


# ----------------------------------------------------------------------------- velocity switch
def act(x: float = 0.0, y: float = 0.0, z: float = 0.0, rx: float = 0.0) -> np.ndarray:
    return np.array([x, y, z, rx, 0.0, 0.0, 1.0])


def test_velocity_switch_thresholds_and_precedence() -> None:
    assert velocity_switch(COARSE, act(0.5), queue_empty=False) == (COARSE, False)
    assert velocity_switch(COARSE, act(0.3), queue_empty=False) == (PRECISE, True)  # re-plan: actions queued
    assert velocity_switch(COARSE, act(0.3), queue_empty=True) == (PRECISE, False)
    assert velocity_switch(COARSE, act(0.05, 0.05, 0.5), queue_empty=True) == (COARSE, False)  # z >= 0.1
    assert velocity_switch(COARSE, act(0.05, 0.05, -0.5, 0.1), queue_empty=True) == (PRECISE, False)  # z is signed
    assert velocity_switch(COARSE, act(0.05, 0.05, -0.5, 0.3), queue_empty=True) == (COARSE, False)  # w >= 0.2
    assert velocity_switch(PRECISE, act(0.0, 0.0, 0.25), queue_empty=False) == (COARSE, False)
    assert velocity_switch(PRECISE, act(0.0, 0.0, 0.0, 0.4), queue_empty=False) == (PRECISE, False)
    assert velocity_switch(PRECISE, act(0.0, 0.0, 0.0, 0.4), queue_empty=True) == (COARSE, False)
    with pytest.raises(ValueError, match="mode"):
        velocity_switch("fast", act(), True)


def test_synthetic_history_drives_the_mode_of_the_next_query() -> None:
    a, b = frame_pair({0: [0]})
    c = SpecPruneCompressor(SpecPruneOptions())
    c.check_model(4)
    c.begin(state_with(a))
    c.end(state_with(a))
    fast = np.stack([act(0.6)] * 7 + [act(0.1)])  # slows down at the last step of the chunk
    assert c.observe_actions(fast) is None  # the whole chunk runs
    assert c.mode == PRECISE and c._replans == 0  # entered with the queue empty: no re-plan
    for _ in range(7):  # the 7 steps between the queries hand their frames over
        c.observe_step_frames(a[0])
    c.begin(state_with(b))
    info = c.stats.resolve().info
    assert info["mode"] == PRECISE and info["steps_since_query"] == 8
    assert info["moved"] == pytest.approx(4.3) and info["reference_prev_t"] == reference_prev_t(4.3)
    # z up: coarse, then precise with 6 queued: the code clears the queue, 2 actions run
    assert c.observe_actions(np.stack([act(0.0, 0.0, 0.3)] + [act(0.1)] * 7)) == 2
    assert c.mode == PRECISE and c._replans == 1 and c._steps == 2
    c.reset()
    assert c.mode == COARSE and c._prev_frames is None


def test_reference_frame_index() -> None:
    assert reference_prev_t(0.0) == 6 and reference_prev_t(4.8) == 6 and reference_prev_t(7.0) == 4
    assert reference_prev_t(20.0) == 2  # clamped (the code would index the current or older frames)


def test_options_are_checked_and_fitted() -> None:
    with pytest.raises(ValueError, match="protect_coarse"):
        SpecPruneOptions(protect_coarse=(16, -1))
    with pytest.raises(ValueError, match="dynamic_ratio"):
        SpecPruneOptions(dynamic_ratio=1.5)
    fitted = SpecPruneOptions().fit_to_depth(8)
    assert all(layer < 8 for layer in (*fitted.dynamic_score_layers, *fitted.dynamic_prune_layers))
    with pytest.raises(ValueError, match="dynamic layers"):
        SpecPruneCompressor(SpecPruneOptions(dynamic=True)).check_model(8)
