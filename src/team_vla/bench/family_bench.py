"""``team-vla bench --model FAMILY``: any registered family's methods side by side, through its policy.

One model instance (the spec's: a random model, or a folder), the compressor switched per
configuration, interleaved rounds after warm-up, the full model as the same-run baseline:
per configuration the policy's query latency (median, p90; pre-processing, forward and
post-processing, the method's own work included), the speed-up (median over rounds of the
paired ratio full / config), the FLOPs % of the full query at the timed model's own shape
(the family's FLOPs model over the traced per-layer lengths) and the visual tokens kept.
A method the family cannot run is listed with the reason, not dropped silently.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any, Callable, Sequence

from team_vla.bench import harness
from team_vla.eval.protocol import PolicyInput

#: what ``--methods`` defaults to on a family: TEAM (the suite's preset, the family's transfer) and the peers
DEFAULT_METHODS = ("team", *harness.PEERS)


@dataclasses.dataclass
class _Config:
    name: str
    method: str
    options: Any  # the method's options object (None: the full model)
    samples: list[float] = dataclasses.field(default_factory=list)
    last: Any = None  # the last QueryResult


def _configs(spec: Any, model: Any, methods: Sequence[str]) -> tuple[list[_Config], dict[str, str]]:
    """The full model, then each method on this model (TEAM from the family's preset hook, a
    peer at its published defaults fitted to the depth); ``{method: why}`` for those refused."""
    from team_vla import compress
    from team_vla.compress.api import backbone_depth, make_options
    from team_vla.eval.policy import fit_to_depth

    depth = backbone_depth(model)
    out, refused = [_Config("full", "none", None)], {}
    for method in methods:
        if method == "team":
            opts = spec.entry.team_preset(model, spec.preset or spec.suite, {})
            name = f"team_{spec.preset or spec.suite}"
        else:
            opts, name = make_options(method), f"{method}_default"
        opts = fit_to_depth(opts, depth) if opts is not None else None
        try:
            compress(model, opts if opts is not None else method)
        except ValueError as e:  # e.g. a method that needs camera frames the model does not pass
            refused[method] = str(e)
            continue
        out.append(_Config(name, method, opts))
    compress(model, None)
    return out, refused


def bench_inputs(seed: int = 0) -> PolicyInput:
    """The synthetic LIBERO-like observation every configuration answers (``harness.make_inputs``)."""
    frames, proprio = harness.make_inputs(seed)
    return PolicyInput(frames[0], frames[1], proprio)


def _flops(spec: Any, model: Any, lengths: Any) -> float | None:
    return None if lengths is None else float(spec.entry.forward_flops(model, lengths, len(spec.entry.views)))


def run_family_bench(spec: Any, methods: Sequence[str] | None = None, repeats: int = 5, warmup: int = 1,
                     log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Measure every configuration on ``spec``'s model (its method is ignored: each is tried)."""
    from team_vla import compress
    from team_vla.families import build_policy

    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats must be >= 1 and warmup >= 0, got repeats={repeats}, warmup={warmup}")
    wanted = list(methods or DEFAULT_METHODS)
    unknown = [m for m in wanted if m not in DEFAULT_METHODS]
    if unknown:
        raise ValueError(f"--methods: unknown method {unknown[0]!r}; expected names from {', '.join(DEFAULT_METHODS)}")
    t0 = time.perf_counter()
    policy = build_policy(spec.replace(method="none", options={}, preset=None))
    build_s = time.perf_counter() - t0
    model = policy.model
    configs, refused = _configs(spec, model, wanted)
    inputs = bench_inputs()
    for round_ in range(warmup + repeats):
        for c in configs:
            compress(model, c.options if c.options is not None else (c.method if c.method != "none" else None))
            policy.reset()
            q = policy.query(inputs, harness.INSTRUCTION)
            c.last = q
            if round_ >= warmup:
                c.samples.append(q.latency_ms)
        if log is not None:
            log(f"round {round_ + 1}/{warmup + repeats} done")
    compress(model, None)
    full = configs[0]
    full_flops = _flops(spec, model, full.last.layer_lengths)
    rows = []
    for c in configs:
        flops = _flops(spec, model, c.last.layer_lengths)
        rows.append({
            "config": c.name, "method": c.method,
            "options": None if c.options is None else dataclasses.asdict(c.options),
            "query_ms": {"median": statistics.median(c.samples), "p90": harness.p90(c.samples), "samples": c.samples},
            "speedup": harness.paired_ratio(full.samples, c.samples),
            "flops": flops, "flops_percent": None if flops is None or not full_flops else 100 * flops / full_flops,
            "visual_in": c.last.visual_in, "kept_stage1": c.last.kept_stage1, "kept_stage2": c.last.kept_stage2,
            "layer_lengths": c.last.layer_lengths,
        })
    return {
        "benchmark": "team-vla bench", "family": spec.family, "model_id": policy.info.model_id,
        "dtype": policy.info.dtype, "device": policy.info.device, "repeats": repeats, "warmup": warmup,
        "instruction": harness.INSTRUCTION, "build_s": build_s, "rows": rows,
        "not_applicable": refused, "env": _environment(),
        "flops_note": "FLOPs % of the full query at the timed model's own shape (the family's FLOPs model over the "
                      "traced per-layer lengths; the methods' own small matmuls aside)",
    }


def _environment() -> dict[str, Any]:
    import os
    import platform

    import team_vla
    from team_vla.bench.timing import environment

    env = environment()
    env.update({"team_vla": team_vla.__version__, "platform": platform.platform(), "cpu_count": os.cpu_count(),
                "loadavg_1m": os.getloadavg()[0]})
    return env


def family_markdown(result: dict[str, Any], command: str) -> str:
    from team_vla.bench.output import markdown_table

    header = ("config", "query ms (median)", "p90 ms", "speed-up", "FLOPs %", "visual in", "kept s1", "kept s2")

    def fmt(x: Any, spec: str) -> str:
        return "-" if x is None else format(x, spec)

    rows = [(r["config"], fmt(r["query_ms"]["median"], ".1f"), fmt(r["query_ms"]["p90"], ".1f"),
             f"{r['speedup']:.2f}x", fmt(r["flops_percent"], ".1f"), fmt(r["visual_in"], ".0f"),
             fmt(r["kept_stage1"], ".0f"), fmt(r["kept_stage2"], ".0f")) for r in result["rows"]]
    lines = [f"# team-vla bench --model {result['family']}", "", f"command: `{command}`", "",
             f"- model: {result['model_id']}, {result['dtype']} on {result['device']}; built in "
             f"{result['build_s']:.1f} s; load average {result['env']['loadavg_1m']:.2f}",
             f"- timing: {result['repeats']} timed rounds after {result['warmup']} warm-up, interleaved on one model; "
             "speed-up = median over rounds of full / config in the same round (the policy's whole query)",
             f"- {result['flops_note']}", "", markdown_table(header, rows)]
    for method, why in result["not_applicable"].items():
        lines.append(f"- {method}: not applicable to {result['family']}: {why}")
    return "\n".join(lines) + "\n"
