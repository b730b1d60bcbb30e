"""``team-vla bench --model openvla``: the original OpenVLA, full model and methods side by side,
with the prefill (vision + projector + causal LLM pass) and the 6 decode steps timed apart.

One random-weight model at the 7B width (fast pool fill: the speed is real, the values are
not), the compressor switched per configuration, interleaved rounds after warm-up, the full
model as the same-run baseline. Per configuration: median and p90 of the query, the prefill
and the decode time; the paired speed-up (median over rounds of full / config) of each; the
prefill length and the keys each decode step reads per layer; FLOPs % of the full query at
the real 7B shape from the recorded trace (``flops.openvla``). On a CPU without native
bfloat16 the model runs float32 with ``layers`` decoder layers (default 4), labelled so;
``layers=None`` runs every layer (``team-vla bench --model openvla`` on a GPU: 32, bfloat16).
"""

from __future__ import annotations

import statistics
from typing import Any, Callable, Sequence

import numpy as np
import torch

__all__ = ["OPENVLA_METHODS", "openvla_specs", "run_openvla_bench"]

#: the configurations timed by default: TEAM's transferred preset and two peers' defaults
OPENVLA_METHODS = ("team", "fastv", "vla_cache")


def openvla_specs(model: Any, methods: Sequence[str]) -> dict[str, Any]:
    """``{"full": None, label: options}``: TEAM = ``OpenVLA.team_preset('libero_goal')``, a
    peer = its published default fitted to the model's depth."""
    from team_vla.compress.api import make_options, registry
    from team_vla.eval.policy import fit_to_depth

    specs: dict[str, Any] = {"full": None}
    for m in methods:
        if m not in registry() or m == "none":
            raise ValueError(f"--methods: unknown method {m!r}; expected names from {', '.join(registry())}")
        if m == "team":
            specs["team_libero_goal"] = model.team_preset("libero_goal")
        else:
            specs[f"{m}_default"] = fit_to_depth(make_options(m), model.num_backbone_layers)
    return specs


def _query(model: Any, spec: Any, frame: np.ndarray, instruction: str) -> tuple[float, dict[str, float], Any]:
    import time

    from team_vla import compress

    compress(model, spec)
    model.reset()
    t0 = time.perf_counter()
    model.predict_action(frame, instruction, unnorm_key="libero_spatial_no_noops")
    total = (time.perf_counter() - t0) * 1e3
    stats = model.last_stats
    t = stats.timings_ms
    return total, {"prefill": t["vision"] + t["projector"] + t["backbone"], "decode": t["decode"]}, stats


def run_openvla_bench(
    layers: int | None = 4,
    repeats: int = 5,
    warmup: int = 1,
    methods: Sequence[str] = OPENVLA_METHODS,
    dtype: torch.dtype = torch.float32,
    device: str = "cpu",
    log: Callable[[str], None] | None = None,
    base: Any = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Time every configuration in interleaved rounds; returns a JSON-friendly result.
    ``base``: the config to truncate (default the 7B's; tests pass the tiny one).
    ``progress``: called after every timed round with the samples so far (a caller writes
    them as they come: a timeout then leaves the rounds that finished)."""
    from dataclasses import replace

    from team_vla import OpenVLA, OpenVLAConfig
    from team_vla.flops.openvla import at_depth, openvla_analytic_flops, openvla_meta_model
    from team_vla.bench.harness import make_inputs, paired_ratio, p90

    cfg = base if base is not None else OpenVLAConfig.full_size()
    full_depth = OpenVLAConfig.full_size().text.num_hidden_layers  # the 7B's 32: fewer is labelled truncated
    layers = cfg.text.num_hidden_layers if layers is None else layers  # None: the whole model
    cfg = cfg.with_(text=replace(cfg.text, num_hidden_layers=layers))
    model = OpenVLA.random(cfg, seed=0, dtype=dtype, device=device, fast=True)
    specs = openvla_specs(model, methods)
    frames, _ = make_inputs(0)
    frame, instruction = frames[0], "pick up the black bowl between the plate and the ramekin and place it on the plate"
    samples: dict[str, dict[str, list[float]]] = {k: {"query": [], "prefill": [], "decode": []} for k in specs}
    traces: dict[str, Any] = {}
    for round_ in range(warmup + repeats):
        for name, spec in specs.items():
            total, parts, stats = _query(model, spec, frame, instruction)
            traces[name] = stats
            if round_ >= warmup:
                samples[name]["query"].append(total)
                for part, ms in parts.items():
                    samples[name][part].append(ms)
        if log is not None:
            log(f"openvla bench: round {round_ + 1}/{warmup + repeats}")
        if progress is not None and round_ >= warmup:
            progress({"rounds_done": round_ + 1 - warmup, "repeats": repeats,
                      "samples_ms": {k: {p: list(v) for p, v in s.items()} for k, s in samples.items()}})
    from team_vla import compress

    compress(model, None)
    big = openvla_meta_model(OpenVLAConfig.full_size())
    rows: dict[str, Any] = {}
    full_flops = None
    for name in specs:
        st = traces[name]
        seq = [r[0] for r in st.seq_len_per_layer]

        def at_32(values: list[int]) -> list[int]:
            return at_depth(values, 32)

        flops = openvla_analytic_flops(
            big, at_32(seq), at_32([r[0] for r in st.kv_len_per_layer]), at_32([r[0] for r in st.mlp_len_per_layer]),
            at_32([r[0] for r in st.decode_kv_len_per_layer]),
        ).total
        full_flops = flops if name == "full" else full_flops
        s = samples[name]
        rows[name] = {
            "options": None if specs[name] is None else specs[name].to_dict(),
            **{f"{part}_ms_median": statistics.median(s[part]) for part in s},
            **{f"{part}_ms_p90": p90(s[part]) for part in s},
            **{f"{part}_speedup": paired_ratio(samples["full"][part], s[part]) for part in s},
            "prefill_len_per_layer": seq,
            "decode_keys_per_layer": [r[0] for r in st.decode_kv_len_per_layer],
            "flops_7b_tflop": flops / 1e12,
            "flops_percent_7b": flops,  # raw until the full model's is known (next loop)
        }
    for row in rows.values():
        row["flops_percent_7b"] = 100 * row["flops_percent_7b"] / full_flops
    return {
        "model": "openvla",
        "shape": f"OpenVLA at hidden {cfg.text.hidden_size} (towers {list(cfg.timm_model_ids)}), {layers} of {full_depth} "
        f"decoder layers{' [TRUNCATED]' if layers < full_depth else ''}, {str(dtype).replace('torch.', '')}, random weights, "
        f"device {device}",
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        "warmup": warmup,
        "rows": rows,
        "note": "rounds interleaved; ratios are medians of per-round full/config pairs; FLOPs at the 7B shape "
        "price each of the 32 layers like the traced layer at the same relative depth",
    }
