"""The vision towers alone at full size, stock vs each tower method, side by side in one run.

OpenVLA-OFT's fused DINOv2-L + SigLIP-So400m (2 views of 224 px) and pi0's SigLIP-So400m
(2 valid views), random weights (the speed is real, the values are not): one instance each,
only the tower method changes, interleaved rounds (stock, a, b, ..., stock, a, ...), the
speed-up the median over rounds of stock / method in the same round. Beside it the
FLOPs-ideal ratio of the towers (``team_vla.flops``: the tower method's merged lengths and
its matching matmuls), and the load average before each round. The towers hold 1.2 GB in
bfloat16, so this runs where the 7B (15 GB) does not fit.

    python benchmarks/towers_speedup.py --towers tome:r=10,-1 --towers tome:r=8,-1 --json docs/towers-bench/towers_speedup.json
    python benchmarks/towers_speedup.py --config tiny --repeats 2           # smoke run
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import torch

from team_vla.bench.timing import environment, write_json
from team_vla.cli.towers_arg import parse_towers
from team_vla.compress.towers import make_tower_method
from team_vla.flops.oft import tower_dims, vit_flops
from team_vla.flops.stages import siglip_tower_flops


def oft_towers(config: str, dtype: torch.dtype) -> tuple[Any, torch.Tensor]:
    from team_vla.models.openvla_oft import OFTConfig
    from team_vla.models.prismatic.vision import FusedVisionBackbone

    cfg = OFTConfig.full_size() if config == "full" else OFTConfig.tiny()
    torch.manual_seed(0)
    towers = FusedVisionBackbone(cfg).to(dtype).eval()
    s = towers.image_size
    return towers, torch.randn(1, 6 * cfg.num_images, s, s, dtype=dtype)


def pi0_siglip(config: str, dtype: torch.dtype) -> tuple[Any, torch.Tensor]:
    from team_vla.models.pi0 import Pi0Config
    from team_vla.models.pi0.vision import SiglipVisionTower

    cfg = (Pi0Config.pi0() if config == "full" else Pi0Config.tiny()).vision
    torch.manual_seed(0)
    tower = SiglipVisionTower(cfg).to(dtype).eval()
    return tower, torch.rand(2, 3, cfg.image_size, cfg.image_size, dtype=dtype) * 2 - 1


def oft_flops(towers: Any, method: Any) -> float:
    return 2 * sum(vit_flops(tower_dims(t, len(t.blocks), method)) for t in towers.towers().values())


def pi0_flops(tower: Any, method: Any) -> float:
    return 2 * siglip_tower_flops(tower.cfg, method)


def lengths(module: Any) -> dict[str, Any]:
    return {k: {"attn": [a for a, _ in v], "mlp": [m for _, m in v]} for k, v in module.tower_lengths().items()}


def bench(name: str, module: Any, x: torch.Tensor, specs: dict[str, Any], flops: Any, repeats: int,
          load: list[dict[str, Any]]) -> dict[str, Any]:
    methods = {label: (None if spec is None else make_tower_method(spec)) for label, spec in specs.items()}
    samples: dict[str, list[float]] = {label: [] for label in methods}
    info: dict[str, Any] = {}
    for rnd in range(repeats + 1):  # round 0 warms up
        load.append({"model": name, "round": rnd, "loadavg_1m_before": os.getloadavg()[0], "time": time.strftime("%H:%M:%S")})
        for label, method in methods.items():
            module.tower_method = method
            with torch.inference_mode():
                t = time.perf_counter()
                module(x)
                ms = (time.perf_counter() - t) * 1e3
            if rnd == 0:
                info[label] = {"flops": flops(module, method), "lengths": lengths(module),
                               "spec": None if specs[label] is None else [specs[label][0], specs[label][1]]}
                continue
            samples[label].append(ms)
            print(f"{name} round {rnd} {label:24s} {ms:9.1f} ms", flush=True)
    module.tower_method = None
    stock = samples["stock"]
    rows = {}
    for label, s in samples.items():
        paired = [b / v for b, v in zip(stock, s, strict=True)]
        ideal = info["stock"]["flops"] / info[label]["flops"]
        rows[label] = {"ms_median": statistics.median(s), "ms_samples": s, "speedup": statistics.median(paired),
                       "speedup_min": min(paired), "speedup_max": max(paired), "flops": info[label]["flops"],
                       "ideal_speedup": ideal, "realised": statistics.median(paired) / ideal, **info[label]}
        print(f"{name} {label:24s} {statistics.median(s):9.1f} ms  measured {rows[label]['speedup']:.2f}x "
              f"(min {min(paired):.2f}, max {max(paired):.2f})  FLOPs-ideal {ideal:.2f}x  "
              f"{info[label]['flops'] / 1e9:.0f} GFLOPs", flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["full", "tiny"], default="full")
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--towers", action="append", default=[], metavar="SPEC",
                        help="a tower method, repeatable (default: tome:r=10,-1)")
    parser.add_argument("--models", default="oft,pi0", help="comma list from oft, pi0")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    specs: dict[str, Any] = {"stock": None}
    for text in args.towers or ["tome:r=10,-1"]:
        specs[text] = parse_towers(text)
    load: list[dict[str, Any]] = []
    results: dict[str, Any] = {}
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        t0 = time.perf_counter()
        module, x = oft_towers(args.config, dtype) if name == "oft" else pi0_siglip(args.config, dtype)
        print(f"built {name} towers ({sum(p.numel() for p in module.parameters()) / 1e6:.0f} M parameters, "
              f"{args.dtype}) in {time.perf_counter() - t0:.1f} s", flush=True)
        results[name] = bench(name, module, x, specs, oft_flops if name == "oft" else pi0_flops, args.repeats, load)
        del module
    print("load average (1 min) before each round:", [round(r["loadavg_1m_before"], 2) for r in load])
    write_json(args.json, {"benchmark": "towers_speedup", "config": args.config, "dtype": args.dtype,
                           "repeats": args.repeats, "towers": args.towers, "results": results, "load": load,
                           "environment": environment()})


if __name__ == "__main__":
    main()
