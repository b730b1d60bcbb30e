"""SmolVLA at its real size (450 M parameters, float32, random weights): the full model beside
TEAM and every single-frame peer, measured side by side in one run, FLOPs-ideal beside each ratio.

One model instance; only the compressor changes between configurations, which run in
interleaved rounds (round 0 warms up) so machine noise hits all alike. On a shared CPU the
wall time of one thread includes the time other processes held the core; the thread's own
CPU time (``time.thread_time``, one thread) does not, so both are recorded and the ratios are
given on each (per stage through forward hooks on the tower, the prefix and the expert). The input is a LIBERO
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


class CpuClock:
    """The calling thread's CPU seconds inside the tower, the prefix and the expert of one
    query (forward pre-hooks / hooks on those modules; the expert runs once per step)."""

    def __init__(self, model: SmolVLA) -> None:
        self.seconds: dict[str, float] = {}
        self._start: dict[str, float] = {}
        for part, module in (("vision", model.vision), ("prefix", model.prefix_lm), ("expert", model.expert)):
            module.register_forward_pre_hook(self._enter(part))
            module.register_forward_hook(self._leave(part))
        self.reset()

    def reset(self) -> None:
        self.seconds = {"vision": 0.0, "prefix": 0.0, "expert": 0.0}

    def _enter(self, part: str) -> Any:
        def hook(module: Any, args: Any) -> None:
            self._start[part] = time.thread_time()
        return hook

    def _leave(self, part: str) -> Any:
        def hook(module: Any, args: Any, out: Any) -> None:
            self.seconds[part] += time.thread_time() - self._start[part]
        return hook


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
    keys = ("prefix", "vision", "expert", "total", "cpu_vision", "cpu_prefix", "cpu_expert", "cpu_total")
    samples: dict[str, dict[str, list[float]]] = {n: {k: [] for k in keys} for n in names}
    info: dict[str, dict[str, Any]] = {}
    load: list[dict[str, Any]] = []
    noise = torch.from_numpy(np.random.default_rng(1).standard_normal((1, cfg.chunk_size, cfg.max_action_dim))).float()
    cpu = CpuClock(model)
    for rnd in range(args.repeats + 1):  # round 0 warms up and records the traces
        load.append({"round": rnd, "loadavg_1m_before": os.getloadavg()[0], "time": time.strftime("%H:%M:%S")})
        for name, (method, drop) in names.items():
            compress(model, method)
            model.config = cfg.with_(drop_masked_slots=drop)
            cpu.reset()
            t, c = time.perf_counter(), time.thread_time()
            model.predict_action(frames, INSTRUCTION, state, noise=noise)
            total, cpu_total = time.perf_counter() - t, time.thread_time() - c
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
            samples[name]["cpu_total"].append(cpu_total)
            for part in ("vision", "prefix", "expert"):
                samples[name][f"cpu_{part}"].append(cpu.seconds[part])
            print(f"round {rnd} {name:22s} wall: tower {ms['vision']:6.0f} prefix {ms['prefix']:6.0f} expert "
                  f"{ms['expert']:6.0f} all {total * 1e3:6.0f} ms | cpu: tower {cpu.seconds['vision'] * 1e3:6.0f} prefix "
                  f"{cpu.seconds['prefix'] * 1e3:6.0f} expert {cpu.seconds['expert'] * 1e3:6.0f} all {cpu_total * 1e3:6.0f} ms",
                  flush=True)
    compress(model, Compressor())
    model.config = cfg
    base = samples["full"]
    rows: dict[str, Any] = {}

    def paired(name: str, key: str, other: str | None = None) -> list[float]:
        s = samples[name]
        num = [a + b for a, b in zip(base[key], base[other])] if other else base[key]
        den = [a + b for a, b in zip(s[key], s[other])] if other else s[key]
        return [a / b for a, b in zip(num, den)]

    print(f"\n{'config':22s} {'cpu ms':>7s} {'e2e x':>6s} {'ideal':>6s} {'pre+exp x':>9s} {'ideal':>6s} {'prefix x':>8s} "
          f"{'ideal':>6s} {'wall e2e x':>10s} {'tokens L0/L15':>13s}")
    for name, s in samples.items():
        fl, fb = info[name]["flops"], info["full"]["flops"]
        rows[name] = {
            "cpu_ms_median": {k[4:]: statistics.median(s[k]) * 1e3 for k in keys if k.startswith("cpu_")},
            "wall_ms_median": {k: statistics.median(s[k]) * 1e3 for k in ("vision", "prefix", "expert", "total")},
            "speedup_cpu_e2e": statistics.median(paired(name, "cpu_total")),
            "speedup_cpu_prefix_plus_expert": statistics.median(paired(name, "cpu_prefix", "cpu_expert")),
            "speedup_cpu_prefix": statistics.median(paired(name, "cpu_prefix")),
            "speedup_wall_e2e": statistics.median(paired(name, "total")),
            "speedup_wall_prefix": statistics.median(paired(name, "prefix")),
            "per_round": {k: spread(paired(name, k)) for k in ("cpu_total", "cpu_prefix", "total", "prefix")},
            "flops_ideal_e2e": fb["total"] / fl["total"],
            "flops_ideal_prefix_plus_expert": (fb["prefix"] + fb["expert"]) / (fl["prefix"] + fl["expert"]),
            "flops_ideal_prefix": fb["prefix"] / fl["prefix"],
            **info[name], "samples_s": s,
        }
        r, lens = rows[name], info[name]["seq_len_per_layer"]
        print(f"{name:22s} {r['cpu_ms_median']['total']:7.0f} {r['speedup_cpu_e2e']:6.2f} {r['flops_ideal_e2e']:6.2f} "
              f"{r['speedup_cpu_prefix_plus_expert']:9.2f} {r['flops_ideal_prefix_plus_expert']:6.2f} "
              f"{r['speedup_cpu_prefix']:8.2f} {r['flops_ideal_prefix']:6.2f} {r['speedup_wall_e2e']:10.2f} "
              f"{lens[0]:>6d}/{lens[-1]:<6d}")
    print("load average (1 min) before each round:", [round(x["loadavg_1m_before"], 2) for x in load])
    write_json(args.json, {"benchmark": "smolvla_speedup", "config": args.config, "dtype": "float32",
                           "repeats": args.repeats, "params": n_params, "instruction": INSTRUCTION, "results": rows,
                           "load": load, "environment": environment()})


if __name__ == "__main__":
    main()
