"""``team-vla ablate``: the paper's Tables 2, 3 and 4 as runnable studies.

The command line of :mod:`team_vla.bench.ablate` (the studies, their runs and outputs).
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path
from typing import Any

from team_vla.bench.ablate import (
    RANDOM_ABLATION_LAYERS,
    STUDIES,
    measure_latency,
    run_ablation,
    study_rows,
    success_note,
    table_rows,
    write_outputs,
)


def command_line(args: argparse.Namespace) -> str:
    """The ``team-vla ablate`` command that reproduces this run (for the written tables)."""
    parts = ["team-vla", "ablate", "--study", args.study, "--suite", args.suite]
    parts += ["--checkpoint", args.checkpoint] if args.checkpoint else ["--random-model", args.random_model]
    if getattr(args, "model", None) is not None:
        parts += ["--model", args.model]
    for flag, value in (("--layers", args.layers), ("--rows", getattr(args, "rows", None)), ("--tasks", args.tasks),
                        ("--trials", args.trials),
                        ("--max-steps", args.max_steps), ("--db", args.db)):
        if value is not None:
            parts += [flag, str(value)]
    if args.latency:
        parts += ["--latency", "--latency-config", args.latency_config, "--repeats", str(args.repeats),
                  "--warmup", str(args.warmup)]
        if args.latency_layers is not None:
            parts += ["--latency-layers", str(args.latency_layers)]
    return " ".join(shlex.quote(p) for p in parts + ["--out", str(args.out)])


def register(sub: Any) -> None:
    p = sub.add_parser(
        "ablate",
        help="the paper's ablation tables (components, layer, tau, budget) as runnable, resumable studies",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--study", required=True, help=f"one of {', '.join(STUDIES)}")
    p.add_argument("--suite", required=True, help="LIBERO suite (tau and budget: one with a TEAM preset)")
    model = p.add_mutually_exclusive_group(required=True)
    from team_vla.cli.model_args import add_family_argument, random_model_help

    model.add_argument("--checkpoint", metavar="DIR", help="folder of a LIBERO checkpoint (--model: its family)")
    model.add_argument("--random-model", metavar="NAME", help=random_model_help("random weights"))
    add_family_argument(p)
    p.add_argument("--layers", type=int, default=None,
                   help=f"random model's backbone depth (default {RANDOM_ABLATION_LAYERS}, the 7B's)")
    p.add_argument("--rows", default=None, metavar="KEY,KEY", help="run only these rows of the study (their keys, e.g. "
                   "full,tau=1; default: every row)")
    p.add_argument("--tasks", default="all", help="task ids: 'all' (default), '0,3', '2-5'")
    p.add_argument("--trials", type=int, default=50, help="trials per task, 1..50")
    p.add_argument("--max-steps", type=int, default=None, help="cap on policy steps per episode (smoke runs)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--db", default="team-vla-results.sqlite", help="SQLite results file (shared with eval)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default=None, help="the evaluated model's dtype (as eval)")
    p.add_argument("--latency", action="store_true", help="also time every row at the 7B shape on this machine")
    p.add_argument("--latency-config", default="full", help="'full' (7B shape, default) or 'tiny' (smoke run)")
    p.add_argument("--latency-layers", type=int, default=None,
                   help="--latency: time the 7B width with only N decoder layers (labelled truncated; saves time)")
    p.add_argument("--repeats", type=int, default=3, help="--latency: timed rounds (default 3)")
    p.add_argument("--warmup", type=int, default=1, help="--latency: untimed rounds first (default 1)")
    p.add_argument("--out", required=True, help="folder for the markdown, CSV, JSON and plot")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_ablate)


def cmd_ablate(args: argparse.Namespace) -> int:
    """Bad input: a ValueError or CliError naming the flag (``team-vla: error: ...``, exit 2)."""
    import team_vla
    from team_vla.bench.output import out_dir
    from team_vla.cli.common import check_device, int_in, log, parse_tasks
    from team_vla.eval.protocol import NUM_INIT_STATES, SUITES
    from team_vla.eval.runner import EvalPlan
    from team_vla.eval.store import ResultStore

    if args.study not in STUDIES:
        raise ValueError(f"--study {args.study!r}: expected one of {', '.join(STUDIES)}")
    if args.suite not in SUITES:
        raise ValueError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
    from team_vla.bench.ablate import check_study
    from team_vla.cli.model_args import family_of, policy_spec

    family = family_of(args)
    check_study(args.study, family)  # a study that does not apply says so, before anything loads
    if args.layers is not None:
        if args.random_model is None:
            raise ValueError("--layers only applies to --random-model")
        if "layers" not in family.takes:
            raise ValueError(f"--layers does not apply to {family.title} (its random model has its own depth)")
        int_in("--layers", args.layers, 1, 64)
    if args.latency and family.name != "oft":
        raise ValueError(f"--latency times OpenVLA-OFT at the 7B shape; for {family.title} run team-vla bench "
                         f"--model {family.name}")
    if args.checkpoint is not None and not Path(args.checkpoint).expanduser().is_dir():
        raise ValueError(f"--checkpoint {args.checkpoint}: folder not found")
    if args.latency_layers is not None:
        int_in("--latency-layers", args.latency_layers, 1, 32)
        if args.latency_config != "full":
            raise ValueError("--latency-layers applies to --latency-config full")
    if args.latency_config not in ("full", "tiny"):
        raise ValueError(f"--latency-config {args.latency_config!r}: expected full or tiny")
    spec = SUITES[args.suite]
    if args.max_steps is not None:
        int_in("--max-steps", args.max_steps, 1, spec.max_steps)
    int_in("--repeats", args.repeats, 1, 1000)
    int_in("--warmup", args.warmup, 0, 1000)
    check_device(args.device)
    from team_vla.bench.ablate import select_rows

    only = [k.strip() for k in args.rows.split(",") if k.strip()] if args.rows is not None else None
    select_rows(study_rows(args.study, args.suite), only)  # a suite without a preset, a bad row: before anything loads
    plan = EvalPlan(suite=args.suite, tasks=parse_tasks(args.tasks, spec.num_tasks),
                    trials=int_in("--trials", args.trials, 1, NUM_INIT_STATES), max_steps=args.max_steps,
                    seed=int_in("--seed", args.seed, 0, 2**31 - 1))
    out = out_dir(args.out)
    store = ResultStore(args.db)
    try:
        model_spec = policy_spec(args, args.suite, method="none")
        if args.layers is not None:
            model_spec = model_spec.replace(layers=args.layers)
        ablation = run_ablation(args.study, plan, store, model_spec, version=team_vla.__version__,
                                progress=not args.no_progress, log=log, only=only)
    finally:
        store.close()
    if args.latency:
        measure_latency(ablation, config=args.latency_config, device=args.device, repeats=args.repeats,
                        warmup=args.warmup, truncate_layers=args.latency_layers, log=log)
    command = command_line(args)
    ablation.files = write_outputs(ablation, out, command)
    header, rows = table_rows(ablation)
    from team_vla.bench.output import markdown_table

    print(markdown_table(header, rows), end="")
    print(f"({success_note(ablation)})")
    print("wrote " + ", ".join(ablation.files.values()))
    print(json.dumps({"ran": sum(r.ran for r in ablation.results), "skipped": sum(r.skipped for r in ablation.results)}))
    return 0
