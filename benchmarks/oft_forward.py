"""Time ``OpenVLAOFT.predict_action`` with random weights, split by stage and decoder layer.

Usage::

    python benchmarks/oft_forward.py --config full --repeats 5 --warmup 2 --json oft_full.json
    python benchmarks/oft_forward.py --config tiny --repeats 3

The full-size model (7.5 B parameters, bfloat16: ~15 GB) is built on the meta device and
filled from a shared pool of random normals, so building takes seconds of compute rather
than minutes of random-number generation; its values are meaningless, its speed is real.
Warm-up calls are discarded (the first forward after building is several times slower).
Each call's stages come from ``model.last_stats.timings_ms``: ``vision``, ``projector``
(fused + proprio), ``backbone`` (sequence assembly, compressor hooks, all layers, final
norm), ``head``; ``preprocess`` is the rest of the call (tokenizer, image pipeline,
proprio normalisation, un-normalisation). Per-layer times are measured with
``model.profile_layers = True``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

STAGES = ("preprocess", "vision", "projector", "backbone", "head", "total")
DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}
INSTRUCTION = "put both the alphabet soup and the tomato sauce in the basket"


def _summary(values: list[float]) -> dict[str, Any]:
    arr = np.asarray(values, dtype=np.float64)
    return {
        "median_ms": float(np.median(arr)),
        "p90_ms": float(np.percentile(arr, 90)),
        "min_ms": float(arr.min()),
        "all_ms": [float(v) for v in arr],
    }


def _inputs(config: OFTConfig, batch: int, seed: int) -> tuple[Any, Any, np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = [[rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(config.num_images)] for _ in range(batch)]
    proprio = rng.uniform(-0.5, 0.5, size=(batch, config.proprio_dim))
    if batch == 1:
        return frames[0], INSTRUCTION, proprio[0]
    return frames, [INSTRUCTION] * batch, proprio


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.threads:
        torch.set_num_threads(args.threads)
    config = OFTConfig.full_size() if args.config == "full" else OFTConfig.tiny()
    dtype = DTYPES[args.dtype]
    t0 = time.perf_counter()
    model = OpenVLAOFT.random(config, seed=0, dtype=dtype, device=args.device)
    build_s = time.perf_counter() - t0
    model.profile_layers = True
    images, instruction, proprio = _inputs(config, args.batch, seed=1)
    key = "libero_spatial_no_noops"
    for _ in range(args.warmup):
        model.predict_action(images, instruction, proprio, unnorm_key=key)
    per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
    per_layer: list[list[float]] = [[] for _ in range(config.text.num_hidden_layers)]
    seq_len = None
    for _ in range(args.repeats):
        t = time.perf_counter()
        model.predict_action(images, instruction, proprio, unnorm_key=key)
        total = (time.perf_counter() - t) * 1e3
        tm = model.last_stats.timings_ms
        inside = sum(tm[s] for s in ("vision", "projector", "backbone", "head"))
        for s in ("vision", "projector", "backbone", "head"):
            per_stage[s].append(tm[s])
        per_stage["preprocess"].append(total - inside)
        per_stage["total"].append(total)
        for i in range(config.text.num_hidden_layers):
            per_layer[i].append(tm[f"backbone.layer{i:02d}"])
        seq_len = model.last_stats.seq_len_per_layer[0]
    return {
        "benchmark": "oft_forward.predict_action",
        "config": args.config,
        "describe": config.describe(),
        "dtype": args.dtype,
        "device": args.device,
        "batch": args.batch,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
        "params": sum(p.numel() for p in model.parameters()),
        "build_s": build_s,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "seq_len": seq_len,
        "stages": {s: _summary(v) for s, v in per_stage.items()},
        "layers": [_summary(v) for v in per_layer],
    }


def report(result: dict[str, Any]) -> str:
    total = result["stages"]["total"]["median_ms"]
    lines = [
        f"{result['describe']}",
        f"dtype {result['dtype']}, device {result['device']}, batch {result['batch']}, threads {result['threads']}, "
        f"seq_len {result['seq_len']}, build {result['build_s']:.1f} s, {result['repeats']} repeats "
        f"after {result['warmup']} warm-up",
        f"{'stage':<12}{'median ms':>12}{'p90 ms':>12}{'share':>8}",
    ]
    for s in STAGES:
        st = result["stages"][s]
        lines.append(f"{s:<12}{st['median_ms']:>12.1f}{st['p90_ms']:>12.1f}{st['median_ms'] / total:>8.1%}")
    layers = result["layers"]
    med = [x["median_ms"] for x in layers]
    lines.append(
        f"backbone per layer: median of medians {np.median(med):.1f} ms, min {min(med):.1f}, max {max(med):.1f}, "
        f"sum {sum(med):.1f} ms"
    )
    for i, x in enumerate(layers):
        lines.append(f"  layer {i:02d}{x['median_ms']:>12.1f}{x['p90_ms']:>12.1f}")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", choices=("tiny", "full"), default="tiny")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--dtype", choices=tuple(DTYPES), default="bf16")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--json", type=Path, default=None, help="write the full result here")
    args = p.parse_args(argv)
    for name in ("repeats", "batch"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        p.error(f"--warmup must be >= 0, got {args.warmup}")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    result = run(args)
    print(report(result))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
