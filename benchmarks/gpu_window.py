"""The steps of the GPU window (benchmarks/gpu_window.sh), one process each, each writing its
own ``STEP.json`` under ``--out`` as soon as it has something (after every round), so a step
that times out or is killed leaves what it finished (``"status"`` says how it ended).

    python benchmarks/gpu_window.py STEP --out DIR [--device cuda] [--config full] [--deadline-s S]

Steps, in the window's order (by value):

``env``          versions (Python, torch, CUDA, cuDNN, numpy, transformers, timm, team_vla's
                 commit), the GPU's name, memory, clocks, power (nvidia-smi), or the CPU's.
``oft_eager``    OpenVLA-OFT (``full``: the 7B at all 32 layers, bfloat16, random weights) eager:
                 the full model vs TEAM (the paper budget and the four presets) vs every peer at
                 its default, interleaved rounds on one model, each ``predict_action`` (one
                 action chunk per query) CUDA-event timed; median, min/max, p10/p90, the paired
                 speed-up vs full; the SDPA kernels each configuration ran.
``oft_graphs``   ``team_vla.compile(mode="reduce-overhead")`` (CUDA graphs): full and TEAM,
                 compiled vs eager on the same model (benchmarks/compiled_check.py's rows).
``oft_compile``  the same with the default mode.
``pi0``          pi0 (``full``: 3.5 B, bfloat16): openpi's layout, the masked-slot drop, TEAM
                 (paper budget, libero_spatial preset), ``sample_actions`` CUDA-event timed.
``openvla``      the original OpenVLA (``full``: 7B, 32 layers, bfloat16): prefill and decode
                 timed apart (``team-vla bench --model openvla``'s measurement).
``summary``      one table from every step's JSON (``summary.json``, ``summary.md``).

On a CPU (``--device cpu --config tiny``) every step runs the same code on the tiny models
(compiled steps with dynamo's eager backend unless ``--backend`` says otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # compiled_check.py, pi0_speedup.py, sdpa_kernels.py

STEPS = ("env", "oft_eager", "oft_graphs", "oft_compile", "pi0", "openvla")


# ----------------------------------------------------------------------------- output
class StepFile:
    """``OUT/STEP.json``, rewritten atomically on every :meth:`write`; SIGTERM marks it
    ``terminated`` (what was written stays) and exits 143."""

    def __init__(self, out: Path, step: str, args: argparse.Namespace) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.path = out / f"{step}.json"
        self.t0 = time.monotonic()
        self.data: dict[str, Any] = {"step": step, "status": "running", "device": args.device, "config": args.config,
                                     "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.write()
        signal.signal(signal.SIGTERM, self._terminated)

    def _terminated(self, signum: int, frame: Any) -> None:
        self.data["status"] = "terminated"
        self.write()
        os._exit(143)

    def write(self) -> None:
        self.data["elapsed_s"] = round(time.monotonic() - self.t0, 3)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=str))
        tmp.replace(self.path)

    def finish(self, status: str = "ok") -> None:
        self.data["status"] = status
        self.write()


class Deadline:
    """Stop starting rounds when the next one would end past ``seconds`` from now."""

    def __init__(self, seconds: float | None) -> None:
        self.end = None if seconds is None else time.monotonic() + seconds
        self.last = 0.0

    def allows(self, round_s: float) -> bool:
        return self.end is None or time.monotonic() + max(round_s, self.last) < self.end

    def left(self) -> float:
        return float("inf") if self.end is None else self.end - time.monotonic()


def spread(values: list[float]) -> dict[str, Any]:
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "p10": float(np.percentile(v, 10)), "p90": float(np.percentile(v, 90)), "n": len(values),
            "samples": [round(x, 4) for x in values]}


def paired(base: list[float], values: list[float]) -> dict[str, float] | None:
    """Per-round base / value: median, min, max (None before a round has both)."""
    n = min(len(base), len(values))
    if n == 0:
        return None
    r = [b / v for b, v in zip(base[:n], values[:n])]
    return {"median": statistics.median(r), "min": min(r), "max": max(r)}


def rounds(config: str) -> tuple[int, int]:
    """(warmup, repeats): the environment's WARMUP / REPEATS, else 3 / 20 (full), 1 / 3 (tiny)."""
    warm, rep = (3, 20) if config == "full" else (1, 3)
    return int(os.environ.get("WARMUP", warm)), int(os.environ.get("REPEATS", rep))


