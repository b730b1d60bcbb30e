"""pi0 / pi0.5 FLOPs: the closed forms equal ``FlopCounterMode`` (on the meta device at full
size, and on a real tiny call with its own trace), ``trace_flops`` prices a pi0 model, and a
pi0 run's report gets its FLOPs % from its measured per-layer lengths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from team_vla.flops.oft import team_method_flops, trace_flops
from team_vla.flops.pi0 import pi0_analytic_flops, pi0_counted_flops, pi0_meta_model, pi0_trace_flops
from team_vla.flops.projection import pi0_flops_percent, pi0_full_model, run_depth_of
from team_vla.families import PolicySpec, build_policy
from team_vla.eval.protocol import PolicyInput
from team_vla.eval.report import format_report, summarize
from team_vla.eval.store import ResultStore, RunSpec
from team_vla.models.pi0 import Pi0, Pi0Config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FULL = [527] * 18
TEAM_LIKE = [211] * 9 + [95] * 9  # stage-1 cut, merge at layer 9
TOME_MLP = [527 - 8 * i for i in range(17)] + [0]  # merges before each MLP; the last layer K/V only


@pytest.mark.parametrize("family, views, seq, mlp", [
    ("pi0", 3, [816] * 18, None),  # openpi's layout: every slot computed
    ("pi0", 2, TEAM_LIKE, [211] * 5 + [0] + [211] * 3 + [95] * 8 + [0]),  # a skipped layer: K/V only
    ("pi05", 2, [527] * 18, TOME_MLP),  # merges before each MLP
])
def test_analytic_equals_counted_on_meta_at_full_size(family: str, views: int, seq: list[int], mlp) -> None:
    model = pi0_full_model(family)
    a = pi0_analytic_flops(model.config, views, seq, None, mlp)
    c = pi0_counted_flops(model, views, seq, mlp)
    for stage in ("vision", "projector", "head"):
        assert getattr(a, stage) == getattr(c, stage), stage
    assert a.backbone_layers == c.backbone_layers
    assert a.total == c.total


def test_shape_facts() -> None:
    """The last prefix layer computes only K/V; the expert's steps read the compressed keys."""
    model = pi0_full_model("pi0")
    full = pi0_analytic_flops(model.config, 2, FULL)
    team = pi0_analytic_flops(model.config, 2, TEAM_LIKE)
    g = model.config.vlm
    assert full.backbone_layers[-1] == 2.0 * 527 * 2 * g.width * g.num_kv_heads * g.head_dim
    assert team.vision == full.vision and team.head < full.head and team.backbone < full.backbone / 2
    assert pi0_analytic_flops(model.config, 3, [816] * 18).vision == 1.5 * full.vision
    with pytest.raises(ValueError, match="18 entries"):
        pi0_analytic_flops(model.config, 2, [527] * 17)
    with pytest.raises(ValueError, match="more MLP tokens than"):
        pi0_analytic_flops(model.config, 2, TEAM_LIKE, None, FULL)
    with pytest.raises(ValueError, match="views must be"):
        pi0_analytic_flops(model.config, 4, FULL)


@pytest.mark.parametrize("pi05, method", [(False, None), (True, "uniform")])
def test_a_real_tiny_call_counts_what_its_trace_prices(pi05: bool, method: str | None) -> None:
    """FlopCounterMode over a whole ``predict_action`` on the CPU == the closed forms at the
    lengths that call recorded (a method whose selection adds no matmul: uniform sampling;
    FastV's and ToMe's own scoring products are theirs, not the model's). SDPA runs its math
    backend here: the fused CPU kernel is not registered with FlopCounterMode (it would count
    no attention at all)."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    import team_vla
    from team_vla.compress.api import make_options

    model = Pi0.random(Pi0Config.tiny(pi05=pi05), seed=0)
    if method is not None:
        opts = make_options(method)
        team_vla.compress(model, opts.fit_to_depth(18) if hasattr(opts, "fit_to_depth") else opts)
    frames = [np.full((256, 256, 3), 40, np.uint8), np.full((256, 256, 3), 200, np.uint8)]
    counter = FlopCounterMode(display=False)
    with sdpa_kernel(SDPBackend.MATH), counter:
        model.predict_action(frames, "put the bowl on the plate", np.zeros(8), generator=torch.Generator().manual_seed(0))
    s = model.last_stats
    priced = trace_flops(model, s.seq_len_per_layer, kv_len_per_layer=s.kv_len_per_layer,
                         mlp_len_per_layer=s.mlp_len_per_layer)
    assert priced.total == pytest.approx(float(counter.get_total_flops()), rel=1e-12)
    if method is not None:  # fewer visual tokens than the 512 of the two views
        from team_vla.eval.policy import kept_tokens

        full_len = s.seq_len_per_layer[0][0] - int(kept_tokens(s)[0]) + 512
        assert priced.total < trace_flops(model, [full_len] * 18).total


def test_a_pi0_runs_report_shows_its_flops_percent(tmp_path: Path) -> None:
    policy = build_policy(PolicySpec(suite="libero_goal", random_model="pi0-tiny", method="team"))
    rng = np.random.default_rng(0)
    frame = lambda: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # noqa: E731
    q = policy.query(PolicyInput(frame(), frame(), rng.normal(size=8)), "open the middle drawer of the cabinet")
    assert run_depth_of(policy.info.model_id) is None  # not priced as the 7B
    db = tmp_path / "pi0.sqlite"
    with ResultStore(db) as store:
        run = RunSpec("libero_goal", "team", policy.info.config, policy.info.model_id, 8, 7)
        store.ensure_run(run, "test")
        store.mark_started(run, task_id=0, task_name="t", instruction="open it", trial=0, seed=1, version="test")
        store.mark_finished(run.key, task_id=0, trial=0, success=False, steps=8, latencies_ms=[q.latency_ms],
                            kept_stage1=[q.kept_stage1], kept_stage2=[q.kept_stage2], layer_lengths=[q.layer_lengths],
                            visual_in=[q.visual_in])
    with ResultStore(db, readonly=True) as store:
        summary = summarize(store)
    (row,) = summary["runs"]
    seq, kv, mlp = (list(x) for x in q.layer_lengths)
    model = pi0_full_model("pi0")
    full = pi0_trace_flops(model, [seq[0] - int(q.kept_stage1) + 512] * 18).total
    ours = pi0_trace_flops(model, seq, kv_len_per_layer=kv, mlp_len_per_layer=mlp)
    text = seq[0] - int(q.kept_stage1) - 2
    ours.method = team_method_flops(text, 512, int(q.kept_stage1), 80, text, 2048)
    assert row["flops_percent_7b"] == pytest.approx(100 * ours.total / full, rel=1e-12)
    assert 20 < row["flops_percent_7b"] < 80
    report = format_report(summary)
    assert f"FLOPs at the real pi0 shape for these kept tokens: {row['flops_percent_7b']:.1f} % of the full pi0" in report
    assert pi0_flops_percent("pi05", "none", {}, 512.0, {"seq": [527] * 18, "visual_in": 512.0}) == pytest.approx(100.0)
    assert pi0_flops_percent("pi0", "none", {}, 512.0, {"seq": [527] * 2, "visual_in": 512.0}) is None


def test_meta_model_matches_the_loaded_shape() -> None:
    m = pi0_meta_model(Pi0Config.tiny())
    assert next(m.parameters()).device.type == "meta" and m.config.vlm.depth == 18
