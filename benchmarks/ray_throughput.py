"""Episodes per minute of a bounded LIBERO run: local (no Ray) vs ``--ray`` with 1 and 2 workers.

One local Ray cluster (``--cpus`` CPUs, 127.0.0.1 only) serves every Ray setting; each
round runs the same plan (a fresh results file each time) once per setting, in an order
that alternates between rounds, so that the machine's load changes hit every setting.
Each timing is the whole call of ``run_eval`` / ``run_eval_ray`` with a fresh store: it
includes what the method costs itself (policy build, env creation, for Ray the actors'
start), not the cluster's start (printed apart). The stored outcomes of every run are
checked equal to the first local run's, so the episodes are the same work.

    python benchmarks/ray_throughput.py --trials 4 --max-steps 20 --rounds 2 --json docs/ray_throughput.json
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sqlite3
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # before `import ray`: 127.0.0.1 only
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")  # others' jobs share this machine's memory

import team_vla  # noqa: E402
from team_vla.bench.timing import environment, write_json  # noqa: E402
from team_vla.eval.distributed import run_eval_ray  # noqa: E402
from team_vla.eval.ray_connection import import_ray  # noqa: E402
from team_vla.eval.ray_pool import RayOptions  # noqa: E402
from team_vla.families import PolicySpec, build_policy  # noqa: E402
from team_vla.eval.runner import EvalPlan, run_eval  # noqa: E402
from team_vla.eval.store import ResultStore  # noqa: E402

#: columns that must be equal between settings (the same episodes were run)
SAME = ("task_id", "trial", "seed", "status", "success", "steps", "num_queries", "kept_stage1_mean", "kept_stage2_mean")


def outcomes(db: Path) -> list[tuple[Any, ...]]:
    conn = sqlite3.connect(str(db))
    try:
        return conn.execute(f"SELECT {', '.join(SAME)} FROM episodes ORDER BY task_id, trial").fetchall()
    finally:
        conn.close()


def run_setting(name: str, plan: EvalPlan, make_policy: Any, folder: Path) -> tuple[float, list[tuple[Any, ...]]]:
    db = folder / f"{name}-{time.monotonic_ns()}.sqlite"
    t0 = time.perf_counter()
    with ResultStore(db) as store:
        if name == "local":
            outcome = run_eval(plan, make_policy(), store, version=team_vla.__version__, progress=False)
        else:
            workers = int(name.split("-")[1])
            outcome = run_eval_ray(
                plan, make_policy, store, version=team_vla.__version__, options=RayOptions(workers=workers),
                progress=False,
            )
    wall = time.perf_counter() - t0
    if outcome.ran != outcome.total:
        raise RuntimeError(f"{name}: ran {outcome.ran} of {outcome.total} episodes")
    return wall, outcomes(db)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default="0", help="comma-separated task ids")
    p.add_argument("--trials", type=int, default=4)
    p.add_argument("--max-steps", type=int, default=20)
    p.add_argument("--method", default="none")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray cluster")
    p.add_argument("--settings", default="local,ray-1,ray-2")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    plan = EvalPlan(
        suite=args.suite, tasks=tuple(int(t) for t in args.tasks.split(",")), trials=args.trials,
        max_steps=args.max_steps,
    )
    episodes = len(plan.episodes())
    make_policy = functools.partial(build_policy, PolicySpec(suite=args.suite, random_model="tiny", method=args.method))
    settings = args.settings.split(",")
    ray = import_ray(loopback=True)
    t0 = time.perf_counter()
    ray.init(num_cpus=args.cpus, object_store_memory=200 * 1024**2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING)
    cluster_start_s = time.perf_counter() - t0
    print(f"ray {ray.__version__}: local cluster of {args.cpus} CPUs started in {cluster_start_s:.1f} s; "
          f"{episodes} episode(s) of {args.suite}, max_steps {args.max_steps}, method {args.method}", flush=True)
    samples: dict[str, list[float]] = {s: [] for s in settings}
    reference: list[tuple[Any, ...]] | None = None
    load: list[tuple[float, float, float]] = []
    try:
        with tempfile.TemporaryDirectory(prefix="ray_throughput_") as tmp:
            for r in range(args.rounds):
                order = settings if r % 2 == 0 else settings[::-1]
                for name in order:
                    load.append(os.getloadavg())
                    wall, rows = run_setting(name, plan, make_policy, Path(tmp))
                    if reference is None:
                        reference = rows
                    elif rows != reference:
                        raise RuntimeError(f"{name} stored other outcomes than the first run: {rows} vs {reference}")
                    samples[name].append(wall)
                    rate = 60 * episodes / wall
                    print(f"round {r + 1} {name:>6}: {wall:7.1f} s  {rate:6.2f} episodes/min", flush=True)
    finally:
        ray.shutdown()

    base = "ray-1" if "ray-1" in settings else settings[0]
    print(f"\n{'setting':>8} {'median s':>9} {'episodes/min':>13} {'x ' + base:>9}  per-round x {base}")
    table = {}
    for name in settings:
        median = statistics.median(samples[name])
        ratios = [b / w for w, b in zip(samples[name], samples[base], strict=True)]  # same round, side by side
        table[name] = {"wall_s": samples[name], "median_s": median, "episodes_per_min": 60 * episodes / median,
                       "speedup_vs_" + base.replace("-", "_") + "_per_round": ratios}
        print(f"{name:>8} {median:9.1f} {60 * episodes / median:13.2f} {statistics.median(ratios):9.2f}"
              f"  {', '.join(f'{x:.2f}' for x in ratios)}")
    print(f"load average (1/5/15 min) before each run: {[tuple(round(x, 1) for x in l) for l in load]}")
    write_json(args.json, {
        "benchmark": "ray_throughput", "command": " ".join(sys.argv), "suite": args.suite, "tasks": plan.tasks,
        "trials": args.trials, "max_steps": args.max_steps, "method": args.method, "episodes": episodes,
        "ray_version": ray.__version__, "cluster_cpus": args.cpus, "cluster_start_s": cluster_start_s,
        "rounds": args.rounds, "settings": table, "load_average_before_each_run": load, "outcomes": reference,
        "environment": environment(),
    })
    return 0


if __name__ == "__main__":
    sys.exit(main())
