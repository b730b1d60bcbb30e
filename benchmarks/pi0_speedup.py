"""pi0 at its full shape (3.5 B, random weights): openpi's layout vs masked-slot drop vs TEAM vs peers.

One model instance; only the compressor and the drop flag change between configurations,
which run in interleaved rounds so machine noise hits all alike. Inputs are a LIBERO query:
two valid camera slots and the masked third, a 15-token prompt of 48 slots. Timed per
configuration, in one ``sample_actions`` call: the prefix (SigLIP + projector + the 18-layer
PaliGemma loop, the method's own selection and merge inside; the model's own timers) and the
call end to end (prefix plus the 10 expert steps over the cached K/V). Reported: medians, speed-ups vs openpi's layout (all 816 slots
computed, as openpi does) and vs the drop alone, analytic FLOPs at the token counts that ran,
and the method's own time. Peers (FastV, ToMe) come from ``team_vla.methods`` where present.

    python benchmarks/pi0_speedup.py --json results/pi0_speedup.json        # full pi0, bf16
    python benchmarks/pi0_speedup.py --dtype float32 --depth 6 --vision-depth 9   # full width, a third of the layers
    python benchmarks/pi0_speedup.py --config tiny --repeats 2               # smoke run
    python benchmarks/pi0_speedup.py --towers tome:r=10,-1                   # + TEAM / FastV with ToMe in SigLIP

``--towers SPEC`` (docs/towers.md) adds the drop, TEAM (paper budget, libero_spatial) and FastV
again with that tower method in SigLIP (``<config>+towers``); SigLIP's FLOPs are priced at its
merged lengths.

``--depth`` / ``--vision-depth`` keep every width and shrink only the layer counts (both Gemmas
share the depth: the expert reads the prefix K/V layer by layer); on a CPU without native
bf16 (bf16 matmuls ~8x slower than float32) and little memory this is the way to measure the
full width. Noise: every per-round sample, the per-round ratios' min / max, and the load
average around each round are written to the JSON and printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import torch

from team_vla import TeamConfig, compress
from team_vla.flops.pi0 import pi0_analytic_flops
from team_vla.bench.harness import make_timer
from team_vla.bench.timing import environment, write_json
from team_vla.compress import Compressor
from team_vla.models.pi0 import Pi0, Pi0Config

TEXT_TOKENS = 15  # BOS + 13 task ids + "\n": a typical LIBERO instruction


def make_inputs(config: Pi0Config, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    s = config.vision.image_size
    images = torch.randint(0, 256, (1, config.num_views, 3, s // 16, s // 16), generator=g).float()
    images = images.repeat_interleave(16, -1).repeat_interleave(16, -2)  # smooth 16 x 16 blocks
    images = images / 255 * 2 - 1
    images[:, 2] = -1.0  # the masked third slot (zeros in uint8)
    masks = torch.tensor([[True, True, False]])
    tokens = torch.zeros(1, config.max_token_len, dtype=torch.long)
    body = torch.randint(1000, min(config.vlm.vocab_size, 250000), (TEXT_TOKENS - 2,), generator=g)
    tokens[0, :TEXT_TOKENS] = torch.cat([torch.tensor([2]), body, torch.tensor([108 % config.vlm.vocab_size])])
    state = torch.zeros(1, config.action_dim)
    state[0, :8] = torch.rand(8, generator=g) * 2 - 1
    noise = torch.randn(1, config.action_horizon, config.action_dim, generator=g)
    return {"images": images, "image_masks": masks, "tokens": tokens, "token_masks": tokens != 0, "state": state, "noise": noise}


def peer_specs(depth: int) -> dict[str, Any]:
    """FastV and ToMe at their defaults (layers fitted to the depth), if the methods exist here."""
    try:
        from team_vla.compress.api import registry
    except ImportError:
        return {}
    out = {}
    for name in ("fastv", "tome"):
        entry = registry().get(name)
        if entry is None or entry.options is None:
            continue
        opts = entry.options()
        out[name] = opts.fit_to_depth(depth) if hasattr(opts, "fit_to_depth") else opts
    return out


def configs(model: Pi0, towers: Any = None) -> dict[str, tuple[Any, bool, Any]]:
    """name -> (method, drop_masked_slots, tower spec or None)."""
    out: dict[str, tuple[Any, bool]] = {"openpi_layout": (None, False), "drop": (None, True)}
    # Random weights give random anchors: the paper's average budget (196 visual tokens after
    # stage 1, M = 80) is reproduced exactly with context sampling alone (as team_speedup.py).
    out["team_paper_budget_196_M80"] = (
        TeamConfig(context_ratio=196 / 512, use_anchors=False, merge_budget=80, merge_layer=model.num_backbone_layers // 2),
        True,
    )
    out["team_libero_spatial"] = (model.team_preset("libero_spatial"), True)
    for name, spec in peer_specs(model.num_backbone_layers).items():
        out[name] = (spec, True)
    with_towers = {f"{k}+towers": (m, d, towers) for k, (m, d) in out.items()
                   if towers is not None and k in ("drop", "team_paper_budget_196_M80", "team_libero_spatial", "fastv")}
    return {**{k: (m, d, None) for k, (m, d) in out.items()}, **with_towers}


def analytic_flops(model: Pi0, seq: list[int], keys: list[int], mlp: list[int], views: int) -> dict[str, float]:
    """The library's pi0 FLOPs model (:mod:`team_vla.flops.pi0`: SigLIP on ``views``
    images, the prefix at the positions computed, its last layer K/V only, 10 expert steps over
    each layer's keys)."""
    f = pi0_analytic_flops(model.config, views, seq, keys, mlp, towers=model.tower_method)
    return {"siglip": f.vision + f.projector, "prefix": f.backbone, "expert_10_steps": f.head, "total": f.total}


