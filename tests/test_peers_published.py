"""The peers as their published code runs them (issue 19): each test's right answer is worked
out here from the code's rule, on a constructed input, not by calling our code twice."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from team_vla.compress.base import SequenceState
from team_vla.compress.layout import Role
from team_vla.eval.policy import fit_explicitly
from team_vla.families import PolicySpec, build_policy
from team_vla.methods.efficientvla import EfficientVLAOptions
from team_vla.methods.specprune import SpecPruneCompressor, SpecPruneOptions
from team_vla.methods.sparsevlm import SparseVLMCompressor, SparseVLMOptions
from team_vla.methods.tome import ToMeCompressor, ToMeOptions

from methods_helpers import hand_state, segments


# ------------------------------------------------------------------ EfficientVLA: no silent drop
def test_efficientvla_out_of_range_skip_layers_is_an_error_naming_option_and_depth() -> None:
    # the tiny model has 2 layers: skip_layers=32 used to be dropped by the fit, running no skipping
    with pytest.raises(ValueError, match=r"skip_layers must be in \[0, 1\] for a backbone of 2 layers, got \[32\]"):
        build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="efficientvla", options={"skip_layers": (32,)}))
    with pytest.raises(ValueError, match=r"skip_layers must be in \[0, 3\] for a backbone of 4 layers"):
        EfficientVLAOptions(skip_layers=(1, 20)).fit_to_depth(4)


def test_a_given_option_that_does_not_fit_is_an_error_a_default_is_moved_and_reported() -> None:
    with pytest.raises(ValueError, match=r"option score_layer=2 does not fit a backbone of 2 layers \(layers 0..1\)"):
        build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="efficientvla", options={"score_layer": 2}))
    # the default score_layer 2 cannot cut on 3 layers (it needs a layer after it) -> round(2 * 3 / 32) = 0;
    # an in-range skip layer stays
    fitted, changes = fit_explicitly(EfficientVLAOptions(skip_layers=(1,)), 3, given={"skip_layers"})
    assert fitted == EfficientVLAOptions(score_layer=0, skip_layers=(1,))
    assert changes == {"score_layer": (2, 0)}
    assert fit_explicitly(EfficientVLAOptions(), 32) == (EfficientVLAOptions(), {})
    with pytest.raises(ValueError, match="which skip_layers"):
        EfficientVLAOptions(skip_layers=(0,)).fit_to_depth(3)  # score layer would land on a removed layer


# ------------------------------------------------------------------ ToMe: the code's token order
def _tome_code_order(metric: torch.Tensor, r: int) -> list[int]:
    """ToMe's rule (tome/merge.py L50-62, L80), written out: A = even, B = odd indices; each a
    takes its best cosine to B; A sorted by it descending; the first r merge; the output is
    [unmerged A in that order, then every B]."""
    m = [v / v.norm() for v in metric]
    a_idx, b_idx = list(range(0, len(m), 2)), list(range(1, len(m), 2))
    best = {a: max(float(m[a] @ m[b]) for b in b_idx) for a in a_idx}
    ranked = sorted(a_idx, key=lambda a: -best[a])
    return ranked[r:] + b_idx


@pytest.mark.parametrize("order", ["position", "tome"])
def test_tome_order_option_gives_the_codes_unmerged_then_destination_order(order: str) -> None:
    state = hand_state([segments(1, 3, 2, 3, 4)], grid=3, dim=6, seed=1)
    vis = state.layout.visual[0]
    metric = torch.randn(1, state.hidden.shape[1], 5, generator=torch.Generator().manual_seed(7))
    c = ToMeCompressor(ToMeOptions(r=2, order=order))
    c.check_model(2)
    c.begin(state)
    c._metric = metric
    out = c.before_mlp(0, state)
    expected = _tome_code_order(metric[0, vis], 2)
    if order == "position":
        expected = sorted(expected)
    kept_patches = out.layout.patches[0][out.layout.visual[0]].tolist()
    assert kept_patches == expected and len(expected) == 9 - 2
    # every token keeps its own position id (patch p sits at position 1 + p here), non-visual untouched
    assert out.position_ids[0][out.layout.visual[0]].tolist() == [1 + p for p in expected]
    assert out.layout.roles[0][~out.layout.visual[0]].tolist() == state.layout.roles[0][~vis].tolist()
    if order == "tome":
        assert expected != sorted(expected)  # the constructed case does tell the two orders apart


# ------------------------------------------------------------------ SparseVLM v1.5 and v2.0
def _gravity(pos: list[int], head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """v2.0's RoPE gravity (modelling_sparse_llama.py L243-250) worked out: rotating an all-ones
    q and k and taking q.k / sqrt(hd) gives 2 / sqrt(hd) * sum_i cos(theta_i (p_q - p_k))."""
    freqs = [theta ** (-2 * i / head_dim) for i in range(head_dim // 2)]
    return torch.tensor([[2 / math.sqrt(head_dim) * sum(math.cos((a - b) * f) for f in freqs) for b in pos] for a in pos])


def _sparsevlm_case() -> tuple[SequenceState, torch.Tensor, torch.Tensor]:
    """16 visual tokens (positions 1..16), raters = instruction slots 20 and 22, 16 heads: heads
    0-13 spread their attention, heads 14-15 put a lot on patches 13 and 15 only, with less
    total rater-to-visual mass than any other head."""
    state = hand_state([segments(1, 4, 2, 3, 4)], grid=4, dim=128, seed=2)  # hd = 128 / 16 = 8
    s = state.layout.seq_len
    g = torch.Generator().manual_seed(3)
    probs = 1.0 + 0.5 * torch.rand(1, 16, s, s, generator=g)
    probs[0, 14:] = 0.0
    probs[0, 14:, :, [14, 16]] = 6.0  # patch p sits at slot 1 + p
    raters = torch.zeros(1, s, dtype=torch.bool)
    raters[0, [20, 22]] = True
    return state, probs, raters


def _run_sparsevlm(version: str, state: SequenceState, probs: torch.Tensor, raters: torch.Tensor) -> SequenceState:
    c = SparseVLMCompressor(SparseVLMOptions(version=version, layers=(0,), fractions=(6 / 16,)))
    c.check_model(2)
    c.begin(state)
    c.before_backbone(state)
    c._raters = raters  # the hand-made raters (select_raters has its own test)
    c.after_attention(0, probs, state)
    return c.before_layer(1, state)


def test_sparsevlm_v15_keeps_the_all_head_top_recycles_and_reindexes() -> None:
    state, probs, raters = _sparsevlm_case()
    # score.py L27-32 (v1.5): mean over every head, rater rows, visual columns, mean over raters
    scores = probs[0].mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    top = sorted(torch.argsort(scores, descending=True)[:6].tolist())  # L41: min(6, 16 - 1) = 6
    out = _run_sparsevlm("1.5", state, probs, raters)
    vis = out.layout.visual[0]
    # the kept patches, then one recycled token (10 deleted -> int(0.3 * 10) + 1 = 4 -> int(4 / 10) + 1 = 1)
    assert out.layout.patches[0][vis].tolist() == top + [-1]
    assert out.layout.seq_len == 28 - 10 + 1
    assert out.position_ids[0].tolist() == list(range(out.layout.seq_len))  # L302: truncated arange


def test_sparsevlm_v20_corrects_rope_selects_14_heads_keeps_positions_no_recycling() -> None:
    state, probs, raters = _sparsevlm_case()
    corrected = probs[0] / _gravity(list(range(28)), 8)[None]  # L251
    mass = corrected[:, [20, 22]][:, :, 1:17].sum(dim=(1, 2))  # score.py L50-52
    heads = sorted(torch.argsort(mass, descending=True)[:14].tolist())  # L53: topk(14)
    assert heads == list(range(14))  # the constructed case: the two concentrated heads drop out
    scores = corrected[heads].mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    top = sorted(torch.argsort(scores, descending=True)[:6].tolist())
    all_heads = corrected.mean(dim=0)[[20, 22]][:, 1:17].mean(dim=0)
    assert top != sorted(torch.argsort(all_heads, descending=True)[:6].tolist())  # head selection matters here
    out = _run_sparsevlm("2.0", state, probs, raters)
    vis = out.layout.visual[0]
    assert out.layout.patches[0][vis].tolist() == top  # no recycled token (L273-274)
    assert out.layout.seq_len == 28 - 10
    keep_slots = [0] + [1 + p for p in top] + list(range(17, 28))
    assert out.position_ids[0].tolist() == keep_slots  # L311-312: original position ids


def test_sparsevlm_versions_default_to_their_codes_counts_and_drop_at_least_one() -> None:
    assert SparseVLMOptions().version == "1.5" and SparseVLMOptions().counts(512) == [267, 178, 98]
    assert SparseVLMOptions(version="2.0").counts(512) == [267, 178, 105]
    v2 = SparseVLMOptions(version="2.0")
    assert (v2.recycle, v2.positions, v2.top_heads, v2.rope_correction) == (False, "original", 14, True)
    v15 = SparseVLMOptions()
    assert (v15.recycle, v15.positions, v15.top_heads, v15.rope_correction) == (True, "reindex", 0, False)
    # a count at or above the current visual tokens still drops one (score.py L41: min(k, Nv - 1))
    state, probs, raters = _sparsevlm_case()
    c = SparseVLMCompressor(SparseVLMOptions(version="2.0", layers=(0, 1), fractions=(1.0, 0.5)))
    c.check_model(3)
    c.begin(state)
    c.before_backbone(state)
    c._raters = raters
    c.after_attention(0, probs, state)
    assert int(c.before_layer(1, state).layout.count(Role.VISUAL)[0]) == 15


# ------------------------------------------------------------------ SpecPrune: per-step reference frame
GRID4, PATCH = 4, 14


def _step_frames(n: int) -> list[torch.Tensor]:
    """(2, 3, 56, 56) frames F_0..F_{n-1}: a shared base, F_t with agent-view patch t replaced."""
    g = torch.Generator().manual_seed(11)
    base = torch.randint(1, 256, (2, 3, GRID4 * PATCH, GRID4 * PATCH), generator=g).float()
    out = []
    for t in range(n):
        f = base.clone()
        r, c = divmod(t % 16, GRID4)
        f[0, :, r * PATCH : (r + 1) * PATCH, c * PATCH : (c + 1) * PATCH] = torch.randint(1, 256, (3, PATCH, PATCH), generator=g).float()
        out.append(f)
    return out


def _state(frame: torch.Tensor) -> SequenceState:
    from team_vla.compress.layout import TokenLayout

    layout = TokenLayout.from_segments([segments(2, GRID4, 12, 6, 4)], GRID4)
    return SequenceState(torch.zeros(1, layout.seq_len, 8), torch.arange(layout.seq_len)[None], layout,
                         extras={"frames": frame[None]})


def _code_prev_t(moved: float) -> int:
    return min(int(-16 / 3 * moved / 6 + 22 / 3) + 3, 6)  # run_libero_eval.py L378-381


@pytest.mark.parametrize("speed", [0.2, 0.5, 0.75, 0.9])
def test_specprune_reference_is_the_step_frame_the_motion_picks(speed: float) -> None:
    frames = _step_frames(9)  # F_0 (query), F_1..F_7 (steps without a query), F_8 (next query)
    c = SpecPruneCompressor(SpecPruneOptions(velocity_switch=speed >= 0.4))  # slow: no switch, no re-plan
    c.check_model(4)
    c.begin(_state(frames[0]))
    c.end(_state(frames[0]))
    chunk = np.tile(np.array([speed, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (8, 1))
    assert c.observe_actions(chunk) is None
    for t in range(1, 8):
        c.observe_step_frames(frames[t][None][0])
    c.begin(_state(frames[8]))
    moved = 8 * speed  # |sum of the executed translations|
    prev_t = _code_prev_t(moved)
    back = prev_t - 1  # replay_images[-prev_T]: the current frame is [-1]
    assert c.stats.resolve().info["reference_steps_back"] == back and 1 <= back <= 5
    # the moving patches are those that differ between F_8 and the reference F_{8 - back}
    non_static = sorted(p for p in range(16) if not bool(c._static[0, p]))
    assert non_static == sorted({8, 8 - back}) and not bool((~c._static[1]).any())


def test_specprune_without_step_frames_says_how_to_fix_it() -> None:
    frames = _step_frames(2)
    c = SpecPruneCompressor(SpecPruneOptions())
    c.check_model(4)
    c.begin(_state(frames[0]))
    c.end(_state(frames[0]))
    c.observe_actions(np.tile(np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (8, 1)))
    with pytest.raises(ValueError, match="observe_step_frames.*reference='query'"):
        c.begin(_state(frames[1]))


class _StillEnv:
    def __init__(self) -> None:
        from team_vla.eval.protocol import AGENT_VIEW_KEY, EEF_POS_KEY, EEF_QUAT_KEY, GRIPPER_QPOS_KEY, WRIST_VIEW_KEY

        frame = np.zeros((32, 32, 3), np.uint8)
        self.obs = {AGENT_VIEW_KEY: frame, WRIST_VIEW_KEY: frame, EEF_POS_KEY: np.zeros(3),
                    EEF_QUAT_KEY: np.array([0.0, 0.0, 0.0, 1.0]), GRIPPER_QPOS_KEY: np.zeros(2)}
        self.steps = 0

    def seed(self, seed: int) -> None:
        pass

    def reset(self) -> dict:
        return self.obs

    def set_init_state(self, state: np.ndarray) -> dict:
        return self.obs

    def step(self, action: list[float]) -> tuple[dict, float, bool, dict]:
        self.steps += 1
        return self.obs, 0.0, False, {}


class _ReplanningPolicy:
    """Wants every step's frames; its method re-plans after 3 actions of the first chunk."""

    needs_step_frames = True

    def __init__(self) -> None:
        self.queries, self.frames, self.plans = 0, 0, [3, None]

    def reset(self) -> None:
        pass

    def query(self, inputs, instruction):
        from team_vla.eval.policy import QueryResult

        self.queries += 1
        return QueryResult(np.zeros((8, 7)), 1.0)

    def observe_frame(self, inputs) -> None:
        self.frames += 1

    def observe_chunk(self, actions) -> int | None:
        return self.plans.pop(0) if self.plans else None


