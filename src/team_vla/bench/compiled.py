"""``team-vla bench --compile MODE``: eager and compiled, side by side, over a real LIBERO
episode's queries.

Per configuration (the full model, TEAM at the paper budget, each asked peer) two models
with the *same* parameter tensors: an eager one (the compressor switched per forward, as
``team-vla bench`` does, no buckets) and a compiled one (``team_vla.compile`` once, with its
method attached, never re-attached). The queries: a real LIBERO episode's
(``bench.consecutive``: ``libero_spatial`` task 0, fixed actions, one query every 8 env steps).

Compile time is measured apart from the steady state, in two steps: each compiled model
first runs the episode's queries cold (every graph compiles at its first call), with
``torch._dynamo``'s counters (``team_vla.graphs.compile_counters``) read around the pass:
its recompiles must not exceed the graphs it met (layer runs x bucket widths); then
``model.warmup`` compiles the rest of the ladder (what ``team-vla serve --compile`` does at
start). Steady state: interleaved rounds, query ``i`` of every configuration and variant
before query ``i + 1``; speed-ups are medians over queries of paired ratios (same query).
"""

from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from team_vla.bench import harness
from team_vla.bench.hardware import ModelPlan, has_native_bf16, plan_model

VARIANTS = ("eager", "compiled")
DEFAULT_QUERIES = 20


def twin(model: Any) -> Any:
    """A second model sharing ``model``'s parameter and buffer tensors (no second copy of the
    weights: a 7B-width fallback fits twice), everything else its own."""
    memo = {id(t): t for t in (*model.parameters(), *model.buffers())}
    return copy.deepcopy(model, memo)


def compile_specs(methods: Sequence[str] | None, depth: int) -> dict[str, Any]:
    """``{"full": None, "team_paper_budget_196_M80": ..., "<peer>_default": ...}`` for
    ``methods`` (default: TEAM only; 'team' = the paper budget), fitted to ``depth`` layers."""
    wanted = list(methods or ["team"])
    specs = harness.select_specs(wanted)  # a ValueError naming the known methods
    keep = {k: v for k, v in specs.items() if not k.startswith("preset_")}
    return harness.fit_specs(keep, depth)


