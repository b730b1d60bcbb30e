"""TEAM's speed-up at the real 7B width, timed on this machine (the quickstart's last lines).

A tiny random model's latency is its vision towers and Python: TEAM's own selection and
merge cost more there than the two narrow layers they shorten. What TEAM buys shows at the
7B's decoder width (hidden 4096, 32 heads, MLP 11008), where each layer's matmuls grow with
the tokens it runs. This builds OpenVLA-OFT with that width but a few decoder layers (and
the tiny vision towers: their output, 2 views x 256 patches, is the real 7B count), and
times whole ``predict_action`` forwards of the full model against TEAM at a run's kept
counts, interleaved on one model instance with the bench harness
(:func:`team_vla.bench.harness.interleaved`: the same-round ratio, its median). The
FLOPs-ideal ratio prices the same two traced forwards (:func:`~team_vla.bench.harness.method_flops`,
TEAM's own matmuls included). bfloat16 only on a CPU with native bf16 matmuls, else float32.

TEAM runs here at the run's mean kept counts through context sampling alone (random
weights pick arbitrary anchors, so anchors could not reproduce the run's counts); its
merge at the same relative depth as the preset's layer 16 of 32 runs for real.
"""

from __future__ import annotations

import dataclasses
import statistics
from dataclasses import dataclass
from typing import Any

from team_vla.bench import harness
from team_vla.bench.hardware import BF16_FLAGS, cpu_flags, has_native_bf16
from team_vla.config import TeamConfig
from team_vla.eval.policy import fit_to_depth

#: the 7B backbone's width: (hidden, attention heads, MLP) of OpenVLA-OFT's Llama 2
SEVEN_B_WIDTH = (4096, 32, 11008)
#: layer the TEAM presets merge before, of the 7B's 32
PRESET_MERGE_LAYER = 16


@dataclass(frozen=True)
class WidthSpeedup:
    """One side-by-side measurement: the model, the token counts, the rounds, the ratios."""

    layers: int
    hidden: int
    heads: int
    mlp: int
    dtype: str
    dtype_reason: str
    kept_stage1: int
    kept_stage2: int
    merge_layer: int
    visual_in: int
    full_lengths: list[int]  # tokens entering each decoder layer
    team_lengths: list[int]
    full_ms: list[float]  # one whole forward per timed round
    team_ms: list[float]
    round_ratios: list[float]  # full / TEAM within each round
    measured: float  # their median
    ideal: float  # FLOPs full / FLOPs TEAM of the same forwards

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def choose_dtype(cpuinfo: str | None = None) -> tuple[str, str]:
    """(dtype, why): bfloat16 where the CPU multiplies it natively, float32 elsewhere."""
    if has_native_bf16(cpuinfo):
        found = sorted(cpu_flags(cpuinfo) & set(BF16_FLAGS))
        return "bfloat16", f"this CPU has native bfloat16 ({', '.join(found)})"
    return "float32", f"this CPU has no native bfloat16 ({', '.join(BF16_FLAGS)} absent; emulated bf16 is slower)"


def wide_model(layers: int, width: tuple[int, int, int] = SEVEN_B_WIDTH, dtype: str = "float32", seed: int = 0) -> Any:
    """Random OpenVLA-OFT: the tiny vision towers, ``layers`` decoder layers of ``width``."""
    import torch

    from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

    hidden, heads, mlp = width
    tiny = OFTConfig.tiny()
    text = dataclasses.replace(tiny.text, hidden_size=hidden, num_attention_heads=heads, num_key_value_heads=heads,
                               intermediate_size=mlp, num_hidden_layers=layers)
    return OpenVLAOFT.random(tiny.with_(text=text), seed=seed, dtype=getattr(torch, dtype), fast=True).eval()


def kept_config(kept_stage1: int, kept_stage2: int, visual_in: int, layers: int) -> TeamConfig:
    """TEAM keeping exactly ``kept_stage1`` visual tokens in stage 1 (context sampling) and
    merging to ``kept_stage2`` before the preset's relative merge layer on ``layers`` layers."""
    if not 1 <= kept_stage2 <= kept_stage1 <= visual_in:
        raise ValueError(
            f"kept counts must satisfy 1 <= stage 2 <= stage 1 <= {visual_in}, got {kept_stage1} and {kept_stage2}"
        )
    cfg = TeamConfig(context_ratio=kept_stage1 / visual_in, use_anchors=False, merge_budget=kept_stage2,
                     merge_layer=PRESET_MERGE_LAYER)
    return fit_to_depth(cfg, layers)


