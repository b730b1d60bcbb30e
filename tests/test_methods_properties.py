"""Property-based tests of every method (TEAM included) in a real backbone loop: random
budgets, batch sizes, padding (prompt lengths per sample), views and grids. Nothing
crashes, the read-out survives, counts stay in range, and the trace is consistent."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from team_vla.compress.api import make_compressor
from team_vla.compress.base import SequenceState
from team_vla.compress.layout import Role, TokenLayout
from team_vla.models.prismatic.backbone import LlamaBackbone
from team_vla.models.prismatic.config import LlamaTextConfig

from methods_helpers import segments

DEPTH = 4
SETTINGS = settings(deadline=None)  # examples: the hypothesis profile (tests/conftest.py)


@pytest.fixture(scope="module")
def backbone() -> LlamaBackbone:
    torch.manual_seed(0)
    cfg = LlamaTextConfig.from_dict(
        {"hidden_size": 16, "intermediate_size": 24, "num_hidden_layers": DEPTH, "num_attention_heads": 2, "vocab_size": 8}
    )
    return LlamaBackbone(cfg).eval().requires_grad_(False)


@st.composite
def states(draw) -> SequenceState:
    b = draw(st.integers(1, 3))
    views = draw(st.integers(1, 3))
    grid = draw(st.integers(1, 5))
    actions = draw(st.integers(1, 4))
    rows = [segments(views, grid, draw(st.integers(0, 3)), draw(st.integers(1, 5)), actions) for _ in range(b)]
    layout = TokenLayout.from_segments(rows, grid)
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**31 - 1)))
    hidden = torch.randn(*layout.roles.shape, 16, generator=g) * draw(st.sampled_from([0.1, 1.0, 10.0]))
    hidden[layout.mask(Role.ACTION)] = 0.0  # OFT's zero action placeholders
    hidden = hidden * layout.valid[..., None]
    pos = torch.arange(layout.seq_len).expand_as(layout.roles) * layout.valid
    return SequenceState(hidden, pos, layout)


def options_for(method: str, draw, n_visual: int) -> dict:
    keep = draw(st.integers(1, n_visual + 3))
    layer = st.integers(0, DEPTH - 2)
    if method in ("random", "uniform"):
        return {"keep": keep, **({"seed": draw(st.integers(0, 99))} if method == "random" else {})}
    if method == "fastv":
        return {"keep": keep, "score_layer": draw(layer), "query": draw(st.sampled_from(["prefill", "last", "prompt", "instruction", "action"])),
                "per_view": draw(st.booleans())}
    if method == "sparsevlm":
        layers = tuple(sorted(draw(st.sets(layer, min_size=1, max_size=3))))
        fracs = tuple(sorted((draw(st.floats(0.01, 1.0)) for _ in layers), reverse=True))
        schedule = draw(st.sampled_from(["fixed", "rank"]))
        return {"layers": layers, "fractions": fracs, "schedule": schedule, "recycle": draw(st.booleans()),
                "positions": draw(st.sampled_from(["reindex", "original"])),
                "rater_tokens": draw(st.sampled_from(["prompt", "instruction"])),
                **({"keep": keep} if schedule == "fixed" and draw(st.booleans()) else {}),
                **({"rank_scale": draw(st.floats(0.0, 20.0)), "rank_bias": draw(st.floats(-5.0, 5.0))} if schedule == "rank" else {})}
    if method == "efficientvla":
        score = draw(layer)
        skips = tuple(sorted(draw(st.sets(st.integers(0, DEPTH - 1).filter(lambda s: s != score), max_size=2))))
        return {"keep": keep, "key_tokens": draw(st.integers(0, keep)), "alpha": draw(st.floats(0.0, 1.0)),
                "score_layer": score, "skip_layers": skips, "diversity": draw(st.sampled_from(["greedy", "one_shot"])),
                "query": draw(st.sampled_from(["instruction", "prompt", "action"]))}
    if method == "tome":
        return {"r": draw(st.integers(0, n_visual)), "prop_attn": draw(st.booleans())}
    if method == "team":
        return {"context_ratio": draw(st.floats(0.0, 1.0)), "merge_budget": draw(st.one_of(st.none(), st.integers(1, n_visual + 3))),
                "kernel_size": draw(st.sampled_from([1, 3, 5])), "tau": draw(st.sampled_from([0, 1, 2, 3])),
                "merge_layer": draw(st.integers(0, DEPTH - 1)), "anchor_scope": draw(st.sampled_from(["per_view", "joint"])),
                "merge_mode": draw(st.sampled_from(["merge", "prune"])), "seed": draw(st.integers(0, 99))}
    raise AssertionError(method)


def expected_visual(method: str, opts: dict, state: SequenceState) -> int | None:
    """The exact visual count at the end, where the method fixes it."""
    lay = state.layout
    n = int(lay.count(Role.VISUAL)[0])
    keep = opts.get("keep")
    if method in ("random", "uniform"):
        return min(keep, n)
    if method == "fastv":
        if keep >= n:
            return n
        if not opts["per_view"]:
            return keep
        base, extra = divmod(keep, lay.num_views)
        return sum(min(base + (1 if v < extra else 0), lay.grid**2) for v in range(lay.num_views))
    if method == "efficientvla":
        return min(keep, n)
    if method == "tome":
        left = n
        for _ in range(DEPTH):  # every layer merges before its MLP
            left -= min(opts["r"], left // 2)
        return left
    return None


@pytest.mark.parametrize("method", ["random", "uniform", "fastv", "sparsevlm", "efficientvla", "tome", "team"])
@SETTINGS
@given(data=st.data())
def test_every_method_keeps_the_contract(backbone: LlamaBackbone, method: str, data) -> None:
    state = data.draw(states())
    n_visual = int(state.layout.count(Role.VISUAL)[0])
    opts = options_for(method, data.draw, n_visual)
    compressor = make_compressor(method, **opts)
    compressor.check_model(DEPTH)
    compressor.reset()
    with torch.no_grad(), _ignore_team_fallback_warning():
        out = backbone(state, compressor)
    lay_in, lay = state.layout, out.layout
    b = lay_in.batch_size
    assert lay.batch_size == b and out.hidden.shape[:2] == lay.roles.shape
    assert torch.isfinite(out.hidden[lay.valid]).all()
    # the read-out survives: same count, same roles, in order, never removed or merged
    assert lay.readout.sum(dim=1).tolist() == lay_in.readout.sum(dim=1).tolist()
    for i in range(b):
        assert lay.roles[i][lay.readout[i]].tolist() == lay_in.roles[i][lay_in.readout[i]].tolist()
    # non-visual tokens are all kept
    for role in (Role.BOS, Role.PROPRIO, Role.TEMPLATE, Role.INSTRUCTION, Role.ACTION, Role.STOP):
        assert lay.count(role).tolist() == lay_in.count(role).tolist()
    visual = lay.count(Role.VISUAL)
    assert bool((visual >= 1).all()), visual
    stats = compressor.stats.resolve()
    assert len(stats.seq_len_per_layer) == DEPTH and all(len(row) == b for row in stats.seq_len_per_layer)
    full = lay_in.lengths().tolist()
    for row in stats.seq_len_per_layer:
        assert all(0 <= n <= f for n, f in zip(row, full))
    # never more visual tokens than came in (SparseVLM's recycled tokens replace deleted ones)
    assert bool((visual <= n_visual).all())
    expected = expected_visual(method, opts, state)
    if expected is not None:
        assert visual.tolist() == [expected] * b, (opts, visual.tolist(), expected)
    if method == "team" and opts["merge_budget"] is not None:
        assert bool((visual <= opts["merge_budget"]).all())
    if method == "efficientvla":
        for layer in opts["skip_layers"]:
            assert stats.seq_len_per_layer[layer] == [0] * b


class _ignore_team_fallback_warning:
    """TEAM warns when it would keep nothing and falls back; that is allowed here."""

    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)
