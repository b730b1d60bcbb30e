"""TEAM and every competing method side by side in one run, against the full model.

Configurations (all on the *same* model instance, only the compressor changes, in
interleaved rounds so machine noise hits all alike): the full model; TEAM at the paper
budget (196 kept after stage 1, M = 80, merge before layer 16) and each preset; every
registered method at (a) its published default and (b) a budget matched to TEAM's FLOPs at
the paper budget. The matched budget (``keep``, or ``r`` for ToMe) is found from real
traces: a probe model with the same token geometry and depth but tiny width runs the
method at candidate budgets, and ``trace_flops`` prices each trace at the benchmark
model's shape (vision towers included); the closest budget wins.

Reported per configuration: visual tokens entering each layer, FLOPs % of the full model
(towers included; TEAM's own matmuls included), backbone and ``predict_action`` speed-ups
(median over rounds of the paired ratio full / method in the same round), and the method's
own timed work (selection, scoring, merging; attention probabilities at the scoring
layers are inside the backbone time) as % of the full forward.

    python benchmarks/methods_speedup.py --json results/methods_speedup.json        # 7B, bf16, CPU
    python benchmarks/methods_speedup.py --config tiny --repeats 2 --warmup 1       # smoke run

Consecutive-query mode (``--consecutive N``, see ``team_vla.bench.consecutive``): the temporal
methods (VLA-Cache, SpecPrune-VLA at its defaults and with its dynamic stage) and TEAM on N
queries of a real LIBERO episode, each configuration keeping its own per-episode state across the
sequence and getting every executed env step's frames as the rollout hands them (``--only`` picks
configurations, ``full`` always runs):

    python benchmarks/methods_speedup.py --consecutive 10 --frames results/libero_steps.npz --json results/temporal.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from typing import Any, Sequence

import torch

from team_vla import TeamConfig, compress
from team_vla.flops.oft import trace_flops
from team_vla.bench.harness import INSTRUCTION, PEERS, make_inputs, method_flops, run_lengths, run_once, team_configs
from team_vla.bench.timing import environment, write_json
from team_vla.compress.api import make_options, registry
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT


#: the other published modes of a method, at their defaults, beside its default row (name -> method, options)
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "sparsevlm_v2_default": ("sparsevlm", {"version": "2.0"}),  # the code's USE_VERSION=2_0
    "tome_codeorder_default": ("tome", {"order": "tome"}),  # survivors in ToMe's [unmerged A, B] order
}


def knob(method: str) -> str:
    return "r" if method == "tome" else "keep"


def matched_budget(method: str, default: Any, probe: OpenVLAOFT, model: OpenVLAOFT, target: float, full: float,
                   frames: Any, proprio: Any, visual: int) -> tuple[int, float]:
    """The knob value (on top of ``default``) whose traced FLOPs, priced at ``model``'s
    shape, come closest to ``target``."""
    name = knob(method)
    cache: dict[int, float] = {}

    def frac(value: int) -> float:
        if value not in cache:
            _, stats = run_once(probe, default.replace(**{name: value}), frames, proprio)
            cache[value] = trace_flops(model, stats.seq_len_per_layer).total / full
        return cache[value]

    lo, hi = (max(1, getattr(default, "key_tokens", 1)), visual) if name == "keep" else (0, visual // 2)
    # FLOPs grow with keep and shrink with r: bisect on the monotone direction
    while hi - lo > 1:
        mid = (lo + hi) // 2
        above = frac(mid) > target
        if (name == "keep") == above:
            hi = mid
        else:
            lo = mid
    best = min((lo, hi), key=lambda v: abs(frac(v) - target))
    return best, frac(best)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["full", "tiny"], default="full")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--layers", type=int, default=None,
                        help="truncate the backbone (the float32 fallback on CPUs without native bf16), labelled")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (median over them), >= 5 for reports")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--only", nargs="*", default=None, help="subset of config names (full always runs)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--consecutive", type=int, default=None,
                        help="consecutive-query mode: N queries of a LIBERO episode (temporal methods)")
    parser.add_argument("--frames", default="results/libero_steps.npz",
                        help="consecutive mode: every env step's frames (rendered from LIBERO and saved here if missing)")
    parser.add_argument("--no-team", action="store_true", help="consecutive mode: leave TEAM out")
    args = parser.parse_args(argv)
    if args.consecutive is not None and args.consecutive < 1:
        parser.error(f"--consecutive must be >= 1, got {args.consecutive}")

    dtype = getattr(torch, args.dtype)
    device = torch.device(args.device)
    cfg = OFTConfig.full_size() if args.config == "full" else OFTConfig.tiny()
    if args.layers is not None:
        cfg = cfg.with_(text=replace(cfg.text, num_hidden_layers=args.layers))
    depth = cfg.text.num_hidden_layers
    t0 = time.perf_counter()
    model = OpenVLAOFT.random(cfg, seed=0, dtype=dtype, device=device)  # built on the meta device, filled on the target (no 15 GB host copy)
    print(f"built {args.config} model ({depth} layers) in {time.perf_counter() - t0:.1f} s ({args.dtype}, {device})",
          flush=True)
    label = f"{args.config} ({depth} layers{', truncated' if args.layers else ''}), {args.dtype}, {device}"
    if args.consecutive is not None:
        from team_vla.bench.consecutive import run_consecutive  # noqa: PLC0415

        result = {"benchmark": "methods_speedup_consecutive", "model": args.config, "layers": depth,
                  "truncated": args.layers is not None, "dtype": args.dtype, "device": str(device),
                  **run_consecutive(model, args, label), "env": environment()}
        write_json(args.json, result)
        return result
    tiny = OFTConfig.tiny()
    probe = OpenVLAOFT.random(tiny.with_(text=replace(tiny.text, num_hidden_layers=depth)), seed=0)
    frames, proprio = make_inputs(0)
    n_instr = int(model.processor([frames], [INSTRUCTION])["instruction_mask"].sum())

    # ---------------------------------------------------------------- configurations
    specs: dict[str, Any] = dict(team_configs(196, 80))
    if depth <= 16:  # short backbones merge in the middle
        specs = {k: (v.replace(merge_layer=depth // 2) if v is not None else None) for k, v in specs.items()}
    _, full_stats = run_once(probe, None, frames, proprio)
    full_flops = trace_flops(model, full_stats.seq_len_per_layer).total
    visual = full_stats.visual_in[0]
    paper = next(k for k in specs if k.startswith("paper_budget"))
    _, paper_stats = run_once(probe, specs[paper], frames, proprio)
    target = method_flops(model, specs[paper], paper_stats, n_instr) / full_flops
    print(f"TEAM paper budget: {100 * target:.1f} % of the full model's FLOPs (towers included)", flush=True)
    def wanted(name: str) -> bool:
        return not args.only or name == "full" or name in args.only

    matched: dict[str, Any] = {}
    assert set(PEERS) <= set(registry())
    for method in PEERS:
        default = make_options(method).fit_to_depth(depth)
        specs[f"{method}_default"] = default
        if not wanted(f"{method}_matched"):
            continue
        value, frac = matched_budget(method, default, probe, model, target, full_flops, frames, proprio, visual)
        specs[f"{method}_matched"] = default.replace(**{knob(method): value})
        matched[method] = {knob(method): value, "flops_fraction": frac}
        print(f"  {method}: matched {knob(method)}={value} -> {100 * frac:.1f} %", flush=True)
    method_of = {f"{m}_{kind}": m for m in PEERS for kind in ("default", "matched")}
    for name, (method, options) in VARIANTS.items():
        specs[name], method_of[name] = make_options(method, **options).fit_to_depth(depth), method
    specs = {k: v for k, v in specs.items() if wanted(k)}

    # ---------------------------------------------------------------- interleaved rounds
    samples: dict[str, dict[str, list[float]]] = {k: {"total": [], "backbone": [], "overhead": []} for k in specs}
    traces: dict[str, Any] = {}
    for round_ in range(args.warmup + args.repeats):
        for name, spec in specs.items():
            total, st = run_once(model, spec, frames, proprio)
            if round_ < args.warmup:
                continue
            own = sum(v for k, v in st.timings_ms.items() if k.startswith("method.") or k in ("stage1", "stage2"))
            samples[name]["total"].append(total)
            samples[name]["backbone"].append(st.timings_ms["backbone"])
            samples[name]["overhead"].append(own)
            traces[name] = (st.seq_len_per_layer, st)
        print(f"round {round_ + 1}/{args.warmup + args.repeats} done", flush=True)
    compress(model, None)

    full_total = statistics.median(samples["full"]["total"])
    non_visual = full_stats.seq_len_per_layer[0][0] - visual
    rows = []
    header = f"{'config':<26}{'visual tokens per layer':<40}{'FLOPs %':>8}{'x backbone':>11}{'x predict':>10}{'own %':>7}"
    print("\n" + header)
    for name, spec in specs.items():
        s = samples[name]
        seq, st = traces[name]
        per_layer = [max(0, row[0] - non_visual) if row[0] else 0 for row in seq]
        flops = method_flops(model, spec, st, n_instr) / full_flops
        paired_total = statistics.median(f / t for f, t in zip(samples["full"]["total"], s["total"]))
        paired_bb = statistics.median(f / t for f, t in zip(samples["full"]["backbone"], s["backbone"]))
        own = statistics.median(s["overhead"])
        row = {
            "config": name,
            "method": "none" if spec is None else ("team" if isinstance(spec, TeamConfig) else method_of[name]),
            "options": None if spec is None else spec.to_dict(),
            "visual_tokens_per_layer": per_layer,
            "seq_len_per_layer": [r[0] for r in seq],
            "flops_percent": 100 * flops,
            "speedup_backbone": paired_bb,
            "speedup_predict_action": paired_total,
            "predict_action_ms": {"median": statistics.median(s["total"]), "samples": s["total"]},
            "backbone_ms": {"median": statistics.median(s["backbone"]), "samples": s["backbone"]},
            "own_ms": {"median": own, "samples": s["overhead"]},
            "own_percent_of_full_forward": 100 * own / full_total,
        }
        rows.append(row)
        print(f"{name:<26}{run_lengths(per_layer):<40}{row['flops_percent']:>7.1f}%{paired_bb:>10.2f}x"
              f"{paired_total:>9.2f}x{row['own_percent_of_full_forward']:>6.2f}%")
    print(f"\n{label}; {args.repeats} timed rounds after {args.warmup} warm-up, interleaved; speed-ups are the median "
          "over rounds of full / config in the same round; FLOPs include the vision towers.")
    result = {
        "benchmark": "methods_speedup",
        "model": args.config,
        "layers": depth,
        "truncated": args.layers is not None,
        "dtype": args.dtype,
        "device": str(device),
        "repeats": args.repeats,
        "warmup": args.warmup,
        "instruction": INSTRUCTION,
        "team_paper_flops_fraction": target,
        "matched": matched,
        "rows": rows,
        "env": environment(),
    }
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