# ----------------------------------------------------------------------------- steps
def step_env(args: argparse.Namespace, f: StepFile) -> None:
    import importlib.metadata as md

    import torch

    versions: dict[str, Any] = {"python": platform.python_version(), "torch": torch.__version__,
                                "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version()}
    for pkg in ("numpy", "transformers", "timm", "torchvision", "tokenizers", "safetensors", "pillow", "simplejpeg",
                "triton"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    try:
        rev = subprocess.run(["git", "-C", str(HERE.parent), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    f.data.update(versions=versions, team_vla_commit=rev or None, platform=platform.platform(),
                  cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count())
    if torch.cuda.is_available():
        p = torch.cuda.get_device_properties(0)
        f.data["gpu"] = {"name": p.name, "memory_gib": round(p.total_memory / 2**30, 2),
                         "multiprocessors": p.multi_processor_count, "capability": f"{p.major}.{p.minor}"}
        fields = "name,memory.total,memory.used,clocks.sm,clocks.max.sm,clocks.mem,clocks.max.mem,power.draw," \
                 "power.limit,temperature.gpu,pstate,driver_version"
        try:
            q = subprocess.run(["nvidia-smi", f"--query-gpu={fields}", "--format=csv,noheader"], capture_output=True,
                               text=True, timeout=20)
            f.data["nvidia_smi"] = dict(zip(fields.split(","), (x.strip() for x in q.stdout.strip().split(","))))
        except (OSError, subprocess.SubprocessError) as e:
            f.data["nvidia_smi"] = f"unavailable: {e}"
    else:
        from team_vla.bench.hardware import has_native_bf16

        f.data["gpu"] = None
        f.data["native_bf16_cpu"] = has_native_bf16()


def step_oft_eager(args: argparse.Namespace, f: StepFile) -> None:
    import torch

    from sdpa_kernels import sdpa_kernels
    from team_vla.bench import harness
    from team_vla.bench.hardware import plan_model

    plan = plan_model(args.config, args.device, "bfloat16" if args.config == "full" else None)
    t0 = time.perf_counter()
    model = harness.build_model(plan)
    depth = model.num_backbone_layers
    f.data.update(model=plan.label, layers=depth, build_s=time.perf_counter() - t0,
                  query="predict_action: one query, one action chunk (8 steps x 7), LIBERO pipeline included")
    specs = harness.fit_specs(harness.select_specs(None), depth)
    frames, proprio = harness.make_inputs(0)
    timer = harness.make_timer(torch.device(args.device))
    f.data["timer"] = timer.kind
    warmup, repeats = rounds(args.config)
    samples: dict[str, dict[str, list[float]]] = {k: {"total": [], "backbone": [], "own": []} for k in specs}
    traces: dict[str, Any] = {}
    deadline = Deadline(args.deadline_s)
    for r in range(warmup + repeats):
        if r >= warmup and not deadline.allows(0.0):
            f.data["stopped_early"] = f"deadline: {r - warmup} of {repeats} timed rounds"
            break
        t_round = time.monotonic()
        for name, spec in specs.items():
            ms, st = harness.run_once(model, spec, frames, proprio, timer)
            if r < warmup:
                continue
            samples[name]["total"].append(ms)
            samples[name]["backbone"].append(float(st.timings_ms.get("backbone", float("nan"))))
            samples[name]["own"].append(harness.method_own_ms(st.timings_ms))
            traces[name] = [row[0] for row in st.seq_len_per_layer]
        deadline.last = time.monotonic() - t_round
        if r >= warmup:
            f.data["rows"] = _oft_rows(specs, samples, traces)
            f.data["rounds_done"] = r + 1 - warmup
            f.write()
    per_forward = deadline.last / max(len(specs), 1)
    for row in f.data.get("rows", []):  # the kernels: one profiled forward per configuration, while time is left
        if deadline.left() < 4 * max(per_forward, 0.5):  # a profiled forward costs a few plain ones
            f.data["sdpa_kernels_skipped"] = "deadline"
            break
        spec = specs[row["config"]]
        row["sdpa_kernels"] = sdpa_kernels(lambda: harness.run_once(model, spec, frames, proprio, timer))
        f.write()
    from team_vla import compress

    compress(model, None)


def _oft_rows(specs: dict[str, Any], samples: dict[str, dict[str, list[float]]], traces: dict[str, Any]) -> list[dict]:
    full = samples["full"]
    out = []
    for name, spec in specs.items():
        s = samples[name]
        out.append({
            "config": name, "options": None if spec is None else spec.to_dict(),
            "predict_action_ms": spread(s["total"]), "backbone_ms": spread(s["backbone"]),
            "own_ms_median": statistics.median(s["own"]),
            "speedup_vs_full": paired(full["total"], s["total"]),
            "backbone_speedup_vs_full": paired(full["backbone"], s["backbone"]),
            "seq_len_per_layer": traces.get(name),
        })
    return out


def step_oft_compiled(mode: str) -> Callable[[argparse.Namespace, StepFile], None]:
    def run(args: argparse.Namespace, f: StepFile) -> None:
        import compiled_check

        backend = args.backend or ("inductor" if args.device.startswith("cuda") else "eager")
        _, repeats = rounds(args.config)
        ns = argparse.Namespace(config=args.config, device=args.device, dtype="bfloat16" if args.config == "full" else None,
                                modes=[mode], backend=backend, repeats=int(os.environ.get("COMPILE_REPEATS", repeats)))
        f.data.update(mode=mode, backend=backend,
                      what="full and TEAM (paper budget), compiled vs the same model eager, interleaved; the first "
                      "compiled query (compiling) apart; steady-state recompiles counted")

        def save(result: dict[str, Any]) -> None:
            f.data["result"] = result
            f.write()

        compiled_check.run(ns, save)

    return run


def step_pi0(args: argparse.Namespace, f: StepFile) -> None:
    import torch

    import pi0_speedup
    from sdpa_kernels import sdpa_kernels
    from team_vla import compress
    from team_vla.bench.harness import make_timer
    from team_vla.models.pi0 import Pi0, Pi0Config

    cfg = Pi0Config.pi0() if args.config == "full" else Pi0Config.tiny()
    dtype = torch.bfloat16 if args.config == "full" else torch.float32
    device = torch.device(args.device)
    t0 = time.perf_counter()
    model = Pi0.random(cfg, seed=0, dtype=dtype, device=device)
    f.data.update(model=f"pi0 {args.config} ({cfg.vlm.depth} + {cfg.expert.depth} layers), {str(dtype)[6:]}",
                  build_s=time.perf_counter() - t0,
                  query="sample_actions: one query, one chunk (prefix + 10 Euler steps of the expert)")
    x = pi0_speedup.make_inputs(cfg)
    names = pi0_speedup.configs(model)
    names = {k: v for k, v in names.items() if k in ("openpi_layout", "drop") or k.startswith("team")}
    timer = make_timer(device)
    f.data["timer"] = timer.kind
    warmup, repeats = rounds(args.config)
    samples: dict[str, dict[str, list[float]]] = {n: {"total": [], "prefix": []} for n in names}
    deadline = Deadline(args.deadline_s)
    with torch.inference_mode():
        for r in range(warmup + repeats):
            if r >= warmup and not deadline.allows(0.0):
                f.data["stopped_early"] = f"deadline: {r - warmup} of {repeats} timed rounds"
                break
            t_round = time.monotonic()
            for name, (method, drop, *_) in names.items():  # (method, drop, tower spec: none here)
                compress(model, method)
                model.config = cfg.with_(drop_masked_slots=drop)
                ms = timer.time_ms(lambda: model.sample_actions(**x))
                if r < warmup:
                    continue
                t = model.last_stats.timings_ms
                samples[name]["total"].append(ms)
                samples[name]["prefix"].append(t.get("vision", 0.0) + t.get("prefix", 0.0))
            deadline.last = time.monotonic() - t_round
            if r >= warmup:
                base = samples["openpi_layout"]
                f.data["rows"] = [{"config": n, "sample_actions_ms": spread(s["total"]), "prefix_ms": spread(s["prefix"]),
                                   "speedup_vs_openpi_layout": paired(base["total"], s["total"]),
                                   "speedup_vs_drop": paired(samples["drop"]["total"], s["total"])}
                                  for n, s in samples.items()]
                f.data["rounds_done"] = r + 1 - warmup
                f.write()
        per_query = deadline.last / max(len(names), 1)
        for row in f.data.get("rows", []):
            if deadline.left() < 4 * max(per_query, 0.5):
                f.data["sdpa_kernels_skipped"] = "deadline"
                break
            method, drop, *_ = names[row["config"]]
            compress(model, method)
            model.config = cfg.with_(drop_masked_slots=drop)
            row["sdpa_kernels"] = sdpa_kernels(lambda: model.sample_actions(**x))
            f.write()
    compress(model, None)


def step_openvla(args: argparse.Namespace, f: StepFile) -> None:
    import torch

    from team_vla import OpenVLAConfig
    from team_vla.bench.openvla_bench import OPENVLA_METHODS, run_openvla_bench

    full = args.config == "full"
    on_gpu = args.device.startswith("cuda")
    warmup, repeats = rounds(args.config)
    f.data["what"] = "prefill (vision + projector + causal pass) and the 6 decode steps timed apart"

    def progress(p: dict[str, Any]) -> None:
        f.data["progress"] = p
        f.write()

    result = run_openvla_bench(
        layers=None if (on_gpu or not full) else 4, repeats=min(repeats, 10), warmup=warmup, methods=OPENVLA_METHODS,
        dtype=torch.bfloat16 if full and on_gpu else torch.float32, device=args.device,
        base=None if full else OpenVLAConfig.tiny(), progress=progress,
    )
    f.data["result"] = result


def step_summary(args: argparse.Namespace, out: Path) -> int:
    """One table from every step's JSON; ``summary.json`` / ``summary.md``; printed."""
    lines = ["| step | status | configuration | median ms | vs baseline | SDPA kernels |", "|---|---|---|---|---|---|"]
    found: dict[str, Any] = {}
    for step in STEPS:
        p = out / f"{step}.json"
        if not p.is_file():
            found[step] = {"status": "missing"}
            lines.append(f"| {step} | missing | | | | |")
            continue
        d = json.loads(p.read_text())
        found[step] = {"status": d.get("status"), "elapsed_s": d.get("elapsed_s")}
        status = f"{d.get('status')} ({d.get('elapsed_s', 0):.0f} s)"
        rows = _summary_rows(step, d)
        if not rows:
            lines.append(f"| {step} | {status} | {_env_line(d) if step == 'env' else ''} | | | |")
        for i, (name, ms, ratio, kernels) in enumerate(rows):
            lines.append(f"| {step if i == 0 else ''} | {status if i == 0 else ''} | {name} | {ms} | {ratio} | {kernels} |")
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(json.dumps({"steps": found, "table": lines}, indent=1))
    print(text, end="")
    return 0


def _env_line(d: dict[str, Any]) -> str:
    v = d.get("versions", {})
    gpu = d.get("gpu") or {}
    return (f"{gpu.get('name', 'no GPU')}, torch {v.get('torch')}, CUDA {v.get('cuda')}, numpy {v.get('numpy')}, "
            f"transformers {v.get('transformers')}, Python {v.get('python')}")


def _fmt(x: Any, spec: str = ".2f") -> str:
    return "" if x is None else format(x, spec)


def _summary_rows(step: str, d: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    out = []
    if step == "oft_eager" or step == "pi0":
        key, ref = ("predict_action_ms", "speedup_vs_full") if step == "oft_eager" else ("sample_actions_ms", "speedup_vs_openpi_layout")
        for r in d.get("rows", []):
            ratio = r.get(ref)
            out.append((r["config"], _fmt(r[key]["median"], ".1f") + f" [{_fmt(r[key]['min'], '.1f')}-{_fmt(r[key]['max'], '.1f')}]",
                        f"{_fmt(ratio and ratio['median'])}x" if ratio else "", ", ".join(r.get("sdpa_kernels", []))))
    elif step in ("oft_graphs", "oft_compile"):
        for mode, row in (d.get("result", {}).get("modes") or {}).items():
            for name, r in row.items():
                if isinstance(r, dict) and "compiled_ms" in r:
                    out.append((f"{name} {mode}", f"{r['compiled_ms']:.1f} (eager {r['eager_ms']:.1f})",
                                f"{r['speedup']:.2f}x vs eager",
                                f"eager {', '.join(r.get('sdpa_kernels_eager', []))}; compiled "
                                f"{', '.join(r.get('sdpa_kernels_compiled', []))}"))
    elif step == "openvla":
        for name, r in (d.get("result", {}).get("rows") or {}).items():
            out.append((name, f"{r['query_ms_median']:.1f} (prefill {r['prefill_ms_median']:.1f}, decode "
                              f"{r['decode_ms_median']:.1f})", f"{r['query_speedup']:.2f}x", ""))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("step", choices=(*STEPS, "summary", "mark"))
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="cuda")
    p.add_argument("--config", choices=("full", "tiny"), default="full")
    p.add_argument("--backend", default=None, help="compiled steps: inductor (GPU default) or eager (CPU default)")
    p.add_argument("--deadline-s", type=float, default=None, help="stop starting timed rounds after this many seconds")
    p.add_argument("--status", default=None, help="mark: the status to record for --mark-step")
    p.add_argument("--mark-step", default=None)
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.step == "summary":
        return step_summary(args, out)
    if args.step == "mark":  # the shell's note of how a step ended, unless the step wrote its own end
        path = out / f"{args.mark_step}.json"
        d = json.loads(path.read_text()) if path.is_file() else {"step": args.mark_step}
        if d.get("status") in (None, "running"):
            d["status"] = args.status
            path.write_text(json.dumps(d, indent=1))
        return 0
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise SystemExit(f"--device {args.device}: CUDA is not available here (use --device cpu --config tiny)")
    f = StepFile(out, args.step, args)
    run = {"env": step_env, "oft_eager": step_oft_eager, "oft_graphs": step_oft_compiled("reduce-overhead"),
           "oft_compile": step_oft_compiled("default"), "pi0": step_pi0, "openvla": step_openvla}[args.step]
    try:
        run(args, f)
    except Exception as e:
        f.data["error"] = f"{type(e).__name__}: {e}"[:2000]
        f.finish("failed")
        raise
    f.finish("ok")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
