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
            torch.testing.assert_close(fast[b].double(), slow_merge(s[b], t[b]), rtol=1e-5, atol=1e-5)


def test_single_source_becomes_the_mean_of_all_visual_tokens() -> None:
    g = torch.Generator().manual_seed(1)
    s = torch.randn(1, 1, 64, generator=g)
    t = torch.randn(1, 20, 64, generator=g)
    merged = soft_bipartite_merge(s, t)
    torch.testing.assert_close(merged[0, 0], torch.cat([s[0], t[0]]).mean(dim=0), rtol=1e-6, atol=1e-6)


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
    torch.testing.assert_close(out.float(), soft_bipartite_merge(s, t), rtol=3e-2, atol=3e-2)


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


def test_bf16_ranking_is_close_to_float32() -> None:
    from team_vla.ops.merge import product_dtype

    g = torch.Generator().manual_seed(5)
    visual = torch.randn(1, 50, 256, generator=g)
    guide = torch.randn(1, 12, 256, generator=g)
    ref = rank_by_guidance(visual, guide)
    low = rank_by_guidance(visual.bfloat16(), guide.bfloat16())
    assert low.dtype == torch.float32
    torch.testing.assert_close(low, ref, rtol=2e-2, atol=2e-2)
    assert product_dtype(visual) == torch.float32  # float32 inputs: float32 products
    assert product_dtype(visual.half()) == torch.float32  # no fast fp16 path on CPU