def counters() -> dict[str, float]:
    """``team_vla.graphs.compile_counters()``, its numeric entries."""
    from team_vla.graphs import compile_counters

    return {k: v for k, v in compile_counters().items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def delta(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {k: after[k] - before.get(k, 0) for k in after}


def recompiles(counts: dict[str, float]) -> float:
    """The recompile count among a counters dict's entries (0 if it names none)."""
    return next((v for k, v in counts.items() if "recompile" in k), 0)


def graphs_met(model: Any) -> set[tuple[int, int, int, int]]:
    """(first layer, end layer, width, batch) of every compiled layer run ``model`` went through
    since its method was attached (``team_vla.compile``'s record)."""
    graphs = getattr(model, "_graphs", None)
    return set(getattr(graphs, "met", ()) or ())


def episode_queries(frames: Path, queries: int) -> dict[str, Any]:
    """The first ``queries`` query observations of the recorded episode, one every
    ``STRIDE`` env steps (every step's frames rendered from LIBERO and saved to ``frames``
    when the file is missing or short)."""
    from team_vla.bench.consecutive import STRIDE, load_steps

    data = load_steps(frames, queries)
    at = slice(0, queries * STRIDE, STRIDE)
    return {"agent": data["agent"][at], "wrist": data["wrist"][at], "proprio": data["proprio"][at],
            "instruction": str(data["instruction"])}


def _forward(model: Any, spec: Any, data: dict[str, Any], i: int, timer: Any, attach: bool) -> tuple[float, Any]:
    from team_vla import compress

    if attach:  # the eager model switches its compressor; a compiled one keeps its own
        compress(model, spec)
    model.reset()  # every query is an episode's first (bench methods are single-frame)
    images = [data["agent"][i], data["wrist"][i]]
    ms = timer.time_ms(lambda: model.predict_action(images, data["instruction"], data["proprio"][i],
                                                    unnorm_key=harness.UNNORM))
    return ms, model.last_stats


def run_compile_bench(
    *,
    mode: str,
    config: str = "tiny",
    device: str = "cpu",
    dtype: str | None = None,
    methods: Sequence[str] | None = None,
    queries: int = DEFAULT_QUERIES,
    warmup: int = 1,
    frames: Path,
    native_bf16: bool | None = None,
    fallback_layers: int | None = None,
    truncate_layers: int | None = None,
    ladder_warmup: bool = True,
    buckets: Sequence[int] | None = None,
    timer: Any | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Measure; the JSON-ready result (``rows``: one per configuration and variant).
    ``ladder_warmup=False`` leaves out ``model.warmup`` (the cold pass compiles what the
    episode meets; the rest of the ladder is never compiled: saves minutes at the 7B width)."""
    import torch

    from team_vla import compress
    import team_vla
    from team_vla.eval.compiled import warm_up

    say = log or (lambda _msg: None)
    native = has_native_bf16() if native_bf16 is None else native_bf16
    kwargs = {} if fallback_layers is None else {"fallback_layers": fallback_layers}
    plan: ModelPlan = plan_model(config, device, dtype, native_bf16=native, truncate_layers=truncate_layers, **kwargs)
    say(f"model: {plan.label} ({plan.reason})")
    t0 = time.perf_counter()
    eager = harness.build_model(plan)
    build_s = time.perf_counter() - t0
    specs = compile_specs(methods, eager.config.text.num_hidden_layers)
    data = episode_queries(frames, queries)
    timer = timer or harness.make_timer(torch.device(device))
    compiled = {name: twin(eager) for name in specs}
    cold: dict[str, dict[str, Any]] = {}
    warm: dict[str, dict[str, Any]] = {}
    for name, spec in specs.items():  # compile time, apart from the steady state below
        model = compiled[name]
        compress(model, spec)
        team_vla.compile(model, mode, buckets=buckets)
        before = counters()
        ms = [_forward(model, spec, data, i, timer, attach=False)[0] for i in range(queries)]
        met = sorted(graphs_met(model))
        cold[name] = {"query_ms": ms, "counters": delta(before, counters()), "graphs_met": [list(m) for m in met],
                      "buckets_met": len(met), "widths_met": sorted({m[2] for m in met})}
        say(f"{name}: cold pass over the episode: {sum(ms) / 1e3:.1f} s, {cold[name]['counters']}")
        if ladder_warmup:
            before = counters()
            report = warm_up(model, lambda m, n=name: say(f"{n}: {m}"))
            warm[name] = {**report, "counters": delta(before, counters())}
    samples: dict[tuple[str, str], list[float]] = {(n, v): [] for n in specs for v in VARIANTS}
    at_start = counters()
    for round_ in range(warmup + queries):
        i = max(0, round_ - warmup)
        for name, spec in specs.items():
            for variant in VARIANTS:
                model = eager if variant == "eager" else compiled[name]
                ms, _ = _forward(model, spec, data, i, timer, attach=variant == "eager")
                if round_ >= warmup:
                    samples[(name, variant)].append(ms)
        say(f"round {round_ + 1}/{warmup + queries} (query {i}) done")
    steady = delta(at_start, counters())
    compress(eager, None)
    rows = []
    base = samples[("full", "eager")]
    for name, spec in specs.items():
        for variant in VARIANTS:
            s = samples[(name, variant)]
            row: dict[str, Any] = {
                "config": name, "variant": variant,
                "method": "none" if spec is None else "team" if name.startswith("paper_budget") else name.rsplit("_", 1)[0],
                "options": None if spec is None else spec.to_dict(),
                "predict_action_ms": {"median": statistics.median(s), "p90": harness.p90(s), "min": min(s),
                                      "max": max(s), "samples": s},
                "speedup_vs_eager_full": harness.paired_ratio(base, s),
                "speedup_vs_eager_same_config": harness.paired_ratio(samples[(name, "eager")], s),
            }
            if variant == "compiled":
                c = cold[name]
                row.update({"cold_episode": c, "warmup": warm.get(name), "buckets": list(compiled[name].buckets or []),
                            "recompiles_within_buckets_met": recompiles(c["counters"]) <= c["buckets_met"]})
            rows.append(row)
    return {
        "benchmark": "team-vla bench --compile", "mode": mode, "config": config,
        "layers": eager.config.text.num_hidden_layers, "dtype": plan.dtype, "device": device, "queries": queries,
        "warmup": warmup, "ladder_warmup": ladder_warmup, "build_s": build_s, "instruction": data["instruction"],
        "episode": {"suite": "libero_spatial", "task": 0, "frames": str(frames), "actions": "fixed (fixed_action)",
                    "stride_env_steps": 8},
        "steady_counters": steady, "rows": rows, "env": _environment(plan, timer, native),
    }


def _environment(plan: ModelPlan, timer: Any, native: bool) -> dict[str, Any]:
    return harness.run_environment(plan, timer, native)


def _ms(r: dict[str, Any]) -> str:
    m = r["predict_action_ms"]
    return f"{m['median']:.1f} ({m['min']:.1f}-{m['max']:.1f})"


def markdown(result: dict[str, Any], command: str) -> str:
    """The table ``docs/history.md`` quotes, with what it was measured on."""
    from team_vla.bench.output import markdown_table

    env = result["env"]
    header = ("config", "variant", "latency median ms (min-max)", "p90 ms", "x eager full", "x eager same config",
              "cold pass: first query ms, all queries s", "cold pass: recompiles / graphs met (widths)",
              "warm-up s (graphs)")
    rows = []
    for r in result["rows"]:
        c, w = r.get("cold_episode"), r.get("warmup") or {}
        rows.append((
            r["config"], r["variant"], _ms(r), f"{r['predict_action_ms']['p90']:.1f}",
            f"{r['speedup_vs_eager_full']:.2f}x", f"{r['speedup_vs_eager_same_config']:.2f}x",
            f"{c['query_ms'][0]:.0f}, {sum(c['query_ms']) / 1e3:.1f}" if c else None,
            f"{recompiles(c['counters']):g} / {c['buckets_met']} ({', '.join(map(str, c['widths_met']))})" if c else None,
            f"{w['seconds']:.1f} ({w.get('graphs')})" if "seconds" in w else None,
        ))
    counts = ", ".join(f"{k} {v:g}" for k, v in result["steady_counters"].items())
    lines = [
        f"# team-vla bench --compile {result['mode']}", "", f"command: `{command}`", "",
        f"- model: {env['model']} ({env['model_reason']}); random weights, batch 1; built in {result['build_s']:.0f} s",
        f"- device: {result['device']} ({env.get('cuda') or env.get('processor') or env.get('machine')}), "
        f"threads {env['threads']}, cpu_count {env['cpu_count']}, native bf16 CPU: {env['native_bf16_cpu']}",
        f"- versions: team-vla {env['team_vla']}, torch {env['torch']}, python {env['python']}; {env['platform']}; "
        f"measured {env['time']}",
        f"- queries: {result['queries']} of a real LIBERO episode ({result['episode']['suite']} task "
        f"{result['episode']['task']}, fixed actions, one query every 8 env steps)",
        "- compile time apart: each compiled model first runs the episode's queries cold (each graph compiles at its "
        "first call; torch._dynamo counters read around the pass: recompiles must not exceed the graphs met, i.e. "
        "the (layer run, bucket width) pairs), then "
        + ("`model.warmup` compiles the rest of the ladder" if result["ladder_warmup"] else
           "no ladder warm-up (`--no-ladder-warmup`)"),
        f"- steady state: {result['warmup']} untimed round(s), then the {result['queries']} queries interleaved "
        "(query i of every row before query i + 1); speed-ups are medians over queries of the paired ratio at the "
        f"same query; torch._dynamo counters over these rounds: {counts or 'none'}",
        "", markdown_table(header, rows),
    ]
    if env["fallback"]:
        lines.insert(4, f"- **{'TRUNCATED' if '[TRUNCATED]' in env['model'] else 'FALLBACK'}**: {env['model_reason']}.")
    return "\n".join(lines) + "\n"


def write_compile_bench(result: dict[str, Any], out: Path, command: str) -> dict[str, str]:
    from team_vla.bench.output import write_json

    files = {"markdown": str(out / "compile_bench.md"), "json": str(out / "compile_bench.json")}
    write_json(Path(files["json"]), {**result, "command": command})
    Path(files["markdown"]).write_text(markdown(result, command))
    return files
