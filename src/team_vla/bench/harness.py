"""What every speed benchmark shares: inputs, the configurations, one timed forward, and
interleaved rounds with paired ratios.

All configurations run on the *same* model instance (only the compressor changes), in
interleaved rounds (full, a, b, ..., full, a, b, ...), so the machine's drift hits them
alike; a speed-up is the median over rounds of (full / config) within the same round. On
CUDA a forward is timed with CUDA events after the warm-up rounds; on a CPU with
``perf_counter`` (``predict_action`` returns numpy, so the device has finished).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np
import torch

from team_vla.flops.oft import team_method_flops, trace_flops
from team_vla.bench.hardware import ModelPlan
from team_vla.config import TeamConfig

INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"
UNNORM = "libero_spatial_no_noops"
#: the competing single-frame methods, in the order the benchmarks list them
PEERS = ("random", "uniform", "fastv", "sparsevlm", "efficientvla", "tome")


@dataclass(frozen=True)
class WithTowers:
    """A configuration with a tower method (docs/towers.md): the language-side spec (an
    options object or None) and the tower spec (``(name, {options})``)."""

    language: Any
    towers: Any

    def to_dict(self) -> dict[str, Any]:
        name, options = self.towers
        return {"language": None if self.language is None else self.language.to_dict(),
                "towers": {"method": name, **{k: list(v) if isinstance(v, tuple) else v for k, v in options.items()}}}


def split_spec(spec: Any) -> tuple[Any, Any]:
    """(language-side spec, tower spec or None)."""
    return (spec.language, spec.towers) if isinstance(spec, WithTowers) else (spec, None)


def tower_label(towers: Any) -> str:
    """``("tome", {"r": 14})`` -> ``"tome_r14"`` (a configuration name's suffix)."""
    name, options = towers
    parts = [name] + [f"{k}{'_'.join(str(x) for x in v) if isinstance(v, (tuple, list)) else v}" for k, v in options.items()]
    return "_".join(parts)


def make_inputs(seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Two smooth synthetic 256 x 256 frames (JPEG and resize see image-like content) and a state."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(2, 16, 16, 3), dtype=np.uint8)
    frames = [np.kron(b, np.ones((16, 16, 1), dtype=np.uint8)) for b in base]
    proprio = rng.uniform(-0.5, 0.5, size=8)
    return frames, proprio


def team_configs(paper_kept: int = 196, paper_m: int = 80) -> dict[str, TeamConfig | None]:
    """The full model, the paper's average token budget, and the four presets.

    Random weights give random anchors, so the paper's average count (196 kept after stage
    1 at tau = 1, M = 80) is reproduced exactly with context sampling alone.
    """
    out: dict[str, TeamConfig | None] = {"full": None}
    out[f"paper_budget_{paper_kept}_M{paper_m}"] = TeamConfig(
        context_ratio=paper_kept / 512, use_anchors=False, merge_budget=paper_m
    )
    for name in TeamConfig.preset_names():
        out[f"preset_{name}"] = TeamConfig.preset(name)
    return out


def fit_specs(specs: dict[str, Any], depth: int) -> dict[str, Any]:
    """Every configuration moved to a backbone of ``depth`` layers (same relative depth)."""
    from team_vla.eval.policy import fit_to_depth

    def fit(v: Any) -> Any:
        if isinstance(v, WithTowers):
            return WithTowers(fit(v.language), v.towers)
        return fit_to_depth(v, depth) if v is not None else None

    return {k: fit(v) for k, v in specs.items()}


def build_model(plan: ModelPlan, seed: int = 0) -> Any:
    """The random-weight OpenVLA-OFT a :class:`ModelPlan` describes, in eval mode."""
    from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

    cfg = OFTConfig.full_size() if plan.config == "full" else OFTConfig.tiny()
    if plan.layers is not None:
        cfg = cfg.with_(text=replace(cfg.text, num_hidden_layers=plan.layers))
    model = OpenVLAOFT.random(cfg, seed=seed, dtype=getattr(torch, plan.dtype), device=plan.device)
    return model.eval()


def probe_model(depth: int, seed: int = 0) -> Any:
    """Tiny width, the real token geometry, ``depth`` layers: traces any method's token
    schedule in milliseconds (priced at the 7B shape with ``trace_flops``)."""
    from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

    tiny = OFTConfig.tiny()
    cfg = tiny.with_(text=replace(tiny.text, num_hidden_layers=depth))
    return OpenVLAOFT.random(cfg, seed=seed, fast=True).eval()  # pool fill: seconds less, values irrelevant


# ---------------------------------------------------------------------- timing one forward
class WallTimer:
    """``perf_counter`` around the call (CPU)."""

    kind = "wall clock (perf_counter)"

    def time_ms(self, fn: Callable[[], Any]) -> float:
        t = time.perf_counter()
        fn()
        return (time.perf_counter() - t) * 1e3


class CudaEventTimer:
    """CUDA events recorded on the current stream around the call, read after it synchronises.

    ``event_factory`` (default ``torch.cuda.Event``) is injectable so the path runs in tests
    without a GPU.
    """

    kind = "CUDA events"

    def __init__(self, device: torch.device, event_factory: Callable[..., Any] | None = None) -> None:
        self.device = device
        self.event_factory = event_factory or torch.cuda.Event

    def time_ms(self, fn: Callable[[], Any]) -> float:
        start = self.event_factory(enable_timing=True)
        end = self.event_factory(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        return float(start.elapsed_time(end))


def make_timer(device: torch.device) -> WallTimer | CudaEventTimer:
    return CudaEventTimer(device) if device.type == "cuda" else WallTimer()


def run_once(
    model: Any, spec: Any, frames: Any, proprio: Any, timer: Any | None = None, instruction: str = INSTRUCTION
) -> tuple[float, Any]:
    """Attach ``spec`` (None: the full model), run one ``predict_action``; (ms, stats)."""
    from team_vla import compress

    language, towers = split_spec(spec)
    compress(model, language, towers=towers)
    timer = timer or make_timer(model.device)
    ms = timer.time_ms(lambda: model.predict_action(frames, instruction, proprio, unnorm_key=UNNORM))
    return ms, model.last_stats


def instruction_tokens(model: Any, instruction: str = INSTRUCTION) -> int:
    return int(model.processor([make_inputs(0)[0]], [instruction])["instruction_mask"].sum())


def method_flops(model: Any, spec: Any, stats: Any, n_instr: int) -> float:
    """Total FLOPs of a traced forward priced at ``model``'s shape; TEAM's own matmuls added;
    the towers at the lengths of the spec's tower method (attached to ``model`` meanwhile)."""
    from team_vla.compress.towers import compress_towers

    spec, towers = split_spec(spec)
    previous = getattr(model, "tower_method", None)
    compress_towers(model, towers)
    try:
        flops = trace_flops(model, stats.seq_len_per_layer, kv_len_per_layer=stats.kv_len_per_layer,
                            mlp_len_per_layer=stats.mlp_len_per_layer)
    finally:
        if hasattr(model, "tower_method"):
            model.tower_method = previous
    if isinstance(spec, TeamConfig):
        kept = sum(stats.visual_after_stage1[0]) if stats.visual_after_stage1 else stats.visual_in[0]
        flops.method = team_method_flops(
            n_instr, stats.visual_in[0], kept, spec.merge_budget, n_instr + 56, model.config.text.hidden_size
        )
    return flops.total


# ---------------------------------------------------------------------- interleaved rounds
@dataclass
class Samples:
    """One configuration's timed samples (ms) and the trace of its last forward."""

    total: list[float] = field(default_factory=list)
    backbone: list[float] = field(default_factory=list)
    own: list[float] = field(default_factory=list)  # the method's own timed work
    stats: Any = None


def method_own_ms(timings_ms: dict[str, float]) -> float:
    """A method's own timed work in one forward (TEAM: stage 1 + stage 2; peers: ``method.*``)."""
    return sum(v for k, v in timings_ms.items() if k.startswith("method.") or k in ("stage1", "stage2"))


def interleaved(
    model: Any,
    specs: dict[str, Any],
    repeats: int,
    warmup: int,
    frames: Any,
    proprio: Any,
    timer: Any | None = None,
    on_round: Callable[[int, int], None] | None = None,
    instruction: str = INSTRUCTION,
    on_samples: Callable[[int, dict[str, "Samples"]], None] | None = None,
) -> dict[str, Samples]:
    """``warmup`` untimed then ``repeats`` timed rounds over all ``specs`` (the model's
    compressor is detached at the end); ``on_samples(timed rounds done, samples)`` after each
    timed round (a caller writes them as they come)."""
    from team_vla import compress

    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got repeats={repeats}, warmup={warmup}")
    if "full" not in specs or specs["full"] is not None:
        raise ValueError("specs needs the full model as 'full': None (the same-run baseline)")
    out = {k: Samples() for k in specs}
    for round_ in range(warmup + repeats):
        for name, spec in specs.items():
            ms, st = run_once(model, spec, frames, proprio, timer, instruction)
            out[name].stats = st
            if round_ < warmup:
                continue
            out[name].total.append(ms)
            out[name].backbone.append(float(st.timings_ms.get("backbone", float("nan"))))
            out[name].own.append(method_own_ms(st.timings_ms))
        if on_round is not None:
            on_round(round_ + 1, warmup + repeats)
        if on_samples is not None and round_ >= warmup:
            on_samples(round_ + 1 - warmup, out)
    compress(model, None)
    return out


def paired_ratio(baseline: Sequence[float], values: Sequence[float]) -> float:
    """Median over rounds of baseline / value in the same round."""
    if len(baseline) != len(values) or not values:
        raise ValueError(f"need equal, non-empty sample lists, got {len(baseline)} and {len(values)}")
    return statistics.median(b / v for b, v in zip(baseline, values, strict=True))


def p90(values: Sequence[float]) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), 90))


