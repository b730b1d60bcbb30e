"""Every registered method on the original OpenVLA: compression on the prefill through the
shared layer loop, the decode steps on the compressed KV cache (tiny 8-layer random model)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import team_vla
from team_vla import OpenVLA, OpenVLAConfig
from team_vla.compress.layout import Role

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models on a shared 2-core machine

INSTRUCTIONS = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "open the top drawer",
    "put both the alphabet soup and the tomato sauce in the basket",
]
#: options that keep every token (one view: 256 visual tokens)
KEEP_ALL = {
    "none": {},
    "random": {"keep": 10**6},
    "uniform": {"keep": 256},
    "fastv": {"keep": 256},
    "sparsevlm": {"keep": 10**6, "layers": (2, 5), "fractions": (0.5, 0.3)},
    "efficientvla": {"keep": 256},
    "tome": {"r": 0},
    "team": {"context_ratio": 1.0, "merge_budget": None},
}
#: options that compress, fitted to the 8-layer model
ACTIVE = {
    "random": {"keep": 100, "seed": 4},
    "uniform": {"keep": 64},
    "fastv": {"keep": 60},
    "sparsevlm": {"layers": (1, 3, 5)},
    "efficientvla": {"keep": 50},
    "tome": {"r": 17},
    "team": {"preset": "libero_goal", "tau": 2, "seed": 5},
    "team_readout_guides": {"preset": "libero_goal", "merge_guides": "readout", "merge_layer": 4},
}
TEMPORAL = {"vla_cache": {"reuse_layers": (2, 4, 6), "relevance_layer": 4}, "specprune": {}}


def _method(key: str) -> str:
    return "team" if key.startswith("team") else key


@pytest.fixture(scope="module")
def model() -> OpenVLA:
    cfg = OpenVLAConfig.tiny()
    return OpenVLA.random(cfg.with_(text=replace(cfg.text, num_hidden_layers=8)), seed=0)


def _frame(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))


@pytest.fixture(scope="module")
def inputs(model: OpenVLA) -> dict:
    return model.processor([[_frame(i)] for i in range(3)], INSTRUCTIONS)


def _single(inputs: dict, b: int) -> dict:
    n = int(inputs["attention_mask"][b].sum())
    return {k: (v[b : b + 1] if k == "pixel_values" else v[b : b + 1, :n]) for k, v in inputs.items()}


def _run(model: OpenVLA, p: dict):
    return model.forward_tokens(p["input_ids"], p["pixel_values"], p["attention_mask"], p["instruction_mask"])


@pytest.fixture(scope="module")
def plain(model, inputs) -> list:
    """The plain model's outputs, on one thread like the tests (bit-for-bit comparisons)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        team_vla.compress(model, None)
        return [_run(model, _single(inputs, 1)), _run(model, inputs)]
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("method", sorted(KEEP_ALL))
def test_openvla_keep_everything_is_the_plain_model_bit_for_bit(model, inputs, plain, method: str) -> None:
    team_vla.compress(model, method, **KEEP_ALL[method])
    kept = [_run(model, _single(inputs, 1)), _run(model, inputs)]
    stats = model.last_stats
    team_vla.compress(model, None)
    for a, b in zip(plain, kept):
        assert torch.equal(a.generated_ids, b.generated_ids)
        assert torch.equal(a.step_logits, b.step_logits)
        assert torch.equal(a.prefill_final_hidden_states, b.prefill_final_hidden_states)
    assert stats.decode_kv_len_per_layer == stats.seq_len_per_layer == [stats.seq_len_per_layer[0]] * 8


@pytest.mark.parametrize("key", sorted(ACTIVE))
def test_openvla_a_batch_of_three_equals_three_singles(model, inputs, key: str) -> None:
    team_vla.compress(model, _method(key), **ACTIVE[key])
    batched = _run(model, inputs)
    batch_stats = model.last_stats
    team_vla.compress(model, _method(key), **ACTIVE[key])  # fresh state: singles draw in batch order
    singles, single_stats = [], []
    for b in range(3):
        singles.append(_run(model, _single(inputs, b)))
        single_stats.append(model.last_stats)
    team_vla.compress(model, None)
    for b, out in enumerate(singles):
        assert torch.equal(batched.generated_ids[b], out.generated_ids[0])
        torch.testing.assert_close(batched.step_logits[b], out.step_logits[0], rtol=1e-4, atol=1e-4)  # reordered sums, tests/bounds.py; logits O(10)
        real = batched.layout.valid[b]
        assert batched.layout.patches[b][real].tolist() == out.layout.patches[0].tolist()
        assert batched.prefill_lengths[b] == out.prefill_lengths[0]  # decode positions: the uncompressed L
        decode = [row[b] for row in batch_stats.decode_kv_len_per_layer]
        assert decode == [row[0] for row in single_stats[b].decode_kv_len_per_layer]
        # the decode steps read exactly the keys each prefill layer attended to (pruned tokens gone)
        assert decode == [row[b] for row in batch_stats.kv_len_per_layer]
    full = batched.prefill_lengths[0]
    assert min(row[0] for row in batch_stats.decode_kv_len_per_layer) < full  # it did compress
    assert bool((batched.layout.readout.sum(1) == 1).all())


