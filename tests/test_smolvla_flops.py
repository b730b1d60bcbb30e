"""SmolVLA FLOPs: the closed forms equal ``FlopCounterMode`` over the model's own code on the meta
device at full size (tower, connector, prefix, expert steps), and on a real tiny call priced
from its own trace."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from team_vla.flops.smolvla import (smolvla_analytic_flops, smolvla_counted_flops, smolvla_meta_model,
                                    smolvla_trace_flops)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FULL = [177] * 16  # 2 x 64 visual + 48 text + 1 state (max_length padding kept)
TEAM_LIKE = [96] * 8 + [69] * 8  # the text padding dropped (148), a stage-1 cut, M = 20 from layer 8


@pytest.fixture(scope="module")
def full():
    return smolvla_meta_model()


@pytest.mark.parametrize("views, seq, mlp", [
    (2, FULL, None),
    (2, TEAM_LIKE, [96] * 5 + [0] + [96] * 2 + [69] * 7 + [0]),  # a skipped layer: K/V only
    (3, [211] * 16, None),  # smolvla_base's three cameras, "longest" padding
])
def test_smolvla_analytic_equals_counted_on_meta_at_full_size(full, views: int, seq: list[int], mlp) -> None:
    if views > full.config.num_views:
        cams = tuple(f"observation.images.image{i or ''}" for i in range(views))
        full = smolvla_meta_model(full.config.with_(cameras=cams))
    a = smolvla_analytic_flops(full.config, views, seq, None, mlp)
    c = smolvla_counted_flops(full, views, seq, mlp)
    for stage in ("vision", "projector", "proprio", "head"):
        assert getattr(a, stage) == getattr(c, stage), stage
    assert a.backbone_layers == c.backbone_layers
    assert a.total == c.total


def test_smolvla_cost_split_at_full_size(full) -> None:
    """The tower is ~71 % of a LIBERO query (``smolvla.md`` section 4); the last layer costs K/V only."""
    f = smolvla_analytic_flops(full.config, 2, FULL)
    t = full.config.text
    assert 0.70 < f.vision / f.total < 0.74
    assert f.backbone_layers[-1] == 2.0 * 177 * 2 * t.width * t.num_kv_heads * t.head_dim
    team = smolvla_analytic_flops(full.config, 2, TEAM_LIKE)
    assert team.vision == f.vision and team.head < f.head and team.backbone < f.backbone / 1.8
    with pytest.raises(ValueError, match="16 entries"):
        smolvla_analytic_flops(full.config, 2, FULL[:-1])
    with pytest.raises(ValueError, match="views must be"):
        smolvla_analytic_flops(full.config, 3, FULL)


@pytest.mark.parametrize("method", [None, "uniform"])
def test_smolvla_real_tiny_call_counts_what_its_trace_prices(method) -> None:
    """FlopCounterMode over a whole ``predict_action`` == the closed forms at the lengths that
    call recorded (uniform sampling adds no matmul of its own). SDPA runs its math backend:
    the fused CPU kernel is not registered with FlopCounterMode."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    import team_vla
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

    model = SmolVLA.random(SmolVLAConfig.tiny(num_steps=2), seed=0)
    if method is not None:
        team_vla.compress(model, method, keep=49)
    frames = [np.full((360, 360, 3), 40, np.uint8), np.full((360, 360, 3), 200, np.uint8)]
    counter = FlopCounterMode(display=False)
    with sdpa_kernel(SDPBackend.MATH), counter:
        model.predict_action(frames, "put the bowl on the plate", np.zeros(8), generator=torch.Generator().manual_seed(0))
    s = model.last_stats
    priced = smolvla_trace_flops(model, s.seq_len_per_layer, kv_len_per_layer=s.kv_len_per_layer,
                                 mlp_len_per_layer=s.mlp_len_per_layer)
    assert priced.total == pytest.approx(float(counter.get_total_flops()), rel=1e-12)
    if method is not None:
        assert s.seq_len_per_layer[0][0] == 49 + 7 + 1  # 49 kept visual, 6 task words + newline, state
