"""``team-vla quickstart``: the embedded default run, end to end, with no files needed.

A random-weight tiny OpenVLA-OFT (the real 2 x 16 x 16 token geometry) drives one real
LIBERO episode, capped, with TEAM and once more without compression, both stored in one
SQLite file, then the report. It exercises exactly what a run with real weights does
(``team-vla eval --checkpoint DIR ...``), only smaller. It ends with what TEAM buys at the
real width: a few 7B-width decoder layers timed full vs TEAM at the run's kept counts
(:mod:`team_vla.bench.width`), since the tiny model's own latency is not the speed-up.
"""

from __future__ import annotations

import argparse
from typing import Any

from team_vla.cli.common import PROG, CliError, int_in

DEFAULT_DB = "results/quickstart.db"


def register(sub: Any) -> None:
    p = sub.add_parser(
        "quickstart",
        help="short real LIBERO run on a random tiny model: TEAM vs no compression, then the report",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", default="0", help="task id (default 0)")
    p.add_argument("--max-steps", type=int, default=40, help="policy steps per episode (default 40)")
    p.add_argument("--db", default=DEFAULT_DB, help=f"SQLite results file (default {DEFAULT_DB})")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--width-layers", type=int, default=2,
                   help="7B-width decoder layers timed at the end, 2..8; 0 skips that part (default 2)")
    p.add_argument("--width-rounds", type=int, default=3, help="their timed interleaved rounds, 1..50 (default 3)")
    p.set_defaults(func=cmd_quickstart)


def cmd_quickstart(args: argparse.Namespace) -> int:
    if int_in("--width-layers", args.width_layers, 0, 8) == 1:
        raise CliError("--width-layers 1: expected 0 (skip) or 2..8 (TEAM merges between two layers)")
    int_in("--width-rounds", args.width_rounds, 1, 50)
    common = [
        "--suite", args.suite, "--random-model", "tiny", "--tasks", str(args.task), "--trials", "1",
        "--max-steps", str(args.max_steps), "--db", args.db,
    ]  # fmt: skip
    if args.no_progress:
        common.append("--no-progress")
    for method in ("team", "none"):
        print(f"== {PROG} eval --method {method} {' '.join(common)}", flush=True)
        run_subcommand(["eval", "--method", method, *common])
    print(f"== {PROG} report --db {args.db}", flush=True)
    rc = run_subcommand(["report", "--db", args.db])
    if rc or not args.width_layers:
        return rc
    print(f"== what TEAM buys at the real width: {args.width_layers} decoder layers of the 7B, full vs TEAM, timed here",
          flush=True)
    from team_vla.bench import width

    kept1, kept2, instruction, flops_7b = team_run_counts(args.db, args.suite, args.max_steps)
    result = width.measure(kept1, kept2, instruction, layers=args.width_layers, rounds=args.width_rounds)
    for line in width.report_lines(result, flops_7b):
        print(line)
    return 0


def team_run_counts(db: str, suite: str, max_steps: int) -> tuple[float, float, str, float | None]:
    """The quickstart's TEAM run in ``db``: mean visual tokens kept after stage 1 and after the
    merge, an instruction it ran, and its FLOPs % at the 7B shape."""
    from pathlib import Path

    from team_vla.eval.report import open_results, summarize

    store = open_results([Path(db)])
    try:
        runs = [r for r in summarize(store)["runs"] if r["method"] == "team" and r["suite"] == suite
                and r["max_steps"] == max_steps and r["model_id"].startswith("random:tiny")]
        if not runs or runs[-1]["suite_total"]["kept_stage1"] is None:
            raise CliError(f"{db}: no TEAM run of the quickstart with kept-token counts")
        run = runs[-1]
        episode = store.episodes(run["run_key"], status="finished")[0]
    finally:
        store.close()
    total = run["suite_total"]
    return float(total["kept_stage1"]), float(total["kept_stage2"]), str(episode["instruction"]), run["flops_percent_7b"]


def run_subcommand(argv: list[str]) -> int:
    """``team-vla eval|report ARGS`` in this process, its errors left to the command line's
    handler (the quickstart sits below the parser: it registers only the two it drives)."""
    from team_vla.cli import eval_command, report_command

    parser = argparse.ArgumentParser(prog=PROG)
    sub = parser.add_subparsers(dest="command", required=True)
    eval_command.register(sub)
    report_command.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)
