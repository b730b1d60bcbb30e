"""The tower merge against ToMe's ``tome/merge.py`` rules on constructed keys (hand-checkable
cases and a rule-by-rule reference written here from the rules), proportional attention,
the source map, ToMeSD's grid partition, and ``parse_r``'s schedules."""

from __future__ import annotations

import math

import pytest
import torch

from team_vla.compress.towers import TowerMethod, TowerState, run_tower
from team_vla.methods.tower_tome import TowerToMe, TowerToMeOptions, parse_r
from team_vla.methods.tower_tomesd import TowerToMeSD, TowerToMeSDOptions
from team_vla.ops.bipartite import apply_matching, bipartite_soft_matching, grid_dst_matching, slot_map

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ------------------------------------------------------------------ a reference from the rules
def reference_merge(metric: list[list[float]], x: list[list[float]], sizes: list[float], r: int, protected: int):
    """One sample, plain Python, ``tome/merge.py`` read line by line: A = even, B = odd
    (L51); cosine (L50-52); class/distill rows/columns -inf (L54-57, here: the first
    ``protected`` slots); best B per A, first index on ties (L59); A ranked by best match,
    descending, lower index first on ties (L60); r capped at (N - protected) // 2 (L44);
    size-weighted mean (merge_wavg L210-224); order [unm, dst] with unm re-sorted by index
    when there is a protected token (L66-68, L80), cls + distill as L78."""
    n = len(metric)

    def cos(i: int, j: int) -> float:
        dot = sum(a * b for a, b in zip(metric[i], metric[j]))
        return dot / math.sqrt(sum(a * a for a in metric[i])) / math.sqrt(sum(b * b for b in metric[j]))

    a_set, b_set = list(range(0, n, 2)), list(range(1, n, 2))
    r = min(r, (n - protected) // 2)
    best, partner = {}, {}
    for a in a_set:
        cands = [(cos(a, b) if b >= protected and a >= protected else -math.inf, b) for b in b_set]
        top = max(c for c, _ in cands)
        best[a], partner[a] = top, next(b for c, b in cands if c == top)
    ranked = sorted(a_set, key=lambda a: (-best[a], a))
    src = ranked[:r]
    unm = ranked[r:]
    if protected:
        unm = sorted(unm)
    out_x = {i: list(v) for i, v in enumerate(x)}
    out_s = dict(enumerate(sizes))
    for d in b_set:
        group = [d] + [s for s in src if partner[s] == d]
        total = sum(sizes[g] for g in group)
        if len(group) > 1:
            out_x[d] = [sum(sizes[g] * x[g][k] for g in group) / total for k in range(len(x[0]))]
            out_s[d] = total
    if protected >= 2:  # cls + distill (L77-78)
        order = [unm[0], b_set[0]] + unm[1:] + b_set[1:]
    else:
        order = unm + b_set
    return [src, [partner[s] for s in src], order, [out_x[i] for i in order], [out_s[i] for i in order]]


def _tensors(metric, x, sizes):
    return (torch.tensor([metric], dtype=torch.float32), torch.tensor([x], dtype=torch.float32),
            torch.tensor([sizes], dtype=torch.float32))


# six tokens: A = 0, 2, 4; B = 1, 3, 5. Best matches: 0 -> 1 (1/sqrt(1.01) = 0.9950), 2 -> 3
# (1/sqrt(1.04) = 0.9806), 4 -> 3 (1.2/sqrt(2 * 1.04) = 0.8321, above 4 -> 1: 1.1/sqrt(2 * 1.01) = 0.7740)
HAND_METRIC = [[1, 0], [1, 0.1], [0, 1], [0.2, 1], [1, 1], [-1, 0]]
HAND_X = [[0.0], [1.0], [2.0], [3.0], [4.0], [5.0]]
HAND_SIZES = [1.0, 2.0, 1.0, 3.0, 1.0, 1.0]


def test_hand_case_no_prefix() -> None:
    """r = 2: the two best edges 0 -> 1 (0.995) and 2 -> 3 (0.981) merge; 4 (-> 3, 0.832) stays.
    x1 = (2 * 1 + 1 * 0) / 3, x3 = (3 * 3 + 1 * 2) / 4; order [unmerged A, all B] = [4, 1, 3, 5]."""
    metric, x, sizes = _tensors(HAND_METRIC, HAND_X, HAND_SIZES)
    m = bipartite_soft_matching(metric, 2)
    assert m.src.tolist() == [[0, 2]] and m.dst.tolist() == [[1, 3]] and m.order.tolist() == [[4, 1, 3, 5]]
    merged, new_sizes = apply_matching(x, sizes, m)
    torch.testing.assert_close(merged[0, :, 0], torch.tensor([4.0, 2 / 3, 11 / 4, 5.0]), rtol=0, atol=1e-7)
    assert new_sizes.tolist() == [[1.0, 3.0, 4.0, 1.0]]
    assert slot_map(m, 6).tolist() == [[1, 1, 2, 2, 0, 3]]


def test_hand_case_class_token_is_never_merged() -> None:
    """class_token (L54-55): slot 0's row is -inf, so r = 2 takes 2 -> 3 and 4 -> 3; the unmerged
    A (only 0) re-sorted, order [0, 1, 3, 5]; r is capped at (6 - 1) // 2 = 2."""
    metric, x, sizes = _tensors(HAND_METRIC, HAND_X, HAND_SIZES)
    m = bipartite_soft_matching(metric, 5, protected=1)
    assert m.r == 2
    assert m.src.tolist() == [[2, 4]] and m.dst.tolist() == [[3, 3]] and m.order.tolist() == [[0, 1, 3, 5]]
    merged, new_sizes = apply_matching(x, sizes, m)
    torch.testing.assert_close(merged[0, :, 0], torch.tensor([0.0, 1.0, (3 * 3 + 2 + 4) / 5, 5.0]), rtol=0, atol=1e-6)
    assert new_sizes.tolist() == [[1.0, 2.0, 5.0, 1.0]]


@pytest.mark.parametrize("protected", [0, 1, 2])
@pytest.mark.parametrize("seed", range(4))
def test_matching_equals_the_reference_rules(protected: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    n, c, d = 11 + seed, 4, 3
    metric = torch.randn(n, c, generator=g)
    x = torch.randn(n, d, generator=g)
    sizes = torch.randint(1, 4, (n,), generator=g).float()
    for r in (1, 3, 20):
        src, dst, order, want_x, want_s = reference_merge(metric.tolist(), x.tolist(), sizes.tolist(), r, protected)
        m = bipartite_soft_matching(metric[None], r, protected)
        assert m.src[0].tolist() == src and m.dst[0].tolist() == dst and m.order[0].tolist() == order
        got_x, got_s = apply_matching(x[None], sizes[None], m)
        torch.testing.assert_close(got_x[0], torch.tensor(want_x), rtol=1e-6, atol=1e-6)
        assert got_s[0].tolist() == want_s


def test_registers_stay_first_and_whole() -> None:
    """Five prefix tokens (CLS + 4 registers): none merges or receives; they lead the order."""
    g = torch.Generator().manual_seed(0)
    metric = torch.randn(2, 25, 8, generator=g)
    metric[:, :5] = metric[:, 5:10]  # prefix keys equal to patch keys: the best matches, were they allowed
    m = bipartite_soft_matching(metric, 10, protected=5)
    assert m.r == 10
    assert m.order[:, :5].tolist() == [[0, 1, 2, 3, 4]] * 2
    assert bool((m.src >= 5).all()) and bool((m.dst >= 5).all())


def test_ties_keep_the_lower_slot() -> None:
    metric = torch.ones(1, 8, 2)  # every cosine is 1
    m = bipartite_soft_matching(metric, 2)
    assert m.src.tolist() == [[0, 2]] and m.dst.tolist() == [[1, 1]]


# ------------------------------------------------------------------ proportional attention
def _timm_block(dim: int = 16, heads: int = 2):
    from timm.models.vision_transformer import Block

    torch.manual_seed(0)
    return Block(dim, heads, qkv_bias=True).eval()


def test_proportional_attention_is_logits_plus_log_size() -> None:
    """timm.py L82-88: softmax(q k^T * scale + log(size)) v, against our branch with the bias."""
    from team_vla.models.prismatic.tower_blocks import TimmTowerBlocks

    tower = torch.nn.Module()
    tower.blocks = torch.nn.ModuleList([_timm_block()])
    blocks = TimmTowerBlocks(tower)
    blk = tower.blocks[0]
    h = torch.randn(2, 7, 16)
    sizes = torch.tensor([[1, 2, 3, 1, 1, 4, 1], [2, 1, 1, 1, 5, 1, 1]], dtype=torch.float32)
    out, keys = blocks.attention(0, h, sizes.log())
    qkv = blk.attn.qkv(h).reshape(2, 7, 3, 2, 8).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    attn = ((q @ k.transpose(-2, -1)) * blk.attn.scale + sizes.log()[:, None, None, :]).softmax(-1)
    want = blk.attn.proj((attn @ v).transpose(1, 2).reshape(2, 7, 16))
    torch.testing.assert_close(out, want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(keys, k.mean(1), rtol=0, atol=0)


def test_proportional_attention_over_a_merged_duplicate_equals_the_full_set() -> None:
    """Why ToMe biases by log(size): a token of size 2 standing for two identical tokens draws
    the attention the two drew, so the other tokens' outputs are unchanged."""
    from team_vla.models.prismatic.tower_blocks import TimmTowerBlocks

    tower = torch.nn.Module()
    tower.blocks = torch.nn.ModuleList([_timm_block()])
    blocks = TimmTowerBlocks(tower)
    h = torch.randn(1, 5, 16)
    full = torch.cat([h, h[:, 2:3]], dim=1)  # token 2 twice
    out_full, _ = blocks.attention(0, full, None)
    out_merged, _ = blocks.attention(0, h, torch.tensor([[1.0, 1.0, 2.0, 1.0, 1.0]]).log())
    torch.testing.assert_close(out_merged, out_full[:, :5], rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ the loop and the source map
class LinearBlocks:
    """Toy tower blocks (random linear attention/MLP branches) to drive run_tower."""

    def __init__(self, num_blocks: int, dim: int, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.w = [torch.randn(dim, dim, generator=g) / dim for _ in range(3 * num_blocks)]
        self.n = num_blocks
        self.biases: list[Tensor | None] = []

    @property
    def num_blocks(self) -> int:
        return self.n

    def block(self, i, x):
        x = x + self.attention(i, self.norm1(i, x), None)[0]
        return x + self.mlp(i, self.norm2(i, x))

    def norm1(self, i, x):
        return torch.nn.functional.layer_norm(x, x.shape[-1:])

    def norm2(self, i, x):
        return torch.nn.functional.layer_norm(x, x.shape[-1:])

    def attention(self, i, h, key_bias):
        self.biases.append(key_bias)
        keys = h @ self.w[3 * i + 2]
        attn = (h @ keys.transpose(1, 2) + (0 if key_bias is None else key_bias[:, None, :])).softmax(-1)
        return attn @ (h @ self.w[3 * i]), keys

    def mlp(self, i, h):
        return torch.tanh(h @ self.w[3 * i + 1])


Tensor = torch.Tensor


class Capture(TowerToMe):
    """ToMe that keeps its merged tokens and sizes at the tower's end (before the unmerge)."""

    def end(self, state: TowerState) -> Tensor:
        self.final = (state.hidden.clone(), None if state.sizes is None else state.sizes.clone())
        return super().end(state)


def test_unmerged_output_is_the_source_map_applied_to_the_merged_tokens() -> None:
    """ToMe's merge_source (L227-239) tracks a 0/1 (N', N0) matrix by amax-merging the identity
    with every step's merge; here that matrix is built from the steps' matchings and the tower's
    output must equal it applied to the merged tokens (each original token: its group's feature),
    and the group sizes must be its row sums."""
    prefix, grid, dim = 1, (4, 4), 8
    blocks = LinearBlocks(3, dim)
    method = Capture(TowerToMeOptions(r=[3, 2, 4]))
    x = torch.randn(2, prefix + 16, dim)
    out = run_tower(x, method, blocks, prefix, grid, "t")
    merged, sizes = method.final
    source = method.groups["t"]  # (B, N0) slot of every original token
    dense = torch.zeros(2, merged.shape[1], prefix + 16)
    dense.scatter_(1, source[:, None, :], 1.0)  # source[b, j, i] = 1 iff token i is in group j
    torch.testing.assert_close(out, dense.transpose(1, 2) @ merged, rtol=0, atol=0)
    assert dense.sum(dim=2).tolist() == sizes.tolist()
    assert merged.shape[1] == 17 - 3 - 2 - 4
    assert source[:, 0].tolist() == [0, 0]  # the class token is its own group, in front


def test_steps_equal_repeated_reference_merges() -> None:
    """Three blocks of ToMe through run_tower equal the reference rule applied per block to the
    same keys (each block's keys from the toy branch), sizes carried, the bias log(size)."""
    prefix, grid, dim = 1, (3, 4), 6
    blocks = LinearBlocks(3, dim, seed=1)
    schedule = [2, 3, 1]
    method = Capture(TowerToMeOptions(r=schedule))
    x = torch.randn(1, prefix + 12, dim)
    run_tower(x, method, blocks, prefix, grid, "t")
    # replay: the same maths with the reference merge
    ref = LinearBlocks(3, dim, seed=1)
    h, sizes = x.clone(), [1.0] * 13
    for i, r in enumerate(schedule):
        bias = None if i == 0 else torch.tensor([sizes]).log()
        out, keys = ref.attention(i, ref.norm1(i, h), bias)
        h = h + out
        _, _, _, mx, sizes = reference_merge(keys[0].tolist(), h[0].tolist(), sizes, r, prefix)
        h = torch.tensor([mx])
        h = h + ref.mlp(i, ref.norm2(i, h))
    torch.testing.assert_close(method.final[0], h, rtol=1e-5, atol=1e-5)
    assert method.final[1][0].tolist() == sizes
    assert method.stats.as_dict()["t"] == {"attn": [13, 11, 8], "mlp": [11, 8, 7]}
    assert [(a, m) for a, m in method.lengths(3, prefix, grid)] == [(13, 11), (11, 8), (8, 7)]


def test_identity_method_runs_the_stock_blocks() -> None:
    blocks = LinearBlocks(2, 4)
    x = torch.randn(1, 9, 4)
    want = blocks.block(1, blocks.block(0, x))
    assert torch.equal(run_tower(x, TowerMethod(), blocks, 0, (3, 3), "t"), want)
    assert torch.equal(run_tower(x, TowerToMe(TowerToMeOptions(r=0)), blocks, 0, (3, 3), "t"), want)


# ------------------------------------------------------------------ schedules (tome/utils.py L80-105)
def test_parse_r_rules() -> None:
    assert parse_r(4, 8) == [8, 8, 8, 8]
    assert parse_r(5, (8, -1.0)) == [16, 12, 8, 4, 0]  # decreasing: min = int(8 * 2), max = 2 * 8 - 16
    assert parse_r(5, (8, 1.0)) == [0, 4, 8, 12, 16]
    assert parse_r(3, (5, 0.5)) == [2, 5, 8]  # min = int(2.5) = 2, max = 2 * 5 - 2 = 8, step 3
    assert parse_r(4, [3, 1]) == [3, 1, 0, 0]  # a list is zero-padded
    assert TowerToMeOptions(r=8, inflection=-1.0).schedule(5) == parse_r(5, (8, -1.0))
    assert TowerToMeOptions(r=[1, 2]).schedule(3) == [1, 2, 0]
    assert TowerToMeOptions(r=(1, 2, 3)).schedule(3) == [1, 2, 3]  # the command line's lists: a tuple, not 2 long


@pytest.mark.parametrize(
    "options, match",
    [({"r": -1}, "r must be an integer >= 0"), ({"r": (4, 2.0)}, r"inflection\) must be a number in \[-1.0, 1.0\]"),
     ({"r": [1, -2]}, r"r\[1\] must be an integer >= 0"), ({"inflection": 3}, "inflection must be")],
)
def test_bad_tome_options_name_the_field(options: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TowerToMeOptions(**options)


# ------------------------------------------------------------------ ToMeSD (tomesd/merge.py L20-124)
def test_tomesd_grid_partition_hand_case() -> None:
    """4 x 4 grid, stride 2, top-left destinations (no_rand): dst = 0, 2, 8, 10 (raster), the
    other 12 are sources; each picks its most similar destination; r best merge."""
    metric = torch.zeros(1, 16, 4)
    for t in range(16):
        y, x = divmod(t, 4)
        metric[0, t, 2 * (y // 2) + (x // 2)] = 1.0  # cosine 1 inside a cell, 0 across
    metric[0, 5] = torch.tensor([1.0, 0.0, 0.0, 0.1])  # cell 0, slightly off
    m = grid_dst_matching(metric, (4, 4), (2, 2), 11)
    assert sorted(m.order[0, -4:].tolist()) == [0, 2, 8, 10]
    partner = dict(zip(m.src[0].tolist(), m.dst[0].tolist()))
    assert all(partner[s] == {0: 0, 1: 2, 2: 8, 3: 10}[2 * ((s // 4) // 2) + (s % 4) // 2] for s in partner)
    assert 5 not in partner  # the one with the worst best match (0.995 < 1) stays unmerged


def test_tomesd_merges_and_unmerges_around_the_branch() -> None:
    """merge_attn: attention runs on N - r tokens, its output is copied back to every source
    (tomesd unmerge L109-124); the residual keeps all N; nothing to unmerge at the end."""
    blocks = LinearBlocks(2, 8)
    method = TowerToMeSD(TowerToMeSDOptions(ratio=0.5, use_rand=False))
    x = torch.randn(3, 1 + 16, 8)
    out = run_tower(x, method, blocks, 1, (4, 4), "t")
    assert out.shape == x.shape
    assert method.stats.as_dict()["t"] == {"attn": [9, 9], "mlp": [17, 17]}
    assert method.lengths(2, 1, (4, 4)) == [(9, 17), (9, 17)]
    assert all(b is None for b in blocks.biases)


def test_tomesd_random_cells_are_seeded_per_call() -> None:
    blocks = LinearBlocks(2, 8)
    x = torch.randn(2, 16, 8)
    a = run_tower(x, TowerToMeSD(TowerToMeSDOptions(seed=3)), blocks, 0, (4, 4), "t")
    b = run_tower(x, TowerToMeSD(TowerToMeSDOptions(seed=3)), blocks, 0, (4, 4), "t")
    singles = torch.cat([run_tower(x[i : i + 1], TowerToMeSD(TowerToMeSDOptions(seed=3)), blocks, 0, (4, 4), "t")
                         for i in range(2)])
    assert torch.equal(a, b)
    torch.testing.assert_close(a, singles, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=r"ratio must be a number in \[0.0, 0.75\]"):
        TowerToMeSDOptions(ratio=0.8)