def test_the_rollout_hands_step_frames_over_and_applies_the_replan() -> None:
    from team_vla.eval.rollout import run_episode

    env, policy = _StillEnv(), _ReplanningPolicy()
    result = run_episode(env, policy, "open the drawer", np.zeros(3), seed=0, max_steps=10, num_noops=1)
    # query at step 0, 3 actions (re-plan), query at step 3, then 8 actions cut by max_steps
    assert result.num_queries == 2 and result.steps == 10 and env.steps == 1 + 10
    assert policy.frames == 10 - 2  # every executed step without a query


def test_the_server_takes_step_frames_from_observe_requests_and_answers_the_replan() -> None:
    import json
    from dataclasses import replace

    import json_numpy

    import team_vla
    from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
    from team_vla.serve.app import as_observation
    from team_vla.serve.engine import Batcher, Engine
    from team_vla.serve.prepare import Preparer

    rng = np.random.default_rng(5)
    obs = [{"full_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist_image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "state": np.zeros(8), "instruction": "open the drawer", "episode": "e"} for _ in range(3)]
    tiny = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    prepare = Preparer(tiny, image_mode="raw")

    def request(o: dict, **kw):
        return prepare(json.dumps({**json.loads(json_numpy.dumps(o)), **kw}).encode())

    team_vla.compress(tiny, SpecPruneOptions())
    engine = Engine(tiny, "libero_spatial_no_noops")
    batcher = Batcher(engine, max_batch=1, max_wait_s=0.0)
    batcher.start()
    try:
        first = batcher.submit(request(obs[0], reset=True)).result(timeout=60)
        served = engine.sessions.get("e", False)
        # the server ran the velocity switch on its answer, as a local policy does before executing it
        local = SpecPruneCompressor(served.options)
        assert first.execute == local.observe_actions(first.actions)
        n = first.execute or len(first.actions)
        for _ in range(n - 1):
            assert batcher.submit(as_observation(request(obs[1]))).result(timeout=60) is None
        assert served._step_frames == n - 1
        step = tiny.step_frames([obs[1]["full_image"], obs[1]["wrist_image"]]).to(torch.uint8)
        assert torch.equal(served._buffer[-1], step)  # the frames a query of that step would have seen
        batcher.submit(request(obs[2])).result(timeout=60)
        info = tiny.last_stats.info
        assert info["steps_since_query"] == n
        prev_t = max(2, _code_prev_t(info["moved"]))  # our clamp at 2 (the code's formula goes below)
        assert info["reference_steps_back"] == (prev_t - 1 if 1 + n >= prev_t else 0)
        with pytest.raises(Exception, match="episode"):
            as_observation(replace(request(obs[1]), request=replace(request(obs[1]).request, episode=None)))
    finally:
        batcher.stop()
