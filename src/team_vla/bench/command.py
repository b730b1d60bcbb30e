"""``team-vla bench``: the full model, each TEAM preset and each method, measured side by side.

One model instance (random weights: the speed is real, the values are not), the
compressor switched per configuration, interleaved rounds after warm-up (CUDA events on a
GPU), the full model as the same-run baseline. Per configuration: ``predict_action``
latency (median, p90), speed-up (median over rounds of the paired ratio full / config,
end to end and backbone), FLOPs % of the full model at the real 7B shape (from the
per-layer trace; vision towers and TEAM's own matmuls included), the method's own timed
work, and the visual tokens entering each layer. Machine, dtype, threads and versions are
recorded. Writes ``bench.md``, ``bench.json``, ``speedup_vs_flops.png`` (each configuration's
measured speed-up against its FLOPs %, beside the FLOPs-ideal curve 100 / FLOPs %) and
``figure5_final_tokens.png`` (the paper's Figure 5: final visual tokens per method). On a CPU without native bfloat16 it runs the
labelled fallback (:mod:`team_vla.bench.hardware`) instead of hours.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from team_vla.bench.hardware import ModelPlan, has_native_bf16, plan_model

FIGURE5 = "figure5_final_tokens.png"
SPEEDUP_FIGURE = "speedup_vs_flops.png"


def final_visual(stats: Any) -> int:
    """Visual tokens the method leaves at the end (after its last cut or merge)."""
    if stats.visual_after_stage2:
        return int(stats.visual_after_stage2[0])
    if stats.visual_after_stage1:
        return int(sum(stats.visual_after_stage1[0]))
    return int(stats.visual_in[0])


def _visual_per_layer(stats: Any) -> list[int]:
    non_visual = stats.seq_len_per_layer[0][0] - (sum(stats.visual_after_stage1[0]) if stats.visual_after_stage1
                                                  else stats.visual_in[0])
    return [max(0, row[0] - non_visual) if row[0] else 0 for row in stats.seq_len_per_layer]


def seven_b_flops(specs: dict[str, Any], model: Any, plan: ModelPlan,
                  traces: dict[str, Any]) -> tuple[dict[str, float], dict[str, Any], str]:
    """FLOPs % at the 7B shape per config and the traces they come from: the timed model's
    own when it is the 7B, else each config's trace on a 32-layer probe (same token
    geometry, tiny width), priced at the 7B shape."""
    from team_vla.bench import harness
    from team_vla.flops.projection import SEVEN_B_DEPTH, seven_b_model

    big = seven_b_model()
    if plan.config == "full" and plan.layers is None:
        n_instr = harness.instruction_tokens(model)
        full = harness.method_flops(model, None, traces["full"], n_instr)
        return ({k: 100 * harness.method_flops(model, specs[k], traces[k], n_instr) / full for k in specs}, traces,
                "the timed 7B model's own traces")
    probe = harness.probe_model(SEVEN_B_DEPTH)
    n_instr = harness.instruction_tokens(probe)
    out: dict[str, float] = {}
    probe_traces: dict[str, Any] = {}
    full = None
    for name, spec in specs.items():
        _, st = harness.run_once(probe, spec, *harness.make_inputs(0))
        flops = harness.method_flops(big, spec, st, n_instr)
        full = flops if name == "full" else full
        out[name] = 100 * flops / full
        probe_traces[name] = st
    return out, probe_traces, ("each configuration's trace on a 32-layer tiny-width probe (the timed model is not "
                               "the 7B); the token columns and Figure 5 come from the same traces")


def tower_tokens(model: Any, spec: Any) -> dict[str, list[int]] | None:
    """Per tower, the tokens each block's attention runs on under the spec's tower method
    (one image; None without one)."""
    from team_vla.bench.harness import split_spec
    from team_vla.compress.towers import make_tower_method

    _, towers = split_spec(spec)
    if towers is None:
        return None
    vis = model.tower_module()
    previous = vis.tower_method
    vis.tower_method = make_tower_method(towers)
    try:
        return {name: [a for a, _ in blocks] for name, blocks in vis.tower_lengths().items()}
    finally:
        vis.tower_method = previous


def run_bench(
    *,
    config: str = "full",
    device: str = "cpu",
    dtype: str | None = None,
    methods: Sequence[str] | None = None,
    repeats: int = 5,
    warmup: int = 1,
    native_bf16: bool | None = None,
    fallback_layers: int | None = None,
    truncate_layers: int | None = None,
    timer: Any | None = None,
    log: Callable[[str], None] | None = None,
    towers: Any = None,
    configs: Sequence[str] | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Measure everything; the JSON-ready result. ``towers`` (``(name, {options})``): each
    configuration also with that tower method (docs/towers.md); ``configs``: only these
    configuration names (the full model always runs: it is the baseline). ``progress(partial)``
    after every timed round: each configuration's samples so far (``"partial": True``), for a
    caller that writes them as they come."""
    import torch

    from team_vla.bench import harness

    native = has_native_bf16() if native_bf16 is None else native_bf16
    kwargs = {} if fallback_layers is None else {"fallback_layers": fallback_layers}
    plan = plan_model(config, device, dtype, native_bf16=native, truncate_layers=truncate_layers, **kwargs)
    if log:
        log(f"model: {plan.label} ({plan.reason})")
    specs = harness.keep_configs(harness.select_specs(methods, towers), configs)
    t0 = time.perf_counter()
    model = harness.build_model(plan)
    depth = model.config.text.num_hidden_layers
    build_s = time.perf_counter() - t0
    timed_specs = harness.fit_specs(specs, depth)
    frames, proprio = harness.make_inputs(0)
    timer = timer or harness.make_timer(torch.device(device))

    def partial(done: int, so_far: dict[str, Any]) -> None:
        if progress is not None:
            progress({"benchmark": "team-vla bench", "partial": True, "rounds_done": done, "repeats": repeats,
                      "config": config, "device": device, "dtype": plan.dtype, "layers": depth,
                      "rows": [{"config": k, "predict_action_ms": {"samples": list(s.total)},
                                "backbone_ms": {"samples": list(s.backbone)}} for k, s in so_far.items()]})

    samples = harness.interleaved(
        model, timed_specs, repeats, warmup, frames, proprio, timer,
        on_round=(lambda i, n: log(f"round {i}/{n} done")) if log else None, on_samples=partial,
    )
    flops, token_traces, flops_source = seven_b_flops(timed_specs if plan.layers is None and config == "full" else specs, model,
                                        plan, {k: s.stats for k, s in samples.items()})
    full = samples["full"]
    full_median = statistics.median(full.total)
    rows = []
    for name, spec in timed_specs.items():
        s = samples[name]
        own = statistics.median(s.own)
        rows.append({
            "config": name,
            "method": "none" if harness.split_spec(spec)[0] is None else (
                "team" if name.startswith(("paper_budget", "preset")) else name.split("+")[0].rsplit("_", 1)[0]),
            "towers": tower_tokens(model, spec),
            "options": None if spec is None else spec.to_dict(),
            "predict_action_ms": {"median": statistics.median(s.total), "p90": harness.p90(s.total), "samples": s.total},
            "backbone_ms": {"median": statistics.median(s.backbone), "samples": s.backbone},
            "speedup_predict_action": harness.paired_ratio(full.total, s.total),
            "speedup_backbone": harness.paired_ratio(full.backbone, s.backbone),
            "flops_percent_7b": flops[name],
            "ideal_speedup_7b": 100 / flops[name],
            "own_ms": {"median": own, "samples": s.own},
            "own_percent_of_full_forward": 100 * own / full_median,
            "visual_tokens_per_layer": _visual_per_layer(token_traces[name]),
            "final_visual_tokens": final_visual(token_traces[name]),
            "timed_model_visual_tokens_per_layer": _visual_per_layer(s.stats),
        })
    return {
        "benchmark": "team-vla bench", "config": config, "layers": depth, "dtype": plan.dtype, "device": device,
        "repeats": repeats, "warmup": warmup, "instruction": harness.INSTRUCTION, "build_s": build_s,
        "flops_source": flops_source, "rows": rows, "env": harness.run_environment(plan, timer, native),
    }


