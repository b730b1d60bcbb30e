"""Stage-2 ranking and soft bipartite merge, against a loop-based implementation of
team-spec steps 11-14 written from the equations."""

from __future__ import annotations

import math

import pytest
import torch

from team_vla.ops import rank_by_guidance, soft_bipartite_merge


def slow_merge(sources: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Direct transcription, one sample, float64, explicit loops."""
    ns, d = sources.shape
    nt = targets.shape[0]

    def rms(x: torch.Tensor) -> torch.Tensor:
        return x / math.sqrt(float((x * x).mean()) + 1e-6)

    rs = [rms(sources[j].double()) for j in range(ns)]
    rt = [rms(targets[i].double()) for i in range(nt)]
    w = torch.zeros(nt, ns, dtype=torch.float64)
    for i in range(nt):
        sims = [float(rt[i] @ rs[j]) / math.sqrt(d) for j in range(ns)]
        top = max(sims)
        exps = [math.exp(s - top) for s in sims]
        for j in range(ns):
            w[i, j] = exps[j] / sum(exps)
    out = torch.zeros(ns, d, dtype=torch.float64)
    for j in range(ns):
        acc = sources[j].double().clone()
        mass = 0.0
        for i in range(nt):
            acc += w[i, j] * targets[i].double()
            mass += float(w[i, j])
        out[j] = acc / (1.0 + mass)
    return out


def test_merge_equals_the_loop_implementation() -> None:
    g = torch.Generator().manual_seed(0)
    for ns, nt, d in [(5, 12, 16), (1, 7, 8), (9, 3, 32)]:
        s = torch.randn(2, ns, d, generator=g)
        t = torch.randn(2, nt, d, generator=g) * 3
        fast = soft_bipartite_merge(s, t)
        for b in range(2):
            torch.testing.assert_close(fast[b].double(), slow_merge(s[b], t[b]), rtol=1e-5, atol=1e-5)  # float32 vs float64 over d <= 32: sqrt(32) * 2**-24 * |3x| values


def test_single_source_becomes_the_mean_of_all_visual_tokens() -> None:
    g = torch.Generator().manual_seed(1)
    s = torch.randn(1, 1, 64, generator=g)
    t = torch.randn(1, 20, 64, generator=g)
    merged = soft_bipartite_merge(s, t)
    torch.testing.assert_close(merged[0, 0], torch.cat([s[0], t[0]]).mean(dim=0), rtol=1e-6, atol=1e-6)  # 21 float32 terms: sqrt(21) * 2**-24 = 2.7e-7


def test_no_targets_is_the_identity() -> None:
    s = torch.randn(2, 4, 8)
    assert torch.equal(soft_bipartite_merge(s, torch.zeros(2, 0, 8)), s)
    # masked-out targets too, bit for bit
    t = torch.randn(2, 3, 8)
    assert torch.equal(soft_bipartite_merge(s, t, torch.zeros(2, 3, dtype=torch.bool)), s)


def test_target_mask_equals_dropping_the_targets() -> None:
    g = torch.Generator().manual_seed(2)
    s = torch.randn(1, 4, 16, generator=g)
    t = torch.randn(1, 6, 16, generator=g)
    mask = torch.tensor([[True, False, True, True, False, True]])
    torch.testing.assert_close(soft_bipartite_merge(s, t, mask), soft_bipartite_merge(s, t[:, mask[0]]))


def test_each_target_spreads_unit_weight() -> None:
    # Total mass received by the sources equals the number of targets.
    from team_vla.ops import merge_weights

    g = torch.Generator().manual_seed(3)
    w = merge_weights(torch.randn(1, 5, 16, generator=g), torch.randn(1, 11, 16, generator=g))
    torch.testing.assert_close(w.sum(), torch.tensor(11.0))
    torch.testing.assert_close(w.sum(dim=-1), torch.ones(1, 11))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_merge_low_precision(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(4)
    s = torch.randn(1, 4, 32, generator=g)
    t = torch.randn(1, 9, 32, generator=g)
    out = soft_bipartite_merge(s.to(dtype), t.to(dtype))
    assert out.dtype == dtype
    torch.testing.assert_close(out.float(), soft_bipartite_merge(s, t), rtol=3e-2, atol=3e-2)  # half/bf16 inputs: 2**-8 relative per value, a few roundings


def test_rank_by_guidance_is_max_cosine_over_valid_guides() -> None:
    visual = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]]])
    guide = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]])
    scores = rank_by_guidance(visual, guide)
    torch.testing.assert_close(scores, torch.tensor([[1.0, 1.0, math.sqrt(0.5)]]))
    only_first = rank_by_guidance(visual, guide, torch.tensor([[True, False]]))
    torch.testing.assert_close(only_first, torch.tensor([[0.0, 1.0, math.sqrt(0.5)]]))


@pytest.mark.parametrize(
    "fn, args, match",
    [
        (soft_bipartite_merge, (torch.randn(1, 3, 8), torch.randn(1, 4, 6)), r"D=6 != sources D=8"),
        (soft_bipartite_merge, (torch.randn(1, 0, 8), torch.randn(1, 4, 8)), "Ns >= 1"),
        (soft_bipartite_merge, (torch.full((1, 3, 8), float("nan")), torch.randn(1, 4, 8)), "sources contains"),
        (soft_bipartite_merge, (torch.randn(1, 3, 8), torch.randn(2, 4, 8)), "batch size"),
        (soft_bipartite_merge, (torch.randn(3, 8), torch.randn(1, 4, 8)), r"sources must have shape"),
        (rank_by_guidance, (torch.randn(1, 3, 8), torch.randn(1, 0, 8)), "guide is empty"),
        (rank_by_guidance, (torch.randn(1, 3, 8), torch.randn(1, 2, 4)), r"D=4 != visual D=8"),
        (rank_by_guidance, (torch.randn(1, 3, 8), torch.full((1, 2, 8), float("inf"))), "guide contains"),
    ],
)
def test_merge_bad_input(fn, args, match) -> None:
    with pytest.raises(ValueError, match=match):
        fn(*args)


def _shared_direction_states(n: int, d: int, seed: int) -> torch.Tensor:
    """(1, n, d) bfloat16 states dominated by one common direction, as real layer-16 states are."""
    g = torch.Generator().manual_seed(seed)
    common = torch.randn(d, generator=g)
    scale = 1.0 + 0.05 * torch.rand(n, 1, generator=g)
    return (scale * common + 0.15 * torch.randn(n, d, generator=g)).unsqueeze(0).bfloat16()


def _float64_sources(visual: torch.Tensor, guide: torch.Tensor, m: int) -> torch.Tensor:
    v, gd = visual[0].double(), guide[0].double()
    cos = (v / v.norm(dim=-1, keepdim=True)) @ (gd / gd.norm(dim=-1, keepdim=True)).T
    return torch.argsort(cos.amax(dim=-1), descending=True, stable=True)[:m]


def test_bf16_states_with_a_shared_direction_pick_the_float64_sources() -> None:
    """team-spec 12: float32 products on every device. Rounding the products to bf16 (the old
    fast path) reorders near-tied cosines; float32 must give float64's top-M and merge."""
    n, g_count, m, d = 512, 86, 80, 4096
    visual = _shared_direction_states(n, d, seed=11)
    guide = _shared_direction_states(g_count, d, seed=12)
    ref = _float64_sources(visual, guide, m)
    scores = rank_by_guidance(visual, guide)
    assert scores.dtype == torch.float32
    ours = torch.argsort(scores[0], descending=True, stable=True)[:m]
    assert set(ours.tolist()) == set(ref.tolist())
    # The test is sensitive: the bf16-product variant picks another set on the same input.
    dots16 = torch.matmul(visual, guide.transpose(1, 2)).float()
    cos16 = dots16 / visual.float().norm(dim=-1, keepdim=True) / guide.float().norm(dim=-1).unsqueeze(1)
    low = torch.argsort(cos16.amax(dim=-1)[0], descending=True, stable=True)[:m]
    assert set(low.tolist()) != set(ref.tolist())
    # Merged values equal the float64 equations to bf16 output precision.
    rest = torch.argsort(scores[0], descending=True, stable=True)[m:]
    merged = soft_bipartite_merge(visual[:, ours], visual[:, rest])
    assert merged.dtype == torch.bfloat16
    expected = slow_merge_vectorised(visual[0, ours].double(), visual[0, rest].double())
    torch.testing.assert_close(merged[0].double(), expected, rtol=1.6e-2, atol=1e-2)  # bf16: 2**-8 = 3.9e-3 per rounding, ~4 on the path


def slow_merge_vectorised(sources: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """team-spec 12-14 in float64 (the loop version above is too slow at d = 4096)."""
    d = sources.shape[-1]

    def rms(x: torch.Tensor) -> torch.Tensor:
        return x / torch.sqrt((x * x).mean(dim=-1, keepdim=True) + 1e-6)

    w = torch.softmax(rms(targets) @ rms(sources).T / math.sqrt(d), dim=-1)
    return (sources + w.T @ targets) / (1.0 + w.sum(dim=0)).unsqueeze(-1)