def measure(
    kept_stage1: float,
    kept_stage2: float,
    instruction: str,
    *,
    layers: int = 2,
    rounds: int = 3,
    warmup: int = 1,
    width: tuple[int, int, int] = SEVEN_B_WIDTH,
    dtype: str | None = None,
    seed: int = 0,
) -> WidthSpeedup:
    """Time the full model and TEAM at the kept counts (rounded), ``rounds`` interleaved rounds."""
    if layers < 2:
        raise ValueError(f"layers must be >= 2 (the merge sits between them), got {layers}")
    chosen, reason = choose_dtype() if dtype is None else (dtype, "as asked")
    model = wide_model(layers, width, chosen, seed)
    frames, proprio = harness.make_inputs(seed)
    visual_in = model.config.num_images * model.vision_backbone.patches_per_image
    spec = kept_config(int(round(kept_stage1)), int(round(kept_stage2)), visual_in, layers)
    samples = harness.interleaved(model, {"full": None, "team": spec}, rounds, warmup, frames, proprio,
                                  instruction=instruction)
    full, team = samples["full"], samples["team"]
    n_instr = harness.instruction_tokens(model, instruction)
    ideal = harness.method_flops(model, None, full.stats, n_instr) / harness.method_flops(model, spec, team.stats, n_instr)
    ratios = [f / t for f, t in zip(full.total, team.total, strict=True)]
    text = model.config.text  # what was built and timed
    return WidthSpeedup(
        layers=text.num_hidden_layers, hidden=text.hidden_size, heads=text.num_attention_heads,
        mlp=text.intermediate_size, dtype=chosen, dtype_reason=reason,
        kept_stage1=sum(team.stats.visual_after_stage1[0]), kept_stage2=team.stats.visual_after_stage2[0],
        merge_layer=spec.merge_layer, visual_in=full.stats.visual_in[0],
        full_lengths=[row[0] for row in full.stats.seq_len_per_layer],
        team_lengths=[row[0] for row in team.stats.seq_len_per_layer],
        full_ms=full.total, team_ms=team.total, round_ratios=ratios,
        measured=harness.paired_ratio(full.total, team.total), ideal=ideal,
    )


def report_lines(r: WidthSpeedup, flops_percent_7b: float | None = None) -> list[str]:
    """What the quickstart prints: the setup, the timings, both ratios and what they mean."""
    full_med, team_med = statistics.median(r.full_ms), statistics.median(r.team_ms)
    where = "the 7B width" if (r.hidden, r.heads, r.mlp) == SEVEN_B_WIDTH else f"width {r.hidden}"
    whole = f", and the report's FLOPs % @7B ({flops_percent_7b:.1f} %) prices all 32 layers and the towers" if (
        flops_percent_7b is not None) else ""
    from team_vla.models.openvla_oft import OFTConfig

    tiny_width = OFTConfig.tiny().text.hidden_size
    return [
        f"{r.layers} decoder layers at {where} (hidden {r.hidden}, {r.heads} heads, MLP {r.mlp}), {r.dtype}: "
        f"{r.dtype_reason}; vision towers tiny (same 2 x 256 patches)",
        f"tokens per layer: full {r.full_lengths} ({r.visual_in} visual); TEAM {r.team_lengths} "
        f"({r.kept_stage1} visual kept, {r.kept_stage2} after the merge before layer {r.merge_layer}: the run's mean counts)",
        f"forward ms, median of {len(r.full_ms)} interleaved rounds: full {full_med:.1f}, TEAM {team_med:.1f} "
        f"(TEAM's own selection and merge included)",
        f"speed-up at {where}: {r.measured:.2f}x measured (rounds {min(r.round_ratios):.2f}-"
        f"{max(r.round_ratios):.2f}x), {r.ideal:.2f}x FLOPs-ideal",
        f"What it means: cutting the visual tokens to TEAM's count makes a forward through these layers "
        f"{r.measured:.2f}x faster on this CPU, {100 * r.measured / r.ideal:.0f} % of what its FLOPs promise (the gap "
        f"is time that does not shrink with the tokens, and this machine's noise); the 7B runs the same kind of "
        f"schedule ({r.merge_layer} of {r.layers} layers before the merge here, {PRESET_MERGE_LAYER} of 32 there)"
        + whole + ".",
        f"Why the latency column above is not the speed-up: the tiny model's layers are {tiny_width} wide, so its time "
        "is the vision towers and Python overhead, and TEAM's own steps can cost more than the tokens they save there.",
    ]