def markdown(result: dict[str, Any], command: str) -> str:
    from team_vla.bench import harness
    from team_vla.bench.output import markdown_table

    env = result["env"]
    header = ("config", "visual tokens entering the 32 layers", "final visual", "FLOPs % @7B", "latency median ms",
              "p90 ms", "speed-up predict_action", "speed-up backbone", "own work ms (% of full)")
    rows = [
        (r["config"], harness.run_lengths(r["visual_tokens_per_layer"]), r["final_visual_tokens"],
         f"{r['flops_percent_7b']:.1f}", f"{r['predict_action_ms']['median']:.1f}", f"{r['predict_action_ms']['p90']:.1f}",
         f"{r['speedup_predict_action']:.2f}x", f"{r['speedup_backbone']:.2f}x",
         f"{r['own_ms']['median']:.1f} ({r['own_percent_of_full_forward']:.2f} %)")
        for r in result["rows"]
    ]
    towered = [r for r in result["rows"] if r.get("towers")]
    if towered or any("+" in r["config"] for r in result["rows"]):
        header = (*header[:4], "ideal speed-up @7B", *header[4:], "tower tokens per block (attention)")
        rows = [(*row[:4], f"{r.get('ideal_speedup_7b', 100 / r['flops_percent_7b']):.2f}x", *row[4:],
                 "; ".join(f"{k}: {harness.run_lengths(v)}" for k, v in (r.get("towers") or {}).items()) or "stock")
                for row, r in zip(rows, result["rows"])]
    lines = [
        "# team-vla bench", "", f"command: `{command}`", "",
        f"- model: {env['model']} ({env['model_reason']}); random weights, batch 1; built in {result['build_s']:.0f} s",
        f"- device: {result['device']} ({env.get('cuda') or env.get('processor') or env.get('machine')}), "
        f"threads {env['threads']}, cpu_count {env['cpu_count']}, native bf16 CPU: {env['native_bf16_cpu']}",
        f"- versions: team-vla {env['team_vla']}, torch {env['torch']}, numpy {env['numpy']}, python {env['python']}; "
        f"{env['platform']}; measured {env['time']}",
        f"- timing: {result['repeats']} timed rounds after {result['warmup']} warm-up, interleaved on one model "
        f"instance, timer {env['timer']}; speed-up = median over rounds of full / config in the same round",
        f"- FLOPs % @7B: {result['flops_source']}; vision towers and TEAM's own matmuls included",
        "- own work: the method's timed selection / scoring / merging (TEAM: stage 1 + stage 2)",
        "", markdown_table(header, rows),
        f"Speed-up against FLOPs % beside the FLOPs-ideal curve 100 / FLOPs %: `{SPEEDUP_FIGURE}`", "",
        f"Figure 5 (final visual tokens per method): `{FIGURE5}`",
    ]
    if env["fallback"]:
        lines.insert(4, f"- **{'TRUNCATED' if '[TRUNCATED]' in env['model'] else 'FALLBACK'}**: {env['model_reason']}. "
                        "Latencies and speed-ups are of this truncated model (the vision towers are a larger share "
                        "of its forward than of the 7B's), not of the 7B; FLOPs % is the 7B's.")
    return "\n".join(lines) + "\n"


