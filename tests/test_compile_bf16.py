"""bfloat16 under compile (issue 18): the compiled bf16 forward stays within eager bf16's own
gap to float32.

The reading of "within tolerance" for bf16: the compiled graphs (inductor fuses and reorders
the bf16 arithmetic, so they round differently) may move the actions away from eager bf16, by
a gap of bf16's own size: the bf16 rounding budget of the forward (``bounds.bf16_rounding_rel_l2``:
one bf16 rounding per residual store on the path to the actions), which holds eager bf16's gap to
the float32 forward of the same weights too; the compiled forward keeps the same tokens.
Measured: on an AMD Zen 2 (no native bf16) compiled-vs-eager 0.011-0.015 against an eager gap of
0.014-0.022; on an AMD EPYC with AVX512-BF16 the eager gap is smaller (0.013, its kernels
accumulate in float32) and the compiled gap to float32 0.019: 1.5 times the eager gap, so a bound
taken as a multiple of the eager gap held on one CPU only. The budget is 0.031.
Inductor, so marked slow (CI's last pass): cold it compiles the towers, projector, head and
the layer runs (~100 s on 2 cores).
"""

from __future__ import annotations

import copy

import pytest
import torch

import team_vla

from bounds import bf16_rounding_rel_l2
from compile_helpers import BUCKETS, DEPTH, episode, queries, rel_l2, tiny_oft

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
    # two residual stores per block on the path: the towers' 2 blocks (compile_helpers' _tiny; DINOv2 and
    # SigLIP side by side), the backbone's DEPTH layers, the projector + head's 2: 2 * (2 + 4 + 2) = 16, 0.031
    budget = bf16_rounding_rel_l2(2 * (2 + DEPTH + 2))
    for r, e, c in zip(reference, eager, compiled):
        bf16_gap = rel_l2(e["actions"], r["actions"])
        assert 0 < bf16_gap <= budget  # bf16 rounding is visible, and within its budget (a wrong kernel: O(1))
        # compiled bf16 is another bf16 rounding of the same float32 function: within the same budget
        assert rel_l2(c["actions"], e["actions"]) <= budget
        assert rel_l2(c["actions"], r["actions"]) <= budget
        assert c["kept"] == e["kept"]
        assert c["seq"] == e["seq"]
