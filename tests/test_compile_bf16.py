"""bfloat16 under compile (issue 18): the compiled bf16 forward stays within eager bf16's own
gap to float32.

The reading of "within tolerance" for bf16: the compiled graphs (inductor fuses and reorders
the bf16 arithmetic, so they round differently) may move the actions away from eager bf16, by
a gap of bf16's own size: at most 1.5 times eager bf16's own gap to the float32 forward of the
same weights (measured on an AMD Zen 2, tiny OFT: 0.70-0.93 times, rel. L2 0.011-0.015
against 0.014-0.022; the margin leaves room for another CPU's bf16 kernels); the compiled
forward also stays as close to float32 as that, and keeps the same tokens.
Inductor, so marked slow (CI's last pass): cold it compiles the towers, projector, head and
the layer runs (~100 s on 2 cores).
"""

from __future__ import annotations

import copy

import pytest
import torch

import team_vla

from compile_helpers import BUCKETS, episode, queries, rel_l2, tiny_oft

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


@pytest.mark.parametrize("name", ["none", "team"])
def test_compiled_bfloat16_stays_within_eager_bfloat16s_gap_to_float32(name: str) -> None:
    f32 = tiny_oft()
    bf16 = team_vla.compile(copy.deepcopy(f32).to(torch.bfloat16), buckets=BUCKETS)
    assert bf16.dtype == torch.bfloat16 and bf16.compile_mode == "default"
    inputs = queries(f32, 2)
    reference = episode(f32, name, inputs, compiled=False)
    eager = episode(bf16, name, inputs, compiled=False)
    compiled = episode(bf16, name, inputs, compiled=True)
    assert bf16._graphs.met, "the compiled episode ran no layer run through a graph"
    for r, e, c in zip(reference, eager, compiled):
        bf16_gap = rel_l2(e["actions"], r["actions"])
        # bf16 stores every activation to 2**-9 relative: a few such roundings per layer over 4 layers and
        # the head give percents (0.014-0.022 measured); 0.1 leaves room, a wrong kernel gives O(1)
        assert 0 < bf16_gap < 0.1  # bf16 rounding is visible, and small
        # compiled bf16 is another bf16 rounding of the same float32 function: its gap is eager bf16's own
        # size (two independent roundings of one size differ by up to sqrt(2) of it: 1.5)
        assert rel_l2(c["actions"], e["actions"]) <= 1.5 * bf16_gap
        assert rel_l2(c["actions"], r["actions"]) <= 1.5 * bf16_gap
        assert c["kept"] == e["kept"]
        assert c["seq"] == e["seq"]
