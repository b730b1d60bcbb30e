"""Full OpenVLA-OFT vs TEAM, side by side in one run, on the real 7B shape (random weights).

Every configuration runs on the *same* model instance (only the compressor changes), in
interleaved rounds (full, team-a, team-b, ..., full, team-a, ...), so machine noise hits all
of them alike. Timed: ``predict_action`` end to end (image pipeline, vision, projector,
backbone with TEAM's own selection and merge inside, head, un-normalisation) and the
backbone stage alone (which includes TEAM's stage-1 and stage-2 work). Reported per
config: medians, speed-ups vs the full model, the FLOPs-ideal backbone speed-up at the
token counts that actually ran, their ratio (how much of the ideal we realise), and TEAM's
own overhead as a share of the full forward.

    python benchmarks/team_speedup.py --json results/team_speedup.json          # 7B, bf16, CPU
    python benchmarks/team_speedup.py --config tiny --repeats 3                   # smoke run
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import torch

from team_vla import TeamConfig, compress
from team_vla.flops.oft import oft_analytic_flops, team_method_flops
from team_vla.bench.harness import INSTRUCTION, make_inputs, team_configs
from team_vla.bench.timing import environment, write_json
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

# shared with methods_speedup.py and `team-vla bench` (team_vla.bench.harness)
configs = team_configs

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["full", "tiny"], default="full")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (median over them), >= 5 for reports")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--only", nargs="*", default=None, help="subset of config names (full always runs)")
    parser.add_argument("--paper-kept", type=int, default=196)
    parser.add_argument("--paper-m", type=int, default=80)
    parser.add_argument("--profile-layers", action="store_true", help="also time every decoder layer (where the time goes)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    dtype = getattr(torch, args.dtype)
    device = torch.device(args.device)
    t0 = time.perf_counter()
    cfg = OFTConfig.full_size() if args.config == "full" else OFTConfig.tiny()
    model = OpenVLAOFT.random(cfg, seed=0, dtype=dtype, device=device)  # built on the meta device, filled on the target (no 15 GB host copy)
    print(f"built {args.config} model in {time.perf_counter() - t0:.1f} s ({args.dtype}, {device})", flush=True)
    model.profile_layers = args.profile_layers
    frames, proprio = make_inputs(0)
    methods = configs(args.paper_kept, args.paper_m)
    if args.only:
        methods = {k: v for k, v in methods.items() if k == "full" or k in args.only}
    if cfg.text.num_hidden_layers <= 16:  # tiny models: merge in the middle
        methods = {
            k: (v.replace(merge_layer=cfg.text.num_hidden_layers // 2) if v is not None else None)
            for k, v in methods.items()
        }

    samples: dict[str, dict[str, list[float]]] = {k: {"total": [], "backbone": [], "overhead": [], "vision": [], "layers": []} for k in methods}
    tokens: dict[str, Any] = {}
    for round_ in range(args.warmup + args.repeats):
        for name, team in methods.items():
            compress(model, team)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t = time.perf_counter()
            model.predict_action(frames, INSTRUCTION, proprio, unnorm_key="libero_spatial_no_noops")
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            total = time.perf_counter() - t
            st = model.last_stats
            if round_ < args.warmup:
                continue
            samples[name]["total"].append(total * 1e3)
            samples[name]["backbone"].append(st.timings_ms["backbone"])
            samples[name]["overhead"].append(st.timings_ms.get("stage1", 0.0) + st.timings_ms.get("stage2", 0.0))
            samples[name]["vision"].append(st.timings_ms["vision"])
            layer_ms = [v for k, v in sorted(st.timings_ms.items()) if k.startswith("backbone.layer")]
            samples[name]["layers"].append(sum(layer_ms))
            samples[name].setdefault("per_layer", []).append(layer_ms)
            tokens[name] = {
                "visual_after_stage1": st.visual_after_stage1[0] if st.visual_after_stage1 else None,
                "visual_after_stage2": st.visual_after_stage2[0] if st.visual_after_stage2 else None,
                "seq_len_per_layer": [row[0] for row in st.seq_len_per_layer],
            }
        print(f"round {round_ + 1}/{args.warmup + args.repeats} done", flush=True)

    full_total = statistics.median(samples["full"]["total"])
    full_bb = statistics.median(samples["full"]["backbone"])
    full_flops = oft_analytic_flops(model, tokens["full"]["seq_len_per_layer"]).backbone
    n_instr = None
    rows = []
    print(
        f"\n{'config':<30}{'kept1':>7}{'kept2':>7}{'total ms':>10}{'bb ms':>9}{'x total':>9}{'x bb':>7}"
        f"{'x ideal':>9}{'real/ideal':>11}{'ovh ms':>8}{'ovh %':>7}"
    )
    for name in methods:
        s = samples[name]
        total, bb, ovh = (statistics.median(s[k]) for k in ("total", "backbone", "overhead"))
        tk = tokens[name]
        flops = oft_analytic_flops(model, tk["seq_len_per_layer"])
        kept1 = sum(tk["visual_after_stage1"]) if tk["visual_after_stage1"] else 512
        kept2 = tk["visual_after_stage2"] if tk["visual_after_stage2"] is not None else kept1
        team = methods[name]
        if team is not None:
            n_instr = n_instr or int(model.processor([frames], [INSTRUCTION])["instruction_mask"].sum())
            flops.method = team_method_flops(
                n_instr, 512, kept1, team.merge_budget, n_instr + 56, cfg.text.hidden_size
            )
        ideal = full_flops / (flops.backbone + flops.method)
        # Paired ratios: each round's full run against the same round's TEAM run, then the
        # median over rounds. Robust to this machine's speed drifting between rounds.
        paired_total = statistics.median(f / t for f, t in zip(samples["full"]["total"], s["total"]))
        paired_bb = statistics.median(f / t for f, t in zip(samples["full"]["backbone"], s["backbone"]))
        row = {
            "config": name,
            "team_config": team.to_dict() if team is not None else None,
            "visual_after_stage1": kept1,
            "visual_after_stage2": kept2,
            "seq_len_per_layer": tk["seq_len_per_layer"],
            "predict_action_ms": {"median": total, "samples": s["total"]},
            "backbone_ms": {"median": bb, "samples": s["backbone"]},
            "overhead_ms": {"median": ovh, "samples": s["overhead"]},
            "speedup_predict_action": paired_total,
            "speedup_backbone": paired_bb,
            "speedup_predict_action_of_medians": full_total / total,
            "speedup_backbone_of_medians": full_bb / bb,
            "speedup_backbone_flops_ideal": ideal,
            "realised_over_ideal": paired_bb / ideal,
            "overhead_percent_of_full_forward": 100 * ovh / full_total,
            "vision_ms": {"median": statistics.median(s["vision"])},
        }
        if args.profile_layers:
            per_layer = [statistics.median(col) for col in zip(*s["per_layer"])]
            row["per_layer_ms_median"] = per_layer
            row["backbone_outside_layers_ms"] = bb - statistics.median(s["layers"])
        rows.append(row)
        print(
            f"{name:<30}{kept1:>7}{kept2:>7}{total:>10.1f}{bb:>9.1f}{row['speedup_predict_action']:>8.2f}x"
            f"{row['speedup_backbone']:>6.2f}x{ideal:>8.2f}x{row['realised_over_ideal']:>11.2f}{ovh:>8.2f}"
            f"{row['overhead_percent_of_full_forward']:>6.2f}%"
        )
    if args.profile_layers:
        print("\nwhere the backbone time goes (medians, ms):")
        for row in rows:
            per = row["per_layer_ms_median"]
            seq = row["seq_len_per_layer"]
            groups: dict[int, list[float]] = {}
            for n, t in zip(seq, per):
                groups.setdefault(n, []).append(t)
            desc = ", ".join(f"{len(ts)} layers at {n} tokens: {statistics.fmean(ts):.1f}/layer" for n, ts in groups.items())
            print(f"  {row['config']:<28} {desc}; outside the layers {row['backbone_outside_layers_ms']:.1f}")
    print(
        f"\n{args.repeats} timed rounds after {args.warmup} warm-up, interleaved; times are medians, speed-ups the"
        " median over rounds of (full / config) in the same round. 'x ideal' = backbone FLOPs"
        " of the full model over TEAM's (its own matmuls included) at the token counts that ran."
    )
    write_json(
        args.json,
        {
            "benchmark": "team_speedup",
            "model": args.config,
            "dtype": args.dtype,
            "device": str(device),
            "repeats": args.repeats,
            "warmup": args.warmup,
            "instruction": INSTRUCTION,
            "rows": rows,
            "env": environment(),
        },
    )


if __name__ == "__main__":
    main()
