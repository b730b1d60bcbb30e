"""Stage-1 expansion: hand-worked cases and the team-spec invariants."""

from __future__ import annotations

import pytest
import torch

from team_vla.ops import density, dilate, expand_mask


def one_anchor(i: int, j: int, p: int = 16) -> torch.Tensor:
    m = torch.zeros(1, 1, p, p, dtype=torch.bool)
    m[0, 0, i, j] = True
    return m


def box(i0: int, i1: int, j0: int, j1: int, p: int = 16) -> torch.Tensor:
    """Expected mask with ones on rows i0..i1, cols j0..j1 (inclusive, clipped)."""
    m = torch.zeros(1, 1, p, p, dtype=torch.bool)
    m[0, 0, max(i0, 0) : min(i1, p - 1) + 1, max(j0, 0) : min(j1, p - 1) + 1] = True
    return m


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("where", ["corner", "centre"])
def test_single_anchor_tau0_is_2k_minus_1_dilation(k: int, where: str) -> None:
    i, j = (0, 0) if where == "corner" else (8, 8)
    r = k - 1  # radius of the (2k-1) x (2k-1) window
    out = expand_mask(one_anchor(i, j), kernel_size=k, tau=0)
    assert torch.equal(out, box(i - r, i + r, j - r, j + r))
    # explicit counts: centre (2k-1)^2, corner k^2 (clipped)
    assert int(out.sum()) == ((2 * k - 1) ** 2 if where == "centre" else k * k)


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("where", [(0, 0), (8, 8), (15, 7)])
def test_single_anchor_tau1_keeps_only_the_anchor(k: int, where: tuple[int, int]) -> None:
    # F <= 1 everywhere: nothing is dense (F > 1), nothing sparse (0 < F < 1).
    m = one_anchor(*where)
    gen = torch.Generator().manual_seed(0)
    state_before = gen.get_state()
    out = expand_mask(m, kernel_size=k, tau=1, generator=gen)
    assert torch.equal(out, m)
    assert torch.equal(gen.get_state(), state_before), "tau = 1 must never draw random numbers"


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("where", [(0, 0), (8, 8)])
def test_single_anchor_tau2_flips_one_random_cell_per_sparse_position(k: int, where: tuple[int, int]) -> None:
    i, j = where
    m = one_anchor(i, j)
    out = expand_mask(m, kernel_size=k, tau=2, generator=torch.Generator().manual_seed(3))
    # Sparse set = the anchor's k x k window (F == 1 there); each flips one zero of M in its
    # own window, so everything stays within the (2k-1) window and the anchor stays.
    r = k - 1
    assert out[0, 0, i, j]
    assert not (out & ~box(i - r, i + r, j - r, j + r)).any()
    n_sparse = int(box(i - k // 2, i + k // 2, j - k // 2, j + k // 2).sum())
    assert 2 <= int(out.sum()) <= 1 + n_sparse
    # same seed, same mask; another seed usually differs
    again = expand_mask(m, kernel_size=k, tau=2, generator=torch.Generator().manual_seed(3))
    assert torch.equal(out, again)


def test_sparse_flip_is_forced_when_the_window_has_one_zero() -> None:
    # 3 x 3 grid, all anchors but the corner (2, 2): F at the centre is 8; with tau = 9 the
    # centre is sparse and its window's only zero is (2, 2), which must flip.
    m = torch.ones(1, 1, 3, 3, dtype=torch.bool)
    m[0, 0, 2, 2] = False
    out = expand_mask(m, kernel_size=3, tau=9, generator=torch.Generator().manual_seed(0))
    assert out.all()


def test_equality_is_in_neither_set() -> None:
    # Two anchors side by side: F == 2 at cells seeing both. With tau = 2: no dense (F > 2),
    # and sparse cells (F == 1) exist, so only random flips are added; with tau = 1, cells
    # with F == 2 are dense and their windows switch on.
    m = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    m[0, 0, 4, 3] = m[0, 0, 4, 4] = True
    f = density(m, 3)
    assert int(f.max()) == 2
    dense_tau1 = expand_mask(m, 3, tau=1)
    assert torch.equal(dense_tau1, m | dilate(f > 1, 3))
    assert int(dense_tau1.sum()) == 5 * 4  # rows 2..6, cols 2..5


def test_density_counts_by_hand() -> None:
    m = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    m[0, 0, 0, 0] = m[0, 0, 1, 1] = True
    f = density(m, 3)[0, 0]
    expected = torch.tensor([[2, 2, 1, 0], [2, 2, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]])
    assert torch.equal(f, expected)
    assert f.dtype == torch.int64


def test_kernel_one_is_the_identity() -> None:
    m = torch.rand(2, 2, 16, 16, generator=torch.Generator().manual_seed(0)) > 0.8
    assert torch.equal(expand_mask(m, 1, 0), m)


def test_views_and_batch_are_independent() -> None:
    g = torch.Generator().manual_seed(1)
    m = torch.rand(3, 2, 16, 16, generator=g) > 0.9
    full = expand_mask(m, 3, 0)
    for b in range(3):
        for v in range(2):
            assert torch.equal(full[b, v], expand_mask(m[b : b + 1, v : v + 1], 3, 0)[0, 0])


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(kernel_size=2), "kernel_size"),
        (dict(kernel_size=0), "kernel_size"),
        (dict(kernel_size=-3), "kernel_size"),
        (dict(kernel_size=3.0), "kernel_size"),
        (dict(tau=-1), "tau"),
        (dict(tau=float("nan")), "tau"),
    ],
)
def test_bad_parameters_name_the_field(kwargs: dict, field: str) -> None:
    m = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match=field) as info:
        expand_mask(m, **kwargs)
    assert repr(list(kwargs.values())[0]) in str(info.value) or "got" in str(info.value)


@pytest.mark.parametrize(
    "mask, match",
    [
        (torch.zeros(1, 4, 4, dtype=torch.bool), r"mask must have shape \(B, V, p, p\)"),
        (torch.zeros(1, 1, 4, 5, dtype=torch.bool), "square"),
        (torch.zeros(1, 1, 4, 4), "bool"),
    ],
)
def test_bad_masks(mask: torch.Tensor, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        expand_mask(mask)
    with pytest.raises(ValueError, match=match):
        density(mask, 3)