def shrink_depth(cfg: Pi0Config, depth: int | None, vision_depth: int | None) -> Pi0Config:
    """The same widths with fewer layers (both Gemmas share ``depth``)."""
    from dataclasses import replace

    if depth is not None:
        if depth < 1:
            raise SystemExit(f"--depth must be >= 1, got {depth}")
        cfg = cfg.with_(vlm=replace(cfg.vlm, depth=depth), expert=replace(cfg.expert, depth=depth))
    if vision_depth is not None:
        if vision_depth < 1:
            raise SystemExit(f"--vision-depth must be >= 1, got {vision_depth}")
        cfg = cfg.with_(vision=replace(cfg.vision, num_hidden_layers=vision_depth))
    return cfg


def spread(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["full", "pi05", "tiny"], default="full")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    parser.add_argument("--depth", type=int, default=None, help="Gemma layers (VLM and expert); default the config's")
    parser.add_argument("--vision-depth", type=int, default=None, help="SigLIP layers; default the config's")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N]: the model is built there (meta, then filled)")
    parser.add_argument("--towers", default=None, metavar="SPEC",
                        help="also run drop, TEAM and FastV with this tower method, e.g. tome:r=10,-1 (docs/towers.md)")
    args = parser.parse_args()
    from team_vla.cli.towers_arg import parse_towers

    towers = parse_towers(args.towers) if args.towers else None
    cfg = {"full": Pi0Config.pi0(), "pi05": Pi0Config.pi05(), "tiny": Pi0Config.tiny()}[args.config]
    cfg = shrink_depth(cfg, args.depth, args.vision_depth)
    dtype = torch.bfloat16 if args.dtype == "bfloat16" else torch.float32
    t0 = time.perf_counter()
    device = torch.device(args.device)
    model = Pi0.random(cfg, seed=0, dtype=dtype, device=device)
    timer = make_timer(device)  # CUDA events on a GPU (the actions stay on the device), perf_counter on a CPU
    n_params = sum(p.numel() for p in model.parameters())
    print(f"built {args.config} pi0 ({n_params / 1e9:.3f} B unique parameters, {args.dtype}) in {time.perf_counter() - t0:.1f} s")
    x = make_inputs(cfg)
    names = configs(model, towers)
    samples: dict[str, dict[str, list[float]]] = {n: {"prefix": [], "total": []} for n in names}
    info: dict[str, dict[str, Any]] = {}
    load: list[dict[str, Any]] = []
    for rnd in range(args.repeats + 1):  # round 0 warms up
        load.append({"round": rnd, "loadavg_1m_before": os.getloadavg()[0], "time": time.strftime("%H:%M:%S")})
        for name, (method, drop, tower_spec) in names.items():
            compress(model, method, towers=tower_spec)
            model.config = cfg.with_(drop_masked_slots=drop)
            with torch.inference_mode():
                t_total = timer.time_ms(lambda: model.sample_actions(**x)) / 1e3
                stats = model.last_stats
                t_prefix = (stats.timings_ms["vision"] + stats.timings_ms["prefix"]) / 1e3
                if rnd == 0:  # positions computed per layer (padding included), for the FLOPs
                    cache = model.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"])
                    stats = model.last_stats
            if rnd == 0:
                lens = [kv.key.shape[2] for kv in cache.kv]  # positions computed (padding included)
                # tokens each MLP ran on, counted like the positions (0: K/V only)
                mlp = [0 if m[0] == 0 else n - (sq[0] - m[0])
                       for n, sq, m in zip(lens, stats.seq_len_per_layer, stats.mlp_len_per_layer)]
                views = 3 if not drop else 2
                info[name] = {
                    "prefix_len_per_layer": lens,
                    "mlp_len_per_layer": mlp,
                    "flops": analytic_flops(model, lens, lens, mlp, views),
                    "method_ms": {k: v for k, v in stats.timings_ms.items() if k in ("stage1", "stage2") or k.startswith(("fastv", "tome"))},
                    "method": type(model.compressor).__name__,
                    "towers": None if tower_spec is None else {"spec": [tower_spec[0], tower_spec[1]],
                                                               "siglip_tokens_per_layer": model.tower_lengths()["siglip"]},
                }
                continue
            samples[name]["prefix"].append(t_prefix)
            samples[name]["total"].append(t_total)
            print(f"round {rnd} {name:28s} prefix {t_prefix * 1e3:8.0f} ms   sample_actions {t_total * 1e3:8.0f} ms", flush=True)
    compress(model, Compressor())
    base, drop = samples["openpi_layout"], samples["drop"]
    rows = {}
    print(f"\n{'config':28s} {'prefix ms':>10s} {'e2e ms':>10s} {'prefix x':>9s} {'e2e x':>7s} {'e2e x drop':>10s} "
          f"{'GFLOPs':>8s} {'FLOPs x':>8s} {'tokens L0/L17':>14s}")
    for name, s in samples.items():
        pm, tm = statistics.median(s["prefix"]), statistics.median(s["total"])
        paired = [b / t for b, t in zip(base["total"], s["total"])]
        paired_prefix = [b / t for b, t in zip(base["prefix"], s["prefix"])]
        paired_drop = [b / t for b, t in zip(drop["total"], s["total"])]
        fl = info[name]["flops"]["total"]
        rows[name] = {
            "e2e_speedup_vs_openpi_layout_per_round": spread(paired),
            "prefix_speedup_vs_openpi_layout_per_round": spread(paired_prefix),
            "e2e_ms_per_round": spread([t * 1e3 for t in s["total"]]),
            "prefix_ms_median": pm * 1e3, "sample_actions_ms_median": tm * 1e3,
            "prefix_speedup_vs_openpi_layout": statistics.median(paired_prefix),
            "e2e_speedup_vs_openpi_layout": statistics.median(paired),
            "e2e_speedup_vs_drop": statistics.median(paired_drop),
            "flops_speedup_vs_openpi_layout": info["openpi_layout"]["flops"]["total"] / fl,
            **info[name], "samples_s": s,
        }
        lens = info[name]["prefix_len_per_layer"]
        print(f"{name:28s} {pm * 1e3:10.0f} {tm * 1e3:10.0f} {rows[name]['prefix_speedup_vs_openpi_layout']:9.2f} "
              f"{rows[name]['e2e_speedup_vs_openpi_layout']:7.2f} {rows[name]['e2e_speedup_vs_drop']:10.2f} "
              f"{fl / 1e9:8.0f} {rows[name]['flops_speedup_vs_openpi_layout']:8.2f} {lens[0]:>7d}/{lens[-1]:<6d}")
        print(f"{'':28s} per-round e2e x min/max {min(paired):.2f}/{max(paired):.2f}, prefix x "
              f"{min(paired_prefix):.2f}/{max(paired_prefix):.2f}, e2e ms min/max {min(s['total']) * 1e3:.0f}/"
              f"{max(s['total']) * 1e3:.0f}")
        if info[name]["method_ms"]:
            print(f"{'':28s} method's own time (warm-up round): {info[name]['method_ms']}")
    print("load average (1 min) before each round:", [round(r["loadavg_1m_before"], 2) for r in load])
    write_json(args.json, {"benchmark": "pi0_speedup", "config": args.config, "dtype": args.dtype,
                           "device": str(device), "timer": timer.kind,
                           "depth": cfg.vlm.depth, "vision_depth": cfg.vision.num_hidden_layers,
                           "repeats": args.repeats, "params": n_params, "results": rows, "load": load,
                           "towers": args.towers,
                           "environment": environment()})


if __name__ == "__main__":
    main()