def run_lengths(values: Sequence[int]) -> str:
    """[512, 512, 256] -> '512x2 256x1'."""
    out: list[list[int]] = []
    for v in values:
        if out and out[-1][0] == v:
            out[-1][1] += 1
        else:
            out.append([v, 1])
    return " ".join(f"{v}x{n}" for v, n in out)


def select_specs(methods: Sequence[str] | None, towers: Any = None) -> dict[str, Any]:
    """``{"full": None, name: options}`` for ``methods`` ('team' = the paper budget and the
    four presets; a peer = its published default); None or empty = everything. ``towers``
    (``(name, {options})``): every configuration also with that tower method, as
    ``<config>+<tower label>`` right after it."""
    from team_vla.compress.api import make_options, registry

    known = ("team", *PEERS)
    wanted = list(methods or known)
    bad = [m for m in wanted if m not in known]
    if bad:
        raise ValueError(f"--methods: unknown method {bad[0]!r}; expected names from {', '.join(known)}")
    assert set(PEERS) <= set(registry())
    specs: dict[str, Any] = {"full": None}
    if "team" in wanted:
        specs.update({k: v for k, v in team_configs().items() if v is not None})
    for m in PEERS:
        if m in wanted:
            specs[f"{m}_default"] = make_options(m)
    if towers is None:
        return specs
    from team_vla.compress.towers import make_tower_method

    make_tower_method(towers)  # a bad name or option fails here
    paired: dict[str, Any] = {}
    for name, spec in specs.items():
        paired[name] = spec
        paired[f"{name}+{tower_label(towers)}"] = WithTowers(spec, towers)
    return paired


def keep_configs(specs: dict[str, Any], configs: Sequence[str] | None) -> dict[str, Any]:
    """Only the named configurations (and the full model, the baseline); a bad name is a ValueError."""
    if not configs:
        return specs
    bad = [c for c in configs if c not in specs]
    if bad:
        raise ValueError(f"--configs: unknown configuration {bad[0]!r}; expected names from {', '.join(specs)}")
    return {k: v for k, v in specs.items() if k == "full" or k in configs}


def run_environment(plan: ModelPlan, timer: Any, native: bool) -> dict[str, Any]:
    """What the numbers were measured on (timing.environment plus versions and the model plan)."""
    import os
    import platform

    import numpy

    import team_vla
    from team_vla.bench.timing import environment as timing_environment

    env = timing_environment()
    env.update({
        "team_vla": team_vla.__version__, "numpy": numpy.__version__, "platform": platform.platform(),
        "native_bf16_cpu": native, "model": plan.label, "model_reason": plan.reason, "fallback": plan.fallback,
        "timer": timer.kind, "cpu_count": os.cpu_count(),
    })
    return env
