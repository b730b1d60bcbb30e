"""The compiled forward beside the eager one, and the proof that no sync is left inside a graph.

For each ``--modes`` entry (default, max-autotune, reduce-overhead = CUDA graphs on a GPU) the
random-weight OpenVLA-OFT (``--config full``: the 7B shape; ``tiny``: the test shape) is
compiled in place (``team_vla.compile``) and timed against itself run eagerly
(``team_vla.graphs.eager_forward``), full model and TEAM at the paper budget (196 kept, M = 80),
in interleaved rounds. The first compiled query of each configuration (where its graphs
compile) is reported apart from the steady state, and so are the recompiles the steady state
made (``compile_counters``: must be 0).

Then one compiled TEAM forward runs with every graph call guarded: on CUDA under
``torch.cuda.set_sync_debug_mode("error")`` (a sync inside a graph raises), the rest of the
forward under "warn" (its syncs counted: the documented host reads, the bucket choice after
stage 1 and the actions); on a CPU, where the sync debug mode does not apply, the device reads
(``Tensor.item``, ``tolist``, ``__bool__``, ``nonzero``, ``cpu``) are counted inside and outside
the graph calls instead. Run by benchmarks/gpu_bench.sh; on a CPU with ``--backend eager``
(dynamo tracing only) as a quick smoke of the same code path.

    python benchmarks/compiled_check.py --config full --device cuda --dtype bfloat16 --json out/compiled.json
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import statistics
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import torch

import team_vla
from team_vla.bench import harness
from team_vla.bench.hardware import plan_model
from team_vla.bench.host_reads import counting_reads
from team_vla.graphs import compile_counters, eager_forward

MODES = ("default", "max-autotune", "reduce-overhead")
UNNORM = "libero_spatial_no_noops"


def timed(model: Any, frames: Any, proprio: Any) -> float:
    """One ``predict_action`` in ms: CUDA events around it on a GPU (the stream's time, read
    after it), ``perf_counter`` on a CPU."""
    return harness.make_timer(model.device).time_ms(
        lambda: model.predict_action(frames, "put the bowl on the plate", proprio, unnorm_key=UNNORM))


def guard_graphs(model: Any, enter: Callable[[], Any]) -> list[int]:
    """Wrap every compiled graph of ``model`` so that each call runs inside ``enter()``; returns
    a one-item list counting the guarded calls."""
    graphs = model._graphs
    calls = [0]

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            calls[0] += 1
            with enter():
                return fn(*args)

        return call

    for table in (graphs._modules, graphs._spans):
        for key, fn in list(table.items()):
            table[key] = wrap(fn)
    return calls


@contextlib.contextmanager
def sync_mode(mode: str) -> Iterator[None]:
    before = torch.cuda.get_sync_debug_mode()
    torch.cuda.set_sync_debug_mode(mode)
    try:
        yield
    finally:
        torch.cuda.set_sync_debug_mode(before)


def sync_check(model: Any, frames: Any, proprio: Any) -> dict[str, Any]:
    """One compiled TEAM forward with its graph calls guarded (see the module docstring)."""
    if model.device.type == "cuda":
        calls = guard_graphs(model, lambda: sync_mode("error"))  # a sync inside a graph raises here
        with warnings.catch_warnings(record=True) as caught, sync_mode("warn"):
            warnings.simplefilter("always")
            timed(model, frames, proprio)
        outside = sum("synchroniz" in str(w.message) for w in caught)
        return {"how": 'torch.cuda.set_sync_debug_mode("error") inside every graph call', "graph_calls": calls[0],
                "syncs_inside_graphs": 0, "syncs_outside_graphs": outside}
    inside: collections.Counter = collections.Counter()

    @contextlib.contextmanager
    def inside_graph() -> Iterator[None]:
        with counting_reads() as counts:
            yield
        inside.update(counts)

    calls = guard_graphs(model, inside_graph)
    with counting_reads() as total:
        timed(model, frames, proprio)
    return {"how": "CPU: Tensor.item/tolist/__bool__/nonzero/cpu calls counted (no sync debug mode on a CPU)",
            "graph_calls": calls[0], "reads_inside_graphs": sum(inside.values()),
            "reads_outside_graphs": sum(total.values()) - sum(inside.values())}


def run(args: argparse.Namespace, save: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Every mode's rows; ``save(result so far)`` after each configuration and mode (the JSON
    is rewritten as rows come: a timeout leaves the finished ones)."""
    from sdpa_kernels import sdpa_kernels  # benchmarks/sdpa_kernels.py, beside this script

    save = save or (lambda result: None)
    plan = plan_model(args.config, args.device, args.dtype)
    model = harness.build_model(plan)
    depth = model.num_backbone_layers
    specs = harness.fit_specs({"full": None, "team": harness.team_configs()["paper_budget_196_M80"]}, depth)
    frames, proprio = harness.make_inputs(0)
    out: dict[str, Any] = {"config": args.config, "device": str(model.device), "dtype": str(model.dtype),
                           "layers": depth, "backend": args.backend, "repeats": args.repeats, "modes": {}}
    save(out)
    for mode in args.modes:
        t0 = time.perf_counter()
        team_vla.compile(model, mode=mode, backend=args.backend)
        row: dict[str, Any] = {"compile_call_s": time.perf_counter() - t0}
        out["modes"][mode] = row
        for name, spec in specs.items():
            team_vla.compress(model, spec)
            first = timed(model, frames, proprio)  # the graphs of this configuration compile here
            before = compile_counters()
            eager_ms, compiled_ms = [], []
            for _ in range(args.repeats):  # interleaved: machine noise hits both alike
                with eager_forward(model):
                    eager_ms.append(timed(model, frames, proprio))
                compiled_ms.append(timed(model, frames, proprio))
            after = compile_counters()
            row[name] = {
                "first_compiled_query_ms": first,
                "eager_ms": statistics.median(eager_ms), "compiled_ms": statistics.median(compiled_ms),
                "speedup": statistics.median(eager_ms) / statistics.median(compiled_ms),
                "eager_samples": eager_ms, "compiled_samples": compiled_ms,
                "steady_recompiles": after["recompiles"] - before["recompiles"],
            }
            # which attention kernel each variant ran (the compiled layer runs pass a bool mask)
            with eager_forward(model):
                row[name]["sdpa_kernels_eager"] = sdpa_kernels(lambda: timed(model, frames, proprio))
            row[name]["sdpa_kernels_compiled"] = sdpa_kernels(lambda: timed(model, frames, proprio))
            save(out)
        team_vla.compress(model, specs["team"])
        row["sync_check_team"] = sync_check(model, frames, proprio)
        save(out)
        print(f"{mode}: " + ", ".join(f"{n} eager {row[n]['eager_ms']:.1f} ms / compiled {row[n]['compiled_ms']:.1f} ms "
                                      f"(first {row[n]['first_compiled_query_ms']:.0f} ms)" for n in specs)
              + f"; sync check {row['sync_check_team']}", flush=True)
    out["counters"] = compile_counters()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", choices=("full", "tiny"), default="tiny")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, help="float32 or bfloat16 (default: the plan's)")
    p.add_argument("--modes", default="default", help=f"comma-separated, of {', '.join(MODES)}")
    p.add_argument("--backend", default="inductor", help='"inductor", or "eager" (dynamo tracing only: a CPU smoke run)')
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default="results/compiled.json")
    args = p.parse_args(argv)
    args.modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in args.modes if m not in MODES]
    if bad:
        p.error(f"--modes: {bad} not in {', '.join(MODES)}")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)

    def save(result: dict[str, Any]) -> None:  # atomic: a reader never sees half a file
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(path)

    result = run(args, save)
    result["complete"] = True
    save(result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