def speedup_points(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of a bench result as :func:`team_vla.bench.output.speedup_plot` draws them."""
    return [{"label": r["config"], "method": r["method"], "flops_percent": r["flops_percent_7b"],
             "speedup": r["speedup_predict_action"], "speedup_backbone": r.get("speedup_backbone")}
            for r in result["rows"]]


def draw_speedup(result: dict[str, Any], path: Path) -> None:
    """``speedup_vs_flops.png`` of a bench result (a fresh one, or a stored ``bench.json``)."""
    from team_vla.bench.output import speedup_plot

    env = result["env"]
    speedup_plot(path, speedup_points(result),
                 f"Speed-up vs FLOPs % ({env['model']}; measured {env.get('time', '')[:10]}; random weights)")


def write_bench(result: dict[str, Any], out: Path, command: str) -> dict[str, str]:
    from team_vla.bench.output import bar_plot, out_dir, write_json

    out = out_dir(out)
    files = {"markdown": str(out / "bench.md"), "json": str(out / "bench.json"), "figure5": str(out / FIGURE5),
             "speedup": str(out / SPEEDUP_FIGURE)}
    result = {**result, "command": command}
    write_json(Path(files["json"]), result)
    Path(files["markdown"]).write_text(markdown(result, command))
    draw_speedup(result, Path(files["speedup"]))
    rows = result["rows"]
    full = next(r["final_visual_tokens"] for r in rows if r["config"] == "full")
    bar_plot(Path(files["figure5"]), [r["config"] for r in rows], [r["final_visual_tokens"] for r in rows],
             f"Final visual tokens per method (32-layer traces; timed model {result['env']['model']}; random weights)",
             "visual tokens at the end",
             reference=full, reference_label=f"full model: {full}")
    return files
