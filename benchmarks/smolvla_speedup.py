"""SmolVLA at its real size (450 M parameters, float32, random weights): the full model beside
TEAM and every single-frame peer, measured side by side in one run, FLOPs-ideal beside each ratio.

One model instance; only the compressor changes between configurations, which run in
interleaved rounds (round 0 warms up) so machine noise hits all alike. The input is a LIBERO
query as LeRobot's pipeline builds it: two 256 x 256 frames (smooth synthetic content, as
``team-vla bench``), a real LIBERO instruction (17 words + the newline = 18 tokens, padded to
48 as ``smolvla_base``'s processor does; the padding is dropped before layer 0, exactly), the
8-d state. Timed per configuration in one ``predict_action``: the tower + connector, the
16-layer prefix (the method's own work inside), the 10 expert steps, end to end. Reported:
medians, paired per-round speed-ups vs the full model (end to end and prefix), FLOPs-ideal
speed-ups from the library's FLOPs model at the token counts that ran (``team_vla.flops.
smolvla``; the methods' own scoring matmuls are not in it), the method's own time, the load
average before each round. ``lerobot_layout`` computes all 177 prefix slots (text padding
kept, as LeRobot does).

    python benchmarks/smolvla_speedup.py --json docs/smolvla_speedup.json       # real size
    python benchmarks/smolvla_speedup.py --config tiny --repeats 1               # smoke run
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from typing import Any

import numpy as np
import torch

from team_vla import compress
from team_vla.bench.timing import environment, write_json
from team_vla.compress import Compressor
from team_vla.flops.smolvla import smolvla_trace_flops
from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"
PEERS = ("random", "uniform", "fastv", "sparsevlm", "efficientvla", "tome")
#: random / uniform keep 196 of 512 by default (TEAM's paper-average stage-1 count); scaled to
#: SmolVLA's 128 visual tokens that is 49 (at 196 they would keep everything here)
SCALED_KEEP = 49


def make_inputs(seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(2, 16, 16, 3), dtype=np.uint8)
    return [np.kron(b, np.ones((16, 16, 1), dtype=np.uint8)) for b in base], rng.uniform(-0.5, 0.5, size=8)


def configs(model: SmolVLA) -> dict[str, tuple[Any, bool]]:
    """name -> (method options or None, drop_masked_slots)."""
    from team_vla.compress.api import make_options

    out: dict[str, tuple[Any, bool]] = {"full": (None, True), "lerobot_layout": (None, False)}
    for suite in ("libero_spatial", "libero_object", "libero_goal"):
        out[f"team_{suite}"] = (model.team_preset(suite), True)
    depth = model.num_backbone_layers
    for name in PEERS:
        opts = make_options(name, keep=SCALED_KEEP) if name in ("random", "uniform") else make_options(name)
        out[name] = (opts.fit_to_depth(depth) if hasattr(opts, "fit_to_depth") else opts, True)
    return out


def spread(values: list[float]) -> dict[str, float]:
    return {"min": min(values), "median": statistics.median(values), "max": max(values)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", choices=["full", "tiny"], default="full")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = SmolVLAConfig.full() if args.config == "full" else SmolVLAConfig.tiny()
    t0 = time.perf_counter()
    model = SmolVLA.random(cfg, seed=0)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"built {args.config} SmolVLA ({n_params / 1e6:.1f} M parameters, float32) in {time.perf_counter() - t0:.1f} s",
          flush=True)
    frames, state = make_inputs()
    names = configs(model)
    samples: dict[str, dict[str, list[float]]] = {n: {"prefix": [], "vision": [], "expert": [], "total": []} for n in names}
    info: dict[str, dict[str, Any]] = {}
    load: list[dict[str, Any]] = []
    noise = torch.from_numpy(np.random.default_rng(1).standard_normal((1, cfg.chunk_size, cfg.max_action_dim))).float()
    for rnd in range(args.repeats + 1):  # round 0 warms up and records the traces
        load.append({"round": rnd, "loadavg_1m_before": os.getloadavg()[0], "time": time.strftime("%H:%M:%S")})
        for name, (method, drop) in names.items():
            compress(model, method)
            model.config = cfg.with_(drop_masked_slots=drop)
            t = time.perf_counter()
            model.predict_action(frames, INSTRUCTION, state, noise=noise)
            total = time.perf_counter() - t
            st = model.last_stats
            ms = st.timings_ms
            if rnd == 0:
                seq, kv, mlp = st.seq_len_per_layer, st.kv_len_per_layer, st.mlp_len_per_layer
                if not drop:  # every slot is computed (the trace counts real tokens): the full width
                    width = model.sequence_width()
                    seq = kv = [[width]] * len(seq)
                    mlp = [[width if m[0] else 0] for m in mlp]
                f = smolvla_trace_flops(model, seq, kv_len_per_layer=kv, mlp_len_per_layer=mlp)
                info[name] = {
                    "seq_len_per_layer": [row[0] for row in seq],
                    "kv_len_per_layer": [row[0] for row in kv],
                    "visual_in": st.visual_in[0] if st.visual_in else None,
                    "flops": {"tower_connector_state": f.vision + f.projector + f.proprio, "prefix": f.backbone,
                              "expert": f.head, "total": f.total},
                    "method_ms_warmup": {k: v for k, v in ms.items() if k not in ("vision", "prefix", "expert")},
                    "method": type(model.compressor).__name__,
                    "options": None if method is None else method.to_dict() if hasattr(method, "to_dict") else str(method),
                }
                continue
            samples[name]["vision"].append(ms["vision"] / 1e3)
            samples[name]["prefix"].append(ms["prefix"] / 1e3)
            samples[name]["expert"].append(ms["expert"] / 1e3)
            samples[name]["total"].append(total)
            print(f"round {rnd} {name:22s} tower {ms['vision']:7.0f} ms  prefix {ms['prefix']:7.0f} ms  expert "
                  f"{ms['expert']:7.0f} ms  predict_action {total * 1e3:7.0f} ms", flush=True)
    compress(model, Compressor())
    model.config = cfg
    base = samples["full"]
    rows: dict[str, Any] = {}
    print(f"\n{'config':22s} {'e2e ms':>8s} {'prefix ms':>9s} {'e2e x':>6s} {'ideal':>6s} {'prefix x':>8s} {'ideal':>6s} "
          f"{'tokens L0/L15':>13s}")
    for name, s in samples.items():
        e2e = [b / v for b, v in zip(base["total"], s["total"])]
        pre = [b / v for b, v in zip(base["prefix"], s["prefix"])]
        fl, fb = info[name]["flops"], info["full"]["flops"]
        rows[name] = {
            "predict_action_ms_median": statistics.median(s["total"]) * 1e3,
            "prefix_ms_median": statistics.median(s["prefix"]) * 1e3,
            "tower_ms_median": statistics.median(s["vision"]) * 1e3,
            "expert_ms_median": statistics.median(s["expert"]) * 1e3,
            "speedup_e2e": statistics.median(e2e), "speedup_e2e_per_round": spread(e2e),
            "speedup_prefix": statistics.median(pre), "speedup_prefix_per_round": spread(pre),
            "flops_ideal_e2e": fb["total"] / fl["total"],
            "flops_ideal_prefix_plus_expert": (fb["prefix"] + fb["expert"]) / (fl["prefix"] + fl["expert"]),
            "flops_ideal_prefix": fb["prefix"] / fl["prefix"],
            **info[name], "samples_s": s,
        }
        r, lens = rows[name], info[name]["seq_len_per_layer"]
        print(f"{name:22s} {r['predict_action_ms_median']:8.0f} {r['prefix_ms_median']:9.0f} {r['speedup_e2e']:6.2f} "
              f"{r['flops_ideal_e2e']:6.2f} {r['speedup_prefix']:8.2f} {r['flops_ideal_prefix']:6.2f} {lens[0]:>6d}/{lens[-1]:<6d}")
    print("load average (1 min) before each round:", [round(x["loadavg_1m_before"], 2) for x in load])
    write_json(args.json, {"benchmark": "smolvla_speedup", "config": args.config, "dtype": "float32",
                           "repeats": args.repeats, "params": n_params, "instruction": INSTRUCTION, "results": rows,
                           "load": load, "environment": environment()})


if __name__ == "__main__":
    main()