def test_openvla_team_preset_transfers_the_paper_settings(model) -> None:
    cfg = model.team_preset("libero_goal")
    assert (cfg.context_ratio, cfg.merge_budget, cfg.merge_layer, cfg.merge_guides) == (0.25, 40, 4, "readout")
    team_vla.compress(model, "libero_goal")
    try:
        assert model.compressor.config == cfg
    finally:
        team_vla.compress(model, None)


def test_openvla_readout_guides_add_the_last_prompt_token(model, inputs, monkeypatch) -> None:
    """The stage-2 guides: the task text (no action placeholders exist), plus the read-out
    (the last prompt token) with ``merge_guides="readout"``."""
    import importlib

    team_module = importlib.import_module("team_vla.compress.team")  # team_vla.compress is also the function

    seen: dict[str, list[int]] = {}
    real = team_module.rank_by_guidance

    def spy(vis, guides, valid, **options):
        seen.setdefault(current, []).append(int(valid.sum()))
        return real(vis, guides, valid, **options)

    monkeypatch.setattr(team_module, "rank_by_guidance", spy)
    one = _single(inputs, 0)
    for current in ("actions", "readout"):
        team_vla.compress(model, "team", preset="libero_goal", merge_guides=current, merge_layer=4, merge_budget=10)
        out = _run(model, one)
        assert int(out.layout.visual.sum()) == 10
    team_vla.compress(model, None)
    task_tokens = int(one["instruction_mask"].sum())
    assert seen == {"actions": [task_tokens], "readout": [task_tokens + 1]}
    with pytest.raises(ValueError, match="merge_guides"):
        team_vla.TeamConfig(merge_guides="last")


@pytest.mark.parametrize("method", sorted(TEMPORAL))
def test_openvla_temporal_methods_reuse_across_queries(model, method: str) -> None:
    """VLA-Cache (published on OpenVLA + LIBERO) and SpecPrune: an episode of 3 similar frames."""
    team_vla.compress(model, method, **TEMPORAL[method])
    model.reset()
    base = _frame(7)
    outs, stats = [], []
    for t in range(3):
        frame = base.copy()
        frame[:16, :16] = (frame[:16, :16].astype(int) + 40 * t) % 256  # one patch moves
        outs.append(model.forward_tokens(**_proc_single(model, frame)))
        stats.append(model.last_stats)
    team_vla.compress(model, None)
    assert all(o.generated_ids.shape == (1, 7) for o in outs)
    for s in stats:
        assert len(s.decode_kv_len_per_layer) == 8
        assert all(0 < row[0] <= outs[0].prefill_lengths[0] for row in s.decode_kv_len_per_layer)
    if method == "vla_cache":
        reused = [sum(r[0] for r in s.kv_reused_per_layer) for s in stats]
        assert reused[0] == 0 and reused[-1] > 0
        # reused tokens are not computed but their cached K/V are read: the decode reads the full set there
        last = stats[-1]
        assert [r[0] for r in last.decode_kv_len_per_layer] == [r[0] for r in last.kv_len_per_layer]
    else:
        assert stats[-1].seq_len_per_layer[-1][0] < outs[0].prefill_lengths[0]


def _proc_single(model: OpenVLA, frame: np.ndarray) -> dict:
    p = model.processor([[frame]], [INSTRUCTIONS[0]])
    return {"input_ids": p["input_ids"], "pixel_values": p["pixel_values"], "attention_mask": p["attention_mask"],
            "instruction_mask": p["instruction_mask"]}


def test_openvla_compression_counts_visual_tokens_of_one_view(model, inputs) -> None:
    team_vla.compress(model, "fastv", keep=60)
    _run(model, inputs)
    stats = model.last_stats
    team_vla.compress(model, None)
    assert stats.visual_in == [256, 256, 256]
    assert Role.VISUAL  # the layout's roles drive every method; no OFT offsets
